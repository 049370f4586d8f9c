"""Panda kinematics, IK and rotation conventions (no MJX: fast)."""

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import robot, rotations


@pytest.fixture(scope="module")
def panda():
    spec = mujoco.MjSpec()
    spec.compiler.degree = False
    robot.add_panda(spec, (-0.66, 0.0, 0.912))
    m = spec.compile()
    return m, robot.robot_ids(m)


def test_jax_kinematics_match_mujoco(panda):
    m, ids = panda
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(robot.JOINT_LO, robot.JOINT_HI)
        d.qpos[ids.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        p, r = robot.tcp_pose(jnp.asarray(q))
        np.testing.assert_allclose(np.asarray(p) + ids.base_pos, d.site_xpos[ids.tcp_site], atol=1e-5)
        np.testing.assert_allclose(np.asarray(r), d.site_xmat[ids.tcp_site].reshape(3, 3), atol=1e-5)


def test_joint_limits_are_the_real_pandas(panda):
    m, _ = panda
    np.testing.assert_allclose(m.joint("joint4").range, (-3.0718, -0.0698))
    np.testing.assert_allclose(m.joint("joint6").range, (-0.0175, 3.7525))
    np.testing.assert_allclose(m.joint("finger_left").range, (0.0, 0.04))


def test_ik_reaches_a_5cm_goal():
    q = jnp.asarray(robot.INIT_QPOS)
    p, r = robot.tcp_pose(q)
    goal = p + jnp.array([0.05, -0.03, -0.04])
    q2 = robot.ik_step(q, goal, r, robot.ControllerConfig())
    p2, r2 = robot.tcp_pose(q2)
    assert float(jnp.linalg.norm(p2 - goal)) < 1e-3
    assert float(jnp.linalg.norm(rotations.rot_error(r, r2))) < 1e-3


def test_gripper_command_mapping():
    np.testing.assert_allclose(robot.gripper_target(jnp.float32(-1.0)), [0.04, -0.04])
    np.testing.assert_allclose(robot.gripper_target(jnp.float32(1.0)), [0.0, 0.0])


def test_axisangle_matches_openpi_formula():
    # openpi: axis * 2 acos(w) / sqrt(1 - w^2), quaternion xyzw; here wxyz.
    q = np.array([0.3, 0.5, -0.2, 0.7])
    q /= np.linalg.norm(q)
    w = q[0]
    expected = q[1:] * 2 * np.arccos(w) / np.sqrt(1 - w * w)
    np.testing.assert_allclose(rotations.quat_to_axisangle(jnp.asarray(q)), expected, rtol=1e-5)
    np.testing.assert_allclose(rotations.quat_to_axisangle(jnp.array([1.0, 0, 0, 0])), 0.0)


def test_mat_quat_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(10):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        back = rotations.mat_to_quat(rotations.quat_to_mat(jnp.asarray(q)))
        np.testing.assert_allclose(back, q, atol=1e-5)
