"""Train the language-conditioned visuomotor policy (`corrector.policy.bc`) of one suite on demonstrations.

    python -m train.policy --suite libero_object --data data/demos/object --out runs/policy_object
        [--steps 30000] [--batch 64] [--lr 3e-4] [--weight-decay 1e-4] [--warmup 500] [--seed 0]
        [--save-every 1000] [--eval-every 1000] [--val-fraction 0.1] [--shift 8] [--photometric 0.1]
        [--time-limit 540] [--until N] [--model-config '{"hidden": 256}']

then `--policy bc:runs/policy_object` (eval.run, train.collect, the server). One policy per suite,
conditioned on the instruction; the suite's vocabulary (`Tokenizer.for_suite`) plus every word of
the data's prompts is stored in the checkpoint.

Demonstrations (`write_demos` writes them; `python -m train.demos` generates them), robomimic / LIBERO-like:

    <data>/manifest.json   {"format": "bc-demos/1", "suite": S,
                            "shards": {"shard_00000.hdf5": {"demos": ["demo_0", ...], "steps": [T, ...]}}}
    <data>/shard_00000.hdf5
      data/ attrs: suite
        demo_<i>/ attrs: prompt (the instruction the policy was given, possibly with a recovery
                         directive), and whatever the writer adds (task, seed, success, ...)
          obs/agentview_rgb (T, S, S, 3) uint8       obs/eye_in_hand_rgb (T, S, S, 3) uint8
          obs/state (T, 8) float32                    actions (T, 7) float32
          [more datasets of T rows the writer adds (`Demo.extra`), e.g. executed_actions]

The manifest and a shard's entry may hold more keys than these (what made the data: `train.demos`
records its settings and per-shard counts there); the reader needs only the ones shown, and ignores
extra datasets.

The views are stored as the policy receives them (`env.observe(state, images="policy")`: rotated and
padded to 224 as openpi's LIBERO client does), S = 224, or at the policy's working resolution
(S = 112: `bc.pooled_views`, the network's own first step, a quarter of the memory; the network
takes either); nothing flips them again. `--data` may name several folders (comma-separated, one
suite, one view size: e.g. one per `train.demos` process), read as one. Action t is the one taken
after observation t. Reading refuses data that cannot train: wrong shapes or dtypes (named), demos
with NaN/inf in state or actions, and empty demos (T = 0), with their counts and names. All of it is
held in host memory (~300 KB per step for the two views at 224 px, ~75 KB at 112).

Training: episode-disjoint split (`--val-fraction` of the episodes held out with all their demos, seeded); every training
step is a sample of `--batch` steps of the training demos (a seeded permutation per epoch, a pure
function of seed and step), each with its chunk of the next 10 actions (masked past the episode's
end); random shifts of both views by up to `--shift` px at 224 (DrQ-style, 0 disables; half that on 112 px data), then
each view's gain per channel jittered by up to `--photometric` and its level by half that x 255 (0
disables), so that what another renderer of the same scene changes (the original LIBERO's OpenGL
against MJX-Warp's: RMSE 6-15 of 255 per view) is not a cue; AdamW with gradient
clipping and a warmup + cosine schedule over `--steps`. Every `--eval-every` steps the held-out demos'
loss (up to 1024 steps of them) is logged; every `--save-every` steps the training state (model,
optimizer, step, rng, data position and the log) is saved atomically with Orbax, so rerunning the
same command resumes exactly where it stopped. `--time-limit S` saves and stops S seconds after
the command started (reading the data counts), `--until N` after step N of the `--steps` schedule
(exit 3 for both: incomplete, rerun to continue; the policy of that step is written), so a run can
go on in time-boxed jobs, and a policy can be taken from part way through a schedule.

Writes to --out: run.json (the arguments and the data's fingerprint a rerun must match),
train_state/ (Orbax CheckpointManager), checkpoint/ (the policy: what `--policy bc:OUT` loads; at
most ~10 MB with the default config), metrics.json (losses, steps, seconds, parameter count and
checkpoint size). Prints one JSON line last.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import os
import queue
import sys
import threading
import time
from collections.abc import Iterable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm import tqdm

from corrector.policy import ACTION_DIM, bc
from corrector.policy.bc import IMAGE_SHAPE, STATE_DIM, BCConfig, BCModel, bc_loss
from corrector.policy.tokenizer import Tokenizer
from envs_mjx import cli

FORMAT = "bc-demos/1"
MANIFEST = "manifest.json"
VIEWS = ("agentview_rgb", "eye_in_hand_rgb")  # obs/ datasets: agent view, wrist view
EVAL_STEPS = 1024  # held-out steps evaluated (evenly spaced over the held-out demos), fixed for comparability
CLIP_NORM = 1.0  # global gradient norm clip
FINAL_LR = 0.01  # cosine schedule's end, as a fraction of --lr
NAMES_SHOWN = 5  # demos named in a refusal
FETCH_EVERY = 20  # steps between fetches of the training metrics from the device


class DemoError(ValueError):
    """Demonstrations that cannot train a policy; the message says which and why."""


# ---- demonstrations ------------------------------------------------------------------------------


@dataclasses.dataclass
class Demo:
    """One demonstration: T steps of what the policy saw and did."""

    agentview: np.ndarray  # (T, 224, 224, 3) uint8
    wrist: np.ndarray  # (T, 224, 224, 3) uint8
    state: np.ndarray  # (T, 8) float32
    actions: np.ndarray  # (T, 7) float32
    prompt: str
    attrs: dict = dataclasses.field(default_factory=dict)  # stored as the demo's HDF5 attributes
    extra: dict = dataclasses.field(default_factory=dict)  # more datasets of the demo: path -> (T, ...) array


#: How a shard stores the views: gzip (level 1, the smallest), lzf (h5py's own filter: faster to
#: write and read), none (contiguous: the fastest; ~1.6x gzip's size on LIBERO's renders).
COMPRESSIONS = ("gzip", "lzf", "none")


def write_demos(
    folder: str,
    demos: Iterable[Demo],
    suite: str,
    shard: str | None = None,
    info: dict | None = None,
    compression: str = "gzip",
) -> str:
    """Adds one shard holding `demos` to `folder` (created) and lists it in the manifest, with the
    keys of `info` in its entry (what made the shard); both are written to a temporary name and
    renamed, so a killed writer leaves no half-written file. Demos are numbered on from the
    folder's last. `compression`: one of COMPRESSIONS, for the views (readers need nothing to
    know it). -> the shard's path."""
    import h5py

    if compression not in COMPRESSIONS:
        raise ValueError(f"compression {compression!r}: pass one of {', '.join(COMPRESSIONS)}")
    demos = list(demos)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, MANIFEST)
    manifest = {"format": FORMAT, "suite": suite, "shards": {}}
    if os.path.exists(path):
        manifest = _read_manifest(folder)
        if manifest["suite"] != suite:
            raise DemoError(f"{folder} holds demos of suite {manifest['suite']!r}; cannot add {suite!r} ones")
    first = sum(len(s["demos"]) for s in manifest["shards"].values())
    shard = shard or f"shard_{len(manifest['shards']):05d}.hdf5"
    if shard in manifest["shards"]:
        raise DemoError(f"{folder} already holds shard {shard}")
    names, steps = [], []
    tmp = os.path.join(folder, shard + ".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["suite"] = suite
        for k, d in enumerate(demos):
            name = f"demo_{first + k}"
            g = data.create_group(name)
            g.attrs.update({"prompt": d.prompt, **d.attrs})
            obs = g.create_group("obs")
            for key, images in zip(VIEWS, (d.agentview, d.wrist)):
                images = np.asarray(images)
                chunked = len(images) > 0 and images.ndim == 4 and compression != "none"
                obs.create_dataset(
                    key,
                    data=images,
                    compression=compression if chunked else None,
                    compression_opts=1 if chunked and compression == "gzip" else None,
                    chunks=(1, *images.shape[1:]) if chunked else None,  # one frame per chunk: random access
                )
            obs.create_dataset("state", data=np.asarray(d.state, np.float32))
            g.create_dataset("actions", data=np.asarray(d.actions, np.float32))
            for key, value in d.extra.items():
                g.create_dataset(key, data=np.asarray(value))
            names.append(name)
            steps.append(int(len(d.actions)))
    os.replace(tmp, os.path.join(folder, shard))
    manifest["shards"][shard] = {**(info or {}), "demos": names, "steps": steps}
    cli.write_json(path, manifest)
    return os.path.join(folder, shard)


def _read_manifest(folder: str) -> dict:
    path = os.path.join(folder, MANIFEST)
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"no demonstration folder at {folder!r} ({path} does not exist); write one with "
            "train.policy.write_demos (see python -m train.policy --help for the layout)"
        )
    try:
        with open(path) as f:
            manifest = json.load(f)
        ok = manifest.get("format") == FORMAT and isinstance(manifest.get("shards"), dict)
    except (OSError, ValueError, AttributeError) as e:
        raise DemoError(f"{path} is not a readable demonstration manifest ({type(e).__name__}: {e})") from None
    if not ok:
        raise DemoError(f"{path}: expected format {FORMAT!r} with a 'shards' mapping; got {manifest.get('format')!r}")
    return manifest


