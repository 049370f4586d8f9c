"""The robot's dynamics in JAX (`envs_mjx.arm`) against MuJoCo's own: on LIBERO's Panda and on a
hand-built tree with what the Panda lacks (rotated principal inertia, a slide under a hinge, a body
with three joints, a massless frame body, a branch, joint refs, off-axis gravity)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import arm, libero_scene

# float64: what MuJoCo computes, to round-off (seen: 8e-14 N m on the Panda's bias of up to 30 N m).
# float32, the GPU's: seen over 64 Panda states (qd ~ N(0, 2) rad/s) 3e-5 N m (bias; the old autodiff
# Lagrange form 2e-5), 3e-6 kg m^2 (M, up to 7), 2.4e-7 (Jacobian, pose).
TOL_X64 = dict(pos=1e-13, mat=1e-13, jac=1e-13, mass=1e-12, bias=1e-11)
TOL_X32 = dict(pos=1e-6, mat=1e-6, jac=1e-6, mass=1e-5, bias=1e-4)


def compiled(t: arm.ArmTables):
    """``arm.dynamics`` jitted in float64 and in float32 (each compiled on its first call)."""
    with jax.enable_x64(True):
        x64 = jax.jit(lambda a, b: arm.dynamics(t, a, b))
    x32 = jax.jit(lambda a, b: arm.dynamics(t, a, b))
    return x64, x32


def mujoco_view(m: mujoco.MjModel, t: arm.ArmTables, d: mujoco.MjData, site: str) -> dict:
    """What ``arm.dynamics`` computes, from C MuJoCo's forwarded data, over the tree's dofs."""
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    s = m.site(site).id
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, s)
    return dict(
        pos=d.site_xpos[s].copy(),
        mat=d.site_xmat[s].reshape(3, 3).copy(),
        jac=np.concatenate([jacp, jacr])[:, t.dof],
        mass=full[np.ix_(t.dof, t.dof)],
        bias=d.qfrc_bias[t.dof].copy(),
    )


def assert_matches(m, t, fns, d, site: str) -> None:
    """Both precisions of ``arm.dynamics`` at d's qpos, qvel against MuJoCo, at TOL_X64 / TOL_X32."""
    want = mujoco_view(m, t, d, site)
    x64, x32 = fns
    with jax.enable_x64(True):
        out64 = x64(jnp.asarray(d.qpos, jnp.float64), jnp.asarray(d.qvel, jnp.float64))
    out32 = x32(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32))
    for out, tol, dtype in ((out64, TOL_X64, jnp.float64), (out32, TOL_X32, jnp.float32)):
        q, qd, pos, mat, jac, mass, bias = out
        assert all(x.dtype == dtype for x in out)
        np.testing.assert_array_equal(q, np.asarray(d.qpos[t.qpos], dtype))
        np.testing.assert_array_equal(qd, np.asarray(d.qvel[t.dof], dtype))
        got = dict(pos=pos, mat=mat, jac=jac, mass=mass, bias=bias)
        for key, value in got.items():
            np.testing.assert_allclose(np.asarray(value, np.float64), want[key], rtol=0, atol=tol[key], err_msg=key)


def velocity_part(m: mujoco.MjModel, t: arm.ArmTables, d: mujoco.MjData) -> float:
    """max |qfrc_bias(q, qd) - qfrc_bias(q, 0)| over the tree's dofs [N m | N]: the test's Coriolis share."""
    rest = mujoco.MjData(m)
    rest.qpos[:] = d.qpos
    mujoco.mj_forward(m, rest)
    return float(np.abs(d.qfrc_bias[t.dof] - rest.qfrc_bias[t.dof]).max())


@pytest.fixture(scope="module")
def panda():
    scene = libero_scene.build("libero_spatial", 2)
    t = arm.tables(scene.model, "robot0_base", "gripper0_grip_site")
    return scene.model, t, compiled(t)


@pytest.mark.needs_assets
def test_tree_is_the_robots(panda):
    m, t, _ = panda
    names = [m.joint(int(j)).name for j in range(m.njnt) if m.jnt_dofadr[j] in set(t.dof)]
    assert names == [f"robot0_joint{i}" for i in range(1, 8)] + ["gripper0_finger_joint1", "gripper0_finger_joint2"]
    moving = {m.body(int(b)).name for b in range(m.nbody) if m.body_rootid[b] == m.body("robot0_base").id}
    assert len(t.parent) == len(moving) and all(n.startswith(("robot0_", "gripper0_", "mount0_")) for n in moving)


