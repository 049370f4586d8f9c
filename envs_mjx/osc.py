"""robosuite 1.4's OSC_POSE controller and Panda gripper as LIBERO configures them, in pure JAX.

LIBERO (``libero.libero.envs.env_wrapper``) builds robosuite's ``OSC_POSE`` from
``robosuite/controllers/config/osc_pose.json``: fixed impedance, kp 150, damping ratio 1, delta
control, position and orientation uncoupled, no interpolator, no position/orientation limits,
inputs [-1, 1] scaled to [-0.05, 0.05] m and [-0.5, 0.5] rad. robosuite's ``env.step`` runs 25
physics substeps of 2 ms per 20 Hz action and, before every substep, calls ``sim.forward()`` and
recomputes the torques from the fresh state (``SingleArm.control``):

    goal (once per action, ``OSC.set_goal``):
        pos_goal = eef_pos + 0.05 a[:3]
        ori_goal = R(0.5 a[3:6]) @ eef_R      (kept unchanged when a[3:6] == 0 exactly)
    torques (every substep, ``OSC.run_controller``):
        F  = kp (pos_goal - eef_pos) - kd v          (kd = 2 sqrt(kp) damping_ratio)
        Tq = kp e_ori(ori_goal, eef_R) - kd w
        tau = J^T [Lp F; Lo Tq] + qfrc_bias + N^T M (kn (q0 - q) - 2 sqrt(kn) qd),   kn = 10
        tau = clip(tau, ctrlrange)                  (``Robot.torque_limits``)
    gripper (every substep, ``PandaGripper.format_action`` / ``Manipulator.grip_action``):
        g = clip(g + [-1, 1] 0.01 sign(a[6]), -1, 1);  ctrl = mid + half_range * g

with Lp = (Jp M^-1 Jp^T)^+, Lo = (Jr M^-1 Jr^T)^+, N = I - M^-1 J^T L J, L = (J M^-1 J^T)^+, M
the arm's 7x7 block of the full mass matrix, J the 6x7 Jacobian of site ``gripper0_grip_site``
over the arm's dofs, v and w the site's linear and angular velocity (J qvel), q0 the nullspace
posture (the robot's init_qpos). The gripper's state g (2,) is robosuite's ``current_action``:
the fingers ramp at 1% of their range per substep, so a full open/close takes 100 substeps (4
control steps).

Everything here is a pure function over MJX data (``mjx.make_data(..., impl="warp")`` or JAX),
jittable and vmappable over worlds:

    consts = osc.model_consts(m, cfg)                   # from the mujoco.MjModel, once
    state = osc.libero_reset(cfg, consts, mx, mjx.forward(mx, d))  # as LIBERO after set_init_state
    d, state = osc.step(mx, d, state, action, cfg, consts)   # one 20 Hz step: 25 substeps

LIBERO quirk reproduced by :func:`libero_reset` (:func:`reset` is the clean alternative): after
``env.set_init_state`` robosuite's controller still holds its view of the arm from ``env.reset``
(init_qpos at rest) for the first control step's goal and first substep. Differences from
robosuite: float32 (MJX-Warp) instead of float64.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from envs_mjx import arm as arm_mod

__all__ = [
    "OSCConfig",
    "OSCConsts",
    "OSCState",
    "ArmState",
    "arm_mass",
    "arm_state",
    "arm_torques",
    "axis_angle_matrix",
    "control",
    "gripper_ctrl",
    "model_consts",
    "orientation_error",
    "libero_reset",
    "libero_step",
    "reset",
    "scale_action",
    "set_goal",
    "view",
    "step",
]


@dataclasses.dataclass(frozen=True)
class OSCConfig:
    """robosuite 1.4 ``OSC_POSE`` with LIBERO's settings (``controllers/config/osc_pose.json``)."""

    kp: float = 150.0  # stiffness [1/s^2]: multiplies the error before the operational-space inertia
    damping_ratio: float = 1.0  # kd = 2 sqrt(kp) damping_ratio = 24.49 [1/s]: critical damping
    input_max: float = 1.0  # action range [-1, 1] (clipped to it)
    pos_output_max: float = 0.05  # [m] per control step for a full action
    ori_output_max: float = 0.5  # [rad] per control step for a full action (axis-angle)
    nullspace_kp: float = 10.0  # [1/s^2] ``control_utils.nullspace_torques``' joint_kp, critical kv
    # [rad] LIBERO's Panda init_qpos (robosuite's Panda.init_qpos), the nullspace posture
    nullspace_posture: tuple[float, ...] = (0.0, -0.161037389, 0.0, -2.44459747, 0.0, 2.2267522, np.pi / 4)
    substeps: int = 25  # 2 ms physics substeps per 20 Hz control step
    gripper_speed: float = 0.01  # PandaGripper.speed: fraction of the command range per substep
    eef_site: str = "gripper0_grip_site"
    arm_joints: tuple[str, ...] = tuple(f"robot0_joint{i}" for i in range(1, 8))
    arm_actuators: tuple[str, ...] = tuple(f"robot0_torq_j{i}" for i in range(1, 8))
    gripper_actuators: tuple[str, ...] = ("gripper0_gripper_finger_joint1", "gripper0_gripper_finger_joint2")
    robot_root: str = "robot0_base"
    # Where the controller's view of the arm (eef pose, Jacobian, inertia, bias) comes from each
    # substep: "tree" = the robot's own rigid-body tree in JAX (envs_mjx.arm; the same quantities,
    # one full forward per substep saved), "forward" = a full ``mjx.forward`` of the scene first,
    # as robosuite's ``sim.forward()``.
    arm_dynamics: str = "tree"

    def __post_init__(self):
        if self.arm_dynamics not in ("tree", "forward"):
            raise ValueError(f"arm_dynamics {self.arm_dynamics!r}: expected 'tree' or 'forward'")

    @property
    def kd(self) -> float:
        """Damping [1/s]: 2 sqrt(kp) damping_ratio (robosuite's ``OperationalSpaceController``)."""
        return 2.0 * float(np.sqrt(self.kp)) * self.damping_ratio