@dataclasses.dataclass
class Demos:
    """Every step of a demonstration folder, concatenated (E demos, N steps)."""

    agent: np.ndarray  # (N, S, S, 3) uint8: S 224, or the policy's working resolution
    wrist: np.ndarray  # (N, S, S, 3) uint8
    state: np.ndarray  # (N, 8) float32
    actions: np.ndarray  # (N, 7) float32
    offsets: np.ndarray  # (E + 1,) int64: demo e is steps offsets[e]:offsets[e + 1]
    prompts: list[str]  # (E,)
    names: list[str]  # (E,) "shard_00000.hdf5/demo_3"
    fingerprint: str  # sha256 of the manifest
    # (E,) the episode each demo was cut from: "task T episode e" where the demo's attributes say
    # (train.demos writes one demo per prompt run of an episode), else the demo's own name
    groups: list[str] = dataclasses.field(default_factory=list)

    @property
    def episode(self) -> np.ndarray:
        """(N,) the demo of each step."""
        return np.repeat(np.arange(len(self.prompts)), np.diff(self.offsets))


def read_demos(folder: str, suite: str, progress: bool = False) -> Demos:
    """Reads and validates a demonstration folder of `suite` (see the module docstring), or several
    (comma-separated: e.g. one per `train.demos` process), concatenated in the order given. Raises
    FileNotFoundError without a manifest, DemoError for another suite, missing shards, wrong shapes
    (naming the dataset, its shape and the expected one), views of different sizes, NaN / inf or
    empty demos (with counts)."""
    import h5py

    folders = [f.strip() for f in folder.split(",") if f.strip()]
    if not folders:
        raise DemoError(f"--data {folder!r} names no folder")
    if len(set(folders)) != len(folders):
        raise DemoError(f"--data {folder!r} names a folder twice; each may appear once")
    digest = hashlib.sha256()
    entries = []  # (folder, shard, demo name, T, view size)
    for where in folders:
        manifest = _read_manifest(where)
        if manifest.get("suite") != suite:
            raise DemoError(f"{where} holds demos of suite {manifest.get('suite')!r}; expected {suite!r} (--suite)")
        with open(os.path.join(where, MANIFEST), "rb") as f:
            digest.update(f.read())
        for shard, info in manifest["shards"].items():
            path = os.path.join(where, shard)
            if not os.path.isfile(path):
                raise DemoError(
                    f"{path} is listed in {MANIFEST} but missing; restore it or remove it from the manifest"
                )
            with h5py.File(path, "r") as f:
                for name in info["demos"]:
                    if f"data/{name}" not in f:
                        raise DemoError(f"{path}: no group data/{name} (listed in {MANIFEST})")
                    entries.append((where, shard, name, *_check_shapes(f[f"data/{name}"], f"{shard}/{name}")))
    fingerprint = digest.hexdigest()[:16]
    if not entries:
        raise DemoError(f"{folder} holds no demos; expected at least one")
    sizes = sorted({e[4] for e in entries})
    if len(sizes) > 1:
        raise DemoError(
            f"{folder}: views of {' and '.join(map(str, sizes))} px; every demo of one training run needs the "
            "same size (regenerate with one train.demos --image-size)"
        )
    size = sizes[0]
    single = len(folders) == 1
    label = lambda where, shard, name: f"{shard}/{name}" if single else f"{where}/{shard}/{name}"  # noqa: E731
    empty = [label(w, s, n) for w, s, n, t, _ in entries if t == 0]
    total = sum(e[3] for e in entries)
    agent = np.empty((total, size, size, 3), np.uint8)
    wrist = np.empty((total, size, size, 3), np.uint8)
    state = np.empty((total, STATE_DIM), np.float32)
    actions = np.empty((total, ACTION_DIM), np.float32)
    offsets, prompts, names, groups, nan = [0], [], [], [], []
    by_shard: dict[tuple[str, str], list] = {}
    for w, s, n, t, _ in entries:
        by_shard.setdefault((w, s), []).append((n, t))
    bar = tqdm(total=len(entries), desc="reading demos", unit="demo", leave=False, disable=not progress)
    for (where, shard), demos in by_shard.items():
        with h5py.File(os.path.join(where, shard), "r") as f:
            for name, t in demos:
                g = f[f"data/{name}"]
                a, b = offsets[-1], offsets[-1] + t
                if t:
                    g[f"obs/{VIEWS[0]}"].read_direct(agent, dest_sel=np.s_[a:b])
                    g[f"obs/{VIEWS[1]}"].read_direct(wrist, dest_sel=np.s_[a:b])
                    state[a:b] = g["obs/state"][()]
                    actions[a:b] = g["actions"][()]
                bad = int((~np.isfinite(state[a:b])).sum() + (~np.isfinite(actions[a:b])).sum())
                if bad:
                    nan.append((label(where, shard, name), bad))
                prompt = g.attrs.get("prompt", "")
                prompt = prompt.decode() if isinstance(prompt, bytes) else str(prompt)
                if not prompt.strip():
                    raise DemoError(
                        f"{label(where, shard, name)}: no 'prompt' attribute; every demo needs the instruction it followed"
                    )
                prompts.append(prompt)
                names.append(label(where, shard, name))
                groups.append(
                    f"{'' if single else where + ': '}task {g.attrs['task']} episode {g.attrs['episode']}"
                    if "task" in g.attrs and "episode" in g.attrs
                    else names[-1]
                )
                offsets.append(b)
                bar.update(1)
    bar.close()
    if nan or empty:
        parts = []
        if nan:
            shown = ", ".join(f"{n} ({k} values)" for n, k in nan[:NAMES_SHOWN])
            parts.append(
                f"{len(nan)} contain NaN/inf in state or actions: {shown}{' ...' if len(nan) > NAMES_SHOWN else ''}"
            )
        if empty:
            parts.append(
                f"{len(empty)} are empty (T = 0): {', '.join(empty[:NAMES_SHOWN])}{' ...' if len(empty) > NAMES_SHOWN else ''}"
            )
        raise DemoError(
            f"{folder}: of {len(entries)} demos, " + "; ".join(parts) + "; remove them or regenerate the data"
        )
    return Demos(agent, wrist, state, actions, np.asarray(offsets, np.int64), prompts, names, fingerprint, groups)


