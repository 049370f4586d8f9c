"""The host-side closed loop: a batch of environments of one task against a frozen policy.

Everything per environment is array state, so one environment's replan or recovery never stalls
the others. Each control step:

1. Environments whose chunk ran out (every `replan_steps` actions; every `recovery_replan_steps`
   in recovery) are gathered into one `policy.infer_batch` call. Observations are openpi's
   (`observation/state`, `prompt`, the 224x224 images only if the policy takes images) plus
   `privileged/*` keys if the policy declares `needs_privileged`.
2. One jitted step: the perturbation protocol (action noise, shifts) and physics, the goal test.
3. Every `monitor_every` steps the monitor (if any) sees the batch and returns per environment
   (trigger, routed stage, context). On a trigger the pending chunk is dropped and the recovery
   prompt `q + " Immediate recovery: " + directive` is used for `recovery_budget` actions, then
   `q` is restored. Recovery ends only by its budget (or success), the same rule for Rule + Prompt
   and Learned + Prompt; a trigger during recovery restarts it with the new directive.

Refill: with more episodes than worlds, a world whose episode ended takes the next one (at a step
that keeps the monitor's sampling in phase), so a batch no longer idles until its longest episode
ends; see `run_episodes`.

An episode ends at success, at the step cap (normal steps only; recovery actions do not count
against it, and at most `max_interventions` x `recovery_budget` of them run), or with
`policy_error` when the policy's reply for it failed. `no_assist` is this
loop with `monitor=None`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Callable, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from corrector import prompts
from corrector.policy import privileged
from corrector.stages import Stage
from envs_mjx import perturb
from envs_mjx.env import Env, select_worlds


REFILL_AT = 0.25  # share of idle worlds that triggers a refill (each costs a full-batch reset)


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    replan_steps: int = 5  # actions executed per chunk in normal execution (openpi's LIBERO client)
    recovery_replan_steps: int = 3
    recovery_budget: int = 100  # actions per intervention
    max_interventions: int = 3  # per episode; later triggers are ignored, which bounds episode length
    max_steps: int = 280  # normal (non-recovery) steps per episode; suites pass their cap
    monitor_every: int = 2  # env steps between monitor samples


class Monitor(Protocol):
    """Decides interventions. `reset(env, state)` once, `on_step(env, state, success, executed)`
    after every env step (optional; executed (N, 7): the actions applied, after noise), and the call
    every `monitor_every` env steps for the whole batch."""

    def __call__(self, env: Env, state, t: int) -> tuple[np.ndarray, np.ndarray, list]:
        """-> (trigger (N,) bool, routed stage (N,) int `Stage`, context: N `RecoveryRecord`s or None)."""
        ...


@dataclasses.dataclass
class EpisodeRecord:
    seed: int
    condition: str
    success: bool
    steps: int  # env steps executed until the episode ended
    perturbation: dict  # `perturb.Events.record`
    triggers: list  # [{"step", "stage"}] interventions
    recovery_actions: int  # actions spent in recovery
    policy_error: str | None = None

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def run_episodes(env: Env, policy, seeds, conditions, cfg: LoopConfig = LoopConfig(),
                 monitor: Monitor | None = None, episode_ids=None,
                 perturb_cfg: perturb.PerturbConfig = perturb.PerturbConfig(),
                 progress: Callable[[int, int], None] | None = None, observers=(),
                 timing: dict | None = None, on_refill: Callable[[np.ndarray, np.ndarray], None] | None = None,
                 refill_at: float = REFILL_AT,
                 on_end: Callable[[list[tuple[int, EpisodeRecord]]], None] | None = None) -> list[EpisodeRecord]:
    """Runs the episodes of seeds (K,), conditions (K,) names. Returns K records, in that order.

    K == env.nworld: one episode per world. K > env.nworld (refill): the first nworld episodes
    start at once and each world whose episode ended takes the next one, in order, at a step that
    is a multiple of `refill_period(cfg, monitor)` (so a monitor's sampling keeps its phase within
    every episode), once a `refill_at` share of the worlds is idle (or none is active; idle worlds
    hold still meanwhile): a refill costs a full-batch reset (`SETTLE_STEPS` control steps), so it
    pays to do it for many worlds at once. Refilling resets those worlds (a masked
    full-batch reset), their perturbation schedules and events, the loop's per-world state and,
    through `monitor.reset_worlds(env, state, mask)`, the monitor's; `on_refill(worlds, episodes)`
    is told which episode indices now run in which worlds (e.g. to re-mask per-world monitors).
    `on_end([(episode index, record), ...])` is called after every env step at which episodes
    ended, with those episodes (e.g. to store them as they are produced).
    An episode's record does not depend on where or when it ran beyond MJX-Warp's batch rounding.

    `episode_ids` (K,) int identify episodes to stateful policies (default: the episode index);
    they must be distinct. A policy sees an episode's clock start again at step 0.
    `observers` (one episode per world only) get `reset(env, state)` and, after every env step,
    `on_step(env, state, executed actions (N, 7), success (N,), active (N,) bool)` (e.g. a dataset
    recorder).
    `timing`, a dict, gets wall seconds added per phase: "policy" (observations and `infer_batch`),
    "step" (perturbation, physics, goal test, until its result is on the host), "monitor" (with
    `on_step` and observers), "refill", and "steps", the env steps run (a batch runs until its last
    episode ends).
    """
    n = env.nworld
    seeds = np.asarray(seeds)
    k_total = len(seeds)
    if seeds.ndim != 1 or k_total < n:
        raise ValueError(f"seeds has shape {seeds.shape}; expected ({n},) or more (K,) with K > {n} to refill "
                         "worlds as episodes end")
    if len(conditions) != k_total:
        raise ValueError(f"{len(conditions)} conditions for {k_total} seeds; pass one per episode")
    refill = k_total > n
    if refill and observers:
        raise ValueError("observers need one episode per world; pass as many seeds as env.nworld")
    if refill and monitor is not None and not hasattr(monitor, "reset_worlds"):
        raise ValueError(f"{type(monitor).__name__} has no reset_worlds(env, state, mask), which refilling "
                         "worlds needs; pass as many seeds as env.nworld")
    all_cond = np.array([perturb.condition_index(c) for c in conditions], np.int32)
    # Shared by every configuration of a (seed, condition), so a stochastic policy draws alike in
    # all of them until their courses part (a paired comparison).
    all_scenario = seeds.astype(np.int64) * len(perturb.CONDITIONS) + all_cond
    all_ids = np.asarray(episode_ids if episode_ids is not None else np.arange(k_total), np.int64)
    if all_ids.shape != (k_total,) or len(np.unique(all_ids)) != k_total:
        raise ValueError("episode_ids must be distinct, one per episode (stateful policies key their memory on them)")
    pert = perturb.Perturber(env, perturb_cfg)
    pert.check(set(conditions))
    step = _step_fn(env, perturb_cfg)
    instruction = env.scene.task.language
    meta = getattr(policy, "metadata", {}) or {}
    wants_priv = bool(meta.get("needs_privileged", False))
    wants_images = bool(meta.get("needs_images", True))
    period = refill_period(cfg, monitor)

    slot = np.arange(n)  # episode index running in each world (-1: idle)
    world_seeds = seeds[:n].copy()

    def start(world_seeds):
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(world_seeds, jnp.uint32))
        cond = jnp.asarray(all_cond[np.maximum(slot, 0)])
        sched = pert.schedule(perturb.schedule_keys(keys), cond)
        return env.reset(keys), sched, pert.init_events(sched)

    state, sched, events = start(world_seeds)
    if monitor is not None and hasattr(monitor, "reset"):
        monitor.reset(env, state)
    on_step = getattr(monitor, "on_step", None)
    for ob in observers:
        ob.reset(env, state)

    hold = np.tile(np.array([0, 0, 0, 0, 0, 0, -1.0], np.float32), (n, 1))
    queue = np.zeros((n, 1, 7), np.float32)
    left = np.zeros(n, np.int32)  # actions left before the next replan
    pos = np.zeros(n, np.int32)  # next action's index in the queue
    active = np.ones(n, bool)
    success = np.zeros(n, bool)
    steps = np.zeros(n, np.int32)
    normal_steps = np.zeros(n, np.int32)
    recovering = np.zeros(n, bool)
    budget = np.zeros(n, np.int32)
    spent = np.zeros(n, np.int32)
    record_prompt = [instruction] * n
    errors: list[str | None] = [None] * n
    triggers: list[list] = [[] for _ in range(n)]
    n_triggers = np.zeros(n, np.int32)
    records: list[EpisodeRecord | None] = [None] * k_total
    next_episode = n
    t = 0
    clock = _Clock(timing)

    def finish(worlds, events_host):
        ended = []
        for i in worlds:
            e = int(slot[i])
            records[e] = EpisodeRecord(seed=int(seeds[e]), condition=conditions[e], success=bool(success[i]),
                                       steps=int(steps[i]), perturbation=events_host.record(i), triggers=triggers[i],
                                       recovery_actions=int(spent[i]), policy_error=errors[i])
            ended.append((e, records[e]))
            slot[i] = -1
        if on_end is not None:
            on_end(ended)

    while active.any() or next_episode < k_total:
        clock.lap(None)
        if refill and next_episode < k_total and t % period == 0:
            idle = np.nonzero(slot < 0)[0][:k_total - next_episode]
            want = min(max(1, math.ceil(refill_at * n)), k_total - next_episode)
            if len(idle) >= want or (len(idle) and not active.any()):
                new = np.arange(next_episode, next_episode + len(idle))
                next_episode += len(idle)
                slot[idle] = new
                world_seeds[idle] = seeds[new]
                mask = np.zeros(n, bool)
                mask[idle] = True
                fresh = start(world_seeds)
                m = jnp.asarray(mask)
                state, sched, events = (select_worlds(m, f, o) for f, o in zip(fresh, (state, sched, events)))
                for arr in (queue, left, pos, steps, normal_steps, budget, spent, n_triggers):
                    arr[idle] = 0
                active[idle], success[idle], recovering[idle] = True, False, False
                for i in idle:
                    record_prompt[i], errors[i], triggers[i] = instruction, None, []
                if monitor is not None:
                    monitor.reset_worlds(env, state, mask)
                if on_refill is not None:
                    on_refill(idle, new)
                clock.lap("refill")
        live = slot >= 0
        ids, scenario = all_ids[np.maximum(slot, 0)], all_scenario[np.maximum(slot, 0)]
        need = active & (left <= 0)
        if need.any():
            idx = np.nonzero(need)[0]
            obs = _observations(env, state, idx, record_prompt, ids, scenario, steps, wants_priv, wants_images)
            chunks = policy.infer_batch(obs)
            bad = ~np.isfinite(chunks).all(axis=(1, 2))
            h = chunks.shape[1]
            if queue.shape[1] < h:  # longer chunks than before: widen, keeping the other worlds' queues
                queue = np.pad(queue, ((0, 0), (0, h - queue.shape[1]), (0, 0)))
            queue[idx] = 0.0
            queue[idx, :h] = np.nan_to_num(chunks)
            pos[idx] = 0
            left[idx] = np.where(recovering[idx], cfg.recovery_replan_steps, cfg.replan_steps)
            for j in np.nonzero(bad)[0]:
                i = idx[j]
                errors[i] = policy.last_errors.get(int(j), "policy returned a non-finite chunk")
                active[i] = False
        actions = np.where(active[:, None], queue[np.arange(n), np.minimum(pos, queue.shape[1] - 1)], hold)
        was_active = active.copy()
        clock.lap("policy")
        state, events, ok_dev, executed = step(state, sched, events, jnp.asarray(actions))
        ok = np.asarray(ok_dev)
        clock.lap("step")
        if on_step is not None:
            on_step(env, state, ok_dev, executed)
        for ob in observers:
            ob.on_step(env, state, executed, ok_dev, was_active)
        t += 1
        steps[active] += 1
        normal_steps[active & ~recovering] += 1
        spent[active & recovering] += 1
        budget[active & recovering] -= 1
        pos[active] += 1
        left[active] -= 1
        success |= ok & active
        ended_recovery = recovering & (budget <= 0)
        if ended_recovery.any():
            recovering[ended_recovery] = False
            for i in np.nonzero(ended_recovery)[0]:
                record_prompt[i] = instruction
            left[ended_recovery] = 0  # replan with the original instruction
        active &= ~success & (normal_steps < cfg.max_steps)
        if monitor is not None and t % cfg.monitor_every == 0 and active.any():
            trig, stage, ctx = monitor(env, state, t)
            fire = np.asarray(trig) & active & (n_triggers < cfg.max_interventions)
            for i in np.nonzero(fire)[0]:
                rec = ctx[i] if ctx is not None and ctx[i] is not None else prompts.RecoveryRecord(
                    Stage(int(stage[i])), *prompts.context_names(env.scene))
                record_prompt[i] = prompts.recovery_prompt(instruction, rec)
                triggers[i].append({"step": int(steps[i]), "stage": rec.stage.name, **({"failure": rec.failure} if rec.failure else {})})
            recovering |= fire
            n_triggers += fire
            budget[fire] = cfg.recovery_budget
            left[fire] = 0  # drop the pending chunk
        ended = np.nonzero(live & ~active)[0]
        if len(ended):
            finish(ended, jax.device_get(events))
        clock.lap("monitor")
        if progress is not None:
            progress(next_episode - int((slot >= 0).sum()), k_total)  # episodes ended so far
    if timing is not None:
        timing["steps"] = timing.get("steps", 0) + t
    return records


def refill_period(cfg: LoopConfig, monitor=None) -> int:
    """Env steps between refills: a multiple of the loop's monitor stride and of the monitor's own
    `period` (e.g. a gate interval), so every episode starts in phase with them."""
    return math.lcm(cfg.monitor_every, int(getattr(monitor, "period", 1) or 1))


class _Clock:
    """Adds the wall time since the last lap to `timing[phase]` (no-op without a dict)."""

    def __init__(self, timing: dict | None):
        self.timing, self.last = timing, time.perf_counter()

    def lap(self, phase: str | None) -> None:
        if self.timing is None:
            return
        now = time.perf_counter()
        if phase is not None:
            self.timing[phase] = self.timing.get(phase, 0.0) + now - self.last
        self.last = now


@functools.lru_cache(maxsize=8)
def _step_fn(env: Env, perturb_cfg: perturb.PerturbConfig):
    """One jitted control step (perturbation protocol, physics, goal test) per env and protocol,
    compiled once and reused by every batch of that env."""
    pert = perturb.Perturber(env, perturb_cfg)

    @jax.jit
    def step(state, sched, events, actions):
        state, events, executed = pert.step(state, sched, events, actions)
        return state, events, env.success(state), executed

    return step


def _observations(env, state, idx, prompt, ids, scenario, steps, wants_priv, wants_images) -> list[dict]:
    """openpi LIBERO observations for worlds `idx` (plus privileged keys / images on request)."""
    obs = env.observe(state, images="policy" if wants_images else None)
    st = np.asarray(obs["state"], np.float32)
    out = [{"observation/state": st[i], "prompt": prompt[i]} for i in idx]
    if wants_images:
        img, wrist = np.asarray(obs["agentview"]), np.asarray(obs["wrist"])
        for o, i in zip(out, idx):
            o["observation/image"], o["observation/wrist_image"] = img[i], wrist[i]
    if wants_priv:
        priv = privileged.privileged_obs(env, env.privileged(state), idx)
        for o, p, i in zip(out, priv, idx):
            o.update(p)
            o["privileged/episode"] = np.int64(ids[i])
            o["privileged/scenario"] = np.int64(scenario[i])
            o["privileged/t"] = np.int32(steps[i])
    return out


def summarize(records: list[EpisodeRecord]) -> dict:
    """Per condition: success rate, triggers, recovery actions, policy errors."""
    out: dict = {}
    for r in records:
        c = out.setdefault(r.condition, {"episodes": 0, "success": 0, "policy_errors": 0, "triggers": 0,
                                         "recovery_actions": 0})
        c["episodes"] += 1
        c["triggers"] += len(r.triggers)
        c["recovery_actions"] += r.recovery_actions
        c["success"] += int(r.success)
        c["policy_errors"] += int(r.policy_error is not None)
    for c in out.values():
        c["success_rate"] = c["success"] / c["episodes"]
    return out