class OSCConsts(NamedTuple):
    """Indices and limits read from the compiled model (:func:`model_consts`); static per scene."""

    site: int  # eef site id
    body: int  # the site's body id
    qpos: np.ndarray  # (7,) arm qpos addresses
    dof: np.ndarray  # (7,) arm dof addresses
    arm_act: np.ndarray  # (7,) arm actuator ids
    grip_act: np.ndarray  # (2,) finger actuator ids
    torque_min: np.ndarray  # (7,) [N m] arm actuators' ctrlrange (Robot.torque_limits)
    torque_max: np.ndarray  # (7,) [N m]
    grip_mid: np.ndarray  # (2,) [m] finger ctrlrange midpoints
    grip_half: np.ndarray  # (2,) [m] finger ctrlrange half widths
    mass_index: np.ndarray  # (7, 7) addresses of the arm block in the CSR mass matrix (-1: zero)
    tree: arm_mod.ArmTables  # the robot's own tree (``arm_dynamics="tree"``)
    tree_arm: np.ndarray  # (7,) positions of the arm's dofs among the tree's


class ArmState(NamedTuple):
    """What robosuite's controller reads from the sim in ``update()`` (its cached copy)."""

    pos: jax.Array  # (3,) [m] eef site position, world frame
    ori: jax.Array  # (3, 3) eef site rotation matrix
    jac: jax.Array  # (6, 7) site Jacobian over the arm's dofs: linear rows, then angular
    mass: jax.Array  # (7, 7) [kg m^2] the arm's block of the joint-space inertia
    q: jax.Array  # (7,) [rad] arm joint positions
    qd: jax.Array  # (7,) [rad/s] arm joint velocities