def _check_shapes(g, where: str) -> tuple[int, int]:
    """-> (T, view size S) of one demo group; DemoError naming a missing dataset or a wrong shape / dtype.
    Views are square uint8 (T, S, S, 3), both of one size: 224 px as the policy receives them, or
    its working resolution (`bc.pooled_views`)."""
    want = {"obs/state": ((STATE_DIM,), "f"), "actions": ((ACTION_DIM,), "f")}
    size = (
        g[f"obs/{VIEWS[0]}"].shape[1] if f"obs/{VIEWS[0]}" in g and g[f"obs/{VIEWS[0]}"].ndim == 4 else IMAGE_SHAPE[0]
    )
    for view in VIEWS:
        want[f"obs/{view}"] = ((size, size, 3), "uint8")
    lengths = {}
    for key, (tail, dtype) in want.items():
        if key not in g:
            raise DemoError(f"{where}: no dataset {key}; expected (T, {', '.join(map(str, tail))})")
        ds = g[key]
        ok_dtype = ds.dtype == np.uint8 if dtype == "uint8" else ds.dtype.kind == "f"
        if ds.ndim != 1 + len(tail) or tuple(ds.shape[1:]) != tail or not ok_dtype:
            kind = "uint8" if dtype == "uint8" else "float"
            raise DemoError(
                f"{where}: {key} is {ds.dtype} {tuple(ds.shape)}; expected (T, {', '.join(map(str, tail))}) {kind}"
            )
        lengths[key] = ds.shape[0]
    if len(set(lengths.values())) != 1:
        raise DemoError(f"{where}: datasets of different lengths {lengths}; every one needs T rows")
    return int(lengths["actions"]), int(size)


