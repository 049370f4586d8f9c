"""The rule teacher on LIBERO-Goal's articulation goals (corrector.teacher.SkillTeacher).

Hand-built privileged states (no physics, no assets) pin each rule; then the teacher runs over
episodes of the scripted expert recorded in the original LIBERO (``reference.Drive``: robosuite's
own physics and controller, the expert closed loop on the returned states), whose MuJoCo states
ship in ``tests/data/teacher_skills`` and are read back here into C MuJoCo data of the port's model
(the same model, field for field), so no MJX compile is needed: the drawer, the stove and the
drawer-then-bowl episodes walk the stages in order without an event, and so does the plate slid
to the stove's front (a `Teacher` of a slide: never lifted); the expert's actions edited (the
gripper opened mid-pull or mid-slide, the jaws closed short of the bar) and the states edited (the
drawer slid open during the reach, pushed shut before the bowl is in) fire the events they should.

``python tests/test_teacher_skills.py [NAME ...]`` records the episodes again (the reference venv:
``python -m envs_mjx.reference --create``).
"""

from __future__ import annotations

import functools
import pathlib
import sys
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from corrector.gate import GateConfig
from corrector.stages import Stage
from corrector.teacher import (
    SUBTASK_PLACE,
    SUBTASK_SKILL,
    Failure,
    OnsetObserver,
    SkillTeacher,
    Teacher,
    TeacherConfig,
    task_spec,
    teacher_for,
)
from envs_mjx import expert, libero_env, libero_expert, reference, suites
from envs_mjx.env import Privileged

# --------------------------------------------------------------------------
# Hand-built states: a drawer whose handle sits at the origin and slides out along +y
# --------------------------------------------------------------------------

HANDLE = np.zeros(3)
OPEN, HOLDING, SHUT = 0.08, 0.016, 0.001  # finger gaps [m]: open, on a drawer's bar, closed on nothing
CLOSED_DRAWER = -0.14  # skill_progress of a closed drawer (LIBERO's wooden cabinet opens past -0.14 m)


def priv(eef, gap=OPEN, out=0.0, fingers_on=(False, False), bowl=(0.3, 0.0, 0.03), goal=(0.0, 0.1, 0.0)):
    """One world: the hand at ``eef``, the drawer pulled ``out`` m (the handle moves with it), a bowl."""
    f = lambda x: jnp.asarray(np.asarray(x, np.float32))[None]  # noqa: E731
    touching = np.zeros((1, 3, 3), bool)
    return Privileged(
        obj_pos=f([bowl]),
        obj_quat=f([[1.0, 0, 0, 0]]),
        obj_vel=jnp.zeros((1, 1, 3)),
        fixture_pos=jnp.zeros((1, 0, 3)),
        fixture_yaw=jnp.zeros((1, 0)),
        goal_pos=f(goal),
        eef_pos=f(eef),
        eef_mat=f(np.eye(3)),
        eef_vel=jnp.zeros((1, 3)),
        fingers=f([gap / 2, -gap / 2]),
        touching=jnp.asarray(touching),
        handle_pos=f(HANDLE + [0.0, out, 0.0]),
        skill_progress=f(CLOSED_DRAWER + out),
        handle_touch=jnp.asarray([list(fingers_on)]),
    )


def run(teacher, seq, success=None):
    """[(stage, failure, risk, route stage, subtask)] after each state of ``seq`` but the first."""
    s = teacher.init(seq[0])
    outs = []
    for i, p in enumerate(seq[1:], 1):
        s, o = teacher.step(s, p, jnp.array([success is not None and i >= success]))
        sub = None if o.subtask is None else int(o.subtask[0])
        outs.append((Stage(int(o.stage[0])), Failure(int(o.failure[0])), float(o.risk[0]), int(o.route_stage[0]), sub))
    return outs


BOTH = (True, True)
FAR = priv([0.0, 0.4, 0.2])
AT_BAR = priv([0.0, 0.03, 0.015])  # 3 cm in front of the bar: ALIGN
CLOSING = priv([0.0, 0.0, 0.015], gap=0.05)  # the jaws closing on it: GRASP
HELD = priv([0.0, 0.0, 0.015], gap=HOLDING, fingers_on=BOTH)
PULLING = [priv([0.0, y, 0.015], gap=HOLDING, out=y, fingers_on=BOTH) for y in (0.02, 0.08, 0.145)]


def test_a_pull_walks_the_stages_without_an_event():
    out = run(SkillTeacher("pull"), [FAR, FAR, AT_BAR, CLOSING, HELD, *PULLING], success=7)
    stages = [o[0] for o in out]
    assert stages == [Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.GRASP] + [Stage.MOVE] * 2 + [Stage.SUCCESS]
    assert all(o[1] == Failure.NONE and o[2] == 0.0 for o in out) and out[0][4] is None


