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

A slid target (LIBERO-Goal's "push the plate to the front of the stove": `task_spec`'s "slide",
`Teacher(slide=True)`) is never lifted: the expert pinches the plate's rim and drags it along the
table (its centre rose at most 1.4 cm on the way, in the original LIBERO). Carried there is held by
both fingers and moved `lift` in XY from where the reach began (the jaws closing nudged it 3 mm, the
drag then moved it ~8 mm a step); MOVE and PLACE need it, and DROPPED is a finger off it for
`lost_steps` steps in MOVE (the plate slipped out of the fingers and stayed where it was). The
other rules are the pick-and-place's.

Articulation goals (LIBERO-Goal's "open the middle drawer", "turn on the stove": `SkillTeacher`,
reading `Privileged.handle_pos`, `skill_progress` and `handle_touch`):

    APPROACH -> ALIGN -> GRASP -> MOVE -> SUCCESS

APPROACH while the hand heads for the handle (a drawer's bar, a knob's lever), ALIGN within
`handle_dist` of it, GRASP as the jaws close at it (not jaws already shut), MOVE once both fingers
hold the moving part and the joint has been driven `drawer_moved` / `knob_turned` toward the goal
since the reach began, SUCCESS the goal predicate. TARGET_MOVED (APPROACH / ALIGN: the handle
`moved_dist` from where the reach began), EMPTY_GRASP (GRASP: the jaws shut with neither finger on
the moving part), DROPPED (MOVE: both fingers off it for `lost_steps` steps with the joint short of
LIBERO's threshold) and TIMEOUT (`timeouts` of APPROACH..MOVE), with the same `RECOVERY_STAGE`;
the alarm holds until forward progress reaches the stage the recovery re-enters (the hand is
still at the handle when an event fires, so the next forward step comes at once). A chained task
("open the top drawer and put the bowl inside") runs the articulation's stages, then, once the
drawer is open past LIBERO's threshold and let go of, the pick-and-place's from APPROACH (a
`Teacher` of the object; `TeacherOutput.subtask` says which runs); the drawer pushed back
`moved_dist` behind the threshold before the goal holds is TARGET_MOVED, and the articulation's
stages begin again.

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
    (any event but TIMEOUT, which a timer raises). A JAX array (also traced) gives a JAX array."""
    f = failure if isinstance(failure, jax.Array) else np.asarray(failure)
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
    lift: float = 0.02  # m above its rest height: the target is lifted -> MOVE (a slide: m slid in XY)
    place_xy: float = 0.05  # m: target this close to the goal in XY -> PLACE
    moved_dist: float = 0.03  # m: target / goal displaced this far from its reference -> moved
    lost_steps: int = 3  # steps without both fingers on the target while carrying -> dropped
    rest_speed: float = 0.02  # m/s: a target slower than this is at rest
    # Steps without a stage change before TIMEOUT, per stage APPROACH..PLACE (20 Hz control steps).
    timeouts: tuple[int, int, int, int, int] = (80, 60, 40, 100, 60)
    # Articulation goals (SkillTeacher); the rules above with the handle for the target.
    handle_dist: float = 0.10  # m: grip site this close to the handle -> ALIGN (the expert comes down
    # 6 cm in front of a drawer's bar and 9 cm above the stove's lever)
    drawer_moved: float = 0.01  # m a drawer slid toward open since the reach began, held -> MOVE
    knob_turned: float = 0.1  # rad a knob turned toward on since the reach began, held -> MOVE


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
    subtask: jax.Array | None = None  # (N,) int32 a chained task's active sub-task (SUBTASK_SKILL,
    # SUBTASK_PLACE); None for a single one


_RECOVERY = np.full(len(Failure), int(Stage.UNKNOWN_FAILURE), np.int32)
for _f, _s in RECOVERY_STAGE.items():
    _RECOVERY[_f] = int(_s)


def _failure(success: jax.Array, *rules: tuple[jax.Array, Failure]) -> jax.Array:
    """(N,) int32 Failure: of the ``(condition (N,) bool, failure)`` rules, the last that holds
    (later rules take precedence); NONE where none holds or the goal holds (``success``)."""
    failure = jnp.zeros(jnp.shape(rules[0][0]), jnp.int32)
    for cond, f in rules:
        failure = jnp.where(cond, int(f), failure)
    return jnp.where(success, int(Failure.NONE), failure)


def task_spec(env) -> tuple[str, int | None]:
    """(kind, target) of an env's task, what its teacher is built from: ("place" | "slide", target
    object index) for a pick-and-place, carried or slid along the table (LIBERO's ``Task.slide``);
    ("pull" | "twist", None) for an articulation goal, with the target of the pick-and-place after
    it for a chained one (LIBERO's scenes: ``env.expert_view``)."""
    view = getattr(env, "expert_view", None)  # LiberoEnv; the primitive scenes are pick-and-place
    task = view[1] if view is not None else None
    if task is not None and task.skill is not None:
        return task.skill.kind, (task.consts.target if task.chained else None)
    slide = task is not None and task.slide is not None
    return "slide" if slide else "place", env.scene.movable.index(env.scene.target)


def teacher_for(spec: tuple[str, int | None], cfg: TeacherConfig = TeacherConfig()) -> Teacher | SkillTeacher:
    """The teacher of a `task_spec`."""
    kind, target = spec
    if kind in ("place", "slide"):
        return Teacher(target, cfg, slide=kind == "slide")
    return SkillTeacher(kind, target, cfg)


class Teacher:
    """The stage machine for one task: `init(priv)` then `step(state, priv, success)` per env step.
    ``slide``: the target is slid along the table, not lifted (module docstring)."""

    def __init__(self, target: int, cfg: TeacherConfig = TeacherConfig(), slide: bool = False):
        self.target, self.cfg, self.slide = target, cfg, slide
        self.spec = ("slide" if slide else "place", target)
        self.step = jax.jit(self._step)

    @classmethod
    def for_env(cls, env, cfg: TeacherConfig = TeacherConfig()) -> Teacher | SkillTeacher:
        """The teacher of ``env``'s task: this one for a pick-and-place, a `SkillTeacher` for an
        articulation goal (`task_spec`)."""
        return teacher_for(task_spec(env), cfg)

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
        if self.slide:  # held and moved along the table since the reach began
            carried = both & (jnp.linalg.norm(tgt[:, :2] - s.target_ref[:, :2], axis=-1) > c.lift)
        else:  # lifted off its support
            carried = tgt[:, 2] > s.rest_z + c.lift
        to_goal = jnp.linalg.norm(tgt[:, :2] - p.goal_pos[:, :2], axis=-1)
        resting = jnp.linalg.norm(p.obj_vel[:, k], axis=-1) < c.rest_speed
        st = s.stage

        # Failure rules, on the stage before this step's transition.
        target_moved = ((st == Stage.APPROACH) | (st == Stage.ALIGN)) & (
            jnp.linalg.norm(tgt - s.target_ref, axis=-1) > c.moved_dist
        )
        empty = (st == Stage.GRASP) & (gap < c.empty_gap) & ~both
        lost = jnp.where((st == Stage.MOVE) & ~both, s.lost + 1, 0)
        dropped = (st == Stage.MOVE) & (lost >= c.lost_steps) & ~carried
        misplaced = (st == Stage.PLACE) & ~any_finger & (gap > c.closing_gap) & resting & (to_goal > c.place_xy)
        goal_moved = ((st == Stage.MOVE) | (st == Stage.PLACE)) & (
            jnp.linalg.norm(p.goal_pos - s.goal_ref, axis=-1) > c.moved_dist
        )
        timeout = s.timer >= jnp.asarray(c.timeouts)[jnp.clip(st, 0, 4)]
        timeout = timeout & (st <= Stage.PLACE)
        failure = _failure(
            success,
            (timeout, Failure.TIMEOUT),
            (goal_moved, Failure.GOAL_MOVED),
            (misplaced, Failure.MISPLACED),
            (dropped, Failure.DROPPED),
            (empty, Failure.EMPTY_GRASP),
            (target_moved, Failure.TARGET_MOVED),
        )

        # Stage transitions: forward by evidence, back to where the evidence says the robot is.
        nxt = st
        nxt = jnp.where(
            (st == Stage.APPROACH) & (d_xy < c.align_xy) & (eef[:, 2] - tgt[:, 2] < c.align_height), Stage.ALIGN, nxt
        )
        nxt = jnp.where((st <= Stage.ALIGN) & closing & (d < c.grasp_dist), Stage.GRASP, nxt)
        nxt = jnp.where((st <= Stage.GRASP) & both & carried, Stage.MOVE, nxt)
        nxt = jnp.where((st == Stage.MOVE) & carried & (to_goal < c.place_xy), Stage.PLACE, nxt)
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


# A chained task's sub-tasks (`TeacherOutput.subtask`, `SkillState.subtask`).
SUBTASK_SKILL, SUBTASK_PLACE = 0, 1


@struct.dataclass
class SkillState:
    """`SkillTeacher`'s state: the articulation's stage machine and a chained task's pick-and-place."""

    stage: jax.Array  # (N,) int32 Stage of the articulation (APPROACH..MOVE, SUCCESS)
    timer: jax.Array  # (N,) int32 steps in the stage
    handle_ref: jax.Array  # (N, 3) the handle's position the reach heads for [m]
    rest: jax.Array  # (N,) the joint's progress when the reach began (`Privileged.skill_progress`)
    lost: jax.Array  # (N,) int32 steps the held part has been out of the hand
    alarm: jax.Array  # (N,) bool: a failure of the articulation fired, its recovery stage not reached since
    alarm_stage: jax.Array  # (N,) int32 Stage the latest failure's recovery re-enters
    subtask: jax.Array  # (N,) int32 SUBTASK_SKILL, or SUBTASK_PLACE once a chained task's drawer is open
    place: TeacherState | None = None  # a chained task's pick-and-place (`Teacher`'s state)


class SkillTeacher:
    """The stage machine of an articulation goal (module docstring): ``kind`` "pull" (a drawer's
    slide) or "twist" (a knob's hinge); ``target``: None, or the object a chained task picks and
    places once the drawer is open (a `Teacher` of it runs then). `init(priv)`, then
    `step(state, priv, success)` per env step, as `Teacher`'s; ``priv`` with the articulation's
    fields (`Privileged.handle_pos`, `skill_progress`, `handle_touch`)."""

    def __init__(self, kind: str, target: int | None = None, cfg: TeacherConfig = TeacherConfig()):
        if kind not in ("pull", "twist"):
            raise ValueError(f"skill kind {kind!r}; expected 'pull' (a drawer) or 'twist' (a knob)")
        self.kind, self.target, self.cfg = kind, target, cfg
        self.spec = (kind, target)
        self.driven = cfg.drawer_moved if kind == "pull" else cfg.knob_turned  # m or rad, as the progress
        self.place = None if target is None else Teacher(target, cfg)
        self.step = jax.jit(self._step)

    def init(self, priv: Privileged) -> SkillState:
        if priv.skill_progress is None:
            raise ValueError(
                "privileged state without an articulation's fields (handle_pos, skill_progress, handle_touch); "
                "an articulation goal's env fills them (libero_env.skill_privileged)"
            )
        n = priv.eef_pos.shape[0]
        opened = priv.skill_progress > 0 if self.place is not None else jnp.zeros(n, bool)
        return SkillState(
            stage=jnp.zeros(n, jnp.int32),
            timer=jnp.zeros(n, jnp.int32),
            handle_ref=priv.handle_pos,
            rest=priv.skill_progress,
            lost=jnp.zeros(n, jnp.int32),
            alarm=jnp.zeros(n, bool),
            alarm_stage=jnp.full(n, int(Stage.UNKNOWN_FAILURE), jnp.int32),
            subtask=jnp.where(opened, SUBTASK_PLACE, SUBTASK_SKILL).astype(jnp.int32),
            place=None if self.place is None else self.place.init(priv),
        )

    def _skill_step(self, s: SkillState, p: Privileged, success: jax.Array):
        """The articulation's machine: (new state, failure (N,), recovery stage (N,))."""
        c = self.cfg
        handle, eef, progress = p.handle_pos, p.eef_pos, p.skill_progress
        gap = p.fingers[:, 0] - p.fingers[:, 1]
        both = p.handle_touch[:, 0] & p.handle_touch[:, 1]
        touched = p.handle_touch[:, 0] | p.handle_touch[:, 1]
        d = jnp.linalg.norm(eef - handle, axis=-1)
        closing = gap < c.closing_gap
        driven = progress - s.rest > self.driven
        st = s.stage

        # Failure rules, on the stage before this step's transition.
        target_moved = (st <= Stage.ALIGN) & (jnp.linalg.norm(handle - s.handle_ref, axis=-1) > c.moved_dist)
        # Neither finger, not "both": a knob's lever is thin, and the jaws closed to 1 mm on it with one
        # finger on it for 6 steps before the knob turned (LIBERO-Goal's stove, the expert).
        empty = (st == Stage.GRASP) & (gap < c.empty_gap) & ~touched
        lost = jnp.where((st == Stage.MOVE) & ~both, s.lost + 1, 0)
        dropped = (st == Stage.MOVE) & (lost >= c.lost_steps) & (progress <= 0)
        timeout = (s.timer >= jnp.asarray(c.timeouts)[jnp.clip(st, 0, Stage.MOVE)]) & (st <= Stage.MOVE)
        failure = _failure(
            success,
            (timeout, Failure.TIMEOUT),
            (dropped, Failure.DROPPED),
            (empty, Failure.EMPTY_GRASP),
            (target_moved, Failure.TARGET_MOVED),
        )

        nxt = st
        nxt = jnp.where((st == Stage.APPROACH) & (d < c.handle_dist), Stage.ALIGN, nxt)
        # Jaws already shut do not start a grasp: after an empty one, the next begins once they open.
        shut = gap < c.empty_gap
        nxt = jnp.where((st <= Stage.ALIGN) & closing & ~shut & (d < c.grasp_dist), Stage.GRASP, nxt)
        nxt = jnp.where((st <= Stage.GRASP) & both & driven, Stage.MOVE, nxt)
        back = ((st == Stage.MOVE) & dropped) | ((st == Stage.GRASP) & empty) | ((st <= Stage.ALIGN) & target_moved)
        nxt = jnp.where(back & ~both, Stage.APPROACH, nxt)
        nxt = jnp.where(success, Stage.SUCCESS, nxt)
        nxt = jnp.where(st == Stage.SUCCESS, Stage.SUCCESS, nxt)

        changed = nxt != st
        fired = failure != Failure.NONE
        new_reach = (changed & (nxt == Stage.APPROACH)) | target_moved | (fired & (nxt == Stage.APPROACH))
        rec = jnp.where(failure == Failure.TIMEOUT, jnp.clip(st, 0, Stage.MOVE), jnp.asarray(_RECOVERY)[failure])
        # The alarm holds until forward progress reaches the stage its recovery re-enters (a slipped
        # handle: until it is held and driven again). At a handle the hand has not left, the first
        # forward step (APPROACH -> ALIGN) comes at once, which `Teacher`'s rule would take for the fix.
        redone = changed & (nxt > st) & (nxt >= jnp.where(s.alarm, s.alarm_stage, 0))
        alarm = (s.alarm | fired) & ~(redone & ~fired) & ~success
        new = s.replace(
            stage=nxt.astype(jnp.int32),
            timer=jnp.where(changed | fired, 0, s.timer + 1).astype(jnp.int32),
            handle_ref=jnp.where(new_reach[:, None], handle, s.handle_ref),
            rest=jnp.where(new_reach & ~both, progress, s.rest),
            lost=jnp.where(dropped, 0, lost).astype(jnp.int32),
            alarm=alarm,
            alarm_stage=jnp.where(fired, rec, s.alarm_stage).astype(jnp.int32),
        )
        return new, failure.astype(jnp.int32), rec.astype(jnp.int32)

    def _step(self, s: SkillState, p: Privileged, success: jax.Array):
        new, failure, rec = self._skill_step(s, p, success)
        if self.place is None:
            out = TeacherOutput(
                stage=new.stage,
                failure=failure,
                recovery_stage=rec,
                risk=new.alarm.astype(jnp.float32),
                route_stage=new.alarm_stage,
            )
            return new, out
        # A chained task: the drawer open past LIBERO's threshold and let go of starts the
        # pick-and-place (a fresh stage machine); pushed back `moved_dist` past it before the goal
        # holds, the drawer is the target again (TARGET_MOVED: the articulation's stages from
        # APPROACH). The hand going for the bowl pushed the expert's drawer back 2.6 cm, past the
        # threshold: hence the margin.
        progress = p.skill_progress
        skill = s.subtask == SUBTASK_SKILL
        done = jnp.where(skill, s.stage, s.place.stage) == Stage.SUCCESS  # as final as a single task's
        let_go = ~(p.handle_touch[:, 0] | p.handle_touch[:, 1])
        opened = skill & (progress > 0) & let_go & ~done
        reclosed = ~skill & (progress < -self.cfg.moved_dist) & ~success & ~done
        placed, place_out = self.place._step(s.place, p, success)
        fresh_place, fresh_skill = self.place.init(p), self.init(p)
        place = select_worlds(opened, fresh_place, select_worlds(skill, s.place, placed))
        fresh_skill = fresh_skill.replace(
            alarm=jnp.ones_like(new.alarm), alarm_stage=jnp.full_like(new.alarm_stage, int(Stage.APPROACH))
        )
        new = select_worlds(reclosed, fresh_skill, new)
        subtask = jnp.where(opened, SUBTASK_PLACE, jnp.where(reclosed, SUBTASK_SKILL, s.subtask)).astype(jnp.int32)
        on_place = subtask == SUBTASK_PLACE
        stage = jnp.where(on_place, place.stage, new.stage)
        stage = jnp.where(success | done, Stage.SUCCESS, stage)
        failure = jnp.where(~skill, place_out.failure, jnp.where(opened, Failure.NONE, failure))
        rec = jnp.where(~skill, place_out.recovery_stage, rec)
        failure = jnp.where(reclosed, Failure.TARGET_MOVED, failure)
        rec = jnp.where(reclosed, int(Stage.APPROACH), rec)
        alarm = jnp.where(on_place, place.alarm, new.alarm)
        out = TeacherOutput(
            stage=stage.astype(jnp.int32),
            failure=failure.astype(jnp.int32),
            recovery_stage=rec.astype(jnp.int32),
            risk=alarm.astype(jnp.float32),
            route_stage=jnp.where(on_place, place.alarm_stage, new.alarm_stage).astype(jnp.int32),
            subtask=subtask,
        )
        return new.replace(subtask=subtask, place=place), out


# The mismatched control of Prompt Recovery (`RuleMonitor(mismatch=True)`, `eval.directives`): each
# routed stage's directive swapped for the one most unlike it that is still a valid directive of the
# same scene. A pick-side fix (reach the object again, line up with it, re-grasp it) gets the carry's
# last step (find the goal and place the object there); a carry-side fix (carry it to the goal, place
# it) gets the pick's (line the open gripper up with the object again). UNKNOWN_FAILURE's generic
# restart names no stage, so it has no opposite and stays.
MISMATCHED_STAGE = {
    Stage.APPROACH: Stage.PLACE,
    Stage.ALIGN: Stage.PLACE,
    Stage.GRASP: Stage.PLACE,
    Stage.MOVE: Stage.ALIGN,
    Stage.PLACE: Stage.ALIGN,
    Stage.UNKNOWN_FAILURE: Stage.UNKNOWN_FAILURE,
}
_MISMATCHED = np.arange(len(Stage), dtype=np.int32)  # Stage id -> the mismatched one (SUCCESS kept)
for _s, _m in MISMATCHED_STAGE.items():
    _MISMATCHED[_s] = int(_m)


class RuleMonitor(Monitor):
    """Rule + Prompt: the teacher drives the gate (p in {0, 1}, certain stages). A loop monitor:
    `on_step` every env step (the stage machine), `__call__` every `gate_cfg.interval` steps.

    `mismatch=True`: the same teacher and gate, so the same triggers at the same steps of the same
    course, but the routed stage (and so the directive and the trigger record's "stage") is
    `MISMATCHED_STAGE` of the right one; the record's failure stays the one that fired. The control
    arm of `eval.directives`: whether the directive's content, not the intervention, helps."""

    def __init__(
        self,
        env,
        cfg: TeacherConfig = TeacherConfig(),
        gate_cfg: gate.GateConfig = gate.GateConfig(),
        mismatch: bool = False,
    ):
        self.teacher, self.gate_cfg = Teacher.for_env(env, cfg), gate_cfg
        self.object, self.goal = prompts.context_names(env.scene)
        self.mismatch = mismatch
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
        if self.mismatch:
            route = _MISMATCHED[route]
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
    every batch of an env (its jitted teacher step is kept while the task is the same: `task_spec`);
    an articulation goal's env gets a `SkillTeacher`."""

    def __init__(self, cfg: TeacherConfig = TeacherConfig()):
        self.cfg = cfg
        self.teacher: Teacher | SkillTeacher | None = None
        self.state = None
        self.steps = np.zeros(0, np.int64)  # (N,) env steps of each world's episode so far
        self.onsets: list[list[int]] = []  # N lists of env steps

    def reset(self, env, state) -> None:
        spec = task_spec(env)
        if self.teacher is None or self.teacher.spec != spec:
            self.teacher = teacher_for(spec, self.cfg)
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
