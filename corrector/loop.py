"""The host-side closed loop: a batch of environments of one task against a frozen policy.

Everything per environment is array state, so one environment's replan or recovery never stalls
the others. Each control step runs these phases (methods of `_Loop`, driven by `run_episodes`):

1. refill: with more episodes than worlds, idle worlds take the next episodes (a masked reset, at
   a step that keeps the monitor's sampling in phase; see `run_episodes`).
2. replan: environments whose chunk ran out (every `replan_steps` actions; every
   `recovery_replan_steps` in recovery) are gathered into one `policy.infer_batch` call.
   Observations are openpi's (`observation/state`, `prompt`, the 224x224 images only if the policy
   takes images) plus `privileged/*` keys if the policy declares `needs_privileged`. A failed reply
   ends that episode with `policy_error`.
3. step: one jitted step (the perturbation protocol: action noise, shifts; physics; the goal
   test), then the per-world counters, recovery budgets and the step cap.
4. monitor: `Monitor.on_step` and the observers after every step; every `monitor_every` steps the
   monitor sees the batch and returns per environment (trigger, routed stage, context).
5. trigger: the pending chunk is dropped and the recovery prompt
   `q + " Immediate recovery: " + directive` is used for `recovery_budget` actions, then `q` is
   restored. Recovery ends only by its budget (or success), the same rule for Rule + Prompt and
   Learned + Prompt; a trigger during recovery restarts it with the new directive.
6. finish: a record for every episode that ended.

The per-world bookkeeping is one `_Worlds` (NumPy arrays (N, ...) and per-world lists), whose
`reset(worlds, ...)` starts episodes both at the beginning and at a refill. Monitors subclass
`corrector.hooks.Monitor`, which declares every hook the loop calls (no-op defaults); observers
(dataset recorders, video strips, `teacher.OnsetObserver`) have `hooks.Observer`'s methods.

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
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from corrector import prompts
from corrector.gate import SAMPLE_EVERY
from corrector.hooks import Monitor
from corrector.policy import ACTION_DIM, bucket, privileged
from corrector.stages import Stage
from envs_mjx import perturb
from envs_mjx.env import Env, select_worlds

REFILL_AT = 0.25  # share of idle worlds that triggers a refill (each costs a full-batch reset)
HOLD_ACTION = np.array([0, 0, 0, 0, 0, 0, -1.0], np.float32)  # (7,) what idle worlds execute: still, gripper open


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    replan_steps: int = 5  # actions executed per chunk in normal execution (openpi's LIBERO client)
    recovery_replan_steps: int = 3  # actions executed per chunk in recovery
    recovery_budget: int = 100  # actions per intervention
    max_interventions: int = 3  # per episode; later triggers are ignored, which bounds episode length
    max_steps: int = 280  # normal (non-recovery) steps per episode; suites pass their cap (`suites.step_cap`)
    monitor_every: int = SAMPLE_EVERY  # env steps between monitor samples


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
    # Env steps (the episode's own, as `triggers[i]["step"]`) at which the privileged teacher fired
    # an observable failure event (`teacher.observable_events`), increasing; filled by a
    # `teacher.OnsetObserver` among the observers ([] without one).
    onsets: list[int] = dataclasses.field(default_factory=list)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def run_episodes(
    env: Env,
    policy,
    seeds,
    conditions,
    cfg: LoopConfig = LoopConfig(),
    monitor: Monitor | None = None,
    episode_ids=None,
    perturb_cfg: perturb.PerturbConfig = perturb.PerturbConfig(),
    progress: Callable[[int, int], None] | None = None,
    observers=(),
    timing: dict | None = None,
    on_refill: Callable[[np.ndarray, np.ndarray], None] | None = None,
    refill_at: float = REFILL_AT,
    on_end: Callable[[list[tuple[int, EpisodeRecord]]], None] | None = None,
) -> list[EpisodeRecord]:
    """Runs the episodes of seeds (K,), conditions (K,) names. Returns K records, in that order.

    K == env.nworld: one episode per world. K > env.nworld (refill): the first nworld episodes
    start at once and each world whose episode ended takes the next one, in order, at a step that
    is a multiple of `refill_period(cfg, monitor)` (so a monitor's sampling keeps its phase within
    every episode), once a `refill_at` share of the worlds is idle (or none is active; idle worlds
    hold still meanwhile): a refill costs a full-batch reset (`SETTLE_STEPS` control steps), so it
    pays to do it for many worlds at once. Refilling resets those worlds (a masked
    full-batch reset), their perturbation schedules and events, the loop's per-world state and,
    through `reset_worlds(env, state, mask)`, the monitor's and the observers'; `on_refill(worlds,
    episodes)` is told which episode indices now run in which worlds (e.g. to re-mask per-world
    monitors).
    `on_end([(episode index, record), ...])` is called after every env step at which episodes
    ended, with those episodes (e.g. to store them as they are produced).
    An episode's record does not depend on where or when it ran beyond MJX-Warp's batch rounding.

    `monitor`: a `Monitor` (TypeError otherwise). `episode_ids` (K,) int identify episodes to
    stateful policies (default: the episode index); they must be distinct. A policy sees an
    episode's clock start again at step 0.
    `observers` get `reset(env, state)`, after every env step `on_step(env, state, executed actions
    (N, 7), success (N,), active (N,) bool)`, when an episode ends `record(world)`, the fields they
    add to its record (if they define it), and at a refill `reset_worlds(env, state, mask)`, which
    every observer must define for K > env.nworld (see `corrector.hooks.Observer`).
    `timing`, a dict, gets wall seconds added per phase: "policy" (observations and `infer_batch`),
    "step" (perturbation, physics, goal test, until its result is on the host), "monitor" (with
    `on_step` and observers), "refill", and "steps", the env steps run (a batch runs until its last
    episode ends).
    """
    episodes = _Episodes.check(env.nworld, seeds, conditions, episode_ids, monitor, observers)
    run = _Loop(env, policy, episodes, cfg, monitor, perturb_cfg, observers, on_refill, on_end, refill_at)
    clock = _Clock(timing)
    while run.running():
        clock.lap(None)
        if run.refill():
            clock.lap("refill")
        run.replan()
        clock.lap("policy")
        success, executed, was_active = run.step()
        clock.lap("step")
        alarm = run.monitor(success, executed, was_active)
        if alarm is not None:
            run.trigger(*alarm)
        run.finish()
        clock.lap("monitor")
        if progress is not None:
            progress(run.ended(), len(episodes))
    if timing is not None:
        timing["steps"] = timing.get("steps", 0) + run.t
    return run.records


def refill_period(cfg: LoopConfig, monitor: Monitor | None = None) -> int:
    """Env steps between refills: a multiple of the loop's monitor stride and of the monitor's own
    `period` (e.g. a gate interval), so every episode starts in phase with them."""
    return math.lcm(cfg.monitor_every, monitor.period if monitor is not None else 1)


@dataclasses.dataclass(frozen=True)
class _Episodes:
    """The K episodes of one `run_episodes` call."""

    seeds: np.ndarray  # (K,) int
    conditions: tuple[str, ...]  # (K,) names from `perturb.CONDITIONS`
    cond: np.ndarray  # (K,) int32 their indices
    # (K,) int64, shared by every configuration of a (seed, condition), so a stochastic policy draws
    # alike in all of them until their courses part (a paired comparison).
    scenario: np.ndarray
    ids: np.ndarray  # (K,) int64 distinct ids for stateful policies

    def __len__(self) -> int:
        return len(self.seeds)

    @classmethod
    def check(cls, nworld: int, seeds, conditions, episode_ids, monitor, observers) -> _Episodes:
        """The validated arguments of `run_episodes` (ValueError / TypeError saying what is wrong)."""
        seeds = np.asarray(seeds)
        k = len(seeds)
        if seeds.ndim != 1 or k < nworld:
            raise ValueError(
                f"seeds has shape {seeds.shape}; expected ({nworld},) or more (K,) with K > {nworld} "
                "to refill worlds as episodes end"
            )
        if len(conditions) != k:
            raise ValueError(f"{len(conditions)} conditions for {k} seeds; pass one per episode")
        fixed = [type(ob).__name__ for ob in observers if not callable(getattr(ob, "reset_worlds", None))]
        if k > nworld and fixed:
            raise ValueError(
                f"observers need one episode per world unless they restart worlds: {', '.join(fixed)} "
                "define no reset_worlds(env, state, mask); pass as many seeds as env.nworld"
            )
        if monitor is not None and not isinstance(monitor, Monitor):
            raise TypeError(
                f"{type(monitor).__name__} is not a corrector.hooks.Monitor; subclass it (every hook "
                "but __call__(env, state, t) has a no-op default)"
            )
        cond = np.array([perturb.condition_index(c) for c in conditions], np.int32)
        ids = np.asarray(episode_ids if episode_ids is not None else np.arange(k), np.int64)
        if ids.shape != (k,) or len(np.unique(ids)) != k:
            raise ValueError(
                "episode_ids must be distinct, one per episode (stateful policies key their memory on them)"
            )
        return cls(seeds, tuple(conditions), cond, seeds.astype(np.int64) * len(perturb.CONDITIONS) + cond, ids)


@dataclasses.dataclass
class _Worlds:
    """The loop's per-world state of N worlds: NumPy arrays (N, ...) and lists of N."""

    slot: np.ndarray  # (N,) int episode index running in each world; -1: idle
    seed: np.ndarray  # (N,) the seed each world was last reset with
    queue: np.ndarray  # (N, H, 7) float32 each world's chunk; H widens to the longest chunk seen
    pos: np.ndarray  # (N,) int32 index of the next action in `queue`
    left: np.ndarray  # (N,) int32 actions before the next replan (<= 0: replan now)
    active: np.ndarray  # (N,) bool the episode runs
    success: np.ndarray  # (N,) bool
    steps: np.ndarray  # (N,) int32 env steps executed
    normal_steps: np.ndarray  # (N,) int32 steps outside recovery (what the step cap counts)
    recovering: np.ndarray  # (N,) bool
    budget: np.ndarray  # (N,) int32 recovery actions left
    spent: np.ndarray  # (N,) int32 recovery actions executed
    n_triggers: np.ndarray  # (N,) int32 interventions so far
    prompt: list  # N prompts of the next requests
    error: list  # N policy errors (None: none)
    triggers: list  # N lists of {"step", "stage"[, "failure"]}

    @classmethod
    def start(cls, seeds: np.ndarray, instruction: str) -> _Worlds:
        """N = len(seeds) worlds running episodes 0 .. N - 1."""
        n = len(seeds)

        def zeros(dtype=np.int32):
            return np.zeros(n, dtype)

        w = cls(
            slot=np.full(n, -1),
            seed=seeds.copy(),
            queue=np.zeros((n, 1, ACTION_DIM), np.float32),
            pos=zeros(),
            left=zeros(),
            active=zeros(bool),
            success=zeros(bool),
            steps=zeros(),
            normal_steps=zeros(),
            recovering=zeros(bool),
            budget=zeros(),
            spent=zeros(),
            n_triggers=zeros(),
            prompt=[None] * n,
            error=[None] * n,
            triggers=[None] * n,
        )
        w.reset(np.arange(n), np.arange(n), seeds, instruction)
        return w

    def reset(self, worlds: np.ndarray, episodes: np.ndarray, seeds: np.ndarray, instruction: str) -> None:
        """Worlds (M,) start episodes (M,) of seeds (M,): empty queue, counters at zero, prompt `instruction`."""
        self.slot[worlds], self.seed[worlds] = episodes, seeds
        for a in (
            self.queue,
            self.pos,
            self.left,
            self.steps,
            self.normal_steps,
            self.budget,
            self.spent,
            self.n_triggers,
        ):
            a[worlds] = 0
        self.active[worlds], self.success[worlds], self.recovering[worlds] = True, False, False
        for i in worlds:
            self.prompt[i], self.error[i], self.triggers[i] = instruction, None, []

    def load(self, worlds: np.ndarray, chunks: np.ndarray, left: np.ndarray) -> None:
        """Worlds (M,) start chunks (M, H, 7) (non-finite values as zeros), replanning after left (M,) actions."""
        h = chunks.shape[1]
        if self.queue.shape[1] < h:  # longer chunks than before: widen, keeping the other worlds' queues
            self.queue = np.pad(self.queue, ((0, 0), (0, h - self.queue.shape[1]), (0, 0)))
        self.queue[worlds] = 0.0
        self.queue[worlds, :h] = np.nan_to_num(chunks)
        self.pos[worlds] = 0
        self.left[worlds] = left

    def actions(self) -> np.ndarray:
        """(N, 7) float32: each active world's next queued action; `HOLD_ACTION` elsewhere."""
        n = len(self.slot)
        queued = self.queue[np.arange(n), np.minimum(self.pos, self.queue.shape[1] - 1)]
        return np.where(self.active[:, None], queued, HOLD_ACTION)

    def advance(self, success: np.ndarray, max_steps: int, instruction: str) -> None:
        """After one env step with goal test success (N,) bool: the active worlds' counters; a recovery
        whose budget is spent hands back to `instruction` (replan now); episodes end at success or
        at `max_steps` normal steps."""
        ran = self.active.copy()  # the worlds whose episode ran in this step
        rec = ran & self.recovering
        self.steps[ran] += 1
        self.normal_steps[ran & ~self.recovering] += 1
        self.spent[rec] += 1
        self.budget[rec] -= 1
        self.pos[ran] += 1
        self.left[ran] -= 1
        self.success |= success & ran
        over = self.recovering & (self.budget <= 0)
        self.recovering[over] = False
        self.left[over] = 0
        for i in np.nonzero(over)[0]:
            self.prompt[i] = instruction
        self.active &= ~self.success & (self.normal_steps < max_steps)

    def intervene(self, records: dict, instruction: str, budget: int) -> None:
        """Worlds {i: `prompts.RecoveryRecord`} enter recovery: its prompt for `budget` actions, the
        pending chunk dropped (replan now)."""
        fire = np.zeros(len(self.slot), bool)
        fire[list(records)] = True
        for i, rec in records.items():
            self.prompt[i] = prompts.recovery_prompt(instruction, rec)
            self.triggers[i].append(
                {
                    "step": int(self.steps[i]),
                    "stage": rec.stage.name,
                    **({"failure": rec.failure} if rec.failure else {}),
                }
            )
        self.recovering |= fire
        self.n_triggers += fire
        self.budget[fire] = budget
        self.left[fire] = 0