def test_jaws_shut_with_neither_finger_on_the_part_is_an_empty_grasp_once():
    """One finger on a knob's thin lever with the jaws at 1 mm is a grasp going on, not an event;
    neither finger is. Shut jaws do not start a grasp again until they open (no event per step)."""
    one_finger = priv([0.0, 0.0, 0.015], gap=SHUT, fingers_on=(False, True))
    assert [o[1] for o in run(SkillTeacher("twist"), [FAR, AT_BAR, CLOSING, one_finger, one_finger])] == [
        Failure.NONE
    ] * 4
    empty = priv([0.0, 0.03, 0.015], gap=SHUT)
    out = run(SkillTeacher("pull"), [FAR, AT_BAR, CLOSING, empty, empty, empty, AT_BAR, CLOSING])
    assert [o[1] for o in out] == [Failure.NONE, Failure.NONE, Failure.EMPTY_GRASP] + [Failure.NONE] * 4
    assert out[2][0] == Stage.APPROACH and out[2][3] == Stage.GRASP and out[2][2] == 1.0
    assert [o[0] for o in out[3:]] == [Stage.ALIGN, Stage.ALIGN, Stage.ALIGN, Stage.GRASP]  # opened, closing again
    assert [o[2] for o in out[3:]] == [1.0, 1.0, 1.0, 0.0]  # held until the grasp starts again


def test_the_handle_slipping_out_short_of_the_threshold_is_dropped():
    slipped = priv([0.0, 0.12, 0.015], gap=OPEN, out=0.08)
    out = run(SkillTeacher("pull"), [FAR, AT_BAR, CLOSING, HELD, *PULLING[:2], slipped, slipped, slipped])
    assert [o[1] for o in out[-3:]] == [Failure.NONE, Failure.NONE, Failure.DROPPED]
    assert out[-1][0] == Stage.APPROACH and out[-1][3] == Stage.MOVE
    # Let go past the threshold (not yet the goal's success): no drop.
    past = priv([0.0, 0.2, 0.015], gap=OPEN, out=0.15)
    out = run(SkillTeacher("pull"), [FAR, AT_BAR, CLOSING, HELD, *PULLING, past, past, past])
    assert all(o[1] == Failure.NONE for o in out)


def test_the_handle_moving_before_the_grasp_is_target_moved():
    knocked = priv([0.0, 0.25, 0.1], out=0.05)
    out = run(SkillTeacher("pull"), [FAR, FAR, knocked, knocked])
    assert [o[1] for o in out] == [Failure.NONE, Failure.TARGET_MOVED, Failure.NONE]
    assert out[1][3] == Stage.APPROACH and out[2][2] == 1.0


def test_chained_task_opens_the_drawer_then_picks_and_places():
    """The pick-and-place's stages start once the drawer is open and let go of; the drawer pushed
    shut again before the goal holds is the target moved, and the articulation starts over."""
    opened = priv([0.0, 0.25, 0.1], out=0.15)  # let go, the drawer 1 cm past LIBERO's threshold
    over_bowl = priv([0.3, 0.0, 0.12], out=0.15)
    teacher = SkillTeacher("pull", target=0)
    out = run(teacher, [FAR, AT_BAR, CLOSING, HELD, *PULLING, opened, over_bowl])
    assert [(o[0], o[4]) for o in out] == [
        (Stage.ALIGN, SUBTASK_SKILL),
        (Stage.GRASP, SUBTASK_SKILL),
        (Stage.GRASP, SUBTASK_SKILL),
        (Stage.MOVE, SUBTASK_SKILL),
        (Stage.MOVE, SUBTASK_SKILL),
        (Stage.MOVE, SUBTASK_SKILL),  # past the threshold, still held
        (Stage.APPROACH, SUBTASK_PLACE),
        (Stage.ALIGN, SUBTASK_PLACE),  # the bowl's stage machine
    ]
    assert all(o[1] == Failure.NONE for o in out)
    nudged = priv([0.3, 0.0, 0.12], out=0.12)  # back 3 cm: 1 cm short of the threshold, within the margin
    shut = priv([0.3, 0.0, 0.12], out=0.0)
    out = run(teacher, [FAR, AT_BAR, CLOSING, HELD, *PULLING, opened, over_bowl, nudged, shut, shut])
    assert [o[1] for o in out[-3:]] == [Failure.NONE, Failure.TARGET_MOVED, Failure.NONE]
    assert out[-2][:5] == (Stage.APPROACH, Failure.TARGET_MOVED, 1.0, Stage.APPROACH, SUBTASK_SKILL)
    assert out[-1][4] == SUBTASK_SKILL and out[-1][2] == 1.0


def test_a_skill_teacher_needs_the_articulation_fields():
    with pytest.raises(ValueError, match="skill_privileged"):
        SkillTeacher("pull").init(FAR.replace(handle_pos=None, skill_progress=None, handle_touch=None))
    with pytest.raises(ValueError, match="'pull'"):
        SkillTeacher("push")


