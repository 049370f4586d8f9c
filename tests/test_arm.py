"""The robot's dynamics in JAX (`envs_mjx.arm`) against MuJoCo's own on LIBERO's Panda."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import arm, libero_scene


@pytest.fixture(scope="module")
def panda():
    scene = libero_scene.build("libero_spatial", 2)
    t = arm.tables(scene.model, "robot0_base", "gripper0_grip_site")
    with jax.enable_x64(True):
        fn = jax.jit(lambda a, b: arm.dynamics(t, a, b))  # compiled once for every seed (~20 s on CPU)
    return scene.model, t, fn


@pytest.mark.needs_assets
def test_tree_is_the_robots(panda):
    m, t, _ = panda
    names = [m.joint(int(j)).name for j in range(m.njnt) if m.jnt_dofadr[j] in set(t.dof)]
    assert names == [f"robot0_joint{i}" for i in range(1, 8)] + ["gripper0_finger_joint1", "gripper0_finger_joint2"]
    moving = {m.body(int(b)).name for b in range(m.nbody) if m.body_rootid[b] == m.body("robot0_base").id}
    assert len(t.parent) == len(moving) and all(n.startswith(("robot0_", "gripper0_", "mount0_")) for n in moving)


@pytest.mark.slow  # one x64 compile of the tree's dynamics, ~30 s on CPU
@pytest.mark.needs_assets
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_mujoco(panda, seed):
    m, t, dynamics = panda
    rng = np.random.default_rng(seed)
    d = mujoco.MjData(m)
    d.qpos[t.qpos[:7]] = rng.uniform(-1.5, 1.5, 7) * np.array([1, 0.8, 1, 0.5, 1, 0.5, 1]) + np.array(
        [0, 0, 0, -2, 0, 2, 0]
    )
    d.qpos[t.qpos[7:]] = [0.03, -0.02]
    d.qvel[t.dof] = rng.normal(0, 1.0, len(t.dof))
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    site = m.site("gripper0_grip_site").id
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jacp, jacr, site)
    with jax.enable_x64(True):
        q, qd, pos, mat, jac, mass, bias = dynamics(jnp.asarray(d.qpos, jnp.float64), jnp.asarray(d.qvel, jnp.float64))
    np.testing.assert_allclose(pos, d.site_xpos[site], atol=1e-12)
    np.testing.assert_allclose(mat, d.site_xmat[site].reshape(3, 3), atol=1e-12)
    np.testing.assert_allclose(jac, np.concatenate([jacp, jacr])[:, t.dof], atol=1e-12)
    np.testing.assert_allclose(mass, full[np.ix_(t.dof, t.dof)], atol=1e-10)
    np.testing.assert_allclose(bias, d.qfrc_bias[t.dof], atol=1e-9)