class _Loop:
    """One `run_episodes` call: the batch's device state (EnvState, perturbation schedule and
    events), its `_Worlds`, and one method per phase of a control step."""

    def __init__(
        self,
        env: Env,
        policy,
        episodes: _Episodes,
        cfg: LoopConfig,
        monitor: Monitor | None,
        perturb_cfg: perturb.PerturbConfig,
        observers,
        on_refill,
        on_end,
        refill_at: float,
    ):
        self.env, self.policy, self.episodes, self.cfg = env, policy, episodes, cfg
        self.mon, self.observers = monitor, list(observers)  # mon: the Monitor (None: no assistance)
        self.on_refill, self.on_end = on_refill, on_end
        self.pert = perturb.Perturber(env, perturb_cfg)
        self.pert.check(set(episodes.conditions))
        self.step_fn = _step_fn(env, perturb_cfg)
        self.instruction = env.prompt
        meta = getattr(policy, "metadata", {}) or {}
        self.wants_priv = bool(meta.get("needs_privileged", False))
        self.wants_images = bool(meta.get("needs_images", True))
        self.period = refill_period(cfg, monitor)
        self.refill_want = max(1, math.ceil(refill_at * env.nworld))  # idle worlds that make a refill worth it
        self.worlds = _Worlds.start(episodes.seeds[: env.nworld], self.instruction)
        self.next_episode = env.nworld  # index of the next episode to start
        self.t = 0  # env steps since the batch began
        self.records: list[EpisodeRecord | None] = [None] * len(episodes)
        self.state, self.sched, self.events = self._fresh()
        if monitor is not None:
            monitor.reset(env, self.state)
        for ob in self.observers:
            ob.reset(env, self.state)

    def running(self) -> bool:
        return bool(self.worlds.active.any()) or self.next_episode < len(self.episodes)

    def ended(self) -> int:
        """Episodes ended so far."""
        return self.next_episode - int((self.worlds.slot >= 0).sum())

    def _fresh(self):
        """(EnvState, Schedule, Events) of every world reset to its seed and its episode's condition."""
        w = self.worlds
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(w.seed, jnp.uint32))
        cond = jnp.asarray(self.episodes.cond[np.maximum(w.slot, 0)])
        sched = self.pert.schedule(perturb.schedule_keys(keys), cond)
        # LIBERO's scenes start episode e from its initial state e mod 50: the seed is that index.
        return self.env.start(keys, jnp.asarray(w.seed, jnp.int32)), sched, self.pert.init_events(sched)

    # --- phases of a control step -------------------------------------------------------------
    def refill(self) -> bool:
        """Idle worlds take the next episodes, at a multiple of `period` and once `refill_want` of
        them are idle (or none is active). -> whether it refilled."""
        waiting = len(self.episodes) - self.next_episode
        if waiting <= 0 or self.t % self.period:
            return False
        w = self.worlds
        idle = np.nonzero(w.slot < 0)[0][:waiting]
        if not len(idle) or (len(idle) < min(self.refill_want, waiting) and w.active.any()):
            return False
        new = np.arange(self.next_episode, self.next_episode + len(idle))
        self.next_episode += len(idle)
        w.reset(idle, new, self.episodes.seeds[new], self.instruction)
        mask = np.zeros(self.env.nworld, bool)
        mask[idle] = True
        m = jnp.asarray(mask)
        self.state, self.sched, self.events = (
            select_worlds(m, f, o) for f, o in zip(self._fresh(), (self.state, self.sched, self.events))
        )
        if self.mon is not None:
            self.mon.reset_worlds(self.env, self.state, mask)
        for ob in self.observers:
            ob.reset_worlds(self.env, self.state, mask)
        if self.on_refill is not None:
            self.on_refill(idle, new)
        return True

    def replan(self) -> None:
        """One `policy.infer_batch` call for the active worlds whose chunk ran out; a failed (NaN)
        reply ends that world's episode with `policy_error`."""
        w, cfg = self.worlds, self.cfg
        idx = np.nonzero(w.active & (w.left <= 0))[0]
        if not len(idx):
            return
        ep = np.maximum(w.slot, 0)
        obs = _observations(
            self.env,
            self.state,
            idx,
            w.prompt,
            self.episodes.ids[ep],
            self.episodes.scenario[ep],
            w.steps,
            self.wants_priv,
            self.wants_images,
        )
        chunks = self.policy.infer_batch(obs)
        w.load(idx, chunks, np.where(w.recovering[idx], cfg.recovery_replan_steps, cfg.replan_steps))
        for j in np.nonzero(~np.isfinite(chunks).all(axis=(1, 2)))[0]:
            i = idx[j]
            w.error[i] = self.policy.last_errors.get(int(j), "policy returned a non-finite chunk")
            w.active[i] = False

    def step(self):
        """The jitted env step of every world (idle ones hold still), then the worlds' bookkeeping.
        -> (success (N,) bool on device, executed actions (N, 7), active before the step (N,) bool)."""
        w = self.worlds
        actions, was_active = w.actions(), w.active.copy()
        self.state, self.events, success, executed = self.step_fn(
            self.state, self.sched, self.events, jnp.asarray(actions)
        )
        w.advance(np.asarray(success), self.cfg.max_steps, self.instruction)
        self.t += 1
        return success, executed, was_active

    def monitor(self, success, executed, was_active):
        """The after-step hooks (`Monitor.on_step`, observers), and every `monitor_every` steps
        while an episode runs the monitor's call -> (trigger, stage, context), else None."""
        mon = self.mon
        if mon is not None:
            mon.on_step(self.env, self.state, success, executed)
        for ob in self.observers:
            ob.on_step(self.env, self.state, executed, success, was_active)
        if mon is None or self.t % self.cfg.monitor_every or not self.worlds.active.any():
            return None
        return mon(self.env, self.state, self.t)

    def trigger(self, trigger, stage, ctx) -> None:
        """Recovery for the active worlds triggered (N,) bool with fewer than `max_interventions`;
        ctx (N records or None) or, where it has none, the routed stage (N,) names the directive."""
        w = self.worlds
        fire = np.asarray(trigger) & w.active & (w.n_triggers < self.cfg.max_interventions)
        records = {}
        for i in np.nonzero(fire)[0]:
            given = ctx[i] if ctx is not None else None
            records[int(i)] = (
                given
                if given is not None
                else prompts.RecoveryRecord(Stage(int(stage[i])), *prompts.context_names(self.env.scene))
            )
        w.intervene(records, self.instruction, self.cfg.recovery_budget)

    def finish(self) -> None:
        """Records of the episodes that ended in this step (`on_end`); their worlds go idle."""
        w = self.worlds
        ended = np.nonzero((w.slot >= 0) & ~w.active)[0]
        if not len(ended):
            return
        events = jax.device_get(self.events)
        out = []
        for i in ended:
            e = int(w.slot[i])
            added = {}
            for ob in self.observers:
                if hasattr(ob, "record"):
                    added.update(ob.record(int(i)))
            self.records[e] = EpisodeRecord(
                seed=int(self.episodes.seeds[e]),
                condition=self.episodes.conditions[e],
                success=bool(w.success[i]),
                steps=int(w.steps[i]),
                perturbation=events.record(i),
                triggers=w.triggers[i],
                recovery_actions=int(w.spent[i]),
                policy_error=w.error[i],
                **added,
            )
            out.append((e, self.records[e]))
            w.slot[i] = -1
        if self.on_end is not None:
            self.on_end(out)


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


