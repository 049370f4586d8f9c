"""envs_mjx.osc: robosuite 1.4's OSC_POSE and Panda gripper as LIBERO drives them.

The fast tests check the pieces against hand-computed values on a 7-dof toy arm; the slow one runs
the controller cross-check against the original LIBERO (needs the reference venv)."""

from __future__ import annotations

import dataclasses
import types

import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import osc

CFG = osc.OSCConfig()


def rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_config_is_libero_osc_pose():
    assert CFG.kp == 150.0 and CFG.damping_ratio == 1.0
    assert CFG.kd == pytest.approx(24.49489742783178)  # the reference dump's kd
    assert (CFG.pos_output_max, CFG.ori_output_max, CFG.substeps) == (0.05, 0.5, 25)
    assert CFG.nullspace_posture[3] == pytest.approx(-2.44459747)


def test_scale_action_clips_and_scales():
    delta = np.asarray(osc.scale_action(CFG, jnp.array([1.0, -0.5, 2.0, 0.2, -3.0, 0.0])))
    np.testing.assert_allclose(delta, [0.05, -0.025, 0.05, 0.1, -0.5, 0.0], atol=1e-7)


def test_axis_angle_matrix():
    np.testing.assert_allclose(osc.axis_angle_matrix(jnp.array([0.0, 0.0, 0.3])), rot_z(0.3), atol=1e-6)
    np.testing.assert_allclose(osc.axis_angle_matrix(jnp.zeros(3)), np.eye(3), atol=0)
    # 90 degrees about x sends y to z
    r = np.asarray(osc.axis_angle_matrix(jnp.array([np.pi / 2, 0.0, 0.0])))
    np.testing.assert_allclose(r @ [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], atol=1e-6)


def test_orientation_error_matches_robosuite_formula():
    # desired = Rz(a) current: the error is sin(a) about z (robosuite's small-angle vector)
    current = osc.axis_angle_matrix(jnp.array([0.4, -0.2, 0.1]))
    desired = jnp.asarray(rot_z(0.3)) @ current
    np.testing.assert_allclose(osc.orientation_error(desired, current), [0, 0, np.sin(0.3)], atol=1e-6)
    np.testing.assert_allclose(osc.orientation_error(current, current), np.zeros(3), atol=1e-7)


def arm(pos, ori, jac=None, mass=None, q=None, qd=None) -> osc.ArmState:
    """A controller view of a toy arm: by default J = [I6 | 0], M = I, at rest at the posture."""
    return osc.ArmState(
        pos=jnp.asarray(pos, dtype=jnp.float32),
        ori=jnp.asarray(ori, dtype=jnp.float32),
        jac=jnp.eye(6, 7) if jac is None else jnp.asarray(jac),
        mass=jnp.eye(7) if mass is None else jnp.asarray(mass),
        q=jnp.asarray(CFG.nullspace_posture) if q is None else jnp.asarray(q),
        qd=jnp.zeros(7) if qd is None else jnp.asarray(qd),
    )


def state_at(view: osc.ArmState, grip_sign: float = 0.0) -> osc.OSCState:
    return osc.OSCState(view.pos, view.ori, jnp.asarray(grip_sign), jnp.zeros(2), view, jnp.asarray(False))


CONSTS = osc.OSCConsts(
    site=0,
    body=0,
    qpos=np.arange(7),
    dof=np.arange(7),
    arm_act=np.arange(7),
    grip_act=np.array([7, 8]),
    torque_min=-np.array([80.0] * 5 + [12.0] * 2),
    torque_max=np.array([80.0] * 5 + [12.0] * 2),
    grip_mid=np.array([0.02, -0.02]),
    grip_half=np.array([0.02, 0.02]),
    mass_index=np.arange(49).reshape(7, 7),
    tree=None,  # the toy arm has no MuJoCo tree: these tests feed the controller its view directly
    tree_arm=np.arange(7),
)


def test_set_goal_delta_from_current_pose():
    view = arm([0.1, 0.2, 1.0], rot_z(0.5))
    goal = osc.set_goal(CFG, view, jnp.array([0.2, 0.0, 1.0, 0.0, 0.0, 0.4, -1.0]), state_at(view))
    np.testing.assert_allclose(goal.goal_pos, [0.11, 0.2, 1.05], atol=1e-6)
    np.testing.assert_allclose(goal.goal_ori, rot_z(0.7), atol=1e-6)  # R(0.2 rad about z) @ Rz(0.5)
    assert float(goal.grip_sign) == -1.0


