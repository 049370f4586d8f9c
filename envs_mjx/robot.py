"""Franka Panda with LIBERO's action semantics, built into an `mujoco.MjSpec`.

Kinematics are the real Panda's (link offsets and joint limits from Franka's datasheet, as in
MuJoCo Menagerie's `franka_emika_panda`); link shapes are capsule stand-ins, and only the hand and
the finger pads collide (the arm links are visual), which keeps contacts per world small.

Controller: LIBERO's OSC_POSE action (7-D in [-1, 1]: delta eef position x 0.05 m, delta axis-angle
x 0.5 rad in the world frame, gripper -1 open / +1 close) is turned into joint targets by
damped-least-squares IK on a pure-JAX forward kinematics of the arm, once per 20 Hz control step,
and tracked by stiff joint position servos with gravity compensation. Why not operational-space
torques: OSC needs the mass matrix and Jacobian every 2 ms substep; IK needs the Jacobian of a 7-link
chain once per control step, computed in closed form here without touching MJX, and position servos
are what MJX integrates most stably at a 5 ms timestep.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import rotations

# (name, parent-frame pos [m], parent-frame quat wxyz, joint range [rad]); joint axis is local z.
_S = math.sqrt(0.5)
ARM_LINKS = (
    ("link1", (0.0, 0.0, 0.333), (1.0, 0.0, 0.0, 0.0), (-2.8973, 2.8973)),
    ("link2", (0.0, 0.0, 0.0), (_S, -_S, 0.0, 0.0), (-1.7628, 1.7628)),
    ("link3", (0.0, -0.316, 0.0), (_S, _S, 0.0, 0.0), (-2.8973, 2.8973)),
    ("link4", (0.0825, 0.0, 0.0), (_S, _S, 0.0, 0.0), (-3.0718, -0.0698)),
    ("link5", (-0.0825, 0.384, 0.0), (_S, -_S, 0.0, 0.0), (-2.8973, 2.8973)),
    ("link6", (0.0, 0.0, 0.0), (_S, _S, 0.0, 0.0), (-0.0175, 3.7525)),
    ("link7", (0.088, 0.0, 0.0), (_S, _S, 0.0, 0.0), (-2.8973, 2.8973)),
)
# Flange -> hand: 0.107 m along link7 z, rotated -45 deg about z (Franka's hand mounting).
HAND_POS = (0.0, 0.0, 0.107)
HAND_QUAT = (0.9238795, 0.0, 0.0, -0.3826834)
FINGER_BASE_Z = 0.0584  # m, hand frame -> finger joint origin
FINGER_RANGE = 0.04  # m per finger; fully open jaw gap 0.08 m
TCP_Z = 0.1034  # m, hand frame -> midpoint between the finger pads (the "grip site")
LINK_MASS = (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74)  # kg, Franka's identified link masses
HAND_MASS = 0.73  # kg

# LIBERO's MountedPanda / OnTheGroundPanda init_qpos.
INIT_QPOS = (0.0, -0.161037389, 0.0, -2.44459747, 0.0, 2.2267522, math.pi / 4)


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """LIBERO OSC_POSE semantics and the servo/IK gains that realise them."""

    pos_scale: float = 0.05  # m per unit action (robosuite OSC_POSE output_max)
    rot_scale: float = 0.5  # rad per unit action
    control_hz: float = 20.0
    ik_iters: int = 3  # DLS iterations per control step on the JAX kinematics
    ik_damping: float = 0.05  # DLS lambda; keeps steps bounded near singularities
    rot_weight: float = 0.3  # m per rad: weights orientation error against position error in IK
    arm_kp: tuple[float, ...] = (12000.0, 12000.0, 10000.0, 10000.0, 6000.0, 6000.0, 6000.0)  # N m/rad
    arm_dampratio: float = 1.0  # critically damped servos
    finger_kp: float = 1000.0  # N/m
    finger_force: float = 15.0  # N per finger; enough for 3x the heaviest item, low enough not to squirt it


@dataclasses.dataclass(frozen=True)
class RobotIds:
    """Indices of the robot's pieces in the compiled model."""

    arm_qpos: np.ndarray  # (7,)
    arm_dof: np.ndarray  # (7,)
    finger_qpos: np.ndarray  # (2,) left (>= 0), right (<= 0)
    arm_act: np.ndarray  # (7,)
    finger_act: np.ndarray  # (2,)
    tcp_site: int
    hand_body: int
    finger_geoms: np.ndarray  # (2,) left pad, right pad
    hand_geoms: np.ndarray  # every collision geom of hand and fingers
    base_pos: np.ndarray  # (3,) world position of link0 [m]


