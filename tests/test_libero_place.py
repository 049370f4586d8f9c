"""Tests of envs_mjx/libero_place.py: LIBERO's reset draws, replayed.

The fast tests need LIBERO's data and assets in the cache (skipped otherwise; nothing is
downloaded) but not the reference venv: poses inside the BDDL regions and yaw ranges, determinism,
episode-to-episode variation, the replay's RNG consumption against figures read from the original,
and ``place``. The ``slow`` test compares with the original itself (``envs_mjx.reference
.fixture_poses``) and runs only where the reference venv exists.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from envs_mjx import libero_data, libero_place, libero_scene, reference
from envs_mjx.bddl import ProblemClass

pytestmark = pytest.mark.skipif(
    not all(libero_data.available(e) for e in (libero_data.DATA, libero_data.ASSETS, libero_data.ROBOT)),
    reason="LIBERO's data / assets are not cached (python -m envs_mjx.libero_data fetches them)",
)

# libero_goal 0: three fixtures on the table, no conditional samplers. libero_spatial 4: a drawer
# opened by an OpenClose sampler and two bowls placed on / in the cabinet's sites.
GOAL = ("libero_goal", 0)
SPATIAL_DRAWER = ("libero_spatial", 4)


@pytest.fixture(scope="module")
def goal_scene():
    return libero_scene.build(*GOAL)


def _regions(scene) -> dict:
    """fixture -> its (On fixture region) region."""
    return {
        p.args[0]: scene.spec.regions[p.args[1]]
        for p in scene.spec.init
        if p.name == "on" and p.args[0] in scene.fixtures
    }


def test_fixture_poses_lie_in_their_regions_and_yaw_ranges(goal_scene):
    layout = libero_scene.LAYOUTS[goal_scene.spec.problem_class]
    ox, oy, oz = layout.workspace_offset
    draws = libero_place.reset_draws(goal_scene, resets=4)
    regions = _regions(goal_scene)
    assert set(regions) == set(goal_scene.fixtures) == set(draws[0].fixtures)
    for draw in draws:
        for name, (pos, quat) in draw.fixtures.items():
            x0, y0, x1, y1 = regions[name].ranges[0]
            assert x0 + ox <= pos[0] <= x1 + ox and y0 + oy <= pos[1] <= y1 + oy
            bottom = libero_place.footprint(goal_scene.kinds[name].xml).bottom[2]
            assert pos[2] == pytest.approx(layout.z_offset + oz - bottom, abs=1e-15)
            yaw_lo, yaw_hi = regions[name].yaw_rotation[-1] if regions[name].yaw_rotation else (0.0, 0.0)
            yaw = 2 * np.arctan2(quat[3], quat[0])
            assert yaw_lo - 1e-12 <= yaw <= yaw_hi + 1e-12
            np.testing.assert_allclose(quat[1:3], 0.0)  # a pure yaw
            assert np.linalg.norm(quat) == pytest.approx(1.0, abs=1e-15)


def test_same_seed_same_poses_other_seed_or_episode_other_poses(goal_scene):
    a = libero_place.reset_draws(goal_scene, seed=7, resets=3)
    b = libero_place.reset_draws(goal_scene, seed=7, resets=3)
    c = libero_place.reset_draws(goal_scene, seed=8, resets=1)
    for da, db in zip(a, b):
        for name in da.fixtures:
            np.testing.assert_array_equal(da.fixtures[name][0], db.fixtures[name][0])
            np.testing.assert_array_equal(da.fixtures[name][1], db.fixtures[name][1])
    regions = _regions(goal_scene)
    for name in goal_scene.fixtures:
        x0, y0, x1, y1 = regions[name].ranges[0]
        assert x1 > x0 and y1 > y0  # non-degenerate ranges: every reset moves the fixture
        assert not np.array_equal(a[0].fixtures[name][0], a[1].fixtures[name][0])
        assert not np.array_equal(a[1].fixtures[name][0], a[2].fixtures[name][0])
        assert not np.array_equal(a[0].fixtures[name][0], c[0].fixtures[name][0])
    # episode_fixtures is reset e + 1's
    for name, (pos, quat) in libero_place.episode_fixtures(goal_scene, episode=2).items():
        np.testing.assert_array_equal(pos, a[2].fixtures[name][0])
        np.testing.assert_array_equal(quat, a[2].fixtures[name][1])


def test_rng_consumption_matches_the_originals():
    """NumPy's RNG position after resets 1..3, read from the original (np.random.get_state()):
    62 / 116 / 174 32-bit words on tasks without rejection or articulation; the drawer task
    (one Open sampler, run twice, then three times, then four) consumes more."""
    goal = libero_place.reset_draws(libero_scene.build(*GOAL), resets=3)
    assert [d.rng_state[2:4] for d in goal] == [(62, 1), (116, 0), (174, 1)]
    drawer = libero_place.reset_draws(libero_scene.build(*SPATIAL_DRAWER), resets=3)
    assert [d.rng_state[2] for d in drawer] == [66, 126, 200]


def test_drawer_values_come_from_the_last_of_the_growing_samplers():
    scene = libero_scene.build(*SPATIAL_DRAWER)
    draws = libero_place.reset_draws(scene, resets=2)
    opened = libero_place.ARTICULATION["wooden_cabinet"]["open"]
    for draw in draws:
        assert draw.joints and all(opened[0] <= v <= opened[1] for v in draw.joints.values())
    # replay reset 1 by hand: randn(7), then the Open sampler twice (the constructor's copy and the
    # reset's); the joint keeps the second value
    rng = np.random.RandomState(libero_place.OPENPI_SEED)
    rng.randn(libero_place.PANDA_DOF)
    rng.uniform(high=opened[1], low=opened[0])
    second = rng.uniform(high=opened[1], low=opened[0])
    assert set(draws[0].joints.values()) == {second}


def test_place_writes_a_copy(goal_scene):
    poses = libero_place.episode_fixtures(goal_scene, episode=1)
    base = mujoco.MjModel.from_xml_string(goal_scene.xml)
    before = base.body_pos.copy()
    placed = libero_place.place(base, poses)
    np.testing.assert_array_equal(base.body_pos, before)
    data = mujoco.MjData(placed)
    mujoco.mj_kinematics(placed, data)
    for name, (pos, quat) in poses.items():
        bid = mujoco.mj_name2id(placed, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
        np.testing.assert_array_equal(placed.body_pos[bid], pos)
        np.testing.assert_array_equal(placed.body_quat[bid], quat)
        np.testing.assert_allclose(data.xpos[bid], pos, atol=1e-12)  # world children: pose = body pose
    with pytest.raises(ValueError, match="no body nothing_main"):
        libero_place.place(base, {"nothing": (np.zeros(3), np.array([1.0, 0, 0, 0]))})


def test_build_places_the_episodes_fixtures(goal_scene):
    draws = libero_place.reset_draws(goal_scene, resets=3)
    compiled = libero_scene.build(*GOAL, episode=None).model
    for episode in (0, 2):
        model = libero_scene.build(*GOAL, episode=episode).model
        for name, (pos, quat) in draws[episode].fixtures.items():
            bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
            np.testing.assert_array_equal(model.body_pos[bid], pos)
            np.testing.assert_array_equal(model.body_quat[bid], quat)
            assert not np.array_equal(compiled.body_pos[bid], pos)
    np.testing.assert_array_equal(goal_scene.model.body_pos, libero_scene.build(*GOAL, episode=0).model.body_pos)


def test_unsupported_problem_class_and_bad_arguments(goal_scene):
    kitchen = dataclasses.replace(
        goal_scene, spec=dataclasses.replace(goal_scene.spec, problem_class=ProblemClass.KITCHEN)
    )
    with pytest.raises(ValueError, match="problem class kitchen is not replayed"):
        libero_place.reset_draws(kitchen)
    with pytest.raises(ValueError, match="resets must be >= 1"):
        libero_place.reset_draws(goal_scene, resets=0)
    with pytest.raises(ValueError, match="episode must be >= 0"):
        libero_place.episode_fixtures(goal_scene, episode=-1)


# --------------------------------------------------------------------------
# Against the original
# --------------------------------------------------------------------------

needs_venv = pytest.mark.skipif(
    not reference.venv_ready(), reason="no reference venv: python -m envs_mjx.reference --create"
)


@pytest.mark.slow
@needs_venv
@pytest.mark.parametrize("suite, task", [("libero_object", 0), GOAL, SPATIAL_DRAWER, ("libero_spatial", 5)])
def test_matches_the_original(suite, task):
    """Three resets after seed 7: fixture and object placements, joint values, the RNG state."""
    scene = libero_scene.build(suite, task)
    draws = libero_place.reset_draws(scene, resets=3)
    result = libero_place.compare(draws, reference.fixture_poses(suite, task, 3))
    assert result["rng_equal"]
    for key in ("fixture_pos", "fixture_quat", "object_quat", "joints"):
        assert result[key] <= 1e-12, (key, result[key])
    # objects placed on / in a site add the site's world position, which the port's compile and
    # MuJoCo 3.17's differ in by ~5e-9 m (measured; compile-time float noise)
    assert result["object_pos"] <= 1e-7
