"""envs_mjx.libero_env: the batched env over LIBERO's own scenes. Its reset is LIBERO's
set_init_state + openpi's 10 no-op waits, step for step what envs_mjx.replay.Replay (LIBERO's
env.step) gives; observe's state is openpi's; episodes wrap modulo 50; each world steps with its
own episode's fixture poses; bad input is refused with a message. Two worlds, one compile of
LIBERO-Object task 0 (no fixtures, so one Replay serves both episodes) and a kinematics-only compile
of LIBERO-Spatial task 0 (fixtures) for the per-world poses."""

from __future__ import annotations

import copy
import functools

import mujoco
import numpy as np
import pytest

from envs_mjx import libero_data, libero_env, libero_scene

SUITE, TASK = "libero_object", 0
WAIT = np.tile(libero_env.WAIT_ACTION, (2, 1))
ATOL = 1e-6  # float32 on both sides; the env scans the waits where the replay calls its step


@functools.cache
def _env_and_replay():
    from envs_mjx import replay

    env = libero_env.LiberoEnv(SUITE, TASK, nworld=2)
    scene = libero_scene.build(SUITE, TASK, episode=0)
    rp = replay.Replay(scene.model, scene.objects, nworld=2, spec=scene.spec, render=False)
    return env, rp


def _replayed(rp, episodes, actions):
    """The replay's (data, obs) after the 10 waits and then ``actions`` (K, 2, 7), per step."""
    init = libero_data.init_states(SUITE, libero_data.task_order(SUITE)[TASK])[np.asarray(episodes) % 50]
    d, ctl, obs = rp.reset(init)
    for _ in range(10):
        d, ctl, obs, _ = rp.step(d, ctl, WAIT)
    rows = [(d, obs)]
    for a in actions:
        d, ctl, obs, _ = rp.step(d, ctl, a)
        rows.append((d, obs))
    return rows


def _close(ours, theirs, what):
    ours, theirs = np.asarray(ours), np.asarray(theirs)
    assert ours.shape == theirs.shape, what
    err = float(np.abs(ours - theirs).max())
    assert err <= ATOL, f"{what}: max |difference| {err:.3g} > {ATOL}"


@pytest.mark.slow
@pytest.mark.needs_assets
def test_reset_and_step_are_libero_steps_as_the_replay_takes_them():
    env, rp = _env_and_replay()
    move = np.array([[0.5, -0.3, 0.2, 0.1, 0.0, -0.2, 1.0], [-0.4, 0.4, -0.1, 0.0, 0.2, 0.0, -1.0]])
    rows = _replayed(rp, [0, 1], [move])
    state = env.reset(np.array([0, 1]))
    assert np.asarray(state.t).tolist() == [0, 0] and np.asarray(state.episode).tolist() == [0, 1]
    init = libero_data.init_states(SUITE, env.stem)[[0, 1]]
    np.testing.assert_allclose(np.asarray(state.data.time), init[:, 0] + 10 * 0.05, atol=1e-5)  # 10 x 20 Hz
    assert not np.allclose(np.asarray(state.data.qpos), init[:, 1 : 1 + env.scene.model.nq], atol=1e-4)  # it moved

    for k, (state_k, (d, obs)) in enumerate(zip([state, env.step(state, move)], rows)):
        _close(state_k.data.qpos, d.qpos, f"qpos after {10 + k} steps")
        _close(state_k.data.qvel, d.qvel, f"qvel after {10 + k} steps")
        for name, value in env.libero_observations(state_k).items():
            _close(value, obs[name], f"{name} after {10 + k} steps")
        _close(env.observe(state_k)["state"], obs["openpi_state"], f"openpi state after {10 + k} steps")
        assert env.observe(state_k)["state"].shape == (2, 8)
        np.testing.assert_array_equal(np.asarray(env.success(state_k)), np.asarray(obs["success"]))
    assert not np.asarray(env.success(state)).any()  # LIBERO's goal is not met at an initial state
    assert env.prompt == "pick up the alphabet soup and place it in the basket" and env.max_steps == 280


@pytest.mark.slow
@pytest.mark.needs_assets
def test_episodes_wrap_modulo_50_and_bad_input_is_refused():
    env, _ = _env_and_replay()
    a, b = env.reset(np.array([0, 1])), env.reset(np.array([50, 101]))
    np.testing.assert_array_equal(np.asarray(a.data.qpos), np.asarray(b.data.qpos))
    assert np.asarray(b.episode).tolist() == [50, 101]
    with pytest.raises(ValueError, match=r"actions have shape \(2, 6\); expected \(2, 7\)"):
        env.step(a, np.zeros((2, 6)))
    with pytest.raises(ValueError, match=r"worlds \[1\] contain NaN"):
        env.step(a, np.array([[0.0] * 7, [np.nan] * 7]))
    with pytest.raises(ValueError, match=r"episodes have shape \(3,\); expected \(2,\)"):
        env.reset(np.arange(3))
    with pytest.raises(ValueError, match="episodes must be >= 0"):
        env.reset(np.array([0, -1]))
    with pytest.raises(ValueError, match="images='depth'"):
        env.observe(a, images="depth")