# ---- batches -------------------------------------------------------------------------------------


@dataclasses.dataclass
class Split:
    """The training or held-out steps of `Demos`: chunk targets are built from `end`."""

    frames: np.ndarray  # (M,) step indices into Demos
    end: np.ndarray  # (N,) per step of Demos: the end offset of its demo


def split_demos(d: Demos, val_fraction: float, seed: int) -> tuple[Split, Split, list[int]]:
    """Episode-disjoint: of the G episodes the demos were cut from (`Demos.groups`; each demo its own
    where they do not say), round(val_fraction x G) (at least one when G >= 2 and the fraction is
    positive), drawn with `seed`, are held out with every demo of theirs, so no segment of a held-out
    episode trains. -> (train, val, held-out demo indices)."""
    groups = d.groups or d.names
    order = list(dict.fromkeys(groups))  # the episodes in order of first appearance
    g = len(order)
    n_val = 0 if val_fraction <= 0 or g < 2 else min(g - 1, max(1, round(val_fraction * g)))
    held_groups = {order[i] for i in np.random.default_rng(seed).permutation(g)[:n_val]}
    held = [i for i, x in enumerate(groups) if x in held_groups]
    ep = d.episode
    end = d.offsets[1:][ep]
    is_val = np.isin(ep, held)
    return Split(np.nonzero(~is_val)[0], end), Split(np.nonzero(is_val)[0], end), held


def batch_positions(seed: int, step: int, batch: int, n: int) -> np.ndarray:
    """(batch,) positions in 0..n-1 of training step `step` (0-based): the step's slice of the
    concatenated per-epoch permutations, each epoch's drawn from (seed, epoch). A pure function of
    its arguments, which is what makes a resumed run repeat the uninterrupted one."""
    p = step * batch + np.arange(batch)
    epoch, within = p // n, p % n
    out = np.empty(batch, np.int64)
    for e in np.unique(epoch):
        sel = epoch == e
        out[sel] = _permutation(seed, int(e), n)[within[sel]]
    return out


@functools.lru_cache(maxsize=2)
def _permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    """Epoch `epoch`'s order of the n training steps (drawn once: a step of a 200k-step epoch would
    otherwise spend milliseconds redrawing it)."""
    out = np.random.default_rng([seed, epoch]).permutation(n)
    out.flags.writeable = False
    return out


