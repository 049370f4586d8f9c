"""The privileged rule teacher: stage labels, failure events and recovery records from ground truth.

A jitted, vmapped stage machine over `envs_mjx.env.Privileged`, one step per env step:

    APPROACH -> ALIGN -> GRASP -> MOVE -> PLACE -> SUCCESS

driven by the target's and goal's poses, the grip site's position and speed, the finger gap and
the finger-object contacts. SUCCESS is the environment's goal predicate, never a teacher guess.
Rules (thresholds in `TeacherConfig`), each a `Failure`:

- TARGET_MOVED (APPROACH / ALIGN): the target is `moved_dist` away from where it was when the
  reach began, i.e. from where the gripper is heading.
- EMPTY_GRASP (GRASP): the jaws closed (gap < `empty_gap`) without both fingers on the target.
- DROPPED (MOVE): the target left the hand during transport (a finger lost contact for
  `lost_steps` steps).
- MISPLACED (PLACE): the jaws opened with the target resting off the goal.
- GOAL_MOVED (MOVE / PLACE): the goal is `moved_dist` away from where it was when the carry began.
- TIMEOUT: no stage change for `timeouts[stage]` steps.

A failure event fires once per incident: the references it compares against are re-read when it
fires (so a target that keeps moving, pushed or rolling, fires again each `moved_dist`), and its
stage is where the fix begins (`RECOVERY_STAGE`). Used as a monitor, the teacher
drives `corrector.gate` with p = 1 on events and one-hot stages (Rule + Prompt).

Observable onsets: every event but TIMEOUT shows in the scene when it fires; a TIMEOUT is raised by
a timer (`observable_events`). `OnsetObserver` runs the teacher beside any configuration of the
closed loop and records each episode's onsets (`EpisodeRecord.onsets`), what `eval.stats` judges
triggers against; `train.dataset` labels its windows with the same rule.
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from corrector import gate, prompts
from corrector.hooks import Monitor, Observer
from corrector.stages import Stage
from envs_mjx.env import Privileged, select_worlds


class Failure(enum.IntEnum):
    NONE = 0
    TARGET_MOVED = 1
    EMPTY_GRASP = 2
    DROPPED = 3
    MISPLACED = 4
    GOAL_MOVED = 5
    TIMEOUT = 6


def observable_events(failure) -> np.ndarray:
    """(T,) or (N,) teacher failure events -> bool of the same shape: an observable failure onset
    (any event but TIMEOUT, which a timer raises)."""
    f = np.asarray(failure)
    return (f != Failure.NONE) & (f != Failure.TIMEOUT)


# The stage a recovery for each failure re-enters.
RECOVERY_STAGE = {
    Failure.TARGET_MOVED: Stage.APPROACH,
    Failure.EMPTY_GRASP: Stage.GRASP,
    Failure.DROPPED: Stage.MOVE,
    Failure.MISPLACED: Stage.PLACE,
    Failure.GOAL_MOVED: Stage.PLACE,
}


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    align_xy: float = 0.03  # m: grip site this close to the target in XY -> ALIGN
    align_height: float = 0.15  # m: ... and at most this far above it
    grasp_dist: float = 0.05  # m: jaws closing within this of the target -> GRASP
    closing_gap: float = 0.07  # m: finger gap below this counts as closing (open: 0.08)
    empty_gap: float = 0.004  # m: closed on nothing below this gap
    lift: float = 0.02  # m above its rest height: the target is lifted -> MOVE
    place_xy: float = 0.05  # m: target this close to the goal in XY -> PLACE
    moved_dist: float = 0.03  # m: target / goal displaced this far from its reference -> moved
    lost_steps: int = 3  # steps without both fingers on the target while carrying -> dropped
    rest_speed: float = 0.02  # m/s: a target slower than this is at rest
    # Steps without a stage change before TIMEOUT, per stage APPROACH..PLACE (20 Hz control steps).
    timeouts: tuple[int, int, int, int, int] = (80, 60, 40, 100, 60)


@struct.dataclass
class TeacherState:
    stage: jax.Array  # (N,) int32 Stage
    timer: jax.Array  # (N,) int32 steps in the stage
    target_ref: jax.Array  # (N, 3) target position the reach heads for [m]
    goal_ref: jax.Array  # (N, 3) goal position the carry heads for [m]
    rest_z: jax.Array  # (N,) the target's height when the reach began [m]
    lost: jax.Array  # (N,) int32 steps the carried target has been out of the hand
    alarm: jax.Array  # (N,) bool: a failure fired and no forward progress since
    alarm_stage: jax.Array  # (N,) int32 Stage the latest failure's recovery re-enters


@struct.dataclass
class TeacherOutput:
    stage: jax.Array  # (N,) int32 Stage after this step
    failure: jax.Array  # (N,) int32 Failure (NONE: no event)
    recovery_stage: jax.Array  # (N,) int32 Stage a recovery would re-enter (valid where failure != NONE)
    risk: jax.Array  # (N,) float32 in {0, 1}: the alarm, what the teacher feeds the gate
    route_stage: jax.Array  # (N,) int32 the alarm's recovery stage


_RECOVERY = np.full(len(Failure), int(Stage.UNKNOWN_FAILURE), np.int32)
for _f, _s in RECOVERY_STAGE.items():
    _RECOVERY[_f] = int(_s)


class Teacher:
    """The stage machine for one task: `init(priv)` then `step(state, priv, success)` per env step."""

    def __init__(self, target: int, cfg: TeacherConfig = TeacherConfig()):
        self.target, self.cfg = target, cfg
        self.step = jax.jit(self._step)

    @classmethod
    def for_env(cls, env, cfg: TeacherConfig = TeacherConfig()) -> Teacher:
        return cls(env.scene.movable.index(env.scene.target), cfg)

    def init(self, priv: Privileged) -> TeacherState:
        n = priv.eef_pos.shape[0]
        tgt = priv.obj_pos[:, self.target]
        return TeacherState(
            stage=jnp.zeros(n, jnp.int32),
            timer=jnp.zeros(n, jnp.int32),
            target_ref=tgt,
            goal_ref=priv.goal_pos,
            rest_z=tgt[:, 2],
            lost=jnp.zeros(n, jnp.int32),
            alarm=jnp.zeros(n, bool),
            alarm_stage=jnp.full(n, int(Stage.UNKNOWN_FAILURE), jnp.int32),
        )

    def _step(self, s: TeacherState, p: Privileged, success: jax.Array):
        c, k = self.cfg, self.target
        tgt = p.obj_pos[:, k]
        eef = p.eef_pos
        gap = p.fingers[:, 0] - p.fingers[:, 1]
        both = p.touching[:, k, -2] & p.touching[:, k, -1]
        any_finger = p.touching[:, k, -2] | p.touching[:, k, -1]
        d_xy = jnp.linalg.norm(eef[:, :2] - tgt[:, :2], axis=-1)
        d = jnp.linalg.norm(eef - tgt, axis=-1)
        closing = gap < c.closing_gap
        lifted = tgt[:, 2] > s.rest_z + c.lift
        to_goal = jnp.linalg.norm(tgt[:, :2] - p.goal_pos[:, :2], axis=-1)
        resting = jnp.linalg.norm(p.obj_vel[:, k], axis=-1) < c.rest_speed
        st = s.stage

        # Failure rules, on the stage before this step's transition.
        target_moved = ((st == Stage.APPROACH) | (st == Stage.ALIGN)) & (
            jnp.linalg.norm(tgt - s.target_ref, axis=-1) > c.moved_dist
        )
        empty = (st == Stage.GRASP) & (gap < c.empty_gap) & ~both
        lost = jnp.where((st == Stage.MOVE) & ~both, s.lost + 1, 0)
        dropped = (st == Stage.MOVE) & (lost >= c.lost_steps) & ~lifted
        misplaced = (st == Stage.PLACE) & ~any_finger & (gap > c.closing_gap) & resting & (to_goal > c.place_xy)
        goal_moved = ((st == Stage.MOVE) | (st == Stage.PLACE)) & (
            jnp.linalg.norm(p.goal_pos - s.goal_ref, axis=-1) > c.moved_dist
        )
        timeout = s.timer >= jnp.asarray(c.timeouts)[jnp.clip(st, 0, 4)]
        timeout = timeout & (st <= Stage.PLACE)
        failure = jnp.full_like(st, Failure.NONE)
        for cond, f in (
            (timeout, Failure.TIMEOUT),
            (goal_moved, Failure.GOAL_MOVED),
            (misplaced, Failure.MISPLACED),
            (dropped, Failure.DROPPED),
            (empty, Failure.EMPTY_GRASP),
            (target_moved, Failure.TARGET_MOVED),
        ):
            failure = jnp.where(cond, f, failure)  # later rules take precedence
        failure = jnp.where(success, Failure.NONE, failure)

        # Stage transitions: forward by evidence, back to where the evidence says the robot is.
        nxt = st
        nxt = jnp.where(
            (st == Stage.APPROACH) & (d_xy < c.align_xy) & (eef[:, 2] - tgt[:, 2] < c.align_height), Stage.ALIGN, nxt
        )
        nxt = jnp.where((st <= Stage.ALIGN) & closing & (d < c.grasp_dist), Stage.GRASP, nxt)
        nxt = jnp.where((st <= Stage.GRASP) & both & lifted, Stage.MOVE, nxt)
        nxt = jnp.where((st == Stage.MOVE) & lifted & (to_goal < c.place_xy), Stage.PLACE, nxt)
        # Evidence of going back: a target out of the hand and resting means reaching for it again.
        back = (
            ((st == Stage.MOVE) & dropped)
            | ((st == Stage.GRASP) & empty)
            | ((st == Stage.PLACE) & misplaced)
            | ((st <= Stage.ALIGN) & target_moved)
        )
        nxt = jnp.where(back & ~both, Stage.APPROACH, nxt)
        nxt = jnp.where(success, Stage.SUCCESS, nxt)
        nxt = jnp.where(st == Stage.SUCCESS, Stage.SUCCESS, nxt)

        changed = nxt != st
        fired = failure != Failure.NONE
        timer = jnp.where(changed | fired, 0, s.timer + 1)
        # References: the target when a reach begins (or a rule on it fired), the goal when a carry
        # begins (or a rule on it fired).
        new_reach = (changed & (nxt == Stage.APPROACH)) | target_moved | (fired & (nxt == Stage.APPROACH))
        new_carry = (changed & (nxt == Stage.MOVE)) | goal_moved
        target_ref = jnp.where(new_reach[:, None], tgt, s.target_ref)
        rest_z = jnp.where(new_reach & ~both, tgt[:, 2], s.rest_z)
        goal_ref = jnp.where(new_carry[:, None], p.goal_pos, s.goal_ref)
        # A timeout re-enters the stage that stalled; the other rules their `RECOVERY_STAGE`.
        rec = jnp.where(failure == Failure.TIMEOUT, jnp.clip(st, 0, Stage.PLACE), jnp.asarray(_RECOVERY)[failure])
        # The alarm holds from a failure until the robot makes forward progress (or succeeds), so
        # the gate's k-consecutive-samples rule sees a sustained signal.
        forward = changed & (nxt > st)
        alarm = (s.alarm | fired) & ~(forward & ~fired) & ~success
        alarm_stage = jnp.where(fired, rec, s.alarm_stage)
        new = TeacherState(
            stage=nxt.astype(jnp.int32),
            timer=timer.astype(jnp.int32),
            target_ref=target_ref,
            goal_ref=goal_ref,
            rest_z=rest_z,
            lost=jnp.where(dropped, 0, lost).astype(jnp.int32),
            alarm=alarm,
            alarm_stage=alarm_stage.astype(jnp.int32),
        )
        out = TeacherOutput(
            stage=new.stage,
            failure=failure.astype(jnp.int32),
            recovery_stage=rec.astype(jnp.int32),
            risk=alarm.astype(jnp.float32),
            route_stage=new.alarm_stage,
        )
        return new, out


class RuleMonitor(Monitor):
    """Rule + Prompt: the teacher drives the gate (p in {0, 1}, certain stages). A loop monitor:
    `on_step` every env step (the stage machine), `__call__` every `gate_cfg.interval` steps."""

    def __init__(self, env, cfg: TeacherConfig = TeacherConfig(), gate_cfg: gate.GateConfig = gate.GateConfig()):
        self.teacher, self.gate_cfg = Teacher.for_env(env, cfg), gate_cfg
        self.object, self.goal = prompts.context_names(env.scene)
        self.state = self.gate = self.out = None
        self.failures = None  # (N,) last failure type seen, for the records

    def reset(self, env, state) -> None:
        priv = env.privileged(state)
        self.state = self.teacher.init(priv)
        self.gate = gate.init(env.nworld)
        self.failures = np.zeros(env.nworld, np.int32)

    def reset_worlds(self, env, state, mask) -> None:
        """Worlds `mask` (N,) bool start new episodes (loop refill): their stage machine and gate restart."""
        self.state = select_worlds(mask, self.teacher.init(env.privileged(state)), self.state)
        self.gate = select_worlds(mask, gate.init(env.nworld), self.gate)
        self.failures = np.where(mask, 0, self.failures)

    def on_step(self, env, state, success, executed=None) -> None:
        self.state, self.out = self.teacher.step(self.state, env.privileged(state), success)
        f = np.asarray(self.out.failure)
        self.failures = np.where(f != Failure.NONE, f, self.failures)

    def __call__(self, env, state, t):
        onehot = jax.nn.one_hot(jnp.clip(self.out.route_stage, 0, 4), 5)
        onehot = jnp.where((self.out.route_stage == Stage.UNKNOWN_FAILURE)[:, None], 0.2, onehot)
        self.gate, trig, route = gate.update(self.gate_cfg, self.gate, self.out.risk, onehot)
        trig, route = np.asarray(trig), np.asarray(route)
        ctx = [
            prompts.RecoveryRecord(
                Stage(int(route[i])), self.object, self.goal, Failure(int(self.failures[i])).name.lower()
            )
            if trig[i]
            else None
            for i in range(env.nworld)
        ]
        return trig, route, ctx


class OnsetObserver(Observer):
    """Loop observer: the privileged teacher's stage machine on every env step of every world,
    whatever the configuration, recording the episode's env steps (counted as the loop counts
    `EpisodeRecord.steps` and trigger steps: 1 after its first step) at which an observable
    failure event fired (`observable_events`). `record(world)` -> {"onsets": [...]}. Refills
    restart the refilled worlds' stage machines and lists (`reset_worlds`). One instance can serve
    every batch of an env (its jitted teacher step is kept while the target is the same)."""

    def __init__(self, cfg: TeacherConfig = TeacherConfig()):
        self.cfg = cfg
        self.teacher: Teacher | None = None
        self.state = None
        self.steps = np.zeros(0, np.int64)  # (N,) env steps of each world's episode so far
        self.onsets: list[list[int]] = []  # N lists of env steps

    def reset(self, env, state) -> None:
        target = env.scene.movable.index(env.scene.target)
        if self.teacher is None or self.teacher.target != target:
            self.teacher = Teacher(target, self.cfg)
        self.state = self.teacher.init(env.privileged(state))
        self.steps = np.zeros(env.nworld, np.int64)
        self.onsets = [[] for _ in range(env.nworld)]

    def reset_worlds(self, env, state, mask) -> None:
        """Worlds `mask` (N,) bool start new episodes: their stage machine, step count and onsets restart."""
        mask = np.asarray(mask, bool)
        self.state = select_worlds(mask, self.teacher.init(env.privileged(state)), self.state)
        self.steps[mask] = 0
        for i in np.nonzero(mask)[0]:
            self.onsets[i] = []

    def on_step(self, env, state, executed, success, active) -> None:
        self.state, out = self.teacher.step(self.state, env.privileged(state), success)
        active = np.asarray(active, bool)
        self.steps[active] += 1
        for i in np.nonzero(observable_events(np.asarray(out.failure)) & active)[0]:
            self.onsets[i].append(int(self.steps[i]))

    def record(self, world: int) -> dict:
        return {"onsets": list(self.onsets[world])}
