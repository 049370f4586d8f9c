"""The online trigger gate: turns per-sample risk and stage estimates into interventions.

Pure per-environment state, jitted and vmapped over a batch. The gate is sampled every
`interval` env steps (the loop's monitor cadence). A trigger needs `k` consecutive samples with
risk p >= `tau` while the gate is not cooling down; after a trigger it ignores the next `cooldown`
samples and its streak starts from zero. Routing takes the stage head's argmax, unless its
probability is below `route_confidence`, in which case the intervention goes to UNKNOWN_FAILURE
(its generic directive).

The teacher drives the same gate as a verifier with p in {0, 1} and one-hot stage probabilities.

    cfg = GateConfig()
    g = gate.init(n)
    g, trigger, route = gate.update(cfg, g, risk, stage_probs)   # risk (N,), stage_probs (N, 5)
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from corrector.stages import PREDICTED, Stage

#: Env steps between monitor samples: the paper's verifier stride, gate interval, collection and
#: video-frame stride. The one definition; everything that samples every few steps reads it.
SAMPLE_EVERY = 2


@dataclasses.dataclass(frozen=True)
class GateConfig:
    tau: float = 0.40  # risk threshold
    k: int = 4  # consecutive samples at or above tau
    cooldown: int = 10  # samples ignored after a trigger
    interval: int = SAMPLE_EVERY  # env steps between samples
    route_confidence: float = 0.9625  # below this max stage probability -> UNKNOWN_FAILURE

    def __post_init__(self):
        if not 0.0 <= self.tau <= 1.0:
            raise ValueError(f"tau={self.tau} is not a probability in [0, 1]")
        if self.k < 1 or self.cooldown < 0 or self.interval < 1:
            raise ValueError(
                f"need k >= 1, cooldown >= 0, interval >= 1; got k={self.k}, "
                f"cooldown={self.cooldown}, interval={self.interval}"
            )


@struct.dataclass
class GateState:
    streak: jax.Array  # (N,) int32 consecutive samples with p >= tau
    cooldown: jax.Array  # (N,) int32 samples left to ignore


def init(n: int) -> GateState:
    return GateState(streak=jnp.zeros(n, jnp.int32), cooldown=jnp.zeros(n, jnp.int32))


_STAGE_IDS = jnp.array([int(s) for s in PREDICTED], jnp.int32)


@jax.jit
def route(stage_probs: jax.Array, confidence: float) -> jax.Array:
    """(N, 5) stage probabilities over APPROACH..PLACE -> (N,) int32 `Stage` to route to."""
    best = jnp.argmax(stage_probs, axis=-1)
    sure = jnp.max(stage_probs, axis=-1) >= confidence
    return jnp.where(sure, _STAGE_IDS[best], int(Stage.UNKNOWN_FAILURE)).astype(jnp.int32)


def update(cfg: GateConfig, state: GateState, risk: jax.Array, stage_probs: jax.Array):
    """One sample for every environment.

    risk (N,) in [0, 1], stage_probs (N, 5) -> (new state, trigger (N,) bool, route (N,) int32).
    """
    return _update(state, risk, stage_probs, cfg.tau, cfg.k, cfg.cooldown, cfg.route_confidence)


@jax.jit
def _update(state, risk, stage_probs, tau, k, cooldown, confidence):
    cooling = state.cooldown > 0
    streak = jnp.where(risk >= tau, state.streak + 1, 0)
    fire = (streak >= k) & ~cooling
    streak = jnp.where(fire, 0, streak)
    left = jnp.where(fire, cooldown, jnp.maximum(state.cooldown - 1, 0))
    return (
        GateState(streak=streak.astype(jnp.int32), cooldown=left.astype(jnp.int32)),
        fire,
        route(stage_probs, confidence),
    )