def prefetched(make, steps: range, depth: int = 2):
    """make(step) for each step of `steps`, built `depth` ahead on a thread: the host gathers the
    next batches while the device runs this one. Yields (step, batch) in order; an error in `make`
    is raised here; closing the generator stops the thread."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work():
        for step in steps:
            try:
                item = (step, make(step), None)
            except BaseException as e:  # handed to the consumer, raised there
                item = (step, None, e)
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if stop.is_set() or item[2] is not None:
                return

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    try:
        for _ in steps:
            step, batch, err = q.get()
            if err is not None:
                raise err
            yield step, batch
    finally:
        stop.set()
        thread.join()


def make_batch(d: Demos, split: Split, frames: np.ndarray, tokens: np.ndarray, chunk: int) -> dict:
    """Steps `frames` (B,) -> bc_loss's batch: views, state, tokens (B, L) of each demo's prompt
    (`tokens` (E, L)), actions (B, chunk, 7) from each step on, mask (B, chunk) 0 past its demo's end."""
    idx = frames[:, None] + np.arange(chunk)
    end = split.end[frames][:, None]
    mask = idx < end
    idx = np.minimum(idx, end - 1)
    return {
        "images_agent": d.agent[frames],
        "images_wrist": d.wrist[frames],
        "state": d.state[frames],
        "tokens": tokens[np.searchsorted(d.offsets, frames, side="right") - 1],
        "actions": d.actions[idx],
        "mask": mask.astype(np.float32),
    }


def random_shift(key, images, pad: int):
    """(B, H, W, 3) uint8 -> each image shifted by up to `pad` px in x and y (edge-replicated)."""
    if pad <= 0:
        return images
    b, h, w, c = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (b, 2), 0, 2 * pad + 1)
    crop = lambda img, o: jax.lax.dynamic_slice(img, (o[0], o[1], 0), (h, w, c))  # noqa: E731
    return jax.vmap(crop)(padded, offsets)


def random_photometric(key, images, strength: float):
    """(B, H, W, 3) uint8 -> each image's channels scaled by a gain in [1 - s, 1 + s] (one per
    channel: brightness and white balance) and offset by one draw in [-s/2, s/2] x 255 (all
    channels), rounded and clipped: the kind of difference two renderers of one scene make."""
    if strength <= 0:
        return images
    kg, ko = jax.random.split(key)
    b = images.shape[0]
    gain = jax.random.uniform(kg, (b, 1, 1, 3), minval=1.0 - strength, maxval=1.0 + strength)
    offset = jax.random.uniform(ko, (b, 1, 1, 1), minval=-strength / 2, maxval=strength / 2) * 255.0
    return jnp.clip(jnp.round(images.astype(jnp.float32) * gain + offset), 0, 255).astype(jnp.uint8)


@nnx.jit(static_argnames=("shift", "gripper_weight", "photometric"))
def train_step(model, optimizer, rng, batch, shift: int, gripper_weight: float, photometric: float = 0.0):
    """One AdamW step -> (next rng, metrics)."""
    rng, ka, kw, kpa, kpw = jax.random.split(rng, 5)
    batch = {
        **batch,
        "images_agent": random_photometric(kpa, random_shift(ka, batch["images_agent"], shift), photometric),
        "images_wrist": random_photometric(kpw, random_shift(kw, batch["images_wrist"], shift), photometric),
    }
    grad_fn = nnx.value_and_grad(lambda m: bc_loss(m, batch, gripper_weight), has_aux=True)
    (_, metrics), grads = grad_fn(model)
    optimizer.update(model, grads)
    return rng, metrics


def stepper(model, optimizer):
    """`train_step` with the model and optimizer bound: (rng, batch, shift, gripper_weight[,
    photometric]) -> (rng,
    metrics), updating both in place. `nnx.cached_partial` walks their object graph once instead of
    on every call (nnx.jit's per-call walk took ~29 ms of host time per step on the GPU machine,
    more than the step's device time)."""
    return nnx.cached_partial(train_step, model, optimizer)


@nnx.jit(static_argnames=("gripper_weight",))
def eval_step(model, batch, gripper_weight: float):
    return bc_loss(model, batch, gripper_weight)[1]


# ---- training ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    suite: str = ""
    data: str = ""  # demonstration folder
    out: str = ""  # run folder (created; a rerun resumes in it)
    steps: int = 30000
    batch: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 500  # steps of linear warmup before the cosine decay
    seed: int = 0  # split, initialisation, batches and augmentation
    val_fraction: float = 0.1  # demos held out
    shift: int = 8  # random-shift augmentation, px at 224 (4 px at the 112 px working resolution)
    photometric: float = 0.1  # per-image gain / offset jitter (random_photometric; 0 disables)
    gripper_weight: float = 1.0  # gripper BCE relative to the arm L1
    model_config: str = "{}"  # JSON of BCConfig fields to change
    save_every: int = 1000
    eval_every: int = 1000
    time_limit: float = 0.0  # seconds; 0: none
    until: int = 0  # stop after this step of the --steps schedule (saved; rerun with a later one to go on); 0: none

    def identity(self) -> dict:
        """What a rerun must repeat to resume (the rest only schedules saving, logging and stopping)."""
        skip = {"out", "save_every", "eval_every", "time_limit", "until"}
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in skip}


def model_config(cfg: TrainConfig) -> BCConfig:
    try:
        fields = json.loads(cfg.model_config)
    except ValueError as e:
        raise ValueError(
            f"--model-config {cfg.model_config!r} is not JSON ({e}); pass e.g. '{{\"hidden\": 256}}'"
        ) from None
    if not isinstance(fields, dict):
        raise ValueError(f"--model-config must be a JSON object of BCConfig fields, got {cfg.model_config!r}")
    return BCConfig.from_dict({**BCConfig().as_dict(), **fields})