class OSCState(NamedTuple):
    """The controller's state between substeps (a pytree; leading batch axes under vmap)."""

    goal_pos: jax.Array  # (3,) [m] world frame
    goal_ori: jax.Array  # (3, 3) rotation matrix, world frame
    grip_sign: jax.Array  # () sign of the gripper action (-1 open, +1 close, 0 hold)
    grip: jax.Array  # (2,) PandaGripper.current_action in [-1, 1]
    cache: ArmState  # the controller's cached view of the arm (used while stale)
    stale: jax.Array  # () bool: the next substep reads ``cache`` instead of the sim (robosuite's
    #                   ``new_update`` False: right after ``env.reset``; see :func:`libero_reset`)


def model_consts(m, cfg: OSCConfig = OSCConfig()) -> OSCConsts:
    """:class:`OSCConsts` of a ``mujoco.MjModel`` holding robosuite's Panda; ValueError if it lacks one."""
    import mujoco

    def ids(kind, names):
        out = [mujoco.mj_name2id(m, kind, n) for n in names]
        missing = [n for n, i in zip(names, out) if i < 0]
        if missing:
            raise ValueError(f"model has no {kind.name[6:].lower()} {missing}; expected robosuite's Panda ({cfg})")
        return np.asarray(out, dtype=np.int32)

    site = int(ids(mujoco.mjtObj.mjOBJ_SITE, [cfg.eef_site])[0])
    joints = ids(mujoco.mjtObj.mjOBJ_JOINT, cfg.arm_joints)
    arm = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, cfg.arm_actuators)
    grip = ids(mujoco.mjtObj.mjOBJ_ACTUATOR, cfg.gripper_actuators)
    grip_range = m.actuator_ctrlrange[grip]
    dof = m.jnt_dofadr[joints].astype(np.int32)
    mass_index = np.full((len(dof), len(dof)), -1, dtype=np.int32)
    for a, i in enumerate(dof):  # M's lower triangle by rows (MuJoCo's d.M / M_rowadr / M_colind)
        for b, j in enumerate(dof):
            row, col = max(i, j), min(i, j)
            start = m.M_rowadr[row]
            hits = np.flatnonzero(m.M_colind[start : start + m.M_rownnz[row]] == col)
            if hits.size:
                mass_index[a, b] = start + hits[0]
    return OSCConsts(
        site=site,
        body=int(m.site_bodyid[site]),
        qpos=m.jnt_qposadr[joints].astype(np.int32),
        dof=dof,
        arm_act=arm,
        grip_act=grip,
        torque_min=m.actuator_ctrlrange[arm, 0].copy(),
        torque_max=m.actuator_ctrlrange[arm, 1].copy(),
        grip_mid=0.5 * (grip_range[:, 1] + grip_range[:, 0]),
        grip_half=0.5 * (grip_range[:, 1] - grip_range[:, 0]),
        mass_index=mass_index,
        tree=(tree := arm_mod.tables(m, cfg.robot_root, cfg.eef_site)),
        tree_arm=np.array([list(tree.dof).index(k) for k in dof], dtype=np.int32),
    )


# --------------------------------------------------------------------------
# Rotations (robosuite's transform_utils / control_utils)
# --------------------------------------------------------------------------


def axis_angle_matrix(vec: jax.Array) -> jax.Array:
    """Rotation matrix (3, 3) of an axis-angle vector (3,) [rad]; identity at 0
    (robosuite's ``quat2mat(axisangle2quat(vec))``, as Rodrigues' formula)."""
    angle = jnp.linalg.norm(vec)
    safe = jnp.where(angle > 0, angle, 1.0)
    k = vec / safe
    kx = jnp.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    rot = jnp.eye(3) + jnp.sin(angle) * kx + (1.0 - jnp.cos(angle)) * (kx @ kx)
    return jnp.where(angle > 0, rot, jnp.eye(3))


def orientation_error(desired: jax.Array, current: jax.Array) -> jax.Array:
    """robosuite's ``orientation_error``: 0.5 sum_i current[:, i] x desired[:, i] (3,) [rad, small
    angles], for rotation matrices (3, 3)."""
    return 0.5 * jnp.sum(jnp.cross(current.T, desired.T), axis=0)