def test_the_env_task_picks_the_teacher_and_the_onset_observer_follows():
    """`task_spec` reads LIBERO's expert view (a skill: pull / twist, chained or not; a slide) or the
    scene's target; the onset observer rebuilds its teacher only when the task changes."""
    skill = types.SimpleNamespace(kind="pull")
    chained = types.SimpleNamespace(skill=skill, slide=None, chained=True, consts=types.SimpleNamespace(target=2))
    alone = types.SimpleNamespace(skill=skill, slide=None, chained=False, consts=types.SimpleNamespace(target=0))
    place = types.SimpleNamespace(skill=None, slide=None, chained=False, consts=types.SimpleNamespace(target=1))
    slid = types.SimpleNamespace(skill=None, slide=object(), chained=False, consts=types.SimpleNamespace(target=1))
    scene = types.SimpleNamespace(movable=["bowl", "plate"], target="plate")
    env = lambda task: types.SimpleNamespace(  # noqa: E731
        expert_view=(None, task), scene=scene, nworld=1, privileged=lambda state: state
    )
    assert task_spec(env(chained)) == ("pull", 2) and task_spec(env(alone)) == ("pull", None)
    assert task_spec(env(place)) == ("place", 1) and task_spec(types.SimpleNamespace(scene=scene)) == ("place", 1)
    assert task_spec(env(slid)) == ("slide", 1)
    assert type(Teacher.for_env(env(alone))) is SkillTeacher and type(Teacher.for_env(env(place))) is Teacher
    assert Teacher.for_env(env(slid)).spec == ("slide", 1) and not Teacher.for_env(env(place)).slide
    drawer = env(alone)
    obs = OnsetObserver()
    obs.reset(drawer, FAR)
    first = obs.teacher
    knocked = priv([0.0, 0.25, 0.1], out=0.05)
    for p in (FAR, knocked):
        obs.on_step(drawer, p, None, jnp.zeros(1, bool), np.ones(1, bool))
    assert obs.record(0) == {"onsets": [2]}  # TARGET_MOVED at the episode's step 2
    obs.reset(drawer, FAR)
    assert obs.teacher is first
    bowl = types.SimpleNamespace(movable=["bowl"], target="bowl")  # the hand-built states' one object
    for task, kind in ((place, "place"), (slid, "slide")):  # the same target, carried or slid
        obs.reset(types.SimpleNamespace(expert_view=(None, task), scene=bowl, nworld=1, privileged=lambda s: s), FAR)
        assert obs.teacher.spec == (kind, 0)


# --------------------------------------------------------------------------
# The recordings: the expert in the original LIBERO (reference.Drive), states as they came back
# --------------------------------------------------------------------------

DATA = pathlib.Path(__file__).parent / "data" / "teacher_skills"
SUITE = "libero_goal"
DRAWER, DRAWER_THEN_BOWL, SLIDE, STOVE = 0, 3, 5, 7  # LIBERO-Goal: open the middle drawer; open the
# top drawer and put the bowl inside; push the plate to the front of the stove; turn on the stove
#: name -> (task, edit of the expert's actions, steps recorded: None = up to the first success).
#: An edit's steps are the clean episode's (the same actions up to there give the same states).
EPISODES = {
    "drawer": (DRAWER, None, None),
    "stove": (STOVE, None, None),
    "drawer_then_bowl": (DRAWER_THEN_BOWL, None, None),
    "slide": (SLIDE, None, None),
    # the gripper opened for 15 steps mid-pull (the drawer ~5 cm out)
    "drawer_let_go": (DRAWER, ("open", 70, 84), None),
    # the gripper opened for 15 steps mid-slide (the plate ~6 cm along)
    "slide_let_go": (SLIDE, ("open", 60, 74), None),
    # the gripper opened and the hand lifted (5 mm a step, not turning) for 15 steps as the knob
    # began to turn (opened alone, the turning hand went on pushing the lever round)
    "stove_let_go": (STOVE, ("lift", 66, 80), None),
    # moving in on the bar, the hand stops 4 cm in front of it and closes there for 20 steps
    "drawer_closed_short": (DRAWER, ("short", 0.04, 20), 70),
}


def _edit(spec, tk):
    """The action edit of an `EPISODES` entry: (step, expert phase, action (7,), data) -> action."""
    if spec is None:
        return lambda step, phase, a, d: a
    if spec[0] in ("open", "lift"):
        first, last = spec[1:]
        edited = np.full(7, np.nan)  # NaN: the expert's
        edited[6] = -1.0
        if spec[0] == "lift":
            edited[2:6] = (0.1, 0.0, 0.0, 0.0)
        return lambda step, phase, a, d: np.where(np.isnan(edited), a, edited) if first <= step <= last else a
    before, hold = spec[1:]
    pull, began = np.asarray(tk.skill.direction), []

    def short(step, phase, a, d):
        ahead = (d.site_xpos[d.model.site(libero_expert.GRIP_SITE).id] - d.geom_xpos[tk.skill.geom]) @ pull
        if not began and phase == libero_expert.SkillPhase.DESCEND and ahead < before:
            began.append(step)
        if began and step < began[0] + hold:
            return np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
        return a

    return short