def check(cfg: TrainConfig) -> None:
    """ValueError for arguments that cannot work, before any data is read."""
    from envs_mjx.libero_data import SUITES

    if cfg.suite not in SUITES:
        raise ValueError(f"--suite {cfg.suite!r} is not one of {', '.join(SUITES)}")
    positive = {
        "--steps": cfg.steps,
        "--batch": cfg.batch,
        "--save-every": cfg.save_every,
        "--eval-every": cfg.eval_every,
    }
    bad = [f"{k} {v}" for k, v in positive.items() if v < 1]
    if (
        bad
        or cfg.lr <= 0
        or cfg.weight_decay < 0
        or cfg.warmup < 0
        or cfg.shift < 0
        or cfg.time_limit < 0
        or cfg.until < 0
    ):
        raise ValueError(
            "need --steps, --batch, --save-every, --eval-every >= 1, --lr > 0 and --weight-decay, --warmup, "
            f"--shift, --time-limit, --until >= 0; got {', '.join(bad) or 'the others out of range'}"
        )
    if not 0 <= cfg.photometric < 1:
        raise ValueError(f"--photometric must be in [0, 1) (a gain of 1 +- it), got {cfg.photometric}")
    if not 0.0 <= cfg.val_fraction < 1.0:
        raise ValueError(f"--val-fraction {cfg.val_fraction}: pass a fraction in [0, 1)")
    model_config(cfg)


def check_views(d: Demos, bcfg: BCConfig) -> None:
    """DemoError unless the model takes the data's views: at its input size, its working resolution,
    or pooled by a factor between (`bc.view_pool`)."""
    try:
        bc.view_pool(d.agent.shape[1], bcfg.image_size, bcfg.pool)
    except ValueError as e:
        raise DemoError(
            f"the demos' {e}; regenerate them (train.demos --image-size) or change --model-config"
        ) from None


def tokenizer_for(suite: str, prompts: list[str]) -> Tokenizer:
    """The suite's vocabulary (instructions, directives, scene names) plus every word of the data's prompts."""
    return Tokenizer.from_texts([*Tokenizer.for_suite(suite).vocab, *prompts])


def unknown_words(suite: str, prompts: list[str]) -> list[str]:
    """Words of the data's prompts outside the suite's own vocabulary (they were added to the policy's)."""
    suite_tok = Tokenizer.for_suite(suite)
    return sorted({w for p in set(prompts) for w in suite_tok.unknown(p)})


def statistics(d: Demos, split: Split) -> tuple[np.ndarray, ...]:
    """State mean / std and action min / max over the training steps."""
    s, a = d.state[split.frames], d.actions[split.frames]
    return s.mean(0), s.std(0), a.min(0), a.max(0)


def optimizer_for(model, cfg: TrainConfig):
    return nnx.Optimizer(model, transform(cfg.lr, cfg.weight_decay, cfg.warmup, cfg.steps), wrt=nnx.Param)


@functools.lru_cache(maxsize=8)
def transform(lr: float, weight_decay: float, warmup: int, steps: int) -> optax.GradientTransformation:
    """Clip + AdamW on a warmup + cosine schedule. One object per setting: the optimizer's graph holds
    it, so runs in one process with the same setting (reruns, tests) reuse the compiled train step."""
    schedule = optax.warmup_cosine_decay_schedule(0.0, lr, min(warmup, steps - 1), steps, end_value=lr * FINAL_LR)
    return optax.chain(optax.clip_by_global_norm(CLIP_NORM), optax.adamw(schedule, weight_decay=weight_decay))


def evaluate(model, d: Demos, val: Split, tokens: np.ndarray, cfg: TrainConfig, chunk: int) -> dict:
    """Held-out loss and metrics over up to EVAL_STEPS steps of the held-out demos, in fixed batches
    of --batch (the last padded with masked-out rows, so one shape compiles)."""
    if not len(val.frames):
        return {}
    frames = val.frames[np.linspace(0, len(val.frames) - 1, min(EVAL_STEPS, len(val.frames))).astype(np.int64)]
    sums: dict[str, float] = {}
    weight = 0.0
    for a in range(0, len(frames), cfg.batch):
        f = frames[a : a + cfg.batch]
        n = len(f)
        batch = make_batch(d, val, np.pad(f, (0, cfg.batch - n), mode="edge"), tokens, chunk)
        batch["mask"][n:] = 0
        m = jax.device_get(eval_step(model, batch, cfg.gripper_weight))
        w = float(m.pop("weight"))
        weight += w
        for k, v in m.items():
            sums[k] = sums.get(k, 0.0) + float(v) * w
    return {f"val_{k}": v / max(weight, 1.0) for k, v in sums.items()}


def _manager(out: str):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True, enable_async_checkpointing=False)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(out, "train_state")), options=options)