def scale_action(cfg: OSCConfig, arm_action: jax.Array) -> jax.Array:
    """(6,) action in [-1, 1] (clipped) -> (6,) delta [m, m, m, rad, rad, rad] (``scale_action``)."""
    scale = jnp.array([cfg.pos_output_max] * 3 + [cfg.ori_output_max] * 3) / cfg.input_max
    return jnp.clip(arm_action, -cfg.input_max, cfg.input_max) * scale


# --------------------------------------------------------------------------
# Controller
# --------------------------------------------------------------------------


def arm_mass(mx, consts: OSCConsts, d) -> jax.Array:
    """The arm's (7, 7) block of the joint-space inertia of forwarded data ``d`` [kg m^2]
    (robosuite's ``mj_fullM(...)[qvel_index][:, qvel_index]``). MJX-Warp keeps M as MuJoCo's
    row-compressed lower triangle (nC,) whatever ``mjx.is_sparse`` says; a dense (nv, nv) M is
    indexed directly."""
    m_impl = d._impl.M if hasattr(d, "_impl") and hasattr(d._impl, "M") else mjx.full_m(mx, d)
    if m_impl.ndim == 2:
        return m_impl[consts.dof][:, consts.dof]
    idx = jnp.asarray(consts.mass_index)
    return jnp.where(idx >= 0, m_impl[jnp.maximum(idx, 0)], 0.0)


def arm_state(mx, consts: OSCConsts, d) -> ArmState:
    """:class:`ArmState` of forwarded data ``d`` (robosuite's ``OperationalSpaceController.update``)."""
    pos, ori = d.site_xpos[consts.site], d.site_xmat[consts.site].reshape(3, 3)
    jacp, jacr = mjx.jac(mx, d, pos, consts.body)  # (nv, 3) each
    jac = jnp.concatenate([jacp[consts.dof].T, jacr[consts.dof].T])
    return ArmState(pos, ori, jac, arm_mass(mx, consts, d), d.qpos[consts.qpos], d.qvel[consts.dof])


def tree_state(consts: OSCConsts, d) -> tuple[ArmState, jax.Array]:
    """:class:`ArmState` and the arm's ``qfrc_bias`` (7,) [N m] from ``d``'s qpos / qvel alone (the
    robot's tree, :mod:`envs_mjx.arm`): what :func:`arm_state` reads after a full forward."""
    q, qd, pos, ori, jac, mass, bias = arm_mod.dynamics(consts.tree, d.qpos, d.qvel)
    k = consts.tree_arm
    view = ArmState(pos, ori, jac[:, k], mass[np.ix_(k, k)], q[k], qd[k])
    return jax.tree.map(lambda x: x.astype(d.qpos.dtype), view), bias[k].astype(d.qpos.dtype)


def _live(cfg: OSCConfig, mx, consts: OSCConsts, d, state: OSCState) -> tuple[ArmState, jax.Array, object]:
    """The controller's view of the arm and the live bias for one substep of ``d`` (not forwarded),
    and the data to step from: with ``arm_dynamics="forward"`` the forwarded data, else ``d``."""
    if cfg.arm_dynamics == "forward":
        d = mjx.forward(mx, d)
        fresh, bias = arm_state(mx, consts, d), d.qfrc_bias[consts.dof]
    else:
        fresh, bias = tree_state(consts, d)
    return _seen(state, fresh), bias, d


def reset(cfg: OSCConfig, consts: OSCConsts, mx, d) -> OSCState:
    """Controller state whose goal is the current eef pose of forwarded data ``d``, gripper state 0
    (robosuite's ``reset_goal`` and ``GripperModel.__init__``), reading fresh state from the first
    substep on."""
    del cfg
    arm = arm_state(mx, consts, d)
    return OSCState(arm.pos, arm.ori, jnp.zeros(()), jnp.zeros(2), arm, jnp.zeros((), dtype=bool))


