"""The privileged rule teacher on hand-built privileged states (no physics): each stage change
and each failure rule, the alarm that drives the gate, firing once per incident, a target slid
along the table instead of lifted, and the loop observer that records observable onsets."""

import jax
import jax.numpy as jnp
import numpy as np

from corrector.stages import Stage
from corrector.teacher import Failure, OnsetObserver, Teacher, TeacherConfig, observable_events, teacher_for
from envs_mjx.env import Privileged

TARGET = np.array([0.0, 0.0, 0.03])
GOAL = np.array([0.2, 0.2, 0.01])
OPEN, CLOSED_ON_OBJ, EMPTY = 0.08, 0.05, 0.001


def priv(eef, gap=OPEN, target=TARGET, goal=GOAL, fingers_on=(False, False), vel=0.0):
    touching = np.zeros((1, 3, 3), bool)
    touching[0, 0, 1] = touching[0, 1, 0] = fingers_on[0]
    touching[0, 0, 2] = touching[0, 2, 0] = fingers_on[1]
    f = lambda x: jnp.asarray(np.asarray(x, np.float32))[None]  # noqa: E731
    return Privileged(
        obj_pos=f([target]),
        obj_quat=f([[1.0, 0, 0, 0]]),
        obj_vel=f([[vel, 0, 0]]),
        fixture_pos=jnp.zeros((1, 0, 3)),
        fixture_yaw=jnp.zeros((1, 0)),
        goal_pos=f(goal),
        eef_pos=f(eef),
        eef_mat=f(np.eye(3)),
        eef_vel=jnp.zeros((1, 3)),
        fingers=f([gap / 2, -gap / 2]),
        touching=jnp.asarray(touching),
    )


def run(seq, cfg=TeacherConfig(), success=None, slide=False):
    t = Teacher(target=0, cfg=cfg, slide=slide)
    s = t.init(seq[0])
    outs = []
    for i, p in enumerate(seq):
        ok = jnp.array([success is not None and i >= success])
        s, o = t.step(s, p, ok)
        outs.append((Stage(int(o.stage[0])), Failure(int(o.failure[0])), float(o.risk[0]), int(o.route_stage[0])))
    return outs


HOLD = (True, True)
NOMINAL = [
    priv([0.0, -0.2, 0.30]),  # far: APPROACH
    priv([0.0, 0.0, 0.12]),  # above the target: ALIGN
    priv([0.0, 0.0, 0.04], gap=0.06),  # jaws closing at the target: GRASP
    priv([0.0, 0.0, 0.04], gap=CLOSED_ON_OBJ, fingers_on=HOLD),
    priv([0.0, 0.0, 0.10], gap=CLOSED_ON_OBJ, target=[0.0, 0.0, 0.09], fingers_on=HOLD),  # lifted: MOVE
    priv([0.19, 0.19, 0.10], gap=CLOSED_ON_OBJ, target=[0.19, 0.19, 0.09], fingers_on=HOLD),  # over goal: PLACE
]


def test_nominal_episode_walks_the_stages_without_failures():
    out = run(NOMINAL + [NOMINAL[-1]], success=6)
    assert [o[0] for o in out] == [
        Stage.APPROACH,
        Stage.ALIGN,
        Stage.GRASP,
        Stage.GRASP,
        Stage.MOVE,
        Stage.PLACE,
        Stage.SUCCESS,
    ]
    assert all(o[1] == Failure.NONE and o[2] == 0.0 for o in out)


def test_target_moved_during_approach_fires_once_and_holds_the_alarm():
    moved = [0.1, 0.0, 0.03]
    seq = [priv([0.0, -0.2, 0.30])] + [priv([0.0, -0.1, 0.25], target=moved)] * 4
    out = run(seq)
    assert [o[1] for o in out] == [Failure.NONE, Failure.TARGET_MOVED, Failure.NONE, Failure.NONE, Failure.NONE]
    assert [o[2] for o in out] == [0.0, 1.0, 1.0, 1.0, 1.0]  # sustained for the gate's k samples
    assert out[-1][3] == Stage.APPROACH
    # Forward progress (reaching the moved target) clears it.
    out = run(seq + [priv([0.1, 0.0, 0.12], target=moved)])
    assert out[-1][0] == Stage.ALIGN and out[-1][2] == 0.0