def test_set_goal_keeps_goal_orientation_on_zero_rotation():
    # robosuite only replaces goal_ori when a rotation delta is non-zero
    state = state_at(arm([0.0, 0.0, 1.0], np.eye(3)))
    goal = osc.set_goal(CFG, arm([0.0, 0.0, 1.0], rot_z(0.5)), jnp.array([0.0] * 6 + [1.0]), state)
    np.testing.assert_allclose(goal.goal_ori, np.eye(3), atol=0)


def test_gripper_ramps_one_percent_per_substep():
    state = state_at(arm([0, 0, 1], np.eye(3)), grip_sign=1.0)
    for _ in range(30):
        ctrl, state = osc.gripper_ctrl(CFG, CONSTS, state)
    np.testing.assert_allclose(state.grip, [-0.3, 0.3], atol=1e-6)
    np.testing.assert_allclose(ctrl, [0.02 - 0.3 * 0.02, -0.02 + 0.3 * 0.02], atol=1e-7)  # closing
    for _ in range(200):
        ctrl, state = osc.gripper_ctrl(CFG, CONSTS, state)
    np.testing.assert_allclose(ctrl, [0.0, 0.0], atol=1e-7)  # clipped at fully closed


def test_arm_torques_toy_arm():
    # J = [I6 | 0], M = I: Lambda = I, the nullspace is joint 7 alone.
    view = arm([0.0, 0.0, 1.0], np.eye(3), q=np.asarray(CFG.nullspace_posture) - 0.1, qd=[0.0] * 6 + [0.2])
    state = state_at(view)._replace(goal_pos=jnp.array([0.01, 0.0, 1.0]), goal_ori=jnp.asarray(rot_z(0.02)))
    bias = jnp.arange(7.0) * 0.1
    tau = np.asarray(osc.arm_torques(CFG, CONSTS, view, bias, state))
    expected = np.asarray(bias).copy()
    expected[0] += 150.0 * 0.01  # kp x 1 cm
    expected[5] += 150.0 * np.sin(0.02)  # kp x orientation error about z
    expected[6] += 10.0 * 0.1 - 2.0 * np.sqrt(10.0) * 0.2  # nullspace posture kp, critical kv
    np.testing.assert_allclose(tau, expected, rtol=1e-5, atol=1e-5)


def test_arm_torques_clipped_to_ctrlrange():
    view = arm([0.0, 0.0, 1.0], np.eye(3))
    state = state_at(view)._replace(goal_pos=jnp.array([10.0, 0.0, 1.0]))  # 10 m away: 1500 N
    tau = np.asarray(osc.arm_torques(CFG, CONSTS, view, jnp.zeros(7), state))
    assert tau[0] == 80.0 and np.all(np.abs(tau[1:]) < 1e-6)


def test_view_uses_cache_only_while_stale(monkeypatch):
    # LIBERO's first substep after set_init_state reads the controller's cache from env.reset
    cached, fresh = arm([1.0, 0.0, 0.0], np.eye(3)), arm([0.0, 2.0, 0.0], rot_z(0.3))
    monkeypatch.setattr(osc, "arm_state", lambda mx, consts, d: fresh)
    stale = state_at(cached)._replace(stale=jnp.asarray(True))
    np.testing.assert_allclose(osc.view(None, CONSTS, None, stale).pos, [1.0, 0.0, 0.0])
    np.testing.assert_allclose(osc.view(None, CONSTS, None, stale._replace(stale=jnp.asarray(False))).pos, [0, 2, 0])
    # the first control clears the flag
    monkeypatch.setattr(osc, "arm_torques", lambda *args: jnp.zeros(7))
    monkeypatch.setattr(osc.mjx, "forward", lambda mx, d: d)
    d = types.SimpleNamespace(ctrl=jnp.zeros(9), qfrc_bias=jnp.zeros(9))
    _, after = osc.control(dataclasses.replace(CFG, arm_dynamics="forward"), CONSTS, None, d, stale)
    assert not bool(after.stale)


def test_unknown_arm_dynamics_is_refused():
    with pytest.raises(ValueError, match="expected 'tree' or 'forward'"):
        osc.OSCConfig(arm_dynamics="fast")


