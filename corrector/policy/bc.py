"""A learned, language-conditioned visuomotor policy (behaviour cloning), registered as "bc".

It takes exactly what openpi's LIBERO client sends a VLA and nothing privileged:

    "observation/image", "observation/wrist_image"  uint8 (224, 224, 3), as the env renders them for
                                                    a policy (rotated and padded as openpi's example)
    "observation/state"                             (8,) eef position, eef axis-angle, finger joints
    "prompt"                                        the instruction, possibly with a recovery directive

and returns a chunk of 10 actions, of which the loop executes 5 per replan as pi05 in openpi's LIBERO
example. The network (`BCModel`), one per suite, conditioned on the instruction:

    each view  224 px --avg pool--> 112 px --[conv s2 -> conv, GroupNorm, FiLM(lang), ReLU] x 4-->
               (14, 14, 128) --1x1 conv--> spatial softmax keypoints (64 x 2) ; global average (128)
    language   word tokens (corrector.policy.tokenizer) -> embedding + positions -> 2 transformer
               layers -> masked mean (128)
    state      (8,) normalised -> MLP (64)
    fusion     LayerNorm [agent 256; wrist 256; lang 128; state 64] -> MLP 512 x 2
    head       (10, 7): dims 0-5 in normalised units (clipped to [-1, 1]), dim 6 a gripper logit

Language reaches the image features through FiLM (as RT-1 / BC-Z: a per-channel scale and shift of
each block's feature map, computed from the instruction embedding, identity at initialisation) and
the fused vector directly. The views have separate weights: the agent view sees the scene, the wrist
view the grasp, and their statistics differ. Why 112 px: LIBERO's objects span tens of pixels at 224,
a 2x2 average (an exact anti-aliased downsampling) keeps them recognisable while cutting the
convolutions' cost 4x; it is also the verifier's resolution. The network also takes views already
pooled by part of that factor (`pooled_views`, `view_pool`): training data stored at 112 px takes a
quarter of the memory and trains the same weights. Spatial softmax gives the positions of
the features that matter (robomimic / BC-Z), the global average what is there.

Actions. The six arm dims are normalised per dimension to [-1, 1] by the training data's min and
max (`Normalization` variables in the model, saved with it: LIBERO's actions are bounded in [-1, 1],
so the extremes are finite, and an expert's saturated +-1 commands are exactly the ones quantiles
would clip). The head regresses them linearly and `act` clips to that range (so to LIBERO's
[-1, 1]): a tanh-bounded head traps L1 regression, since an overshoot lands on tanh's flat tail where
the gradient vanishes (the two-prompt overfit test stalled at the bound that way). The gripper
command is a binary choice (LIBERO: -1 open, +1 closed): a logit trained with BCE, its sign -> -1 / +1
at inference, so the arm never receives a half-closed command. Loss (`bc_loss`): L1 on the normalised
arm dims + BCE on the gripper, over the chunk steps that lie inside the episode (`mask`).

    model = BCModel(BCConfig(), vocab_size=len(tok), rngs=nnx.Rngs(0))
    arm, grip_logit = model(agent, wrist, state, tokens)      # (B, 10, 6) normalised, (B, 10)
    actions = model.act(agent, wrist, state, tokens)          # (B, 10, 7) in LIBERO's action units

    policy = BCPolicy(suite="libero_object")          # docs/results/policies/libero_object/checkpoint
    policy = registry.from_spec("bc:runs/policy_object")      # a train.policy run (or its checkpoint/)
    chunks = policy.infer_batch(obs_list)                     # (B, 10, 7); NaN rows + last_errors

Checkpoint (`save` / `load`; the conventions of `corrector.checkpoint`):

    <dir>/policy.json   {"policy": "bc", "format", "suite", "observation" (the spec it was trained
                         on), "chunk": [10, 7], "config": BCConfig fields, "tokenizer": vocabulary,
                         "vocab_size", "params", and what training adds ("train")}
    <dir>/state/        Orbax StandardCheckpointer of `nnx.state(model)` (weights + normalisation)
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from corrector.policy import ACTION_DIM, PolicyError, bucket, registry, validate_actions
from corrector.policy.tokenizer import PAD, Tokenizer
from corrector.verifier import Normalization

IMAGE_KEYS = ("observation/image", "observation/wrist_image")  # agent view, wrist view
STATE_KEY = "observation/state"
PROMPT_KEY = "prompt"
STATE_DIM = 8  # openpi's LIBERO observation/state
IMAGE_SHAPE = (224, 224, 3)  # what openpi's LIBERO client sends (uint8)
# What a checkpoint must have been trained on to be driven by openpi's LIBERO observations.
OBSERVATION_SPEC = {"image": list(IMAGE_SHAPE), "image_dtype": "uint8", "views": list(IMAGE_KEYS), "state": STATE_DIM}
META = "policy.json"
STATE = "state"
FORMAT = 1  # of policy.json; bump when the layout changes
REPO = pathlib.Path(__file__).resolve().parents[2]
SHIPPED = REPO / "docs" / "results" / "policies"  # <suite>/checkpoint
MIN_STD = 1e-3  # floor of a state dimension's std (a constant dimension would divide by zero)
MIN_HALF_RANGE = 1e-2  # floor of an action dimension's half range (a constant action)


@dataclasses.dataclass(frozen=True)
class BCConfig:
    image_size: int = 224  # input views, px (openpi's)
    pool: int = 2  # average pooling factor: 224 -> 112 px working resolution (see the docstring)
    channels: tuple[int, ...] = (32, 64, 128, 128)  # conv blocks' widths
    strides: tuple[int, ...] = (2, 2, 2, 1)  # their first conv's stride: 112 -> 14 px
    groups: int = 8  # GroupNorm groups
    keypoints: int = 64  # spatial-softmax keypoints per view
    max_tokens: int = 64  # prompt length limit (LIBERO's longest instruction + directive: ~46 tokens)
    embed: int = 128  # language embedding width
    text_layers: int = 2
    text_heads: int = 4
    state_dim: int = STATE_DIM
    state_hidden: int = 64
    hidden: int = 512  # fusion MLP width
    chunk: int = 10  # actions per chunk (pi05-LIBERO's action horizon)
    action_dim: int = ACTION_DIM

    def __post_init__(self):
        if self.image_size % self.pool:
            raise ValueError(f"pool {self.pool} does not divide image_size {self.image_size}")
        if len(self.channels) != len(self.strides) or not self.channels:
            raise ValueError(f"channels {self.channels} and strides {self.strides} need the same, nonzero length")
        if any(c % self.groups for c in self.channels):
            raise ValueError(f"GroupNorm groups {self.groups} must divide every channel count {self.channels}")
        if self.embed % self.text_heads:
            raise ValueError(f"text_heads {self.text_heads} must divide embed {self.embed}")
        if self.action_dim != ACTION_DIM:
            raise ValueError(f"action_dim {self.action_dim}; LIBERO's actions have {ACTION_DIM}")

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BCConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"BCConfig has no field {', '.join(unknown)}; its fields: {', '.join(sorted(known))}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


# ---- modules -------------------------------------------------------------------------------------


class ConvBlock(nnx.Module):
    """(B, H, W, C_in), lang (B, E) -> (B, H / stride, W / stride, C): conv (stride) -> GroupNorm ->
    ReLU -> conv -> GroupNorm -> FiLM -> ReLU."""

    def __init__(self, c_in: int, c: int, stride: int, cfg: BCConfig, *, rngs: nnx.Rngs):
        self.conv1 = nnx.Conv(c_in, c, (3, 3), strides=stride, rngs=rngs)
        self.norm1 = nnx.GroupNorm(c, num_groups=cfg.groups, rngs=rngs)
        self.conv2 = nnx.Conv(c, c, (3, 3), rngs=rngs)
        self.norm2 = nnx.GroupNorm(c, num_groups=cfg.groups, rngs=rngs)
        # Zero-initialised: FiLM starts as the identity (scale 1, shift 0), as in BC-Z.
        self.film = nnx.Linear(cfg.embed, 2 * c, kernel_init=nnx.initializers.zeros, rngs=rngs)

    def __call__(self, x, lang):
        x = jax.nn.relu(self.norm1(self.conv1(x)))
        x = self.norm2(self.conv2(x))
        scale, shift = jnp.split(self.film(lang), 2, axis=-1)
        return jax.nn.relu(x * (1.0 + scale[:, None, None]) + shift[:, None, None])


def spatial_softmax(x, temperature):
    """(B, H, W, K) -> (B, 2K): each channel's softmax-weighted mean (x, y) position in [-1, 1]."""
    b, h, w, k = x.shape
    attn = jax.nn.softmax(x.reshape(b, h * w, k) / temperature, axis=1)
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # (H * W, 2)
    return jnp.einsum("bnk,nd->bkd", attn, grid).reshape(b, 2 * k)