@pytest.mark.slow  # two compiles of the tree's dynamics (float64, float32), ~30 s on CPU
@pytest.mark.needs_assets
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_mujoco(panda, seed):
    m, t, fns = panda
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[t.qpos[:7]] = rng.uniform(-1.5, 1.5, 7) * np.array([1, 0.8, 1, 0.5, 1, 0.5, 1]) + np.array(
        [0, 0, 0, -2, 0, 2, 0]
    )
    d.qpos[t.qpos[7:]] = [0.03, -0.02]
    d.qvel[t.dof] = rng.normal(0, 1.0, len(t.dof))
    mujoco.mj_forward(m, d)
    assert velocity_part(m, t, d) > 0.1  # Coriolis and centrifugal terms are checked, not only gravity
    assert_matches(m, t, fns, d, "gripper0_grip_site")


HAND_BUILT = """
<mujoco>
  <compiler angle="radian"/>
  <option gravity="0.4 -0.3 -9.81"/>
  <default><joint armature="0.05"/></default>
  <worldbody>
    <body name="ball" pos="1 0 0"><freejoint/><geom size="0.05" mass="1"/></body>
    <body name="root" pos="0.3 -0.2 0.5" quat="0.9 0.1 0.3 -0.2">
      <geom size="0.1" mass="3"/>
      <body name="a" pos="0.05 0.02 0.1" quat="0.8 0 0.6 0">
        <joint name="hinge_a" axis="0 1 1" pos="0.02 -0.03 0.01" ref="0.3"/>
        <inertial pos="0.07 -0.02 0.04" quat="0.7 0.3 -0.5 0.4" mass="1.3" diaginertia="0.02 0.05 0.03"/>
        <body name="b" pos="0.2 0 0.05">
          <joint name="slide_b" type="slide" axis="1 0.5 -0.2" ref="0.1" armature="0.4"/>
          <inertial pos="0.03 0.05 -0.02" mass="0.7" fullinertia="0.01 0.02 0.015 0.002 -0.001 0.003"/>
          <body name="frame" pos="0 0.1 0" euler="0.3 0 0">
            <body name="c" pos="0.1 0 0.1">
              <joint name="hinge_c" axis="1 0 0" pos="0 0.02 0"/>
              <joint name="slide_c" type="slide" axis="0 0 1"/>
              <joint name="hinge_c2" axis="0 1 0.3" pos="0.01 0 -0.02" ref="-0.2"/>
              <inertial pos="0.04 0.01 0.06" quat="0.5 0.5 -0.5 0.5" mass="0.5" diaginertia="0.004 0.006 0.008"/>
              <site name="tip" pos="0.05 0.02 0.1" quat="0.9 0 0.2 0.1"/>
            </body>
          </body>
          <body name="d" pos="-0.05 -0.1 0">
            <joint name="hinge_d" axis="0 0 1"/>
            <geom type="box" size="0.02 0.03 0.05" pos="0.03 0 0.02" euler="0.2 0.4 0" mass="0.3"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.fixture(scope="module")
def hand_built():
    m = mujoco.MjModel.from_xml_string(HAND_BUILT)
    t = arm.tables(m, "root", "tip")
    return m, t, compiled(t)


def test_hand_built_tree_has_what_the_panda_lacks(hand_built):
    m, t, _ = hand_built
    assert [len(row) for row in t.joints] == [0, 1, 1, 0, 3, 1]  # root, a, b, frame, c, d
    assert t.mass[3] == 0.0 and not t.inertia[3].any()  # the frame body is massless
    assert np.abs(t.iquat[1:3] - [1, 0, 0, 0]).max() > 0.1  # principal axes rotated in the body frame
    np.testing.assert_array_equal(t.dof, np.arange(6, 12))  # after the ball's free joint
    assert np.abs(m.qpos0[t.qpos]).max() > 0.1  # joint refs: q - qpos0 is what turns a hinge


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hand_built_matches_mujoco(hand_built, seed):
    m, t, fns = hand_built
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[t.qpos] += rng.uniform(-1.5, 1.5, len(t.qpos))
    d.qvel[:] = rng.normal(0, 2.0, m.nv)  # the ball's too: it is not on the tree
    mujoco.mj_forward(m, d)
    assert velocity_part(m, t, d) > 0.1
    assert_matches(m, t, fns, d, "tip")


def test_tables_refuse_other_joints():
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body name="r"><body name="l"><joint type="ball"/><geom size="0.1"/>'
        '<site name="s"/></body></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="only hinge and slide joints"):
        arm.tables(m, "r", "s")
