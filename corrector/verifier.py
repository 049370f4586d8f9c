"""The Learned Verifier: per-sample failure risk and manipulation stage from what a robot observes.

    Proj64(two views' features, 2 x 54) ; Proj32([s_t; u_t], 8 + 7)  ->  GRU(64)
        -> risk head (1 logit, sigmoid)  +  stage head (5 logits over APPROACH .. PLACE)

Every variant (see `corrector.verifiers` and docs/verifiers.md) has the same interface:

    model = verifiers.make("gru", mask="full")
    risk_logit, stage_logits = model(x)           # x: Inputs with (B, T, ...) -> (B, T), (B, T, 5)
    carry = model.init_carry(x0)                  # x0: Inputs with (B, ...), the episode's first sample
    carry, risk_prob, stage_probs = model.step(carry, x_t)   # (B,), (B, 5); online, one sample

Output t of the sequence call depends on inputs 0..t only, and stepping from `init_carry(x[:, 0])`
reproduces it exactly. Samples are `corrector.gate.SAMPLE_EVERY` (2) env steps apart.

`InputEncoder` is shared by all variants: it holds the input normalisation (mean / std of the
training split, `Normalization` variables, so a checkpoint carries them; not trained) and the
ablation mask, which zeroes whole input groups after normalisation, and projects the two groups.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import nnx, struct

from corrector import verifiers
from corrector.features import NUM_FEATURES
from corrector.stages import NUM_PREDICTED


@struct.dataclass
class Inputs:
    """One verifier input per sample; leading dims (B, T) for sequences, (B,) for one step."""

    agent: jax.Array  # (..., 54) agent-view features (corrector.features)
    wrist: jax.Array  # (..., 54) wrist-view features
    state: jax.Array  # (..., 8) proprio s_t: eef position, eef axis-angle, finger joints
    action: jax.Array  # (..., 7) the action executed in the step that led to this sample, u_t

    def concat(self) -> jax.Array:
        """(..., 123) in `FIELDS` order."""
        return jnp.concatenate([getattr(self, k) for k in FIELDS], axis=-1)

    @classmethod
    def split(cls, flat) -> Inputs:
        """Inverse of `concat`: (..., 123) -> Inputs."""
        edges = [0]
        for k in FIELDS:
            edges.append(edges[-1] + FIELDS[k])
        return cls(**{k: flat[..., a:b] for k, a, b in zip(FIELDS, edges[:-1], edges[1:])})


FIELDS = {"agent": NUM_FEATURES, "wrist": NUM_FEATURES, "state": 8, "action": 7}
INPUT_DIM = sum(FIELDS.values())  # 123
VISUAL_DIM = FIELDS["agent"] + FIELDS["wrist"]  # 108: the first block of `concat`


@dataclasses.dataclass(frozen=True)
class Mask:
    """Which inputs a configuration sees. A masked group is zeroed after normalisation."""

    agent: bool = True
    wrist: bool = True
    state_action: bool = True
    temporal: bool = True  # False: no memory across samples (GRU state reset each step)

    def keep(self) -> tuple[float, ...]:
        """(123,) 1 for kept, 0 for masked input dimensions, in `FIELDS` order."""
        on = {"agent": self.agent, "wrist": self.wrist, "state": self.state_action, "action": self.state_action}
        return tuple(float(on[k]) for k in FIELDS for _ in range(FIELDS[k]))


# The paper's ablation rows, in its table's order; "agent view only" keeps one camera and nothing else.
MASKS = {
    "single_frame": Mask(temporal=False),
    "agent_view_only": Mask(wrist=False, state_action=False),
    "vision_only": Mask(state_action=False),
    "state_action_only": Mask(agent=False, wrist=False),
    "full": Mask(),
}
MASK_TITLES = {
    "single_frame": "Single frame",
    "agent_view_only": "Agent view only",
    "vision_only": "Vision only",
    "state_action_only": "State-action only",
    "full": "Temporal + fusion",
}


def mask_named(name: str) -> Mask:
    if name not in MASKS:
        raise ValueError(f"unknown input mask {name!r}; choose one of {list(MASKS)}")
    return MASKS[name]


@dataclasses.dataclass(frozen=True)
class VerifierConfig:
    mask: str = "full"  # a key of MASKS
    window: int = 8  # samples per training window (16 env steps)
    visual_dim: int = 64  # Proj64
    sa_dim: int = 32  # Proj32
    hidden: int = 64  # GRU(64)

    def __post_init__(self):
        mask_named(self.mask)
        if self.window < 1:
            raise ValueError(f"window={self.window}; need at least 1 sample")


class Normalization(nnx.Variable):
    """Input statistics of the training split: saved with the model, never trained."""


class InputEncoder(nnx.Module):
    """Inputs (..., fields) -> (..., visual_dim + sa_dim): normalise, mask, project each group."""

    def __init__(self, cfg: VerifierConfig, *, rngs: nnx.Rngs):
        self.mask = mask_named(cfg.mask)
        self.keep = self.mask.keep()
        self.mean = Normalization(jnp.zeros(INPUT_DIM))
        self.std = Normalization(jnp.ones(INPUT_DIM))
        self.visual = nnx.Linear(VISUAL_DIM, cfg.visual_dim, rngs=rngs)
        self.state_action = nnx.Linear(INPUT_DIM - VISUAL_DIM, cfg.sa_dim, rngs=rngs)

    def normalized(self, x: Inputs) -> jax.Array:
        """(..., 123): (x - mean) / std, masked groups zero."""
        return (x.concat() - self.mean[...]) / self.std[...] * jnp.asarray(self.keep)

    def __call__(self, x: Inputs) -> jax.Array:
        z = self.normalized(x)
        # ReLU after each projection: without it Proj64 / Proj32 would fold into the GRU's input weights.
        return jnp.concatenate(
            [jax.nn.relu(self.visual(z[..., :VISUAL_DIM])), jax.nn.relu(self.state_action(z[..., VISUAL_DIM:]))],
            axis=-1,
        )

    def set_normalization(self, mean, std) -> None:
        """mean, std (123,) in `FIELDS` order (the training split's statistics)."""
        mean, std = jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32)
        if mean.shape != (INPUT_DIM,) or std.shape != (INPUT_DIM,):
            raise ValueError(f"normalisation has shapes {mean.shape}, {std.shape}; expected ({INPUT_DIM},) each")
        if not bool(jnp.all(std > 0)):
            raise ValueError("normalisation std must be positive (floor constant inputs' std before passing it)")
        self.mean[...] = mean
        self.std[...] = std