def average_pool(x, p: int):
    """(B, H, W, C) -> (B, H / p, W / p, C): the mean of each p x p block."""
    if p == 1:
        return x
    b, h, w, c = x.shape
    return x.reshape(b, h // p, p, w // p, p, c).mean(axis=(2, 4))


def view_pool(size: int, image_size: int, pool: int) -> int:
    """The pooling that takes `size` px views to the working resolution image_size / pool: views
    already pooled by a factor dividing `pool` (as `pooled_views` stores them) need only the rest.
    ValueError for a size that is not one of those."""
    work = image_size // pool
    if size % work or image_size % size:
        sizes = [image_size // k for k in range(1, pool + 1) if pool % k == 0]
        raise ValueError(
            f"views of {size} px; the policy takes {image_size} px (openpi's) or views average-pooled toward "
            f"its working resolution {work} px ({', '.join(map(str, sizes))} px: `pooled_views`)"
        )
    return size // work


def pooled_views(images, factor: int):
    """uint8 (B, 224, 224, 3) views -> uint8 (B, 224 / factor, 224 / factor, 3): the model's first step
    (average pooling toward the working resolution), rounded to uint8 (within 0.5 of 255 of what the
    model computes from the full views). Demonstrations stored this way (`train.demos --image-size
    112`: factor 2, the default model's whole pooling) take a quarter of the memory and train the
    same network, which takes either size (`view_pool`)."""
    x = average_pool(jnp.asarray(images, jnp.float32), factor)
    return jnp.clip(jnp.round(x), 0, 255).astype(jnp.uint8)


class ViewEncoder(nnx.Module):
    """One camera: uint8 (B, 224, 224, 3), or pooled toward the working resolution (`view_pool`),
    lang (B, E) -> (B, 2K + C_last)."""

    def __init__(self, cfg: BCConfig, *, rngs: nnx.Rngs):
        self.pool, self.size = cfg.pool, cfg.image_size
        widths = (3, *cfg.channels)
        self.blocks = nnx.List(
            [ConvBlock(a, c, s, cfg, rngs=rngs) for a, c, s in zip(widths[:-1], widths[1:], cfg.strides)]
        )
        self.keypoints = nnx.Conv(cfg.channels[-1], cfg.keypoints, (1, 1), rngs=rngs)
        self.log_temperature = nnx.Param(jnp.zeros(()))  # spatial softmax temperature, learned

    def __call__(self, images, lang):
        x = images.astype(jnp.float32) / 127.5 - 1.0
        x = average_pool(x, view_pool(images.shape[1], self.size, self.pool))
        for block in self.blocks:
            x = block(x, lang)
        kp = spatial_softmax(self.keypoints(x), jnp.exp(self.log_temperature[...]))
        return jnp.concatenate([kp, x.mean(axis=(1, 2))], axis=-1)


class TextLayer(nnx.Module):
    """Pre-LayerNorm transformer encoder layer over (B, L, E) with a (B, 1, L, L) attention mask."""

    def __init__(self, cfg: BCConfig, *, rngs: nnx.Rngs):
        e = cfg.embed
        self.norm1 = nnx.LayerNorm(e, rngs=rngs)
        self.attn = nnx.MultiHeadAttention(cfg.text_heads, e, decode=False, keep_rngs=False, rngs=rngs)
        self.norm2 = nnx.LayerNorm(e, rngs=rngs)
        self.mlp1 = nnx.Linear(e, 2 * e, rngs=rngs)
        self.mlp2 = nnx.Linear(2 * e, e, rngs=rngs)

    def __call__(self, x, mask):
        x = x + self.attn(self.norm1(x), mask=mask)
        return x + self.mlp2(jax.nn.gelu(self.mlp1(self.norm2(x))))


class TextEncoder(nnx.Module):
    """Tokens (B, L) int32 (0 = padding) -> (B, E): transformer layers, then the mean over real tokens."""

    def __init__(self, cfg: BCConfig, vocab_size: int, *, rngs: nnx.Rngs):
        self.embed = nnx.Embed(vocab_size, cfg.embed, rngs=rngs)
        self.position = nnx.Param(0.02 * jax.random.normal(rngs.params(), (cfg.max_tokens, cfg.embed)))
        self.layers = nnx.List([TextLayer(cfg, rngs=rngs) for _ in range(cfg.text_layers)])
        self.norm = nnx.LayerNorm(cfg.embed, rngs=rngs)

    def __call__(self, tokens):
        real = tokens != PAD
        x = self.embed(tokens) + self.position[...][: tokens.shape[1]]
        mask = nnx.make_attention_mask(real, real)
        for layer in self.layers:
            x = layer(x, mask)
        x = self.norm(x)
        w = real[..., None].astype(x.dtype)
        return (x * w).sum(axis=1) / jnp.maximum(w.sum(axis=1), 1.0)


class BCModel(nnx.Module):
    """(agent, wrist uint8 (B, 224, 224, 3), state (B, 8), tokens (B, L)) -> arm (B, H, 6) in normalised
    units (unbounded; the data's range is [-1, 1]) and gripper logits (B, H). `act` gives LIBERO's
    actions (B, H, 7)."""

    def __init__(self, cfg: BCConfig, vocab_size: int, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.agent = ViewEncoder(cfg, rngs=rngs)
        self.wrist = ViewEncoder(cfg, rngs=rngs)
        self.text = TextEncoder(cfg, vocab_size, rngs=rngs)
        self.state1 = nnx.Linear(cfg.state_dim, cfg.state_hidden, rngs=rngs)
        self.state2 = nnx.Linear(cfg.state_hidden, cfg.state_hidden, rngs=rngs)
        view = 2 * cfg.keypoints + cfg.channels[-1]
        fused = 2 * view + cfg.embed + cfg.state_hidden
        self.fuse_norm = nnx.LayerNorm(fused, rngs=rngs)
        self.fuse1 = nnx.Linear(fused, cfg.hidden, rngs=rngs)
        self.fuse2 = nnx.Linear(cfg.hidden, cfg.hidden, rngs=rngs)
        self.head = nnx.Linear(cfg.hidden, cfg.chunk * cfg.action_dim, rngs=rngs)
        # Training data statistics (set_statistics), saved with the weights, never trained.
        self.state_mean = Normalization(jnp.zeros(cfg.state_dim))
        self.state_std = Normalization(jnp.ones(cfg.state_dim))
        self.action_low = Normalization(-jnp.ones(cfg.action_dim))
        self.action_high = Normalization(jnp.ones(cfg.action_dim))

    def __call__(self, agent, wrist, state, tokens):
        lang = self.text(tokens)
        s = (state - self.state_mean[...]) / self.state_std[...]
        s = jax.nn.relu(self.state2(jax.nn.relu(self.state1(s))))
        z = jnp.concatenate([self.agent(agent, lang), self.wrist(wrist, lang), lang, s], axis=-1)
        z = jax.nn.relu(self.fuse1(self.fuse_norm(z)))
        z = jax.nn.relu(self.fuse2(z))
        out = self.head(z).reshape(-1, self.cfg.chunk, self.cfg.action_dim)
        return out[..., :-1], out[..., -1]

    def act(self, agent, wrist, state, tokens):
        """-> (B, H, 7) float32: arm dims in LIBERO's units, within the data's range (and [-1, 1]), gripper
        -1 / +1."""
        arm, logit = self(agent, wrist, state, tokens)
        grip = jnp.where(logit > 0, 1.0, -1.0)[..., None]
        arm = jnp.clip(self.denormalize_arm(jnp.clip(arm, -1.0, 1.0)), -1.0, 1.0)
        return jnp.concatenate([arm, grip], axis=-1)

    def _arm_scale(self):
        low, high = self.action_low[...][:-1], self.action_high[...][:-1]
        mid = 0.5 * (low + high)
        half = jnp.maximum(0.5 * (high - low), MIN_HALF_RANGE)
        return mid, half

    def normalize_arm(self, arm):
        """(..., 6) in action units -> normalised, clipped to [-1, 1]."""
        mid, half = self._arm_scale()
        return jnp.clip((arm - mid) / half, -1.0, 1.0)

    def denormalize_arm(self, z):
        mid, half = self._arm_scale()
        return mid + half * z

    def set_statistics(self, state_mean, state_std, action_low, action_high) -> None:
        """The training data's state mean / std (8,) and per-dimension action min / max (7,)."""
        arrays = [np.asarray(a, np.float32) for a in (state_mean, state_std, action_low, action_high)]
        want = [(self.cfg.state_dim,)] * 2 + [(self.cfg.action_dim,)] * 2
        if [a.shape for a in arrays] != want:
            raise ValueError(f"statistics have shapes {[a.shape for a in arrays]}; expected {want}")
        if not all(np.isfinite(a).all() for a in arrays):
            raise ValueError("statistics contain NaN/inf; the training data must be finite")
        self.state_mean[...] = jnp.asarray(arrays[0])
        self.state_std[...] = jnp.asarray(np.maximum(arrays[1], MIN_STD))
        self.action_low[...] = jnp.asarray(arrays[2])
        self.action_high[...] = jnp.asarray(np.maximum(arrays[3], arrays[2]))


def count_params(model: nnx.Module) -> int:
    """Trainable parameters."""
    return int(sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


def bc_loss(model: BCModel, batch: dict, gripper_weight: float = 1.0):
    """batch: images_agent, images_wrist (B, 224, 224, 3) uint8, state (B, 8), tokens (B, L) int32,
    actions (B, H, 7), mask (B, H) (1 where the chunk step lies inside the episode) ->
    (loss, metrics): L1 on the normalised arm dims + `gripper_weight` x BCE on the gripper logit,
    both averaged over the masked-in steps. Metrics: loss, arm_l1 (normalised), arm_l1_units
    (LIBERO's action units), gripper_bce, gripper_acc, weight (masked-in steps)."""
    arm, logit = model(batch["images_agent"], batch["images_wrist"], batch["state"], batch["tokens"])
    actions = batch["actions"].astype(jnp.float32)
    m = batch["mask"].astype(jnp.float32)
    n = jnp.maximum(m.sum(), 1.0)
    target = model.normalize_arm(actions[..., :-1])
    l1 = (jnp.abs(arm - target).mean(axis=-1) * m).sum() / n
    l1_units = (jnp.abs(model.denormalize_arm(arm) - actions[..., :-1]).mean(axis=-1) * m).sum() / n
    closed = (actions[..., -1] > 0).astype(jnp.float32)
    bce = (optax.sigmoid_binary_cross_entropy(logit, closed) * m).sum() / n
    acc = (((logit > 0) == (closed > 0)) * m).sum() / n
    loss = l1 + gripper_weight * bce
    metrics = {"loss": loss, "arm_l1": l1, "arm_l1_units": l1_units, "gripper_bce": bce, "gripper_acc": acc}
    return loss, {**metrics, "weight": m.sum()}


# ---- checkpoint ----------------------------------------------------------------------------------


def resolve(directory: str) -> str:
    """A checkpoint folder, or a `train.policy` run folder holding one in `checkpoint/`."""
    inner = os.path.join(directory, "checkpoint")
    if not os.path.exists(os.path.join(directory, META)) and os.path.exists(os.path.join(inner, META)):
        return inner
    return directory


def save(directory: str, model: BCModel, tokenizer: Tokenizer, suite: str, meta: dict | None = None) -> str:
    """Writes (or replaces, atomically: a sibling folder renamed into place) a policy checkpoint."""
    import orbax.checkpoint as ocp

    directory = os.path.abspath(directory)  # Orbax wants absolute paths
    tmp = directory + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(os.path.join(tmp, STATE), flat_state(model))
    ckptr.wait_until_finished()
    info = {
        "policy": "bc",
        "format": FORMAT,
        "suite": suite,
        "observation": OBSERVATION_SPEC,
        "chunk": [model.cfg.chunk, model.cfg.action_dim],
        "config": model.cfg.as_dict(),
        "vocab_size": len(tokenizer),
        "tokenizer": tokenizer.as_dict(),
        "params": count_params(model),
        **(meta or {}),
    }
    with open(os.path.join(tmp, META), "w") as f:
        json.dump(info, f, indent=1)
    old = directory + ".old"
    shutil.rmtree(old, ignore_errors=True)
    if os.path.exists(directory):
        os.rename(directory, old)
    os.rename(tmp, directory)
    shutil.rmtree(old, ignore_errors=True)
    return directory


def read_meta(directory: str) -> dict:
    """policy.json of a checkpoint; ValueError saying how to make one when it is missing."""
    path = os.path.join(resolve(directory), META)
    if not os.path.exists(path):
        raise ValueError(
            f"no bc policy checkpoint at {directory!r} ({path} does not exist); train one with "
            "`python -m train.policy --suite S --out runs/policy_S --data DEMOS` and pass "
            "`--policy bc:runs/policy_S`"
        )
    with open(path) as f:
        return json.load(f)


def check_meta(meta: dict, where: str, suite: str | None = None) -> None:
    """Raises ValueError naming what was expected if the checkpoint cannot serve `suite` through
    openpi's LIBERO observations (another policy, format, suite, observation spec or action size)."""
    if meta.get("policy") != "bc" or meta.get("format") != FORMAT:
        raise ValueError(
            f"checkpoint at {where!r} is policy {meta.get('policy')!r} format {meta.get('format')!r}; "
            f"expected policy 'bc' format {FORMAT}: retrain it with python -m train.policy"
        )
    if suite is not None and meta.get("suite") != suite:
        raise ValueError(
            f"checkpoint at {where!r} was trained on suite {meta.get('suite')!r}; expected {suite!r}: pass "
            f"that suite's checkpoint or train one with `python -m train.policy --suite {suite} --out "
            f"runs/policy_{suite} --data DEMOS`"
        )
    if meta.get("observation") != OBSERVATION_SPEC:
        raise ValueError(
            f"checkpoint at {where!r} was trained on observations {meta.get('observation')}; this policy takes "
            f"openpi's LIBERO observations {OBSERVATION_SPEC}: retrain it with python -m train.policy"
        )
    chunk = meta.get("chunk")
    if not (isinstance(chunk, list) and len(chunk) == 2 and chunk[1] == ACTION_DIM and chunk[0] >= 1):
        raise ValueError(f"checkpoint at {where!r} has action chunk {chunk}; expected [H, {ACTION_DIM}]")


def load(directory: str, suite: str | None = None) -> tuple[BCModel, Tokenizer, dict]:
    """-> (model with the saved weights and statistics, its tokenizer, policy.json). `suite`: the
    suite the caller runs (ValueError if the checkpoint is another's; see `check_meta`)."""

    directory = os.path.abspath(resolve(directory))
    meta = read_meta(directory)
    check_meta(meta, directory, suite)
    state_dir = os.path.join(directory, STATE)
    if not os.path.isdir(state_dir):
        raise ValueError(f"{state_dir} is missing: the checkpoint at {directory!r} is incomplete; retrain it")
    cfg = BCConfig.from_dict(meta["config"])
    if [cfg.chunk, cfg.action_dim] != meta["chunk"]:
        raise ValueError(
            f"checkpoint at {directory!r}: config chunk ({cfg.chunk}, {cfg.action_dim}) != {meta['chunk']}"
        )
    tokenizer = Tokenizer.from_dict(meta["tokenizer"])
    model = nnx.eval_shape(lambda: BCModel(cfg, len(tokenizer), rngs=nnx.Rngs(0)))
    try:
        stored = _restore_arrays(state_dir)
    except (ValueError, KeyError, FileNotFoundError) as e:
        raise ValueError(f"checkpoint at {directory!r}: its weights cannot be read ({e}); retrain it") from None
    try:
        set_flat_state(model, _by_path(stored))
    except ValueError as e:
        raise ValueError(f"checkpoint at {directory!r}: its weights do not fit its config ({e}); retrain it") from None
    return model, tokenizer, meta


def _restore_arrays(state_dir: str) -> dict:
    """The stored tree as host NumPy arrays: no target tree and no sharding, so a checkpoint saved on
    a GPU under one Flax version loads on a CPU under another."""
    import orbax.checkpoint as ocp

    ckptr = ocp.PyTreeCheckpointer()
    meta = ckptr.metadata(state_dir)
    tree = meta.item_metadata.tree if hasattr(meta, "item_metadata") else meta.tree
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), tree)
    return ckptr.restore(state_dir, args=ocp.args.PyTreeRestore(restore_args=args))


def _key(path) -> str:
    """A state path as 'agent/blocks/0/conv1/kernel', whatever the Flax version calls its parts (an
    int or a str list index, the Variable's value as an attribute or a 'value' key)."""
    parts = [str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path]
    return "/".join(parts[:-1] if parts and parts[-1] == "value" else parts)


def _by_path(tree) -> dict:
    """{`_key` of each leaf's path: leaf}."""
    return {_key(path): leaf for path, leaf in jax.tree_util.tree_leaves_with_path(tree)}


def flat_state(model: nnx.Module) -> dict[str, jax.Array]:
    """The model's arrays keyed by their path ('agent/blocks/0/conv1/kernel'): the checkpoint's layout,
    the same under every Flax version (nnx.State's own tree is not)."""
    return _by_path(nnx.state(model))


def set_flat_state(model: nnx.Module, arrays: dict[str, np.ndarray]) -> None:
    """Puts `arrays` (as `flat_state` keys them) into the model; ValueError naming the missing, the
    unexpected and the misshapen ones."""
    state = nnx.state(model)
    want = _by_path(state)  # in the tree's leaf order
    missing, extra = sorted(set(want) - set(arrays)), sorted(set(arrays) - set(want))
    shape = [k for k in want if k in arrays and tuple(arrays[k].shape) != tuple(want[k].shape)]
    if missing or extra or shape:
        raise ValueError(
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''}, unexpected {extra[:5]}"
            f"{'...' if len(extra) > 5 else ''}, other shapes {shape[:5]}"
        )
    leaves = [jnp.asarray(arrays[k], dtype=leaf.dtype) for k, leaf in want.items()]
    nnx.update(model, jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(state), leaves))