def test_empty_grasp():
    seq = NOMINAL[:3] + [priv([0.0, 0.0, 0.04], gap=EMPTY)]
    out = run(seq)
    assert out[-1][1] == Failure.EMPTY_GRASP and out[-1][3] == Stage.GRASP and out[-1][2] == 1.0


def test_drop_during_transport_after_lost_steps():
    carried = NOMINAL[:5]
    fallen = priv([0.1, 0.1, 0.15], gap=EMPTY, target=[0.05, 0.05, 0.03])
    out = run(carried + [fallen] * 3)
    assert [o[1] for o in out[-3:]] == [Failure.NONE, Failure.NONE, Failure.DROPPED]
    assert out[-1][3] == Stage.MOVE


def test_goal_moved_while_carrying():
    moved_goal = GOAL + np.array([0.1, 0.0, 0.0])
    carrying = priv([0.05, 0.05, 0.15], gap=CLOSED_ON_OBJ, target=[0.05, 0.05, 0.14], fingers_on=HOLD, goal=moved_goal)
    out = run(NOMINAL[:5] + [carrying])
    assert out[-1][1] == Failure.GOAL_MOVED and out[-1][3] == Stage.PLACE


def test_misplaced_release():
    released = priv([0.3, 0.3, 0.10], gap=OPEN, target=[0.3, 0.3, 0.03])
    out = run(NOMINAL + [released])
    assert out[-1][1] == Failure.MISPLACED and out[-1][3] == Stage.PLACE


def test_timeout_reenters_the_stalled_stage():
    cfg = TeacherConfig(timeouts=(5, 60, 40, 100, 60))
    out = run([priv([0.0, -0.2, 0.30])] * 7, cfg)
    fired = [i for i, o in enumerate(out) if o[1] == Failure.TIMEOUT]
    assert fired == [5] and out[5][3] == Stage.APPROACH


def test_no_failure_after_success():
    out = run([priv([0.3, 0.3, 0.10], target=[0.3, 0.3, 0.03])] * 3, TeacherConfig(timeouts=(1, 1, 1, 1, 1)), success=0)
    assert all(o[0] == Stage.SUCCESS and o[1] == Failure.NONE for o in out)


# A slide: the target pinched and dragged along the table at its resting height, toward the goal.
SLID = [
    priv([0.0, 0.0, 0.04], gap=CLOSED_ON_OBJ, target=[x, x, 0.03], fingers_on=HOLD) for x in (0.01, 0.03, 0.19)
]  # 1.4 cm along: not yet; 4.2 cm: MOVE; within place_xy of the goal: PLACE


def test_a_slide_walks_the_stages_without_a_lift():
    """Held and slid `lift` along the table is carried: MOVE, then PLACE at the goal; the lift
    rule sees no lift and stays in GRASP until its TIMEOUT."""
    seq = NOMINAL[:4] + SLID + [SLID[-1]]
    out = run(seq, success=7, slide=True)
    walked = [Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.GRASP, Stage.GRASP, Stage.MOVE, Stage.PLACE]
    assert [o[0] for o in out] == walked + [Stage.SUCCESS]
    assert all(o[1] == Failure.NONE and o[2] == 0.0 for o in out)
    lifting = run(seq[:-1] + [SLID[-1]] * 3, TeacherConfig(timeouts=(80, 60, 5, 100, 60)))
    assert [o[0] for o in lifting][2:] == [Stage.GRASP] * 8
    assert [o[1] for o in lifting].count(Failure.TIMEOUT) == 1 and lifting[-1][3] == Stage.GRASP
    assert Teacher(0, slide=True).spec == ("slide", 0) and Teacher(0).spec == ("place", 0)
    assert teacher_for(("slide", 0)).slide and not teacher_for(("place", 0)).slide


def test_a_slide_needs_both_fingers_on_the_target():
    """Dragged along with one finger on it is not carried: no MOVE."""
    pushed = [p.replace(touching=p.touching.at[0, 0, 2].set(False).at[0, 2, 0].set(False)) for p in SLID]
    out = run(NOMINAL[:4] + pushed, slide=True)
    assert [o[0] for o in out][2:] == [Stage.GRASP] * 5 and all(o[1] == Failure.NONE for o in out)