def _train_tree(model, optimizer, rng, step: int) -> dict:
    return {
        "model": nnx.state(model),
        "optimizer": nnx.state(optimizer),
        "rng": rng,
        "step": np.asarray(step, np.int64),
    }


def open_run(cfg: TrainConfig, fingerprint: str) -> None:
    """Creates --out with run.json, or checks that an existing run was made with the same arguments and data."""
    path = os.path.join(cfg.out, "run.json")
    run = {"args": cfg.identity(), "data_fingerprint": fingerprint}
    if os.path.exists(cfg.out) and not os.path.isdir(cfg.out):
        raise ValueError(f"--out {cfg.out} is a file; pass a folder for the run")
    if os.path.exists(path):
        with open(path) as f:
            stored = json.load(f)
        if stored != run:
            diff = sorted(k for k in run["args"] if stored.get("args", {}).get(k) != run["args"][k])
            if stored.get("data_fingerprint") != fingerprint:
                diff.append("data (its manifest changed)")
            raise ValueError(
                f"{cfg.out} holds a run made with other arguments ({', '.join(diff)} differ); use another --out, "
                "or the same arguments and data to resume"
            )
        return
    if os.path.isdir(os.path.join(cfg.out, "train_state")):
        raise ValueError(f"{cfg.out} holds a training state without run.json; use another --out")
    os.makedirs(cfg.out, exist_ok=True)
    cli.write_json(path, run)


def folder_mb(path: str) -> float:
    total = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)
    return round(total / 2**20, 3)


def train(
    cfg: TrainConfig, d: Demos, progress: bool = True, after_step=None, started: float | None = None
) -> tuple[dict, bool]:
    """Trains (or resumes) the run in cfg.out -> (metrics, complete). `after_step(step)` is called
    after each step's bookkeeping (tests use it to interrupt a run). `--time-limit` counts from
    `started` (time.time(); default: now), so that main's reading of the data counts too."""
    import orbax.checkpoint as ocp

    t_call = time.time()
    t_limit = t_call if started is None else started
    bcfg = model_config(cfg)
    tr, val, held = split_demos(d, cfg.val_fraction, cfg.seed)
    tokenizer = tokenizer_for(cfg.suite, d.prompts)
    tokens = tokenizer.encode_batch(d.prompts, bcfg.max_tokens)  # (E, L)
    model = BCModel(bcfg, len(tokenizer), rngs=nnx.Rngs(cfg.seed))
    model.set_statistics(*statistics(d, tr))
    optimizer = optimizer_for(model, cfg)
    rng = jax.random.PRNGKey(cfg.seed + 1)
    log = {"history": [], "seconds": 0.0, "window": {}, "window_steps": 0}
    mgr = _manager(cfg.out)
    step = 0
    if mgr.latest_step() is not None:
        tree = _train_tree(model, optimizer, rng, 0)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, tree)
        restored = mgr.restore(
            mgr.latest_step(),
            args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), log=ocp.args.JsonRestore()),
        )
        nnx.update(model, restored["state"]["model"])
        nnx.update(optimizer, restored["state"]["optimizer"])
        rng, step, log = restored["state"]["rng"], int(restored["state"]["step"]), restored["log"]
        if progress:
            tqdm.write(f"resuming {cfg.out} at step {step} of {cfg.steps}")
    # Committed to the device on both paths (Orbax restores committed arrays): jit's cache tells
    # committed from uncommitted inputs, so a resumed run in the same process would compile again.
    device = jax.devices()[0]
    nnx.update(model, jax.device_put(nnx.state(model), device))
    nnx.update(optimizer, jax.device_put(nnx.state(optimizer), device))
    rng = jax.device_put(rng, device)
    params = bc.count_params(model)
    n = len(tr.frames)
    shift = round(cfg.shift * d.agent.shape[1] / bcfg.image_size)  # --shift is in px at 224
    step_fn = stepper(model, optimizer)

    def save(at: int) -> None:
        e, o = divmod(at * cfg.batch, n)
        log["data_position"] = {"epoch": int(e), "offset": int(o)}  # of the next batch
        log["seconds"] = seconds()
        state = ocp.args.StandardSave(_train_tree(model, optimizer, rng, at))
        mgr.save(at, args=ocp.args.Composite(state=state, log=ocp.args.JsonSave(log)), force=True)
        mgr.wait_until_finished()

    base_seconds = log["seconds"]
    seconds = lambda: round(base_seconds + time.time() - t_call, 1)  # noqa: E731  across every call of the run
    pending: list[dict] = []  # metrics of steps not yet added to the log (device arrays)

    def flush() -> float:
        """Adds the pending steps' metrics to the log's window; -> the last step's loss (nan: none)."""
        last = float("nan")
        for m in jax.device_get(pending):
            for k, v in m.items():
                if k != "weight":
                    log["window"][k] = log["window"].get(k, 0.0) + float(v)
            log["window_steps"] += 1
            last = float(m["loss"])
        pending.clear()
        return last

    bar = tqdm(total=cfg.steps, initial=step, desc=f"bc {cfg.suite}", unit="step", disable=not progress)
    stopped = False
    batches = prefetched(
        lambda at: make_batch(d, tr, tr.frames[batch_positions(cfg.seed, at, cfg.batch, n)], tokens, bcfg.chunk),
        range(step, min(cfg.steps, cfg.until or cfg.steps)),
    )
    with contextlib.closing(batches):
        for _, batch in batches:
            rng, m = step_fn(rng, batch, shift, cfg.gripper_weight, cfg.photometric)
            pending.append(m)  # fetched in groups: a fetch per step would stall the device on the host
            step += 1
            bar.update(1)
            if step % FETCH_EVERY == 0:
                bar.set_postfix(loss=f"{flush():.4f}")
            if step % cfg.eval_every == 0 or step == cfg.steps:
                flush()
                row = {"step": step, **{f"train_{k}": v / log["window_steps"] for k, v in log["window"].items()}}
                row.update(evaluate(model, d, val, tokens, cfg, bcfg.chunk))
                row["seconds"] = seconds()
                log["history"].append(row)
                log["window"], log["window_steps"] = {}, 0
                if progress:
                    tqdm.write(
                        f"step {step}: train loss {row['train_loss']:.4f}"
                        + (
                            f", val loss {row['val_loss']:.4f}, val arm L1 {row['val_arm_l1_units']:.4f}"
                            if "val_loss" in row
                            else ""
                        )
                    )
            out_of_time = cfg.time_limit > 0 and time.time() - t_limit > cfg.time_limit and step < cfg.steps
            if step % cfg.save_every == 0 or step == cfg.steps or out_of_time:
                flush()
                save(step)
            if after_step is not None:
                after_step(step)
            if out_of_time:
                stopped = True
                break
    bar.close()
    if mgr.latest_step() != step:  # stopped by --until; a rerun of a finished run saves nothing new
        flush()
        save(step)
    mgr.close()
    complete = step >= cfg.steps and not stopped
    last = log["history"][-1] if log["history"] else {}
    meta = {
        "train": {
            "steps": step,
            "of": cfg.steps,
            "complete": complete,
            "data": ",".join(os.path.abspath(f.strip()) for f in cfg.data.split(",") if f.strip()),
            "data_fingerprint": d.fingerprint,
            "val_loss": last.get("val_loss"),
            "args": cfg.identity(),
        }
    }
    ckpt = bc.save(os.path.join(cfg.out, "checkpoint"), model, tokenizer, cfg.suite, meta)
    metrics = {
        "suite": cfg.suite,
        "checkpoint": ckpt,
        "complete": complete,
        "steps": step,
        "of": cfg.steps,
        "seconds": seconds(),
        "seconds_this_call": round(time.time() - t_call, 1),
        "params": params,
        "param_mb": round(4 * params / 2**20, 3),
        "checkpoint_mb": folder_mb(ckpt),
        "demos": {
            "train": len(d.prompts) - len(held),
            "val": len(held),
            "steps_train": n,
            "steps_val": len(val.frames),
        },
        "vocab_size": len(tokenizer),
        "unknown_prompt_words": unknown_words(cfg.suite, d.prompts),
        "history": log["history"],
        "final": last,
        "config": dataclasses.asdict(cfg),
        "model_config": bcfg.as_dict(),
        "device": str(jax.devices()[0]),
    }
    cli.write_json(os.path.join(cfg.out, "metrics.json"), metrics)
    return metrics, complete


