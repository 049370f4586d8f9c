"""The robot's rigid-body dynamics in pure JAX: what the OSC controller reads, without a full forward.

robosuite's controller reads, every 2 ms substep, the eef site's pose and Jacobian, the arm's block
of the joint-space inertia M and the bias forces (``qfrc_bias``: gravity, Coriolis, centrifugal).
All of them depend only on the robot's own kinematic tree (its links' inertias, joint axes,
armature) and its joints' positions and velocities: objects and contacts do not enter them. On
MJX-Warp a full ``mjx.forward`` (collisions and the constraint solve of the whole scene) computes
them at about the cost of the step itself, so reading them from it doubles a substep's cost. This
module computes them from the robot's tree alone, as MuJoCo defines them:

    body poses: MuJoCo's kinematics (a hinge turns about its anchor by q - qpos0, a slide shifts
        along its axis); each body's COM frame from its inertial pose;
    J_b (6, n): the COM's linear and the body's angular Jacobian over the tree's dofs;
    M = sum_b m_b J_pb^T J_pb + J_rb^T R_b I_b R_b^T J_rb + diag(armature);
    qfrc_bias = (dM/dt) qd - d/dq (qd^T M qd / 2) + dV/dq,  V = -sum_b m_b g . com_b
        (Lagrange's equations with qdd = 0; the derivatives by JAX autodiff),

tables built once from a ``mujoco.MjModel`` (:func:`tables`), functions of (qpos, qvel) of the
whole model, jittable and vmappable. ``tests/test_arm.py`` checks them against MuJoCo.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

__all__ = ["ArmTables", "site_pose", "mass_matrix", "bias", "tables", "dynamics"]


class ArmTables(NamedTuple):
    """One robot tree of a compiled model (NumPy; static). B bodies in MuJoCo's order (parents
    first), n dofs (the tree's, in dof order)."""

    parent: np.ndarray  # (B,) index into these bodies, -1: the world (the tree's root is welded)
    pos: np.ndarray  # (B, 3) body frame in its parent's [m]
    quat: np.ndarray  # (B, 4) wxyz
    ipos: np.ndarray  # (B, 3) COM in the body frame [m]
    iquat: np.ndarray  # (B, 4) principal axes in the body frame
    mass: np.ndarray  # (B,) [kg]
    inertia: np.ndarray  # (B, 3) principal moments [kg m^2]
    joints: tuple  # per body: ((kind "hinge" | "slide", anchor (3,), axis (3,), qpos adr, dof index, qpos0), ...)
    ancestors: np.ndarray  # (B, n) bool: dof k moves body b
    qpos: np.ndarray  # (n,) the tree's qpos addresses in the model
    dof: np.ndarray  # (n,) the tree's dof addresses in the model
    armature: np.ndarray  # (n,) [kg m^2 | kg]
    gravity: np.ndarray  # (3,) [m/s^2]
    site_body: int  # index (into these bodies) of the site's body
    site_pos: np.ndarray  # (3,) site in its body's frame
    site_quat: np.ndarray  # (4,)


def tables(m: mujoco.MjModel, root: str, site: str) -> ArmTables:
    """The tree under body ``root`` (e.g. ``"robot0_base"``) and the site it reports (e.g.
    ``"gripper0_grip_site"``). ValueError when a joint is neither hinge nor slide or the site is
    not on the tree."""
    root_id = m.body(root).id
    bodies = [b for b in range(m.nbody) if m.body_rootid[b] == m.body_rootid[root_id] and _under(m, b, root_id)]
    index = {b: i for i, b in enumerate(bodies)}
    dofs, joints = [], []
    for b in bodies:
        row = []
        for j in range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b]):
            kind = {int(mujoco.mjtJoint.mjJNT_HINGE): "hinge", int(mujoco.mjtJoint.mjJNT_SLIDE): "slide"}.get(
                int(m.jnt_type[j])
            )
            if kind is None:
                raise ValueError(f"joint {m.joint(j).name}: only hinge and slide joints are supported")
            adr = int(m.jnt_qposadr[j])
            row.append((kind, m.jnt_pos[j].copy(), m.jnt_axis[j].copy(), adr, len(dofs), float(m.qpos0[adr])))
            dofs.append(int(m.jnt_dofadr[j]))
        joints.append(tuple(row))
    n = len(dofs)
    ancestors = np.zeros((len(bodies), n), dtype=bool)
    for i, b in enumerate(bodies):
        chain = b
        while chain in index:
            for joint in joints[index[chain]]:
                ancestors[i, joint[4]] = True
            chain = m.body_parentid[chain]
    site_id = m.site(site).id
    if m.site_bodyid[site_id] not in index:
        raise ValueError(f"site {site} is not on the tree under {root}")
    return ArmTables(
        parent=np.array([index.get(m.body_parentid[b], -1) for b in bodies]),
        pos=m.body_pos[bodies].copy(),
        quat=m.body_quat[bodies].copy(),
        ipos=m.body_ipos[bodies].copy(),
        iquat=m.body_iquat[bodies].copy(),
        mass=m.body_mass[bodies].copy(),
        inertia=m.body_inertia[bodies].copy(),
        joints=tuple(joints),
        ancestors=ancestors,
        qpos=np.array([j[3] for row in joints for j in row]),
        dof=np.array(dofs),
        armature=m.dof_armature[dofs].copy(),
        gravity=m.opt.gravity.copy(),
        site_body=index[int(m.site_bodyid[site_id])],
        site_pos=m.site_pos[site_id].copy(),
        site_quat=m.site_quat[site_id].copy(),
    )