def libero_reset(cfg: OSCConfig, consts: OSCConsts, mx, d) -> OSCState:
    """Controller state as LIBERO leaves it after ``env.reset()`` + ``env.set_init_state(s)``, for
    forwarded data ``d`` holding state s.

    ``env.reset`` puts the arm at its init_qpos (= ``cfg.nullspace_posture``) at rest and caches the
    controller's view of it (``update(force=True)`` clears ``new_update``); ``set_init_state``
    moves the sim but not that cache, so the first control step's goal is the init_qpos pose's eef
    pose + delta, and its first substep's torques use that pose, its Jacobian, inertia, joints and
    zero velocity (only ``qfrc_bias`` is read live). A zero rotation keeps the init_qpos pose's
    orientation as the goal (openpi's no-op wait steps turn the hand toward it). The cache is taken
    at ``cfg.nullspace_posture``, which is LIBERO's init_qpos, with ``d``'s other joints (robosuite's
    has the fingers at their init_qpos; they enter only the arm block's inertia, slightly). Measured on LIBERO-Object task 0 over
    40 free-space steps: without this the hand is 5.9 mm off from the third step on (mean 5.90,
    max 6.04 mm); with it 0.001 mm mean on MJX-Warp (float32), 1e-6 mm in NumPy float64.
    """
    posture = jnp.asarray(cfg.nullspace_posture, dtype=d.qpos.dtype)
    rest = d.replace(qpos=d.qpos.at[consts.qpos].set(posture), qvel=jnp.zeros_like(d.qvel))
    arm = arm_state(mx, consts, mjx.forward(mx, rest))
    return OSCState(arm.pos, arm.ori, jnp.zeros(()), jnp.zeros(2), arm, jnp.ones((), dtype=bool))


def view(mx, consts: OSCConsts, d, state: OSCState) -> ArmState:
    """The arm state the controller sees: the cached one while ``state.stale``, else ``d``'s."""
    return _seen(state, arm_state(mx, consts, d))


def _seen(state: OSCState, fresh: ArmState) -> ArmState:
    return jax.tree.map(lambda c, f: jnp.where(state.stale, c, f), state.cache, fresh)


def set_goal(cfg: OSCConfig, arm: ArmState, action: jax.Array, state: OSCState) -> OSCState:
    """The goal of one control step (``OSC.set_goal``) from the controller's view ``arm`` (see
    :func:`view`) and ``action`` (7,):
    eef pos + scaled delta, R(scaled rotation) @ eef orientation (the previous goal orientation if
    the rotation is exactly zero, as robosuite's ``math.isclose`` check), the gripper's sign."""
    delta = scale_action(cfg, action[:6])
    new_ori = axis_angle_matrix(delta[3:]) @ arm.ori
    goal_ori = jnp.where(jnp.any(delta[3:] != 0), new_ori, state.goal_ori)
    return state._replace(goal_pos=arm.pos + delta[:3], goal_ori=goal_ori, grip_sign=jnp.sign(action[6]))


def arm_torques(cfg: OSCConfig, consts: OSCConsts, arm: ArmState, bias: jax.Array, state: OSCState) -> jax.Array:
    """OSC torques (7,) [N m] toward ``state``'s goal from the controller's view ``arm`` and the arm's
    ``qfrc_bias`` (7,) [N m], clipped to the arm actuators' ctrlrange (``OSC.run_controller`` +
    ``SingleArm.control``)."""
    j = arm.jac
    jp, jr = j[:3], j[3:]
    vel = j @ arm.qd  # (6,) site linear, angular velocity (robosuite: jac @ qvel)
    force = cfg.kp * (state.goal_pos - arm.pos) - cfg.kd * vel[:3]
    torque = cfg.kp * orientation_error(state.goal_ori, arm.ori) - cfg.kd * vel[3:]

    m_inv = jnp.linalg.inv(arm.mass)
    lam = jnp.linalg.pinv(j @ m_inv @ j.T)
    lam_pos = jnp.linalg.pinv(jp @ m_inv @ jp.T)
    lam_ori = jnp.linalg.pinv(jr @ m_inv @ jr.T)
    nullspace = jnp.eye(7) - m_inv @ j.T @ lam @ j

    tau = j.T @ jnp.concatenate([lam_pos @ force, lam_ori @ torque]) + bias
    kv = 2.0 * jnp.sqrt(cfg.nullspace_kp)
    posture = arm.mass @ (cfg.nullspace_kp * (jnp.asarray(cfg.nullspace_posture) - arm.q) - kv * arm.qd)
    tau = tau + nullspace.T @ posture
    return jnp.clip(tau, consts.torque_min, consts.torque_max)