def add_panda(spec: mujoco.MjSpec, base_pos, cfg: ControllerConfig = ControllerConfig()) -> None:
    """Adds the Panda (link0 at `base_pos`, facing +x) with its actuators and cameras to `spec`."""
    g = mujoco.mjtGeom
    white, grey, dark = (0.95, 0.95, 0.95, 1.0), (0.55, 0.55, 0.6, 1.0), (0.15, 0.15, 0.15, 1.0)
    base = spec.worldbody.add_body(name="link0", pos=list(base_pos))
    base.add_geom(
        type=g.mjGEOM_CYLINDER, size=[0.07, 0.07, 0], pos=[0, 0, 0.07], rgba=white, contype=0, conaffinity=0, group=1
    )
    # Visual capsules approximating each link's shell, in the link's own frame.
    shells = {
        "link1": ((0, 0, -0.19), (0, 0, -0.03), 0.065),
        "link2": ((0, 0, 0), (0, -0.15, 0), 0.065),
        "link3": ((0, 0, -0.12), (0.07, 0, -0.02), 0.06),
        "link4": ((0, 0, 0), (-0.07, 0.12, 0), 0.06),
        "link5": ((0, 0, -0.24), (0, 0.07, -0.02), 0.055),
        "link6": ((0, 0, -0.02), (0.08, 0, 0), 0.05),
        "link7": ((0, 0, -0.02), (0, 0, 0.08), 0.045),
    }
    parent = base
    for i, (name, pos, quat, rng) in enumerate(ARM_LINKS):
        body = parent.add_body(
            name=name,
            pos=list(pos),
            quat=list(quat),
            gravcomp=1.0,
            mass=LINK_MASS[i],
            inertia=[0.02, 0.02, 0.01],
            explicitinertial=True,
        )
        body.add_joint(
            name=f"joint{i + 1}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0, 0, 1],
            range=list(rng),
            armature=0.1,
            damping=1.0,
        )
        a, b, r = shells[name]
        body.add_geom(
            type=g.mjGEOM_CAPSULE,
            fromto=[*a, *b],
            size=[r, 0, 0],
            rgba=white if i % 2 == 0 else grey,
            contype=0,
            conaffinity=0,
            group=1,
            mass=0,
        )
        parent = body
    hand = parent.add_body(
        name="hand",
        pos=list(HAND_POS),
        quat=list(HAND_QUAT),
        gravcomp=1.0,
        mass=HAND_MASS,
        inertia=[0.003, 0.002, 0.002],
        explicitinertial=True,
    )
    hand.add_geom(name="hand_col", type=g.mjGEOM_BOX, size=[0.02, 0.1, 0.025], pos=[0, 0, 0.03], rgba=white, mass=0)
    hand.add_site(name="grip_site", pos=[0, 0, TCP_Z], size=[0.004, 0, 0], rgba=(1, 0, 0, 0))
    # Eye-in-hand camera: on the hand, looking along the approach axis (+z of hand), image up = +x.
    hand.add_camera(name="robot0_eye_in_hand", pos=[0.05, 0, 0], quat=[0, 0.7071068, 0.7071068, 0], fovy=75.0)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        finger = hand.add_body(
            name=f"{side}_finger",
            pos=[0, 0, FINGER_BASE_Z],
            gravcomp=1.0,
            mass=0.015,
            inertia=[1e-5, 1e-5, 1e-5],
            explicitinertial=True,
        )
        lo, hi = (0.0, FINGER_RANGE) if sign > 0 else (-FINGER_RANGE, 0.0)
        finger.add_joint(
            name=f"finger_{side}",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, 1, 0],
            range=[lo, hi],
            armature=1.0,
            damping=20.0,
        )  # robosuite: armature 1.0
        finger.add_geom(
            type=g.mjGEOM_BOX,
            size=[0.01, 0.008, 0.02],
            pos=[0, sign * 0.012, 0.02],
            rgba=grey,
            contype=0,
            conaffinity=0,
            group=1,
            mass=0,
        )
        # Pad: its inner face sits at y = q, so the jaw gap is q_left - q_right.
        finger.add_geom(
            name=f"{side}_pad",
            type=g.mjGEOM_BOX,
            size=[0.009, 0.004, 0.011],
            pos=[0, sign * 0.004, TCP_Z - FINGER_BASE_Z],
            rgba=dark,
            friction=[1.5, 0.05, 0.001],
            condim=4,
            mass=0,
            priority=1,
            solref=[0.01, 1.0],
            solimp=[0.95, 0.99, 0.001, 0.5, 2.0],
        )
    for i in range(7):
        act = spec.add_actuator(name=f"act{i + 1}", target=f"joint{i + 1}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=cfg.arm_kp[i], dampratio=cfg.arm_dampratio)
        act.ctrlrange = list(ARM_LINKS[i][3])
        act.ctrllimited = True
    for side, sign in (("left", 1.0), ("right", -1.0)):
        act = spec.add_actuator(name=f"act_finger_{side}", target=f"finger_{side}", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=cfg.finger_kp, dampratio=1.0)
        act.ctrlrange = [0.0, FINGER_RANGE] if sign > 0 else [-FINGER_RANGE, 0.0]
        act.ctrllimited = True
        act.forcerange = [-cfg.finger_force, cfg.finger_force]
        act.forcelimited = True


def robot_ids(m: mujoco.MjModel) -> RobotIds:
    """Looks the robot's pieces up by name in a compiled model."""
    jnt = [m.joint(f"joint{i + 1}") for i in range(7)]
    fingers = [m.joint(f"finger_{s}") for s in ("left", "right")]
    hand = m.body("hand").id
    bodies = {hand, m.body("left_finger").id, m.body("right_finger").id}
    hand_geoms = [i for i in range(m.ngeom) if m.geom_bodyid[i] in bodies and m.geom_contype[i]]
    return RobotIds(
        arm_qpos=np.array([j.qposadr[0] for j in jnt]),
        arm_dof=np.array([j.dofadr[0] for j in jnt]),
        finger_qpos=np.array([j.qposadr[0] for j in fingers]),
        arm_act=np.array([m.actuator(f"act{i + 1}").id for i in range(7)]),
        finger_act=np.array([m.actuator(f"act_finger_{s}").id for s in ("left", "right")]),
        tcp_site=m.site("grip_site").id,
        hand_body=hand,
        finger_geoms=np.array([m.geom("left_pad").id, m.geom("right_pad").id]),
        hand_geoms=np.array(hand_geoms),
        base_pos=np.array(m.body("link0").pos),
    )


# ---------------------------------------------------------------------------------------------
# Pure-JAX kinematics of the arm (base frame = link0 frame, world-aligned).

_LINK_POS = np.array([p for _, p, _, _ in ARM_LINKS])
_LINK_ROT = np.stack([rotations.quat_to_mat_np(np.array(q)) for _, _, q, _ in ARM_LINKS])
_HAND_ROT = rotations.quat_to_mat_np(np.array(HAND_QUAT))
JOINT_LO = np.array([r[0] for *_, r in ARM_LINKS])
JOINT_HI = np.array([r[1] for *_, r in ARM_LINKS])


def _rot_z(a):
    c, s = jnp.cos(a), jnp.sin(a)
    z, o = jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def tcp_pose(q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Grip-site pose in the base frame: position (3,) [m] and rotation matrix (3, 3), for q (7,)."""
    pos = jnp.zeros(3)
    rot = jnp.eye(3)
    for i in range(7):
        pos = pos + rot @ _LINK_POS[i]
        rot = rot @ _LINK_ROT[i] @ _rot_z(q[i])
    pos = pos + rot @ np.array(HAND_POS)
    rot = rot @ _HAND_ROT
    return pos + rot @ np.array([0.0, 0.0, TCP_Z]), rot


def ik_step(q: jax.Array, pos_goal: jax.Array, rot_goal: jax.Array, cfg: ControllerConfig) -> jax.Array:
    """Damped-least-squares IK: joint targets (7,) moving the TCP toward (pos_goal, rot_goal).

    Goals are in the base frame. Iterates `cfg.ik_iters` Gauss-Newton steps on the JAX kinematics,
    clipped to the joint limits.
    """

    def residual(q):
        p, r = tcp_pose(q)
        return jnp.concatenate([pos_goal - p, cfg.rot_weight * rotations.rot_error(rot_goal, r)])

    def body(q, _):
        e = residual(q)
        jac = -jax.jacfwd(residual)(q)  # (6, 7): d(pose)/dq
        jjt = jac @ jac.T + cfg.ik_damping**2 * jnp.eye(6)
        dq = jac.T @ jnp.linalg.solve(jjt, e)
        return jnp.clip(q + dq, JOINT_LO, JOINT_HI), None

    return jax.lax.scan(body, q, None, length=cfg.ik_iters)[0]


def gripper_target(g: jax.Array) -> jax.Array:
    """Finger targets (2,) [m] for a gripper command g in [-1, 1] (-1 open, +1 closed)."""
    opening = FINGER_RANGE * jnp.clip((1.0 - g) / 2.0, 0.0, 1.0)
    return jnp.stack([opening, -opening])