@pytest.mark.slow
@pytest.mark.needs_assets
def test_each_world_has_its_episodes_fixture_poses():
    """MJX-Warp reads the batched body_pos / body_quat per world: forwarded kinematics of episodes
    0 and 1 (different cabinet and stove poses) equal MuJoCo's on libero_scene.build(episode=e)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    suite = "libero_spatial"
    env = libero_env.LiberoEnv(suite, 0, nworld=2)
    m = env.scene.model
    init = libero_data.init_states(suite, env.stem)[[0, 1]]

    @jax.jit
    def forward(qpos):
        mx = env._model(jnp.array([0, 1]))
        d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=512, njmax=1024))(jnp.arange(2))
        return jax.vmap(lambda d: mjx.forward(mx, d))(d.replace(qpos=qpos))

    d = forward(jnp.asarray(init[:, 1 : 1 + m.nq], jnp.float32))
    placed = libero_env.place_static_geoms(m, d)
    cabinet = m.body("wooden_cabinet_1_main").id
    assert np.abs(np.asarray(d.xpos[0, cabinet] - d.xpos[1, cabinet])).max() > 1e-3  # the episodes differ
    static = m.body_weldid[m.geom_bodyid] == 0
    for e in (0, 1):
        theirs = libero_scene.build(suite, 0, episode=e).model
        ref = mujoco.MjData(theirs)
        ref.qpos[:] = init[e, 1 : 1 + m.nq]
        mujoco.mj_kinematics(theirs, ref)
        assert np.abs(np.asarray(d.xpos[e]) - ref.xpos).max() < 1e-5
        assert np.abs(np.asarray(d.site_xpos[e]) - ref.site_xpos).max() < 1e-5  # the goal regions
        # static geoms (the fixtures' collision and visual geoms) only once placed per world
        assert np.abs(np.asarray(placed.geom_xpos[e]) - ref.geom_xpos).max() < 1e-5
        assert np.abs(np.asarray(placed.geom_xmat[e]).reshape(-1, 9) - ref.geom_xmat).max() < 1e-4
    # MJX-Warp's own forward leaves world 1's static geoms where make_data put them (episode 0)
    assert np.abs(np.asarray(d.geom_xpos[1, static]) - np.asarray(d.geom_xpos[0, static])).max() < 1e-6


@pytest.mark.slow
@pytest.mark.needs_assets
def test_episodes_with_other_fixture_poses_start_at_rest():
    """LIBERO-Goal episode 4 (cabinet, stove and rack 1.3 cm from episode 0's): after reset and the
    wait steps every object rests where LIBERO's initial state put it (MuJoCo settles the same
    state within 1 cm), none launched off or dropped through a fixture left at episode 0's pose."""
    import jax.numpy as jnp

    env = libero_env.LiberoEnv("libero_goal", 0, nworld=2)
    m = env.scene.model
    init = np.asarray(env._init_states)
    q = np.asarray(env.reset(jnp.asarray([0, 4], jnp.int32)).data.qpos)
    m = copy.deepcopy(m)  # the env's own model stays as compiled
    for w, e in enumerate((0, 4)):
        m.body_pos[:], m.body_quat[:] = np.asarray(env._body_pos)[e], np.asarray(env._body_quat)[e]
        ref = mujoco.MjData(m)
        ref.qpos[:] = init[e, 1 : 1 + m.nq]
        for _ in range(250):  # the wait steps' substeps, the arm holding still under no control
            mujoco.mj_step(m, ref)
        for j in np.flatnonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_FREE):
            a = m.jnt_qposadr[j]
            assert np.abs(q[w, a : a + 3] - ref.qpos[a : a + 3]).max() < 0.01, (e, m.joint(j).name)


@pytest.mark.needs_assets
def test_fixture_tables_are_libero_scenes_episode_models():
    compiled = libero_scene.build("libero_goal", 0, episode=None)
    pos, quat = libero_env.fixture_tables(compiled, episodes=3)
    assert pos.shape == (3, compiled.model.nbody, 3) and quat.shape == (3, compiled.model.nbody, 4)
    for e in range(3):
        theirs = libero_scene.build("libero_goal", 0, episode=e).model
        np.testing.assert_array_equal(pos[e], theirs.body_pos)
        np.testing.assert_array_equal(quat[e], theirs.body_quat)
    assert np.abs(pos[0] - pos[1]).max() > 1e-3  # fixtures move between episodes