def _under(m, b: int, root: int) -> bool:
    while b != root and b != 0:
        b = m.body_parentid[b]
    return b == root


def _quat_mat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axis_angle_mat(axis, angle):
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def _kinematics(t: ArmTables, q):
    """q (n,) -> body positions (B, 3), rotations (B, 3, 3), joint anchors and axes (n, 3) (world)."""
    xpos, xmat = [], []
    anchors, axes = [None] * len(t.dof), [None] * len(t.dof)
    for i, p in enumerate(t.parent):
        parent_pos = jnp.zeros(3) if p < 0 else xpos[p]
        parent_mat = jnp.eye(3) if p < 0 else xmat[p]
        pos = parent_pos + parent_mat @ t.pos[i]
        mat = parent_mat @ _quat_mat(t.quat[i])
        for kind, anchor, axis, _, k, q0 in t.joints[i]:
            world_anchor = pos + mat @ anchor
            world_axis = mat @ axis
            anchors[k], axes[k] = world_anchor, world_axis
            if kind == "hinge":
                mat = mat @ _axis_angle_mat(axis, q[k] - q0)
                pos = world_anchor - mat @ anchor
            else:
                pos = pos + world_axis * (q[k] - q0)
        xpos.append(pos)
        xmat.append(mat)
    return jnp.stack(xpos), jnp.stack(xmat), jnp.stack(anchors), jnp.stack(axes)


def _point_jacobian(t: ArmTables, anchors, axes, body: int, point):
    """(6, n) linear and angular Jacobian of a point fixed to ``body``."""
    hinge = np.array([kind == "hinge" for row in t.joints for kind, *_ in row])
    mask = jnp.asarray(t.ancestors[body], dtype=anchors.dtype)
    lin = jnp.where(hinge[:, None], jnp.cross(axes, point - anchors), axes) * mask[:, None]
    ang = jnp.where(hinge[:, None], axes, 0.0) * mask[:, None]
    return jnp.concatenate([lin.T, ang.T])


def _coms(t: ArmTables, xpos, xmat):
    com = xpos + jnp.einsum("bij,bj->bi", xmat, jnp.asarray(t.ipos, xpos.dtype))
    rot = jnp.einsum("bij,bjk->bik", xmat, jax.vmap(_quat_mat)(jnp.asarray(t.iquat, xpos.dtype)))
    return com, rot


def mass_matrix(t: ArmTables, q) -> jax.Array:
    """The tree's joint-space inertia (n, n) at q (n,) [kg m^2], armature included (MuJoCo's qM)."""
    xpos, xmat, anchors, axes = _kinematics(t, q)
    com, rot = _coms(t, xpos, xmat)
    m = jnp.diag(jnp.asarray(t.armature, q.dtype))
    for b in range(len(t.parent)):
        if not t.ancestors[b].any() or (t.mass[b] == 0.0 and not t.inertia[b].any()):
            continue  # welded to the world (the mount) or massless: no contribution
        j = _point_jacobian(t, anchors, axes, b, com[b])
        inertia = rot[b] @ jnp.diag(jnp.asarray(t.inertia[b], q.dtype)) @ rot[b].T
        m = m + t.mass[b] * j[:3].T @ j[:3] + j[3:].T @ inertia @ j[3:]
    return m


def _potential(t: ArmTables, q):
    xpos, xmat, _, _ = _kinematics(t, q)
    com, _ = _coms(t, xpos, xmat)
    return -jnp.sum(jnp.asarray(t.mass, q.dtype)[:, None] * com * jnp.asarray(t.gravity, q.dtype))


def bias(t: ArmTables, q, qd) -> jax.Array:
    """MuJoCo's ``qfrc_bias`` of the tree (n,) at q, qd (n,): Coriolis, centrifugal and gravity."""
    return _mass_and_bias(t, q, qd)[1]


def _mass_and_bias(t: ArmTables, q, qd):
    """(M, qfrc_bias) at q, qd: M comes with the derivative dM/dt that the bias needs (one jvp)."""
    m, dm = jax.jvp(lambda x: mass_matrix(t, x), (q,), (qd,))
    kinetic = jax.grad(lambda x: 0.5 * qd @ mass_matrix(t, x) @ qd)(q)
    return m, dm @ qd - kinetic + jax.grad(lambda x: _potential(t, x))(q)


def site_pose(t: ArmTables, q):
    """The site's world position (3,), rotation (3, 3) and Jacobian (6, n) at q."""
    xpos, xmat, anchors, axes = _kinematics(t, q)
    b = t.site_body
    pos = xpos[b] + xmat[b] @ jnp.asarray(t.site_pos, q.dtype)
    mat = xmat[b] @ _quat_mat(jnp.asarray(t.site_quat, q.dtype))
    return pos, mat, _point_jacobian(t, anchors, axes, b, pos)


def dynamics(t: ArmTables, qpos, qvel):
    """From the model's full qpos (nq,) and qvel (nv,): the tree's q, qd (n,), the site's pose and
    Jacobian, M (n, n) and qfrc_bias (n,)."""
    q, qd = qpos[t.qpos], qvel[t.dof]
    pos, mat, jac = site_pose(t, q)
    mass, frc = _mass_and_bias(t, q, qd)
    return q, qd, pos, mat, jac, mass, frc