def record(name: str) -> dict:
    """One `EPISODES` entry in the original LIBERO (the reference venv), episode 0 (its first
    reset: episode 0's fixture poses, as ``libero_expert.setup`` places them): {"states": (T + 1,
    1 + nq + nv) float64 after openpi's wait steps and after each step, "success": (T + 1,) bool
    (LIBERO's check), "phases": (T,) the expert's phase before each step, "actions": (T, 7)}."""
    task, spec, steps = EPISODES[name]
    scene, t, tk = libero_expert.setup(SUITE, task)
    m = scene.model
    act, edit = libero_expert.make_policy(t, tk), _edit(spec, tk)
    d = mujoco.MjData(m)
    with reference.Drive(SUITE, task) as ref:
        ok, state = ref.reset(0)
        for _ in range(libero_env.LiberoConfig.wait_steps):
            ok, state = ref.step(libero_env.WAIT_ACTION)
        out = {"states": [state], "success": [ok], "phases": [], "actions": []}
        es = expert.init_state(1)
        for step in range(steps or suites.openpi_step_cap(SUITE)):
            d.time, d.qpos[:], d.qvel[:] = state[0], state[1 : 1 + m.nq], state[1 + m.nq :]
            mujoco.mj_forward(m, d)
            out["phases"].append(int(es.phase[0]))
            a, es = act(libero_expert._batched(d), libero_expert.mujoco_contacts(d), es)
            a = edit(step, out["phases"][-1], np.asarray(a[0], np.float64), d)
            ok, state = ref.step(a)
            for key, value in (("states", state), ("success", ok), ("actions", a)):
                out[key].append(value)
            if ok and steps is None:
                break
    return {k: np.asarray(v) for k, v in out.items()}


@functools.cache
def _task(task: int):
    """(scene, tables, task, jitted (batched data, contacts) -> Privileged, with the skill's fields
    for an articulation goal), as LiberoEnv.privileged reads it."""
    scene, t, tk = libero_expert.setup(SUITE, task)
    st = None if tk.skill is None else libero_env.skill_tables(scene, t, tk)

    @jax.jit
    def of(d, contacts):
        p = libero_expert.privileged(t, d, contacts)
        if tk.skill is None or tk.chained:  # a pure articulation has no goal position
            p = libero_expert.goal_position(tk, d, p, t)
        return p if st is None else libero_env.skill_privileged(st, d, contacts, p)

    return scene, t, tk, of


def _privileged(task: int, states: np.ndarray) -> list[Privileged]:
    """Privileged of each flattened state (T, 1 + nq + nv), from C MuJoCo data of the port's model."""
    scene, _, _, of = _task(task)
    m = scene.model
    d = mujoco.MjData(m)
    out = []
    for s in states:
        d.qpos[:], d.qvel[:] = s[1 : 1 + m.nq], s[1 + m.nq :]
        mujoco.mj_forward(m, d)
        out.append(of(libero_expert._batched(d), libero_expert.mujoco_contacts(d)))
    return out


@functools.cache
def _recorded(name: str) -> dict:
    path = DATA / f"{name}.npz"
    with np.load(path) as f:
        r = dict(f)
    task = EPISODES[name][0]
    nq, nv = _task(task)[0].model.nq, _task(task)[0].model.nv
    if r["states"].shape[1] != 1 + nq + nv:
        raise AssertionError(f"{path}: states of width {r['states'].shape[1]}, the model has 1 + {nq} + {nv}")
    return r


@functools.cache
def _teacher(task: int, slide: bool | None = None) -> Teacher | SkillTeacher:
    """The task's teacher, as `task_spec` picks it; ``slide`` False: a slid target's task as a
    pick-and-place that lifts it (the teacher before slides)."""
    scene, _, tk, _ = _task(task)
    env = types.SimpleNamespace(expert_view=(None, tk), scene=scene)
    kind, target = task_spec(env)
    if slide is not None:
        kind = "slide" if slide else "place"
    return teacher_for((kind, target))


def timeline(task: int, states: np.ndarray, success: np.ndarray, slide: bool | None = None) -> dict:
    """The teacher over an episode (``slide``: `_teacher`'s): init on states[0], a step on each later
    one -> {stage, failure, risk, route, subtask}: (T,) int arrays, entry i after states[i + 1]."""
    teacher, ps = _teacher(task, slide), _privileged(task, states)
    s = teacher.init(ps[0])
    rows = []
    for p, ok in zip(ps[1:], success[1:]):
        s, o = teacher.step(s, p, jnp.array([bool(ok)]))
        sub = -1 if o.subtask is None else int(o.subtask[0])
        rows.append((int(o.stage[0]), int(o.failure[0]), float(o.risk[0]), int(o.route_stage[0]), sub))
    return dict(zip(("stage", "failure", "risk", "route", "subtask"), map(np.array, zip(*rows))))


def _runs(stages) -> list[int]:
    """The stages an episode went through, each run of equal stages once."""
    return [int(s) for i, s in enumerate(stages) if i == 0 or s != stages[i - 1]]


