"""Learned + Prompt: the trained verifier drives the gate (the `learned_prompt` configuration).

    mon = LearnedMonitor.load("runs/object/checkpoint", env)        # gate params chosen on validation
    loop.run_episodes(env, policy, seeds, conds, monitor=mon)

A loop monitor (`corrector.hooks.Monitor`) like `teacher.RuleMonitor`. Every call (every
`gate.SAMPLE_EVERY` = 2 env steps, the stride the verifier was trained at) it renders the 112 px
verifier views, featurizes them, runs one online step of the verifier per world (the carry is per
world, so no window is recomputed) and feeds risk and stage probabilities to `corrector.gate`,
which is updated every `gate_cfg.interval` env steps. The step needs the action executed in the
last env step, which the loop hands to `on_step(env, state, success, executed)`. A checkpoint
whose alarm is a time-indexed band (`corrector.calibrate.Band`, `train.verifier --alarm band`)
feeds the gate the band's exceedance (1 where risk > the band at the world's env step in its
episode, else 0) instead of the risk.

`online_step(model)` is the compiled single-sample step used here, by `train.verifier`'s latency
figure and by `eval.bench verifier`.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from corrector import calibrate, checkpoint, gate, prompts
from corrector.features import featurize
from corrector.hooks import Monitor
from corrector.stages import Stage
from corrector.verifier import FIELDS, Inputs
from envs_mjx.env import select_worlds


def online_step(model):
    """-> (init(x0) -> carry, step(carry, x_t) -> (carry, risk (B,), stage_probs (B, 5))), both jitted
    with the model's weights baked in; x0, x_t: `Inputs` with (B, ...) leaves."""
    graphdef, state = nnx.split(model)
    init = jax.jit(lambda x0: nnx.merge(graphdef, state).init_carry(x0))
    step = jax.jit(lambda carry, x: nnx.merge(graphdef, state).step(carry, x))
    return init, step


@jax.jit
def observation_inputs(agent_images, wrist_images, state, action) -> Inputs:
    """(B, 112, 112, 3) uint8 views, (B, 8) state, (B, 7) executed action -> Inputs (B, ...)."""
    return Inputs(
        agent=featurize(agent_images),
        wrist=featurize(wrist_images),
        state=state.astype(jnp.float32),
        action=action.astype(jnp.float32),
    )


def random_inputs(batch: int, seed: int = 0) -> Inputs:
    """(batch, ...) standard-normal inputs, for timing."""
    rng = np.random.default_rng(seed)
    return Inputs(**{k: jnp.asarray(rng.standard_normal((batch, d)), jnp.float32) for k, d in FIELDS.items()})


def step_latency(model, batch: int = 1, calls: int = 1000, warmup: int = 50, from_images: bool = False) -> dict:
    """Wall time of one online step (compiled, result on the host) over `calls` calls after
    `warmup`: {"p50_ms", "p95_ms", "mean_ms", "batch", "calls", "from_images", "device"}.
    from_images: each call also featurizes two (batch, 112, 112, 3) uint8 views (what the monitor does
    per call besides rendering); otherwise the step starts from features."""
    init, step = online_step(model)
    x = random_inputs(batch)
    rng = np.random.default_rng(1)
    views = [jnp.asarray(rng.integers(0, 256, (batch, 112, 112, 3), dtype=np.uint8)) for _ in range(2)]

    def call(carry):
        xi = observation_inputs(*views, x.state, x.action) if from_images else x
        return step(carry, xi)

    carry = init(x)
    for _ in range(warmup):
        out = call(carry)
        carry = out[0]
    jax.block_until_ready(out)
    lat = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        out = jax.block_until_ready(call(carry))
        lat[i] = time.perf_counter() - t0
        carry = out[0]
    ms = 1000 * lat
    return {
        "p50_ms": float(np.percentile(ms, 50)),
        "p95_ms": float(np.percentile(ms, 95)),
        "mean_ms": float(ms.mean()),
        "batch": batch,
        "calls": calls,
        "from_images": from_images,
        "device": jax.devices()[0].device_kind,
    }