def gripper_ctrl(cfg: OSCConfig, consts: OSCConsts, state: OSCState) -> tuple[jax.Array, OSCState]:
    """One substep of robosuite's Panda gripper: (finger ctrl (2,) [m], state with the new g)."""
    grip = jnp.clip(state.grip + jnp.array([-1.0, 1.0]) * cfg.gripper_speed * state.grip_sign, -1.0, 1.0)
    return consts.grip_mid + consts.grip_half * grip, state._replace(grip=grip)


def control(cfg: OSCConfig, consts: OSCConsts, mx, d, state: OSCState) -> tuple[jax.Array, OSCState]:
    """``d.ctrl`` (nu,) for one substep from data ``d`` (its qpos / qvel; forwarded when
    ``cfg.arm_dynamics == "forward"``), and the updated state."""
    arm, bias, d = _live(cfg, mx, consts, d, state)
    return _control(cfg, consts, d, arm, bias, state)


def _control(cfg: OSCConfig, consts: OSCConsts, d, arm: ArmState, bias, state: OSCState) -> tuple[jax.Array, OSCState]:
    tau = arm_torques(cfg, consts, arm, bias, state)
    fingers, state = gripper_ctrl(cfg, consts, state._replace(stale=jnp.zeros_like(state.stale)))
    ctrl = d.ctrl.at[consts.arm_act].set(tau.astype(d.ctrl.dtype))
    return ctrl.at[consts.grip_act].set(fingers.astype(d.ctrl.dtype)), state


def step(mx, d, state: OSCState, action: jax.Array, cfg: OSCConfig, consts: OSCConsts):
    """One 20 Hz control step: goal from ``action`` (7,), then ``cfg.substeps`` physics substeps
    (``lax.scan``), each: the controller's view of the arm (:func:`_live`) -> torques -> ``mjx.step``,
    as robosuite's ``env.step`` (``sim.forward``, ``_pre_action``, ``sim.step``). Returns (data,
    state) after the last substep; ``d`` need not be forwarded. Jit it closing over cfg and consts
    (static), e.g. ``jax.jit(lambda d, s, a: osc.step(mx, d, s, a, cfg, consts))``; vmap over d,
    state, action."""

    def substep(carry, first):
        d, state = carry
        arm, bias, d = _live(cfg, mx, consts, d, state)
        state = jax.lax.cond(first, lambda s: set_goal(cfg, arm, action, s), lambda s: s, state)
        ctrl, state = _control(cfg, consts, d, arm, bias, state)
        return (mjx.step(mx, d.replace(ctrl=ctrl)), state), None

    firsts = jnp.arange(cfg.substeps) == 0
    (d, state), _ = jax.lax.scan(substep, (d, state), firsts)
    return d, state


#: robosuite samples LIBERO's 20 Hz observables right after this many of a step's 25 substeps.
OBSERVE_SUBSTEP = 24


def libero_step(mx, d, state: OSCState, action: jax.Array, cfg: OSCConfig, consts: OSCConsts):
    """:func:`step` as LIBERO's ``env.step`` is seen from outside: (data at the end of the step,
    controller state, data after substep :data:`OBSERVE_SUBSTEP`, which holds what robosuite's
    observables read). One world; vmap it."""
    d_obs, state = step(mx, d, state, action, dataclasses.replace(cfg, substeps=OBSERVE_SUBSTEP), consts)
    d = d_obs
    for _ in range(cfg.substeps - OBSERVE_SUBSTEP):  # the rest, as step's later substeps
        ctrl, state = control(cfg, consts, mx, d, state)
        d = mjx.step(mx, d.replace(ctrl=ctrl))
    return d, state, d_obs
