"""The batched MJX env on CPU (impl="warp"): determinism, placement, validation, observation, and the
expert solving a task. Compiles once per module (~1 min on a 2-core CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import expert, robot
from envs_mjx.env import HostEnv

N = 2


@pytest.fixture(scope="module")
def env(object_env):
    return object_env


@pytest.fixture(scope="module")
def host(env):
    return HostEnv(env)


@pytest.fixture(scope="module")
def state0(host):
    return host.reset([0, 1])


def test_same_seed_same_initial_state(host, state0):
    again = host.reset([0, 1])
    np.testing.assert_array_equal(np.asarray(state0.data.qpos), np.asarray(again.data.qpos))
    other = host.reset([2, 3])
    assert not np.allclose(np.asarray(state0.data.qpos), np.asarray(other.data.qpos))


def test_objects_start_inside_their_bddl_regions(env, state0):
    sc = env.scene
    p = env.privileged(state0)
    for step in sc.plan:
        if step.kind != "region":
            continue
        k = sc.movable.index(step.name)
        xy = np.asarray(p.obj_pos[:, k, :2])
        margin = 0.01  # settling may nudge an object this much [m]
        assert np.all(xy >= np.array(step.lo) - margin) and np.all(xy <= np.array(step.hi) + margin), step
    # Upright and at rest on the floor after settling.
    k = sc.movable.index(sc.target)
    np.testing.assert_allclose(np.asarray(p.obj_pos[:, k, 2]), sc.infos[sc.target].half_extents[2], atol=0.004)


def test_same_actions_same_trajectory(host, state0):
    rng = np.random.default_rng(0)
    acts = rng.uniform(-0.5, 0.5, (3, N, 7)).astype(np.float32)
    runs = []
    for _ in range(2):
        s = state0
        for a in acts:
            s = host.step(s, a)
        runs.append(np.asarray(s.data.qpos))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_observation_is_openpis_state_layout(env, state0):
    obs = np.asarray(env.observe(state0)["state"])
    assert obs.shape == (N, 8)
    np.testing.assert_allclose(obs[:, :3], np.asarray(state0.data.site_xpos[:, env.ids.tcp_site]), atol=1e-6)
    np.testing.assert_allclose(obs[:, 6:], [[0.04, -0.04]] * N, atol=2e-3)  # open fingers
    assert np.all(np.abs(np.linalg.norm(obs[:, 3:6], axis=1) - np.pi) < 0.1)  # hand points down


def test_action_moves_the_grip_site_as_commanded(host, env, state0):
    a = np.zeros((N, 7), np.float32)
    a[:, 2] = 0.5  # +2.5 cm in z per step
    a[:, 6] = -1
    z = [np.asarray(env.observe(state0)["state"][:, 2])]
    s = state0
    for _ in range(6):
        s = host.step(s, a)
        z.append(np.asarray(env.observe(s)["state"][:, 2]))
    step = 0.5 * robot.ControllerConfig.pos_scale
    # Steady state: each step achieves 80-105% of the commanded 2.5 cm (measured: ~87%, the
    # position servos' lag within one 50 ms step; see docs/BENCHMARKS.md).
    per_step = (z[6] - z[3]) / 3
    assert np.all(per_step > 0.8 * step) and np.all(per_step < 1.05 * step), per_step
    assert np.all(6 * step - (z[6] - z[0]) < 2 * step)


def test_host_wrapper_rejects_bad_actions(host, state0):
    with pytest.raises(ValueError, match=r"expected \(2, 7\)"):
        host.step(state0, np.zeros((2, 6)))
    bad = np.zeros((2, 7))
    bad[1, 3] = np.nan
    with pytest.raises(ValueError, match=r"worlds \[1\] contain NaN or inf"):
        host.step(state0, bad)
    with pytest.raises(ValueError, match="one seed per world"):
        host.reset([0, 1, 2])


def test_render_shapes_and_content(env, state0):
    img = env.render(state0, 64)
    assert img["agentview"].shape == (N, 64, 64, 3) and img["agentview"].dtype == jnp.uint8
    a = np.asarray(img["agentview"][0]).astype(float)
    assert a.std() > 5  # a scene, not a blank frame


def test_expert_solves_the_task(env):
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(N))
    ok, when, _, _ = expert.rollout(env, keys, 150)
    assert np.asarray(ok).all(), np.asarray(when)


def test_privileged_eef_velocity_matches_motion(host, env, state0):
    a = np.zeros((N, 7), np.float32)
    a[:, 1] = 0.6  # +3 cm/step in y: 0.6 m/s commanded
    a[:, 6] = -1
    s = state0
    for _ in range(4):
        s = host.step(s, a)
    p0 = env.privileged(s)
    s = host.step(s, a)
    p1 = env.privileged(s)
    finite = np.asarray(p1.eef_pos - p0.eef_pos)[:, 1] / 0.05
    np.testing.assert_allclose(np.asarray(p1.eef_vel)[:, 1], finite, rtol=0.35)


@pytest.mark.parametrize("growth,timer,moves_on", [(10, 0, False), (10, 10, True), (0, 10, False)])
def test_expert_tolerance_widens_with_time_in_phase(env, state0, growth, timer, moves_on):
    """Carrying 1.5 cm beside the place point: outside the 1 cm tolerance at first, inside it
    once it has doubled (10 steps in the phase with tol_growth 10); fixed with tol_growth 0."""
    import dataclasses

    p = env.privileged(state0)
    k = env.scene.movable.index(env.scene.target)
    eef = p.goal_pos + jnp.array([0.015, 0.0, 0.0])
    eef = eef.at[:, 2].set(0.3)
    p = p.replace(eef_pos=eef, obj_pos=p.obj_pos.at[:, k].set(eef), eef_vel=jnp.zeros_like(eef))
    s = expert.init_state(N).replace(
        phase=jnp.full(N, expert.Phase.MOVE, jnp.int32), timer=jnp.full(N, timer, jnp.int32)
    )
    act = expert.make_policy(env, dataclasses.replace(expert.ExpertConfig(), tol_growth=growth))
    _, s1 = act(p, s)
    want = expert.Phase.LOWER if moves_on else expert.Phase.MOVE
    assert (np.asarray(s1.phase) == want).all(), np.asarray(s1.phase)