def state_hash(model: nnx.Module) -> str:
    """sha256 (16 hex digits) of the model's arrays (weights and statistics), in path order."""
    h = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_leaves_with_path(nnx.state(model)), key=lambda kv: str(kv[0])):
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def shipped(suite: str) -> pathlib.Path:
    """Where the shipped checkpoint of `suite` lives."""
    return SHIPPED / suite / "checkpoint"


# ---- the policy ----------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnums=0)
def _act(graphdef, state, agent, wrist, st, tokens):
    """The jitted forward, shared by every policy of one architecture (graphdef) and batch shape."""
    return nnx.merge(graphdef, state).act(agent, wrist, st, tokens)


@registry.register("bc")
def make(path: str | None = None, suite: str | None = None, replan: int = 5):
    """`--policy bc`: every shipped checkpoint, each prompt served by its suite's (`ShippedPolicies`);
    `bc:PATH`: a checkpoint or a train.policy run folder; `bc:suite=S`: the shipped checkpoint of S
    (both a `BCPolicy`). `replan`: actions the loop executes per chunk."""
    if path is None and suite is None:
        return ShippedPolicies(replan=replan)
    return BCPolicy(path, suite, replan)


make.positional = "path"  # registry.parse_spec: "bc:PATH" is bc(path=PATH)