def test_a_slid_target_out_of_the_fingers_is_dropped():
    """A finger off the slid target for `lost_steps` steps in MOVE is DROPPED, though it lies as far
    along the table as it was (no lift to lose), re-entering MOVE; off for fewer steps, nothing."""
    slipped = priv([0.05, 0.05, 0.04], gap=CLOSED_ON_OBJ, target=[0.03, 0.03, 0.03], fingers_on=(True, False))
    carried = NOMINAL[:4] + SLID[:2]
    out = run(carried + [slipped] * 3, slide=True)
    assert [o[1] for o in out[-3:]] == [Failure.NONE, Failure.NONE, Failure.DROPPED]
    assert out[-4][0] == Stage.MOVE and out[-1][0] == Stage.APPROACH and out[-1][3] == Stage.MOVE
    assert out[-1][2] == 1.0
    out = run(carried + [slipped] * 2 + [SLID[1]] * 2, slide=True)
    assert all(o[1] == Failure.NONE for o in out) and out[-1][0] == Stage.MOVE


def test_the_goal_moving_during_a_slide_is_goal_moved():
    moved_goal = GOAL + np.array([0.1, 0.0, 0.0])
    out = run(
        NOMINAL[:4] + SLID[:2] + [SLID[1].replace(goal_pos=jnp.asarray(moved_goal[None], jnp.float32))], slide=True
    )
    assert out[-2][0] == Stage.MOVE and out[-1][1] == Failure.GOAL_MOVED and out[-1][3] == Stage.PLACE


def test_observable_events_leave_out_timeouts():
    f = np.array([Failure.NONE, Failure.TARGET_MOVED, Failure.TIMEOUT, Failure.DROPPED, Failure.GOAL_MOVED])
    assert observable_events(f).tolist() == [False, True, False, True, True]


def test_onset_observer_records_episode_steps_of_observable_events_and_restarts_refilled_worlds():
    """Two worlds: world 0's target moves at its step 2 (TARGET_MOVED, an onset); world 1 stalls
    into a TIMEOUT at its step 4 (no onset) and sits out step 3 (not its step). A refill of world 0
    restarts its stage machine, step count and onsets."""
    import types

    def batch(*worlds):  # per-world `priv` states -> one (2, ...) Privileged
        return jax.tree.map(lambda *a: jnp.concatenate(a), *worlds)

    env = types.SimpleNamespace(nworld=2, scene=types.SimpleNamespace(movable=["soup"], target="soup"))
    env.privileged = lambda state: state  # the "state" here is the Privileged itself
    far, moved = priv([0.0, -0.2, 0.30]), priv([0.0, -0.1, 0.25], target=[0.1, 0.0, 0.03])
    obs = OnsetObserver(TeacherConfig(timeouts=(3, 60, 40, 100, 60)))
    obs.reset(env, batch(far, far))
    no = np.zeros(2, bool)
    active = [np.array([True, True]), np.array([True, True]), np.array([True, False]), np.array([True, True])]
    for state, act in zip([batch(far, far), batch(moved, far), batch(moved, far), batch(moved, far)], active):
        obs.on_step(env, state, None, jnp.asarray(no), act)
    assert obs.record(0) == {"onsets": [2]}  # fired at the batch's step 2, world 0's step 2
    assert obs.record(1) == {"onsets": []}  # its TIMEOUT (3 steps in APPROACH) is no onset
    assert int(obs.state.timer[1]) == 0 and int(obs.state.stage[1]) == Stage.APPROACH  # the timeout fired
    assert obs.steps.tolist() == [4, 3]
    obs.reset_worlds(env, batch(far, far), np.array([True, False]))
    assert obs.record(0) == {"onsets": []} and obs.steps.tolist() == [0, 3]
    obs.on_step(env, batch(far, far), None, jnp.asarray(no), np.ones(2, bool))
    obs.on_step(env, batch(moved, far), None, jnp.asarray(no), np.ones(2, bool))
    assert obs.record(0) == {"onsets": [2]}  # its reference restarted with the new episode
    assert obs.record(1) == {"onsets": []}