@pytest.mark.slow
def test_controller_matches_original_libero(tmp_path):
    from envs_mjx import crosscheck, reference

    if not reference.venv_ready():
        pytest.skip("no reference venv (python -m envs_mjx.reference --create)")
    r = crosscheck.controller_check("libero_object", 0, 0, 40, tmp_path)
    assert r["hand_error_mm_mean"] <= crosscheck.HAND_MEAN_MM, r
    assert r["hand_error_mm_max"] <= crosscheck.HAND_MAX_MM, r
    assert r["gripper_error_mm_max"] <= 1.0, r


def toy_panda_xml() -> str:
    """A 7-hinge chain with two finger slides, named as robosuite's Panda (no mesh, compiles in ms)."""
    body, close = "", ""
    for i in range(1, 8):
        axis = "0 0 1" if i % 2 else "0 1 0"
        body += (
            f'<body name="{"robot0_base" if i == 1 else f"l{i}"}" pos="0 0 0.1"><joint name="robot0_joint{i}" axis="{axis}"/>'
            f'<geom type="capsule" size="0.03 0.05" mass="{1.0 + 0.1 * i}"/>'
        )
        close += "</body>"
    fingers = "".join(
        f'<body name="f{k}" pos="0 {0.02 * s} 0.05"><joint name="gripper0_finger_joint{k}" type="slide" '
        f'axis="0 1 0" range="-0.04 0.04"/><geom type="box" size="0.01 0.01 0.02" mass="0.1"/></body>'
        for k, s in ((1, 1), (2, -1))
    )
    tail = '<site name="gripper0_grip_site" pos="0 0 0.1"/>' + fingers
    motors = "".join(
        f'<motor name="robot0_torq_j{i}" joint="robot0_joint{i}" ctrllimited="true" '
        f'ctrlrange="-{80 if i < 6 else 12} {80 if i < 6 else 12}"/>'
        for i in range(1, 8)
    )
    grips = (
        '<position name="gripper0_gripper_finger_joint1" joint="gripper0_finger_joint1" kp="1000" '
        'ctrllimited="true" ctrlrange="0 0.04"/>'
        '<position name="gripper0_gripper_finger_joint2" joint="gripper0_finger_joint2" kp="1000" '
        'ctrllimited="true" ctrlrange="-0.04 0"/>'
    )
    return (
        '<mujoco><default><geom contype="0" conaffinity="0"/><joint armature="0.1" damping="1"/></default>'
        f'<worldbody><body name="free" pos="1 0 0"><freejoint/><geom size="0.05" mass="1"/></body>'
        f"{body}{tail}{close}</worldbody><actuator>{motors}{grips}</actuator></mujoco>"
    )


def test_model_consts_reads_the_panda():
    import mujoco

    m = mujoco.MjModel.from_xml_string(toy_panda_xml())
    consts = osc.model_consts(m)
    np.testing.assert_array_equal(consts.dof, np.arange(6, 13))  # after the free joint's 6 dofs
    np.testing.assert_array_equal(consts.torque_max, [80.0] * 5 + [12.0] * 2)
    np.testing.assert_allclose(consts.grip_mid, [0.02, -0.02])
    np.testing.assert_allclose(consts.grip_half, [0.02, 0.02])
    d = mujoco.MjData(m)
    d.qpos[7:14] = CFG.nullspace_posture
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    block = np.where(consts.mass_index >= 0, d.M[np.maximum(consts.mass_index, 0)], 0.0)
    np.testing.assert_allclose(block, full[6:13, 6:13], atol=1e-12)
    assert np.abs(block - np.diag(np.diag(block))).max() > 1e-3  # the block is not diagonal


def test_model_consts_names_what_is_missing():
    import mujoco

    m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size="1"/></worldbody></mujoco>')
    with pytest.raises(ValueError, match="gripper0_grip_site"):
        osc.model_consts(m)