# ---- command line --------------------------------------------------------------------------------


def parse_args(argv) -> TrainConfig:
    d = TrainConfig()
    ap = cli.parser(__doc__)
    ap.add_argument("--suite", required=True, help="LIBERO suite the policy serves")
    ap.add_argument(
        "--data", required=True, help="demonstration folder (manifest.json + HDF5 shards), or several comma-separated"
    )
    ap.add_argument("--out", required=True, help="run folder (created; a rerun resumes in it)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("suite", "data", "out"):
            continue
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name))
    return TrainConfig(**vars(ap.parse_args(argv)))


@cli.command
def main(argv=None, progress: bool = True, after_step=None) -> int:
    """`python -m train.policy`; `progress` False hides the bars (tests); `after_step(step)`: a test hook."""
    started = time.time()
    cfg = parse_args(argv)
    with cli.bad_input():
        check(cfg)
        demos = read_demos(cfg.data, cfg.suite, progress=progress)
        check_views(demos, model_config(cfg))
        tokenizer_for(cfg.suite, demos.prompts).encode_batch(demos.prompts, model_config(cfg).max_tokens)  # fit?
        open_run(cfg, demos.fingerprint)
    metrics, complete = train(cfg, demos, progress, after_step, started)
    cli.emit(
        {
            "out": cfg.out,
            "checkpoint": metrics["checkpoint"],
            "complete": complete,
            "steps": metrics["steps"],
            "of": metrics["of"],
            "final": metrics["final"],
            "params": metrics["params"],
            "checkpoint_mb": metrics["checkpoint_mb"],
            "seconds": metrics["seconds"],
        }
    )
    return 0 if complete else cli.EXIT_INCOMPLETE


if __name__ == "__main__":
    sys.exit(main())