@pytest.mark.parametrize(
    "args, says",
    [
        (("libero_nowhere", 0), "unknown suite 'libero_nowhere'"),
        (("libero_object", 10), "tasks 0..9"),
        (("libero_object", "no_such_task"), "has no task 'no_such_task'"),
    ],
)
def test_unknown_suite_or_task_is_refused_before_anything_compiles(args, says):
    with pytest.raises(ValueError, match=says):
        libero_env.LiberoEnv(*args, nworld=2)


def test_bad_init_modes_and_device_splits_are_refused():
    with pytest.raises(ValueError, match="expected one of libero, sampled, mixed"):
        libero_env.LiberoEnv(SUITE, TASK, nworld=2, init_states="random")
    with pytest.raises(ValueError, match="does not split evenly over 3 devices"):
        libero_env.LiberoEnv(SUITE, TASK, nworld=2, devices=[None] * 3)


# --- the closed loop's view: names, privileged state, shifts --------------------------------------
@pytest.mark.needs_assets
@pytest.mark.parametrize(
    "suite, task, target, goal, owner",
    [
        ("libero_object", 0, "alphabet_soup_1", "basket_1_contain_region", "basket_1"),
        ("libero_spatial", 3, "akita_black_bowl_1", "plate_1", "plate_1"),
        ("libero_goal", 1, "akita_black_bowl_1", "flat_stove_1_cook_region", "flat_stove_1"),
        ("libero_goal", 5, "plate_1", "main_table_stove_front_region", None),  # a table region: no owner
        ("libero_goal", 7, None, None, None),  # turn on the stove: no pick-and-place
    ],
)
def test_scene_names_what_the_loop_moves_and_where(suite, task, target, goal, owner):
    from corrector import prompts

    sc = libero_scene.build(suite, task)
    assert (sc.target, sc.goal, sc.goal_owner) == (target, goal, owner)
    assert sc.movable == sc.objects
    if target is not None:
        assert prompts.context_names(sc)[0] == target.rsplit("_", 1)[0].replace("_", " ")


@pytest.mark.needs_assets
def test_workspace_and_surface_are_the_scenes_own():
    from envs_mjx import libero_place

    floor, table = libero_scene.build("libero_object", 0), libero_scene.build("libero_spatial", 0)
    assert libero_place.surface_z(floor) == pytest.approx(0.0)
    assert libero_place.surface_z(table) == pytest.approx(0.9)  # LIBERO's table top
    (lo, hi) = libero_place.workspace(table, floor_margin=10.0, table_margin=0.05)
    assert lo == pytest.approx((-0.45, -0.55)) and hi == pytest.approx((0.45, 0.55))  # clipped to the table
    lo, hi = libero_place.workspace(floor, floor_margin=0.0, table_margin=0.05)
    init = libero_data.init_states("libero_object", floor.stem)[:, 1:]
    m = floor.model
    for name in floor.objects:  # every object of every initial state lies inside the regions
        adr = m.jnt_qposadr[m.joint(f"{name}_joint0").id]
        xy = init[:, adr : adr + 2]
        assert (xy >= np.asarray(lo) - 1e-6).all() and (xy <= np.asarray(hi) + 1e-6).all(), name


@pytest.mark.slow
@pytest.mark.needs_assets
def test_target_shift_moves_the_target_and_what_the_step_observed():
    import jax.numpy as jnp

    from envs_mjx import perturb

    env, _ = _env_and_replay()
    pert = perturb.Perturber(env)
    g = pert.geo
    assert g.target == env.scene.objects.index(env.scene.target) and g.goal_obj == env.scene.objects.index("basket_1")
    state = env.reset(np.array([0, 1]))
    keys = jnp.stack([jnp.array([0, 7], jnp.uint32)] * 2)
    sched = pert.schedule(keys, jnp.array([perturb.condition_index("clean"), perturb.condition_index("target_shift")]))
    sched = sched.replace(target_step=jnp.ones(2, jnp.int32))
    before = np.asarray(env.privileged(state).obj_pos[:, g.target])
    state, ev, _ = pert.step(state, sched, pert.init_events(sched), jnp.asarray(WAIT, jnp.float32))
    after = np.asarray(env.privileged(state).obj_pos[:, g.target])
    assert int(ev.target[0]) == perturb.Shift.OFF and int(ev.target[1]) == perturb.Shift.APPLIED
    moved = np.linalg.norm((after - before)[:, :2], axis=1)
    assert moved[0] < 2e-3 and abs(moved[1] - 0.1) < 5e-3, moved
    name = f"{env.scene.target}_pos"
    seen = np.asarray(env.libero_observations(state)[name])
    assert np.abs(seen[1, :2] - after[1, :2]).max() < 0.03  # LIBERO's <object>_pos is the body's, not the box's
    assert np.linalg.norm(seen[1, :2] - before[1, :2]) > 0.08  # the observation shows the shift