def _events(out) -> list[tuple[int, Failure]]:
    """[(env step, failure)] of the events fired: step k is the k-th action's (1-based)."""
    return [(int(i) + 1, Failure(int(out["failure"][i]))) for i in np.flatnonzero(out["failure"])]


needs_data = pytest.mark.needs_assets  # the recordings ship; the model is built from LIBERO's assets


@needs_data
@pytest.mark.parametrize("name", ["drawer", "stove"])
def test_a_clean_articulation_walks_the_stages_in_order(name):
    """The expert opens the middle drawer (86 steps) and turns on the stove (74): APPROACH, ALIGN,
    GRASP, MOVE, then SUCCESS exactly when LIBERO's goal first holds, no event, no alarm."""
    r = _recorded(name)
    out = timeline(EPISODES[name][0], r["states"], r["success"])
    assert _runs(out["stage"]) == [Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.MOVE, Stage.SUCCESS]
    assert np.flatnonzero(out["stage"] == Stage.SUCCESS)[0] + 1 == np.flatnonzero(r["success"])[0]
    assert not out["failure"].any() and not out["risk"].any()
    # GRASP starts as the expert closes at the handle (or comes down on the stove's lever, which
    # pushes a finger in), MOVE while it works the joint; out[i] follows the expert's i-th action.
    phase = lambda stage: libero_expert.SkillPhase(r["phases"][np.flatnonzero(out["stage"] == stage)[0]])  # noqa: E731
    assert phase(Stage.GRASP) in (libero_expert.SkillPhase.DESCEND, libero_expert.SkillPhase.CLOSE)
    assert phase(Stage.MOVE) == libero_expert.SkillPhase.WORK


@needs_data
def test_the_chained_task_opens_the_drawer_then_picks_and_places_the_bowl():
    """Open the top drawer and put the bowl inside (224 steps): the drawer's stages, then, once it
    is open and let go of, the bowl's from APPROACH (its rim grasp skips ALIGN: the pick-and-place
    teacher's ALIGN is 3 cm of the bowl's centre, the pinch 5 cm off it), then SUCCESS; no event,
    though the hand going for the bowl pushed the drawer back past LIBERO's threshold."""
    r = _recorded("drawer_then_bowl")
    out = timeline(DRAWER_THEN_BOWL, r["states"], r["success"])
    switch = np.flatnonzero(out["subtask"] == SUBTASK_PLACE)[0]
    assert (out["subtask"][switch:] == SUBTASK_PLACE).all()  # one switch
    assert _runs(out["stage"][:switch]) == [Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.MOVE]
    assert _runs(out["stage"][switch:]) == [Stage.APPROACH, Stage.GRASP, Stage.MOVE, Stage.PLACE, Stage.SUCCESS]
    assert np.flatnonzero(out["stage"] == Stage.SUCCESS)[0] + 1 == np.flatnonzero(r["success"])[0]
    assert not out["failure"].any() and not out["risk"].any()
    progress = np.array([float(p.skill_progress[0]) for p in _privileged(DRAWER_THEN_BOWL, r["states"])])
    moved = np.flatnonzero(out["stage"] == Stage.MOVE)[0] + 1  # env steps: states' indices
    opened = np.flatnonzero(progress > 0)[0]
    assert moved < opened <= switch + 1  # open past LIBERO's threshold during the pull, then the switch
    assert progress[-1] < 0  # pushed back behind it by the end, which is no event
    assert r["phases"][switch] < libero_expert.CHAIN_PHASE  # the expert still on the drawer (its release)


def _slid(name: str) -> tuple[np.ndarray, dict]:
    """The plate's centre (T + 1, 3) [m] over a `SLIDE` recording, and the slide teacher's timeline."""
    r = _recorded(name)
    k = _teacher(SLIDE).target
    centre = np.array([np.asarray(p.obj_pos[0, k]) for p in _privileged(SLIDE, r["states"])])
    return centre, timeline(SLIDE, r["states"], r["success"])