class BCPolicy:
    """The trained policy in-process: one jitted forward over the whole (padded) batch on the default
    device. `path`: a checkpoint or a train.policy run folder (`--policy bc:PATH`); None: the shipped
    checkpoint of `suite` (`--policy bc:suite=libero_object`). `replan`: actions the loop executes per
    chunk (declared in `metadata`; the loop's `replan_steps` decides)."""

    def __init__(self, path: str | None = None, suite: str | None = None, replan: int = 5):
        if path is None:
            if suite is None:
                raise ValueError(
                    "BCPolicy needs a checkpoint: a path (a train.policy run folder or its checkpoint/) or a "
                    "suite for the shipped checkpoint docs/results/policies/S/checkpoint"
                )
            path = str(shipped(suite))
            if not os.path.exists(os.path.join(path, META)):
                raise ValueError(
                    f"no shipped bc policy for suite {suite!r} ({path} does not exist); train one with "
                    f"`python -m train.policy --suite {suite} --out runs/policy_{suite} --data DEMOS` and pass "
                    f"`--policy bc:runs/policy_{suite}`"
                )
        model, self.tokenizer, meta = load(str(path), suite)
        self.cfg = model.cfg
        if isinstance(replan, bool) or not isinstance(replan, int) or not 1 <= replan <= self.cfg.chunk:
            raise ValueError(f"replan must be an integer in [1, {self.cfg.chunk}] (actions per chunk), got {replan!r}")
        self.path = os.path.abspath(resolve(str(path)))
        self.suite = meta["suite"]
        self._graphdef, state = nnx.split(model)
        self._state = jax.device_put(state)
        self.metadata = {
            "policy": "bc",
            "suite": self.suite,
            "action_horizon": self.cfg.chunk,
            "chunk": [self.cfg.chunk, self.cfg.action_dim],
            "replan": replan,
            "needs_images": True,
            "needs_privileged": False,
            "checkpoint": self.path,
            "checkpoint_hash": state_hash(model),
            "params": count_params(model),
        }
        self.last_errors: dict[int, str] = {}

    def infer(self, obs: dict) -> dict:
        """One observation -> {"actions": (10, 7) float32}; PolicyError if it is malformed."""
        out = self.infer_batch([obs])
        if 0 in self.last_errors:
            raise PolicyError(self.last_errors[0])
        return {"actions": out[0]}

    def infer_batch(self, obs_list: list[dict]) -> np.ndarray:
        """(B,) openpi observations -> (B, 10, 7) float32; malformed rows NaN, explained in last_errors."""
        self.last_errors = {}
        h = self.cfg.chunk
        out = np.full((len(obs_list), h, ACTION_DIM), np.nan, np.float32)
        rows, good = [], []
        for i, o in enumerate(obs_list):
            try:
                rows.append(self._row(o))
                good.append(i)
            except ValueError as e:
                self.last_errors[i] = str(e)
        if not good:
            return out
        n, b = len(good), bucket(len(good))
        agent, wrist, state, tokens = (np.stack([r[k] for r in rows]) for k in range(4))
        pad = lambda x: np.pad(x, [(0, b - n)] + [(0, 0)] * (x.ndim - 1))  # noqa: E731  NumPy: no compile per n
        actions = np.asarray(_act(self._graphdef, self._state, pad(agent), pad(wrist), pad(state), pad(tokens)))[:n]
        for j, i in enumerate(good):
            try:
                out[i] = validate_actions(actions[j], h)
            except PolicyError as e:
                self.last_errors[i] = str(e)
        return out

    def _row(self, o) -> tuple:
        """One observation -> (agent, wrist uint8 (224, 224, 3), state (8,) float32, tokens (L,)); ValueError
        naming the malformed field."""
        if not isinstance(o, dict):
            raise ValueError(f"observation is a {type(o).__name__}; expected openpi's dict")
        missing = [k for k in (*IMAGE_KEYS, STATE_KEY, PROMPT_KEY) if k not in o]
        if missing:
            raise ValueError(f"observation lacks {missing}; the bc policy needs both views, the state and the prompt")
        views = []
        for k in IMAGE_KEYS:
            a = np.asarray(o[k])
            if a.shape != IMAGE_SHAPE or a.dtype != np.uint8:
                raise ValueError(f"{k} is {a.dtype} {a.shape}; expected uint8 {IMAGE_SHAPE} as openpi sends it")
            views.append(a)
        s = np.asarray(o[STATE_KEY])
        if s.shape != (self.cfg.state_dim,) or s.dtype.kind not in "iuf" or not np.isfinite(s).all():
            raise ValueError(f"{STATE_KEY} is {s.dtype} {s.shape}; expected {self.cfg.state_dim} finite numbers")
        prompt = o[PROMPT_KEY]
        if not isinstance(prompt, str) or not prompt.strip():
            raise ValueError(f"prompt is {prompt!r}; expected the instruction text")
        return views[0], views[1], s.astype(np.float32), self.tokenizer.encode(prompt, self.cfg.max_tokens)