# --- seeded placements (init_states="sampled") ---------------------------------------------------
@pytest.mark.needs_assets
@pytest.mark.parametrize("suite, task", [("libero_object", 1), ("libero_spatial", 0), ("libero_goal", 8)])
def test_sampled_placements_are_seeded_in_the_regions_and_clear_of_each_other(suite, task):
    from envs_mjx import libero_place

    sc = libero_scene.build(suite, task, episode=None)
    m = sc.model
    robot = libero_data.init_states(suite, sc.stem)[0]
    states, body_pos, _ = libero_env.sampled_tables(sc, 6, robot)
    again, _, _ = libero_env.sampled_tables(sc, 6, robot)
    assert np.array_equal(states, again)  # the same seeds, the same placements
    lo, hi = libero_place.workspace(sc, floor_margin=0.0, table_margin=0.0)
    top = libero_place.surface_z(sc)
    xy = []
    for name in sc.objects:
        adr = m.jnt_qposadr[m.joint(f"{name}_joint0").id]
        p = states[:, 1 + adr : 1 + adr + 3]
        xy.append(p[:, :2])
        assert (p[:, 2] > top - 0.01).all() and (p[:, 2] < top + 0.3).all(), name  # above the surface
    assert np.ptp(states[:, 1:], axis=0).max() > 1e-3  # seeds differ (LIBERO-Object's regions are points: yaw)
    xy = np.stack(xy, axis=1)  # (E, K, 2)
    loose = [i for i, n in enumerate(sc.objects) if n in {s.name for s in libero_place._plan(sc).main}]
    for e in range(len(states)):
        assert (xy[e, loose] >= np.asarray(lo) - 1e-6).all() and (xy[e, loose] <= np.asarray(hi) + 1e-6).all()
        pts = xy[e][loose]  # (L, 2)
        gap = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(len(loose))
        assert gap.min() > 0.01  # LIBERO's samplers keep footprints apart
    robot_q = slice(1, 1 + m.jnt_qposadr[m.joint(f"{sc.objects[0]}_joint0").id])
    assert np.allclose(states[:, robot_q], robot[robot_q]) or sc.fixtures  # the robot as LIBERO holds it
    if sc.fixtures:
        fid = m.body(f"{sc.fixtures[0]}_main").id
        assert np.ptp(body_pos[:, fid, :2], axis=0).max() > 1e-3  # fixtures are drawn per episode too


@pytest.mark.slow  # three envs built (mjx.put_model); reset and step are not compiled
@pytest.mark.needs_assets
def test_mixed_episodes_are_liberos_50_then_the_sampled_placements():
    import jax.numpy as jnp

    cfg = libero_env.LiberoConfig(sampled_episodes=2)
    envs = {
        mode: libero_env.LiberoEnv("libero_spatial", 0, nworld=2, init_states=mode, cfg=cfg)
        for mode in libero_env.INIT_MODES
    }
    mixed = envs["mixed"]
    assert mixed.episodes == libero_env.table_size("mixed", cfg) == 52
    for table in ("_init_states", "_body_pos", "_body_quat"):
        want = np.concatenate([getattr(envs["libero"], table), getattr(envs["sampled"], table)])
        np.testing.assert_array_equal(getattr(mixed, table), want, err_msg=table)
    assert np.abs(mixed._init_states[50] - mixed._init_states[0]).max() > 1e-3  # the parts differ
    fid = mixed.scene.model.body(f"{mixed.scene.fixtures[0]}_main").id
    assert np.abs(mixed._body_pos[50, fid] - mixed._body_pos[0, fid]).max() > 1e-3
    # episode e takes row e mod 52: 50 and 102 are sampled placement 0, 51 placement 1
    pos = np.asarray(mixed._model(jnp.asarray([0, 49, 50, 51, 102], jnp.int32)).body_pos)
    np.testing.assert_array_equal(pos, mixed._body_pos[[0, 49, 50, 51, 50]])


@pytest.mark.slow
@pytest.mark.needs_assets
def test_sampled_episodes_settle_and_do_not_start_solved():
    env = libero_env.LiberoEnv("libero_object", 1, nworld=2, init_states="sampled")
    state = env.reset(np.array([3, 4]))
    d = state.data
    speed = np.abs(np.asarray(d.qvel)).max(axis=1)
    assert (speed < 0.5).all(), speed  # the waits let the placed objects come to rest
    assert not np.asarray(env.success(state)).any()
    assert np.abs(np.asarray(d.qpos[0]) - np.asarray(d.qpos[1])).max() > 1e-3  # two different placements
