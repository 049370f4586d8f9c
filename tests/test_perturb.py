"""The perturbation protocol: seeded schedules, action noise, target and goal shifts."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import perturb
from envs_mjx.perturb import CONDITIONS, PerturbConfig, Perturber, Shift

N = 2


@pytest.fixture(scope="module")
def pert(object_env):
    return Perturber(object_env)


def keys(seeds):
    return perturb.schedule_keys(jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds)))


def test_schedule_is_a_function_of_the_seed(pert):
    a = pert.schedule(keys([0, 1]), jnp.array([4, 4]))
    b = pert.schedule(keys([0, 1]), jnp.array([4, 4]))
    jax.tree.map(np.testing.assert_array_equal, a, b)
    # Same seed under another condition: same shift steps and directions.
    c = pert.schedule(keys([0, 1]), jnp.array([2, 3]))
    np.testing.assert_array_equal(a.target_step, c.target_step)
    np.testing.assert_array_equal(a.angle0, c.angle0)
    other = pert.schedule(keys([5, 6]), jnp.array([4, 4]))
    assert not np.array_equal(a.angle0, other.angle0)


def test_condition_flags_and_windows(pert):
    n = 200
    s = pert.schedule(keys(np.arange(n)), jnp.asarray(np.arange(n) % 5))
    cond = np.arange(n) % 5
    np.testing.assert_array_equal(s.noise, np.isin(cond, [1, 4]))
    np.testing.assert_array_equal(s.target_on, np.isin(cond, [2, 4]))
    np.testing.assert_array_equal(s.goal_on, np.isin(cond, [3, 4]))
    cfg = PerturbConfig()
    ts, gs = np.asarray(s.target_step), np.asarray(s.goal_step)
    assert ts.min() >= cfg.target_window[0] and ts.max() < cfg.target_window[1]
    assert gs.min() >= cfg.goal_window[0] and gs.max() < cfg.goal_window[1]
    assert len(np.unique(ts)) > 5  # the step is actually drawn


def test_action_noise_statistics_and_clipping(pert):
    n = 4096
    s = pert.schedule(keys(np.arange(n)), jnp.asarray(np.where(np.arange(n) < n // 2, 0, 1)))
    a = jnp.zeros((n, 7))
    out = np.asarray(pert.noisy(s, jnp.full(n, 3), a))
    np.testing.assert_array_equal(out[: n // 2], 0.0)  # clean: untouched
    noisy = out[n // 2 :]
    assert abs(noisy.std() - 0.1) < 0.005 and abs(noisy.mean()) < 0.005
    again = np.asarray(pert.noisy(s, jnp.full(n, 3), a))
    np.testing.assert_array_equal(out, again)  # deterministic in (seed, step)
    later = np.asarray(pert.noisy(s, jnp.full(n, 4), a))
    assert not np.allclose(later[n // 2 :], noisy)  # fresh noise every step
    big = np.asarray(pert.noisy(s, jnp.full(n, 3), jnp.ones((n, 7))))
    assert big.max() <= 1.0


def _forced(pert, cond, target_step, goal_step):
    s = pert.schedule(keys([0, 1]), jnp.array([cond, cond]))
    return s.replace(target_step=jnp.full(N, target_step, jnp.int32), goal_step=jnp.full(N, goal_step, jnp.int32))


def _run(env, pert, sched, n_steps):
    state = env.reset(jax.vmap(jax.random.PRNGKey)(jnp.arange(N)))
    ev = pert.init_events(sched)
    hold = jnp.tile(jnp.array([0, 0, 0, 0, 0, 0, -1.0]), (N, 1))
    trace = []
    for _ in range(n_steps):
        state, ev, _ = pert.step(state, sched, ev, hold)
        trace.append(env.privileged(state))
    return trace, ev


def test_target_and_goal_shift_move_by_the_recorded_delta(object_env, pert):
    env = object_env
    sched = _forced(pert, CONDITIONS.index("combined"), target_step=2, goal_step=3)
    trace, ev = _run(env, pert, sched, 5)
    np.testing.assert_array_equal(ev.target, Shift.APPLIED)
    np.testing.assert_array_equal(ev.goal, Shift.APPLIED)
    np.testing.assert_array_equal(ev.target_at, 2)
    np.testing.assert_array_equal(ev.goal_at, 3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(ev.target_delta), axis=-1), 0.1, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(ev.goal_delta), axis=-1), 0.1, atol=1e-6)
    k_t, k_g = pert.target, pert.goal_obj
    # Target: one step after the shift it sits the recorded delta away (objects are at rest).
    moved_t = np.asarray(trace[1].obj_pos[:, k_t, :2] - trace[0].obj_pos[:, k_t, :2])
    np.testing.assert_allclose(moved_t, np.asarray(ev.target_delta), atol=3e-3)
    moved_g = np.asarray(trace[2].obj_pos[:, k_g, :2] - trace[1].obj_pos[:, k_g, :2])
    np.testing.assert_allclose(moved_g, np.asarray(ev.goal_delta), atol=3e-3)
    # The goal position the teacher reads moved with the basket.
    np.testing.assert_allclose(
        np.asarray(trace[2].goal_pos[:, :2] - trace[1].goal_pos[:, :2]), np.asarray(ev.goal_delta), atol=3e-3
    )
    # Clear of the other objects after the shift and inside the workspace.
    last = trace[-1]
    radius = pert.radius[: last.obj_pos.shape[1]]
    for w in range(N):
        for j in (k_t, k_g):
            for o in range(last.obj_pos.shape[1]):
                if o != j:
                    gap = np.linalg.norm(np.asarray(last.obj_pos[w, j, :2] - last.obj_pos[w, o, :2]))
                    assert gap >= radius[j] + radius[o] + 0.005, (w, j, o, gap)
    rec = ev.record(0)
    assert rec["target_shift"]["outcome"] == "applied" and rec["target_shift"]["step"] == 2
    assert len(rec["goal_shift"]["delta_xy"]) == 2


def test_clean_changes_nothing(object_env, pert):
    env = object_env
    sched = _forced(pert, CONDITIONS.index("clean"), target_step=2, goal_step=3)
    trace, ev = _run(env, pert, sched, 4)
    np.testing.assert_array_equal(ev.target, Shift.OFF)
    np.testing.assert_array_equal(ev.goal, Shift.OFF)
    drift = np.abs(np.asarray(trace[-1].obj_pos - trace[0].obj_pos)).max()
    assert drift < 2e-3
    assert ev.record(1) == {"target_shift": {"outcome": "off"}, "goal_shift": {"outcome": "off"}}


def test_shift_that_cannot_stay_in_the_workspace_is_skipped(object_env):
    pert = Perturber(object_env, PerturbConfig(shift=3.0))  # 3 m leaves any workspace
    sched = _forced(pert, CONDITIONS.index("target_shift"), target_step=2, goal_step=3)
    trace, ev = _run(object_env, pert, sched, 3)
    np.testing.assert_array_equal(ev.target, Shift.SKIPPED_BLOCKED)
    np.testing.assert_array_equal(ev.target_delta, 0.0)
    assert ev.record(0)["target_shift"] == {"outcome": "skipped_blocked", "step": 2}


def test_unknown_condition_is_a_clear_error():
    with pytest.raises(ValueError, match="choose from clean, action_noise"):
        perturb.condition_index("gaussian")


# --- timing="stage" -----------------------------------------------------------------------

# "combined" schedules of seeds 0..7 as the window timing drew them before the stage timing
# existed (perturb.schedule_keys of PRNGKey(seed)): adding it must leave every draw as it was.
WINDOW_TARGET_STEPS = [10, 10, 19, 5, 17, 5, 11, 18]
WINDOW_GOAL_STEPS = [49, 33, 42, 27, 44, 36, 25, 32]
WINDOW_ANGLE0 = [[4.064185619354248, 2.3696131706237793], [6.121752738952637, 2.330773115158081]]  # seeds 0, 1
WINDOW_NOISE_KEYS = [[447108661, 967728057], [1024224433, 218615077]]


def test_window_schedule_is_unchanged_and_stage_shares_its_draws():
    cond = jnp.full(8, CONDITIONS.index("combined"))
    for timing in perturb.TIMINGS:
        s = perturb.draw_schedule(PerturbConfig(timing=timing), keys(np.arange(8)), cond)
        np.testing.assert_array_equal(s.target_step, WINDOW_TARGET_STEPS)
        np.testing.assert_array_equal(s.goal_step, WINDOW_GOAL_STEPS)
        np.testing.assert_allclose(s.angle0[:2], WINDOW_ANGLE0, rtol=1e-6)
        np.testing.assert_array_equal(s.key[:2], WINDOW_NOISE_KEYS)
    # The progress shares: drawn per seed in the configured ranges, the same under either timing.
    n = 200
    cfg = PerturbConfig(timing="stage", target_progress=(0.3, 0.6), goal_progress=(0.1, 0.9))
    s = perturb.draw_schedule(cfg, keys(np.arange(n)), jnp.full(n, 4))
    ft, fg = np.asarray(s.target_frac), np.asarray(s.goal_frac)
    assert ft.min() >= 0.3 and ft.max() < 0.6 and fg.min() >= 0.1 and fg.max() < 0.9
    assert ft.std() > 0.05 and fg.std() > 0.1 and abs(np.corrcoef(ft, fg)[0, 1]) < 0.2
    again = perturb.draw_schedule(PerturbConfig(target_progress=(0.3, 0.6)), keys(np.arange(n)), jnp.full(n, 0))
    np.testing.assert_array_equal(again.target_frac, ft)


def test_stage_firing_rule_on_hand_made_arrays():
    # progress_reached: dist <= (1 - frac) * start; a start < 0 (not begun) never fires.
    start = jnp.array([0.5, 0.5, 0.5, -1.0])
    frac = jnp.array([0.25, 0.25, 0.25, 0.25])
    reached = perturb.progress_reached(jnp.array([0.38, 0.375, 0.1, 0.0]), start, frac)
    np.testing.assert_array_equal(reached, [False, True, True, False])

    cfg = PerturbConfig(timing="stage", target_window=(5, 20), lift=0.02, stage_cap=50)
    n = 4
    prog = perturb.Progress(reach0=jnp.full(n, -1.0), rest_z=jnp.zeros(n), carry0=jnp.full(n, -1.0))
    eef0 = jnp.array([[0.5, 0.0, 0.3]] * n)
    tgt = jnp.array([[0.0, 0.0, 0.04]] * n)
    prog = perturb.begin_reach(prog, eef0, tgt)
    np.testing.assert_allclose(prog.reach0, 0.5)
    np.testing.assert_allclose(prog.rest_z, 0.04)
    # Measured once: a later call does not move the reach's start.
    np.testing.assert_allclose(perturb.begin_reach(prog, eef0 * 2, tgt + 1).reach0, 0.5)

    goal = jnp.array([[0.0, 1.0, 0.0]] * n)
    frac_t = jnp.full(n, 0.5)  # fires once the grip site is within 0.25 m of the target
    frac_g = jnp.full(n, 0.25)  # fires once the target is within 0.75 x its lift-off distance of the goal
    eef = jnp.array([[0.2, 0.0, 0.3], [0.2, 0.0, 0.3], [0.3, 0.0, 0.3], [0.2, 0.0, 0.3]])
    t = jnp.array([4, 5, 5, 51])  # before target_window[0]; at it; at it but not far enough; past the cap
    due_t, due_g, prog = perturb.stage_due(cfg, prog, t, eef, tgt, goal, frac_t, frac_g)
    np.testing.assert_array_equal(due_t, [False, True, False, False])
    np.testing.assert_array_equal(due_g, False)  # resting: no carry yet
    np.testing.assert_array_equal(prog.carry0, -1.0)

    # Lift-off (worlds 1 to 3 more than `lift` above rest_z; world 0 only 0.01 m): the carry's
    # start is recorded, past the cap too, and the goal shift waits for its share of it.
    held = jnp.array([[0.0, 0.0, 0.05], [0.0, 0.0, 0.07], [0.0, 0.0, 0.07], [0.0, 0.0, 0.07]])
    t = jnp.array([30, 30, 30, 51])
    due_t, due_g, prog = perturb.stage_due(cfg, prog, t, eef, held, goal, frac_t, frac_g)
    np.testing.assert_allclose(prog.carry0, [-1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(due_g, False)  # lift-off itself covers none of the carry
    carried = jnp.array([[0.0, 0.3, 0.05], [0.0, 0.25, 0.07], [0.0, 0.2, 0.03], [0.0, 0.3, 0.07]])
    due_t, due_g, prog = perturb.stage_due(cfg, prog, jnp.array([31, 31, 31, 52]), eef, carried, goal, frac_t, frac_g)
    # World 0 never lifted; world 1: 0.75 m to go of 1 m, lifted -> due; world 2 came down (not
    # lifted); world 3 past the cap.
    np.testing.assert_array_equal(due_g, [False, True, False, False])
    np.testing.assert_allclose(prog.carry0, [-1.0, 1.0, 1.0, 1.0])  # the first lift-off's distance stays


def test_config_record_and_timing_validation():
    window = perturb.config_record(PerturbConfig())
    assert set(window) == {f.name for f in dataclasses.fields(PerturbConfig)} - set(perturb.STAGE_FIELDS)
    stage = perturb.config_record(PerturbConfig(timing="stage"))
    assert stage["timing"] == "stage" and stage["target_progress"] == (0.2, 0.8) and stage["lift"] == 0.02
    assert PerturbConfig(**stage) == PerturbConfig(timing="stage")
    with pytest.raises(ValueError, match="timing='clock'; choose from window, stage"):
        PerturbConfig(timing="clock")
    with pytest.raises(ValueError, match="target_progress"):
        PerturbConfig(target_progress=(0.8, 0.2))


@pytest.fixture(scope="module")
def stage_pert(object_env):
    return Perturber(object_env, PerturbConfig(timing="stage"))


def _stage_keys(pert, field, seeds=range(32)):
    """Schedule keys (2, 2) of the seeds with the smallest and the largest drawn `field` share."""
    ks = keys(np.asarray(seeds))
    frac = np.asarray(getattr(pert.schedule(ks, jnp.full(len(ks), 4)), field))
    return ks[np.array([frac.argmin(), frac.argmax()])]


def _drive(env, pert, sched, act, n_steps):
    """Both worlds from the same reset (identical scenes and, until a shift, trajectories), driven by
    act(priv) -> (N, 7) -> (privileged state before the first step, [after each step], events)."""
    state = env.reset(jax.vmap(jax.random.PRNGKey)(jnp.zeros(N, jnp.int32)))
    ev = pert.init_events(sched)
    first = env.privileged(state)
    trace = []
    for _ in range(n_steps):
        state, ev, _ = pert.step(state, sched, ev, act(env.privileged(state)))
        trace.append(jax.tree.map(np.asarray, env.privileged(state)))
    return first, trace, ev


def _xy_dist(a, b):
    return np.linalg.norm(np.asarray(a)[..., :2] - np.asarray(b)[..., :2], axis=-1)


def test_stage_timing_fires_the_target_shift_at_the_drawn_share_of_the_reach(object_env, stage_pert):
    env, pert, k = object_env, stage_pert, stage_pert.target
    sched = pert.schedule(_stage_keys(pert, "target_frac"), jnp.full(N, CONDITIONS.index("target_shift")))

    def reach(p):  # the grip site toward the target in XY at <= 0.01 m per step, gripper open
        v = jnp.clip((p.obj_pos[:, k, :2] - p.eef_pos[:, :2]) / 0.05 * 0.5, -0.2, 0.2)
        return jnp.concatenate([v, jnp.zeros((N, 4)), -jnp.ones((N, 1))], axis=1)

    first, trace, ev = _drive(env, pert, sched, reach, 30)
    d0 = _xy_dist(first.eef_pos, first.obj_pos[:, k])
    np.testing.assert_allclose(ev.progress.reach0, d0, rtol=1e-6)
    np.testing.assert_array_equal(ev.target, Shift.APPLIED)
    at = np.asarray(ev.target_at)
    assert at[0] < at[1]  # the smaller share fires earlier: same scene, other key, other step
    lo = PerturbConfig().target_window[0]
    for w in range(N):
        u = float(sched.target_frac[w])
        limit = (1 - u) * d0[w]
        # Step s is trace[s - 1]; at the firing step the target was read before it moved.
        dist = np.array([_xy_dist(p.eef_pos[w], p.obj_pos[w, k]) for p in trace])
        dist[at[w] - 1] = _xy_dist(trace[at[w] - 1].eef_pos[w], trace[at[w] - 1].obj_pos[w, k, :2] - ev.target_delta[w])
        assert at[w] > lo and dist[at[w] - 1] <= limit + 1e-6, (w, at[w], dist[at[w] - 1], limit)
        assert (dist[lo - 1 : at[w] - 1] > limit).all(), (w, dist[: at[w]], limit)  # not reached before
        rec = ev.record(w)["target_shift"]
        assert rec["outcome"] == "applied" and rec["step"] == at[w]


def test_stage_timing_fires_the_goal_shift_at_the_drawn_share_of_the_carry(object_env, stage_pert):
    from envs_mjx import expert

    env, pert, k = object_env, stage_pert, stage_pert.target
    sched = pert.schedule(_stage_keys(pert, "goal_frac"), jnp.full(N, CONDITIONS.index("goal_shift")))
    act, es = expert.make_policy(env), [expert.init_state(N)]

    def pick_and_place(p):
        a, es[0] = act(p, es[0])
        return a

    first, trace, ev = _drive(env, pert, sched, pick_and_place, 60)
    np.testing.assert_array_equal(ev.goal, Shift.APPLIED)
    rest = np.asarray(first.obj_pos[:, k, 2])
    np.testing.assert_allclose(ev.progress.rest_z, rest, rtol=1e-6)
    lifted = np.array([p.obj_pos[:, k, 2] > rest + PerturbConfig().lift for p in trace])  # (T, N)
    at = np.asarray(ev.goal_at)
    assert at[0] < at[1]
    for w in range(N):
        off = int(np.argmax(lifted[:, w]))  # trace index of lift-off (step off + 1)
        assert lifted[off, w] and off + 1 < at[w]
        carry0 = _xy_dist(trace[off].obj_pos[w, k], trace[off].goal_pos[w])
        np.testing.assert_allclose(ev.progress.carry0[w], carry0, rtol=1e-5)
        limit = (1 - float(sched.goal_frac[w])) * carry0
        dist = np.array([_xy_dist(p.obj_pos[w, k], p.goal_pos[w]) for p in trace])
        dist[at[w] - 1] = _xy_dist(trace[at[w] - 1].obj_pos[w, k], trace[at[w] - 1].goal_pos[w, :2] - ev.goal_delta[w])
        assert lifted[at[w] - 1, w] and dist[at[w] - 1] <= limit + 1e-6, (w, at[w], dist[at[w] - 1], limit)
        assert (dist[off : at[w] - 1] > limit).all(), (w, dist[: at[w]], limit)
        assert ev.record(w)["goal_shift"]["step"] == at[w]