def _rows(x, idx: np.ndarray) -> np.ndarray:
    """Rows `idx` of a batch's (N, ...) array, gathered where it lies before the copy to the host:
    a replan asks for the worlds whose chunk ran out, often a few of N (301 KB of views each). The
    index is padded to a `bucket` so the gather compiles for a handful of sizes."""
    pad = np.concatenate([idx, np.full(bucket(len(idx)) - len(idx), idx[0], idx.dtype)])
    return np.asarray(jnp.take(x, jnp.asarray(pad), axis=0))[: len(idx)]


def _observations(env, state, idx, prompt, ids, scenario, steps, wants_priv, wants_images) -> list[dict]:
    """openpi LIBERO observations for worlds `idx` (plus privileged keys / images on request)."""
    obs = env.observe(state, images="policy" if wants_images else None)
    st = np.asarray(obs["state"], np.float32)
    out = [{"observation/state": st[i], "prompt": prompt[i]} for i in idx]
    if wants_images:
        img, wrist = _rows(obs["agentview"], idx), _rows(obs["wrist"], idx)
        for o, a, b in zip(out, img, wrist):
            o["observation/image"], o["observation/wrist_image"] = a, b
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
        c = out.setdefault(
            r.condition, {"episodes": 0, "success": 0, "policy_errors": 0, "triggers": 0, "recovery_actions": 0}
        )
        c["episodes"] += 1
        c["triggers"] += len(r.triggers)
        c["recovery_actions"] += r.recovery_actions
        c["success"] += int(r.success)
        c["policy_errors"] += int(r.policy_error is not None)
    for c in out.values():
        c["success_rate"] = c["success"] / c["episodes"]
    return out
