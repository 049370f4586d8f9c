"""The perturbation protocol: seeded schedules, action noise, target and goal shifts."""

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