@needs_data
def test_the_plate_slid_to_the_stove_walks_the_stages_without_a_lift():
    """Push the plate to the front of the stove (147 steps): the expert pinches its rim and drags
    it 25 cm along the table, its centre at most 1.4 cm above where it rested. The slide teacher
    walks APPROACH, GRASP (at the close; the pinch 5 cm off the plate's centre skips ALIGN, as the
    bowl's rim grasp does), MOVE once it is held and 2 cm along, PLACE within 5 cm of the region,
    then SUCCESS when LIBERO's goal first holds: no event, no alarm. The lift rule never sees it
    lifted: it sits in GRASP and times out, the alarm up on a correct slide."""
    r = _recorded("slide")
    centre, out = _slid("slide")
    assert _teacher(SLIDE).spec == ("slide", _task(SLIDE)[2].consts.target)
    assert _runs(out["stage"]) == [Stage.APPROACH, Stage.GRASP, Stage.MOVE, Stage.PLACE, Stage.SUCCESS]
    assert np.flatnonzero(out["stage"] == Stage.SUCCESS)[0] + 1 == np.flatnonzero(r["success"])[0]
    assert not out["failure"].any() and not out["risk"].any()
    cfg = TeacherConfig()
    assert 0.01 < (centre[:, 2] - centre[0, 2]).max() < cfg.lift  # risen a little, never lifted
    slid = np.linalg.norm(centre[:, :2] - centre[0, :2], axis=-1)
    moved = np.flatnonzero(out["stage"] == Stage.MOVE)[0] + 1  # env steps: states' indices
    assert slid[moved] > cfg.lift >= slid[moved - 1] and slid[-1] > 0.2
    phase = lambda stage: expert.Phase(r["phases"][np.flatnonzero(out["stage"] == stage)[0]])  # noqa: E731
    assert phase(Stage.GRASP) == expert.Phase.CLOSE and phase(Stage.MOVE) == expert.Phase.MOVE
    lifting = timeline(SLIDE, r["states"], r["success"], slide=False)
    grasp = np.flatnonzero(lifting["stage"] == Stage.GRASP)[0] + 1
    assert _runs(lifting["stage"]) == [Stage.APPROACH, Stage.GRASP, Stage.SUCCESS]
    events = _events(lifting)
    assert events[0] == (grasp + cfg.timeouts[Stage.GRASP] + 1, Failure.TIMEOUT)
    assert {f for _, f in events} == {Failure.TIMEOUT} and lifting["risk"].any()


@needs_data
def test_the_plate_slipping_out_of_the_fingers_mid_slide_is_a_drop():
    """The gripper opened for 15 steps from the slide's 10th step (the plate 6 cm along): DROPPED
    `lost_steps` after the first finger left the rim, the plate lying where it slipped, the recovery's
    stage MOVE; the alarm holds until the expert pinches the rim again, then the slide goes on to
    SUCCESS without another event. The lift rule, which never saw a carry, sees no drop."""
    r = _recorded("slide_let_go")
    centre, out = _slid("slide_let_go")
    clean = _slid("slide")[1]
    first = EPISODES["slide_let_go"][1][1]
    events = _events(out)
    assert events == [(events[0][0], Failure.DROPPED)] and first + 1 < events[0][0] <= first + 8
    drop = events[0][0]
    assert (out["stage"][: first + 1] == clean["stage"][: first + 1]).all()  # the same episode up to the edit
    assert out["stage"][drop - 2] == Stage.MOVE and out["route"][drop - 1] == Stage.MOVE
    assert abs(centre[drop, 2] - centre[0, 2]) < 0.005  # on the table: no lift to lose
    again = drop + np.flatnonzero(out["stage"][drop:] == Stage.GRASP)[0]  # the next pinch (an index of out)
    assert (out["risk"][drop - 1 : again] == 1.0).all() and not out["risk"][again:].any()
    assert _runs(out["stage"][drop - 1 :]) == [Stage.APPROACH, Stage.GRASP, Stage.MOVE, Stage.SUCCESS]
    assert r["success"][-1]
    lifting = timeline(SLIDE, r["states"], r["success"], slide=False)
    assert {f for _, f in _events(lifting)} == {Failure.TIMEOUT}


@needs_data
def test_the_gripper_opened_mid_pull_is_a_drop():
    """The gripper opened for 15 steps from the pull's 11th step: DROPPED within the jaws' swing,
    the recovery's stage MOVE; the expert then closes its jaws on nothing (EMPTY_GRASP), takes the
    bar again and opens the drawer: SUCCESS."""
    r = _recorded("drawer_let_go")
    out = timeline(DRAWER, r["states"], r["success"])
    clean = timeline(DRAWER, _recorded("drawer")["states"], _recorded("drawer")["success"])
    first, last = EPISODES["drawer_let_go"][1][1:]
    events = _events(out)
    assert events[0][1] == Failure.DROPPED and first + 1 < events[0][0] <= first + 8
    assert out["stage"][events[0][0] - 2] == Stage.MOVE and out["route"][events[0][0] - 1] == Stage.MOVE
    assert (out["stage"][: first + 1] == clean["stage"][: first + 1]).all()  # the same episode up to the edit
    assert [f for _, f in events] == [Failure.DROPPED, Failure.EMPTY_GRASP]
    assert out["stage"][-1] == Stage.SUCCESS and r["success"][-1]
    # The alarm holds from the drop on, through the empty grasp, until the latest event's recovery
    # stage comes again: the next grasp of the bar (then the pull, MOVE, and SUCCESS).
    empty = events[1][0]
    again = empty + np.flatnonzero(out["stage"][empty:] == Stage.GRASP)[0]
    assert (out["risk"][events[0][0] - 1 : again] == 1.0).all() and not out["risk"][again:].any()
    assert _runs(out["stage"][again:]) == [Stage.GRASP, Stage.MOVE, Stage.SUCCESS]