class Heads(nnx.Module):
    """(..., hidden) -> risk logit (...,), stage logits (..., 5)."""

    def __init__(self, hidden: int, *, rngs: nnx.Rngs):
        self.risk = nnx.Linear(hidden, 1, rngs=rngs)
        self.stage = nnx.Linear(hidden, NUM_PREDICTED, rngs=rngs)

    def __call__(self, h: jax.Array):
        return self.risk(h)[..., 0], self.stage(h)


def probabilities(risk_logit, stage_logits):
    """Logits -> (risk probability, stage probabilities)."""
    return jax.nn.sigmoid(risk_logit), jax.nn.softmax(stage_logits, axis=-1)


@verifiers.register("gru")
class Verifier(nnx.Module):
    """The paper's verifier: projections -> GRU(64) -> heads. Carry: (B, hidden) GRU state."""

    Config = VerifierConfig

    def __init__(self, cfg: VerifierConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.encoder = InputEncoder(cfg, rngs=rngs)
        self.cell = nnx.GRUCell(cfg.visual_dim + cfg.sa_dim, cfg.hidden, rngs=rngs)
        self.heads = Heads(cfg.hidden, rngs=rngs)
        self.memory = 1.0 if self.encoder.mask.temporal else 0.0  # 0: the state is reset every sample

    def _cell(self, h, e):
        h, _ = self.cell(h * self.memory, e)
        return h, h

    def __call__(self, x: Inputs):
        e = self.encoder(x)  # (B, T, 96)
        _, hs = jax.lax.scan(self._cell, self.init_carry(x), jnp.swapaxes(e, 0, 1))
        return self.heads(jnp.swapaxes(hs, 0, 1))

    def init_carry(self, x0: Inputs) -> jax.Array:
        """(B, hidden) zeros; x0 only gives the batch size."""
        return jnp.zeros((x0.state.shape[0], self.cfg.hidden), jnp.float32)

    def step(self, carry, x_t: Inputs):
        carry, h = self._cell(carry, self.encoder(x_t))
        return (carry, *probabilities(*self.heads(h)))