def robosuite_step(m, d, action: np.ndarray, goal_ori: np.ndarray, grip: np.ndarray, consts) -> tuple:
    """robosuite 1.4's env.step for OSC_POSE in NumPy on C MuJoCo (float64), as a reference."""
    import mujoco

    kp, kd = CFG.kp, CFG.kd
    dof, site = consts.dof, consts.site
    for k in range(CFG.substeps):
        mujoco.mj_forward(m, d)
        pos, rot = d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
        if k == 0:
            delta = np.clip(action[:6], -1, 1) * np.array([0.05] * 3 + [0.5] * 3)
            goal_pos = pos + delta[:3]
            if np.any(delta[3:] != 0):
                goal_ori = np.asarray(osc.axis_angle_matrix(jnp.asarray(delta[3:])), dtype=np.float64) @ rot
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, site)
        jp, jr = jp[:, dof], jr[:, dof]
        j = np.vstack([jp, jr])
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, full)
        mass = full[dof][:, dof]
        q, qd = d.qpos[consts.qpos], d.qvel[dof]
        vel = j @ qd
        err = 0.5 * sum(np.cross(rot[:, i], goal_ori[:, i]) for i in range(3))
        force, torque = kp * (goal_pos - pos) - kd * vel[:3], kp * err - kd * vel[3:]
        m_inv = np.linalg.inv(mass)
        lam = np.linalg.pinv(j @ m_inv @ j.T)
        lam_pos, lam_ori = np.linalg.pinv(jp @ m_inv @ jp.T), np.linalg.pinv(jr @ m_inv @ jr.T)
        null = np.eye(7) - m_inv @ j.T @ lam @ j
        posture = mass @ (10.0 * (np.asarray(CFG.nullspace_posture) - q) - 2 * np.sqrt(10.0) * qd)
        tau = j.T @ np.concatenate([lam_pos @ force, lam_ori @ torque]) + d.qfrc_bias[dof] + null.T @ posture
        grip = np.clip(grip + np.array([-1.0, 1.0]) * 0.01 * np.sign(action[6]), -1, 1)
        d.ctrl[consts.arm_act] = np.clip(tau, consts.torque_min, consts.torque_max)
        d.ctrl[consts.grip_act] = consts.grip_mid + consts.grip_half * grip
        mujoco.mj_step(m, d)
    mujoco.mj_kinematics(m, d)
    return goal_ori, grip


@pytest.mark.slow
def test_step_matches_robosuite_in_numpy_and_vmaps():
    """osc.step on MJX-Warp (two worlds under vmap) against robosuite's algorithm on C MuJoCo."""
    import jax
    import mujoco
    from mujoco import mjx

    m = mujoco.MjModel.from_xml_string(toy_panda_xml())
    m.opt.gravity[:] = 0.0  # the free ball would fall away; the arm is compensated either way
    consts = osc.model_consts(m)
    actions = np.array([[[0.3, -0.2, 0.5, 0.1, 0.0, -0.2, -1.0]] * 3, [[-0.4, 0.1, 0.0, 0.0, 0.2, 0.0, 1.0]] * 3])
    expected = []
    for world in actions:
        d = mujoco.MjData(m)
        d.qpos[7:14] = np.asarray(CFG.nullspace_posture) + 0.05
        mujoco.mj_forward(m, d)
        goal_ori, grip = d.site_xmat[consts.site].reshape(3, 3).copy(), np.zeros(2)
        for a in world:
            goal_ori, grip = robosuite_step(m, d, a, goal_ori, grip, consts)
        expected.append(np.concatenate([d.site_xpos[consts.site], d.qpos[14:16]]))
    mx = mjx.put_model(m, impl="warp")

    def run(acts):
        d = mjx.make_data(m, impl="warp", naconmax=8, njmax=64)
        d = mjx.forward(mx, d.replace(qpos=d.qpos.at[7:14].set(jnp.asarray(CFG.nullspace_posture) + 0.05)))
        state = osc.reset(CFG, consts, mx, d)
        for a in acts:
            d, state = osc.step(mx, d, state, a, CFG, consts)
        d = mjx.forward(mx, d)
        return jnp.concatenate([d.site_xpos[consts.site], d.qpos[14:16]])

    got = np.asarray(jax.jit(jax.vmap(run))(jnp.asarray(actions, dtype=jnp.float32)))
    moved = np.abs(np.asarray(expected)[:, :3] - np.asarray(expected)[:, None, :3]).max()
    assert moved > 0.005  # the two worlds went different ways (8.8 mm apart)
    np.testing.assert_allclose(got, np.asarray(expected), atol=2e-5)  # float32 MJX-Warp vs float64 C