@needs_data
def test_the_hand_leaving_the_turning_knob_is_a_drop():
    r = _recorded("stove_let_go")
    out = timeline(STOVE, r["states"], r["success"])
    first = EPISODES["stove_let_go"][1][1]
    events = _events(out)
    assert events == [(events[0][0], Failure.DROPPED)] and first < events[0][0] <= first + 6
    assert out["stage"][events[0][0] - 2] == Stage.MOVE


@needs_data
def test_jaws_closed_short_of_the_bar_are_an_empty_grasp_once():
    r = _recorded("drawer_closed_short")
    out = timeline(DRAWER, r["states"], r["success"])
    events = _events(out)
    assert [f for _, f in events] == [Failure.EMPTY_GRASP]  # once for the 20 steps shut
    step = events[0][0]
    assert out["stage"][step - 2] == Stage.GRASP and out["route"][step - 1] == Stage.GRASP
    # The alarm holds until the next grasp starts (the jaws opened and closing at the bar): long
    # enough for the gate's k consecutive samples.
    regrasp = step - 1 + np.flatnonzero(out["stage"][step - 1 :] == Stage.GRASP)[0]
    assert (out["risk"][step - 1 : regrasp] == 1.0).all() and out["risk"][regrasp] == 0.0
    assert regrasp - (step - 1) >= GateConfig().k * GateConfig().interval
    gaps = np.array(
        [float(p.fingers[0, 0] - p.fingers[0, 1]) for p in _privileged(DRAWER, r["states"][step : step + 1])]
    )
    assert gaps[0] < TeacherConfig().empty_gap


@needs_data
def test_the_drawer_slid_open_during_the_reach_is_target_moved():
    """The clean drawer episode's states with the drawer slid 5 cm open from step 15 of the reach
    (qpos edited; physics re-read): TARGET_MOVED at step 15, once, the alarm held."""
    r = _recorded("drawer")
    scene, _, tk, _ = _task(DRAWER)
    states = r["states"][:26].copy()
    states[15:, 1 + tk.skill.qpos] = 0.05 * tk.skill.sign
    out = timeline(DRAWER, states, r["success"][:26])
    assert _events(out) == [(15, Failure.TARGET_MOVED)]
    assert out["route"][14] == Stage.APPROACH and (out["risk"][14:] == 1.0).all()
    assert (out["stage"][14:] <= Stage.ALIGN).all()


@needs_data
def test_the_drawer_pushed_shut_before_the_bowl_is_in_starts_the_drawer_over():
    r = _recorded("drawer_then_bowl")
    _, _, tk, _ = _task(DRAWER_THEN_BOWL)
    states = r["states"].copy()
    states[130:, 1 + tk.skill.qpos] = 0.0  # shut while the hand goes for the bowl
    out = timeline(DRAWER_THEN_BOWL, states[:141], r["success"][:141])
    assert out["subtask"][128] == SUBTASK_PLACE  # the bowl's stages before
    assert _events(out) == [(130, Failure.TARGET_MOVED)]
    assert out["route"][129] == Stage.APPROACH and (out["subtask"][129:] == SUBTASK_SKILL).all()
    assert out["stage"][129] == Stage.APPROACH and (out["risk"][129:] == 1.0).all()


@needs_data
def test_skill_privileged_reads_the_handle_joint_and_finger_contacts():
    """On the recorded pull: the handle's centre, the joint past LIBERO's -0.14 m, and which fingers
    touch the drawer agree with MuJoCo's own data and contact list, at every step."""
    r = _recorded("drawer")
    scene, t, tk, _ = _task(DRAWER)
    m = scene.model
    drawer = m.geom_bodyid[tk.skill.geom]
    fingers = [m.body(b).id for b in libero_expert.FINGER_BODIES]
    d = mujoco.MjData(m)
    seen = set()
    for s, p in zip(r["states"], _privileged(DRAWER, r["states"])):
        d.qpos[:], d.qvel[:] = s[1 : 1 + m.nq], s[1 + m.nq :]
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(np.asarray(p.handle_pos[0]), d.geom_xpos[tk.skill.geom], atol=1e-6)
        assert float(p.skill_progress[0]) == pytest.approx(-(d.qpos[tk.skill.qpos] + 0.14), abs=1e-6)
        touch = [False, False]
        for c in d.contact[: d.ncon]:
            bodies = [m.geom_bodyid[g] for g in c.geom]
            parents = [{b, m.body_parentid[b]} for b in bodies]  # a finger's pad is its child body
            for i, f in enumerate(fingers):
                touch[i] |= (drawer in bodies) and any(f in q for q in parents)
        assert np.asarray(p.handle_touch[0]).tolist() == touch
        seen.add(tuple(touch))
    assert {(False, False), (True, True), (False, True)} <= seen  # the rule had all three to read