class LearnedMonitor(Monitor):
    """Learned + Prompt: the verifier drives the gate; the hooks of `corrector.hooks.Monitor`."""

    def __init__(self, model, meta: dict, env, gate_cfg: gate.GateConfig | None = None):
        self.model, self.meta = model, meta
        self.gate_cfg = gate_cfg or gate.GateConfig(**meta.get("gate", {}))
        self.sample_every = int(meta.get("sample_every", gate.SAMPLE_EVERY))
        if self.gate_cfg.interval % self.sample_every:
            raise ValueError(
                f"gate interval {self.gate_cfg.interval} is not a multiple of the verifier's sample "
                f"stride {self.sample_every} env steps"
            )
        self.band = calibrate.Band.from_dict(meta["band"]) if meta.get("band") else None
        self.uses_actions = model.encoder.mask.state_action
        self.init, self.step = online_step(model)
        self.object, self.goal = prompts.context_names(env.scene)
        self.carry = self.gate = self.executed = self.last_t = self.fresh = None
        self.start = None  # (N,) loop step of each world's first sample in its episode (for the band)
        self.risk = self.stage_probs = None  # the latest verifier outputs (N,), (N, 5), for logging

    @classmethod
    def load(cls, ckpt_dir: str, env, gate_cfg: gate.GateConfig | None = None) -> LearnedMonitor:
        """From a `train.verifier` checkpoint directory; gate parameters default to the ones chosen
        on validation (stored with it). Raises FileNotFoundError naming a missing checkpoint."""
        model, meta = checkpoint.load(ckpt_dir)
        return cls(model, meta, env, gate_cfg)

    def reset(self, env, state) -> None:
        self.carry = self.last_t = self.executed = self.risk = self.stage_probs = self.fresh = self.start = None
        self.gate = gate.init(env.nworld)

    @property
    def period(self) -> int:
        """Env steps of one gate cycle: worlds refilled at multiples of it sample in phase."""
        return self.gate_cfg.interval

    def reset_worlds(self, env, state, mask) -> None:
        """Worlds `mask` (N,) bool start new episodes (loop refill): their gate restarts now and
        their GRU carry restarts from their next input."""
        if self.gate is not None:
            self.gate = select_worlds(mask, gate.init(env.nworld), self.gate)
        self.fresh = np.asarray(mask, bool) if self.fresh is None else self.fresh | np.asarray(mask, bool)

    def on_step(self, env, state, success, executed=None) -> None:
        if executed is not None:
            self.executed = executed

    def __call__(self, env, state, t):
        if self.last_t is not None and t - self.last_t != self.sample_every:
            raise ValueError(
                f"LearnedMonitor called at env step {t}, {t - self.last_t} steps after the last call; the "
                f"verifier was trained on samples every {self.sample_every} steps: run the loop with "
                f"monitor_every={self.sample_every}"
            )
        self.last_t = t
        if self.executed is None:
            if self.uses_actions:
                raise RuntimeError(
                    "LearnedMonitor has no executed actions: drive it with corrector.loop.run_episodes "
                    "(or call on_step(env, state, success, executed) after every env step)"
                )
            self.executed = jnp.zeros((env.nworld, FIELDS["action"]), jnp.float32)
        obs = env.observe(state, images="verifier")
        x = observation_inputs(obs["agentview"], obs["wrist"], obs["state"], jnp.asarray(self.executed))
        if self.carry is None:
            self.carry = self.init(x)
            self.start = np.full(env.nworld, t)
        elif self.fresh is not None and self.fresh.any():
            self.carry = select_worlds(self.fresh, self.init(x), self.carry)
            self.start = np.where(self.fresh, t, self.start)
        self.fresh = None
        self.carry, self.risk, self.stage_probs = self.step(self.carry, x)
        if t % self.gate_cfg.interval:
            route = np.asarray(gate.route(self.stage_probs, self.gate_cfg.route_confidence))
            return np.zeros(env.nworld, bool), route, [None] * env.nworld
        signal = self.risk
        if self.band is not None:  # the episode's own clock: its first sample is at env step sample_every
            steps = t - self.start + self.sample_every
            signal = jnp.asarray(self.band.exceeds(np.asarray(self.risk, np.float64), steps), jnp.float32)
        self.gate, trig, route = gate.update(self.gate_cfg, self.gate, signal, self.stage_probs)
        trig, route = np.asarray(trig), np.asarray(route)
        ctx = [
            prompts.RecoveryRecord(Stage(int(route[i])), self.object, self.goal) if trig[i] else None
            for i in range(env.nworld)
        ]
        return trig, route, ctx