def _instruction_key(text: str) -> str:
    """An instruction as the router compares it: its words, lower case (`tokenizer.words`)."""
    from corrector.policy.tokenizer import words

    return " ".join(words(text))


class ShippedPolicies:
    """`--policy bc`: every shipped checkpoint (`SHIPPED`/<suite>/checkpoint, or `root`), one `BCPolicy`
    per suite, each request served by the checkpoint of the suite whose LIBERO instruction it carries
    (the prompt's instruction, a recovery directive stripped: `prompts.parse`). One name for the whole
    benchmark, as one pi05_libero serves every LIBERO suite: the loop, the server and the collectors
    need not know the suite. A prompt of no shipped suite gets a NaN row and a reason; an instruction
    that two shipped suites share is refused when the policies load (pass bc:suite=S instead)."""

    def __init__(self, root: str | os.PathLike | None = None, replan: int = 5):
        from envs_mjx import libero_data

        root = pathlib.Path(SHIPPED if root is None else root)
        suites = sorted(p.parent.parent.name for p in root.glob(f"*/checkpoint/{META}")) if root.is_dir() else []
        if not suites:
            raise ValueError(
                f"no shipped bc policy in {root} (no <suite>/checkpoint/{META}); train one with "
                "`python -m train.policy --suite S --out runs/policy_S --data DEMOS` and pass "
                "`--policy bc:runs/policy_S`"
            )
        self.policies = {s: BCPolicy(str(root / s / "checkpoint"), s, replan) for s in suites}
        self.route: dict[str, str] = {}  # instruction key -> suite
        for s in suites:
            for task in libero_data.task_order(s):
                key = _instruction_key(libero_data.task_language(task))
                if self.route.setdefault(key, s) != s:
                    raise ValueError(
                        f"the shipped policies of {self.route[key]} and {s} both take the instruction {key!r}: "
                        "pass --policy bc:suite=S for the suite you run"
                    )
        first = self.policies[suites[0]].metadata
        shapes = {tuple(p.metadata["chunk"]) for p in self.policies.values()}
        if len(shapes) != 1:
            raise ValueError(f"the shipped policies' action chunks differ ({sorted(shapes)}); retrain them alike")
        self.metadata = {
            "policy": "bc",
            "suites": suites,
            "action_horizon": first["action_horizon"],
            "chunk": first["chunk"],
            "replan": replan,
            "needs_images": True,
            "needs_privileged": False,
            "checkpoints": {s: p.metadata["checkpoint"] for s, p in self.policies.items()},
            "checkpoint_hash": {s: p.metadata["checkpoint_hash"] for s, p in self.policies.items()},
        }
        self.last_errors: dict[int, str] = {}

    def suite_of(self, obs) -> str:
        """The suite whose checkpoint serves `obs`; ValueError naming the shipped suites if none."""
        prompt = obs.get(PROMPT_KEY) if isinstance(obs, dict) else None
        if not isinstance(prompt, str):
            return next(iter(self.policies))  # that policy's own checks name what is wrong
        from corrector import prompts

        suite = self.route.get(_instruction_key(prompts.parse(prompt)[0]))
        if suite is None:
            raise ValueError(
                f"the prompt's instruction {prompts.parse(prompt)[0][:80]!r} is none of LIBERO's instructions of "
                f"the shipped policies' suites ({', '.join(self.policies)}); pass --policy bc:PATH for another"
            )
        return suite

    def infer(self, obs: dict) -> dict:
        """One observation -> {"actions": (10, 7) float32}; PolicyError if it is malformed or of no suite."""
        try:
            return self.policies[self.suite_of(obs)].infer(obs)
        except ValueError as e:
            raise PolicyError(str(e)) from None

    def infer_batch(self, obs_list: list[dict]) -> np.ndarray:
        """(B,) openpi observations -> (B, 10, 7) float32: each suite's rows in one call of its policy;
        malformed rows and rows of no shipped suite NaN, explained in last_errors."""
        self.last_errors = {}
        h, a = self.metadata["chunk"]
        out = np.full((len(obs_list), h, a), np.nan, np.float32)
        rows: dict[str, list[int]] = {}
        for i, o in enumerate(obs_list):
            try:
                rows.setdefault(self.suite_of(o), []).append(i)
            except ValueError as e:
                self.last_errors[i] = str(e)
        for suite, idx in rows.items():
            policy = self.policies[suite]
            out[idx] = policy.infer_batch([obs_list[i] for i in idx])
            self.last_errors.update({idx[j]: msg for j, msg in policy.last_errors.items()})
        return out