@needs_data
def test_rule_monitor_on_the_drawer_triggers_after_the_drop():
    """Rule + Prompt on the recorded pull with the gripper opened: the monitor builds the drawer's
    teacher from the env's task, and its gate (4 samples in a row, every 2 steps) triggers after the
    drop, routed to MOVE, the record naming the failure and the drawer."""
    from corrector import prompts

    assert prompts.context_names(_task(DRAWER)[0]) == ("wooden cabinet middle region",) * 2
    mon, triggers = _rule_monitor("drawer_let_go")
    assert type(mon.teacher) is SkillTeacher and mon.teacher.spec == ("pull", None)
    r = _recorded("drawer_let_go")
    drop = _events(timeline(DRAWER, r["states"], r["success"]))[0][0]
    step, route, record = triggers[0]
    assert drop < step <= drop + 2 * GateConfig().k and route == Stage.MOVE
    assert record.failure == "dropped" and record.object == "wooden cabinet middle region"


@needs_data
def test_rule_monitor_on_the_slide_triggers_after_the_drop_only():
    """Rule + Prompt on the recorded slides: the monitor builds the slide's teacher from the env's
    task; on the clean slide it never triggers, with the plate slipping out it triggers after the
    drop, while the alarm holds, routed to MOVE, the record naming the failure and the plate."""
    mon, triggers = _rule_monitor("slide")
    assert type(mon.teacher) is Teacher and mon.teacher.spec == ("slide", _task(SLIDE)[2].consts.target)
    assert triggers == []
    _, triggers = _rule_monitor("slide_let_go")
    r = _recorded("slide_let_go")
    out = timeline(SLIDE, r["states"], r["success"])
    drop = _events(out)[0][0]
    again = drop + np.flatnonzero(out["stage"][drop:] == Stage.GRASP)[0] + 1  # env step of the next pinch
    step, route, record = triggers[0]
    assert drop < step <= drop + 2 * GateConfig().k and route == Stage.MOVE
    assert record.failure == "dropped" and record.object == "plate"
    assert all(drop < s < again for s, _, _ in triggers)  # only while the alarm holds


def _rule_monitor(name: str):
    """(the RuleMonitor of a recording's task, [(env step, routed stage, recovery record)] of its
    triggers over the recording), the gate sampled every `GateConfig.interval` steps as the loop does."""
    from corrector.teacher import RuleMonitor

    task = EPISODES[name][0]
    scene, t, tk, _ = _task(task)
    env = types.SimpleNamespace(expert_view=(t, tk), scene=scene, nworld=1, privileged=lambda state: state)
    r = _recorded(name)
    ps = _privileged(task, r["states"])
    mon = RuleMonitor(env)
    mon.reset(env, ps[0])
    triggers = []
    for step, (p, ok) in enumerate(zip(ps[1:], r["success"][1:]), 1):
        mon.on_step(env, p, jnp.array([bool(ok)]))
        if step % GateConfig().interval == 0:
            trig, route, ctx = mon(env, p, step)
            if trig[0]:
                triggers.append((step, Stage(int(route[0])), ctx[0]))
    return mon, triggers


@pytest.mark.slow
@needs_data
def test_the_env_privileged_path_fills_the_articulation_fields():
    """LiberoEnv.privileged (MJX-Warp's kinematics and contacts) on recorded states of the pull
    agrees with the C MuJoCo path the tests above read: handle, progress, finger contacts."""
    from mujoco import mjx

    env = libero_env.LiberoEnv(SUITE, DRAWER, nworld=2)
    assert env.expert_view[1].skill.kind == "pull"  # no longer refused
    with pytest.raises(libero_expert.UnsupportedGoal, match="pull skill"):
        env.task_consts()
    r = _recorded("drawer")
    steps = [40, 75]  # in front of the bar; pulling, both fingers on it
    m = env.scene.model

    @jax.jit
    def privileged(qpos, qvel):
        mx = env._model(jnp.zeros(2, jnp.int32))
        d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=env.cfg.naconmax * 2, njmax=env.cfg.njmax))(
            jnp.arange(2)
        )
        d = jax.vmap(lambda d: mjx.forward(mx, d))(d.replace(qpos=qpos, qvel=qvel))
        return env._privileged_of(types.SimpleNamespace(data=d))

    states = r["states"][steps]
    p = privileged(jnp.asarray(states[:, 1 : 1 + m.nq], jnp.float32), jnp.asarray(states[:, 1 + m.nq :], jnp.float32))
    ref = _privileged(DRAWER, states)
    for w in range(2):
        np.testing.assert_allclose(np.asarray(p.handle_pos[w]), np.asarray(ref[w].handle_pos[0]), atol=1e-4)
        assert float(p.skill_progress[w]) == pytest.approx(float(ref[w].skill_progress[0]), abs=1e-5)
        assert np.asarray(p.handle_touch[w]).tolist() == np.asarray(ref[w].handle_touch[0]).tolist()
    assert np.asarray(p.handle_touch).tolist() == [[False, False], [True, True]]


if __name__ == "__main__":  # python tests/test_teacher_skills.py [NAME ...]: record into DATA (reference venv)
    DATA.mkdir(parents=True, exist_ok=True)
    for name in sys.argv[1:] or EPISODES:
        r = record(name)
        np.savez_compressed(DATA / f"{name}.npz", **r)
        print(name, len(r["actions"]), "steps, success", bool(r["success"].any()), flush=True)
