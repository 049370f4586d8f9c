"""The robot's rigid-body dynamics in pure JAX: what the OSC controller reads, without a full forward.

robosuite's controller reads, every 2 ms substep, the eef site's pose and Jacobian, the arm's block
of the joint-space inertia M and the bias forces (``qfrc_bias``: gravity, Coriolis, centrifugal).
All of them depend only on the robot's own kinematic tree (its links' inertias, joint axes,
armature) and its joints' positions and velocities: objects and contacts do not enter them. On
MJX-Warp a full ``mjx.forward`` (collisions and the constraint solve of the whole scene) computes
them at about the cost of the step itself, so reading them from it doubles a substep's cost. This
module computes them from the robot's tree alone, as MuJoCo does, from one kinematics pass:

    body poses: MuJoCo's kinematics (a hinge turns about its anchor by q - qpos0, a slide shifts
        along its axis); each dof's motion axis S_k (6,) as a spatial vector (angular, linear) at
        one reference point (the tree's root body's origin), world axes (MuJoCo's cdof); each
        body's spatial inertia I_b about that point from its mass, COM and rotated principal inertia;
    the site's Jacobian (6, n): S_k's velocity at the site, over the dofs that move it;
    M by the composite rigid body algorithm (MuJoCo's mj_crb): M_ij = S_i . Ic_b S_j, Ic_b the
        inertia of b's subtree, b the deeper of the two dofs' bodies, + diag(armature);
    qfrc_bias by recursive Newton-Euler with qdd = 0 (MuJoCo's mj_rne, flg_acc=0): forward, body
        velocities v_b = v_parent + sum_k S_k qd_k and accelerations a_b = a_parent + sum_k (v x S_k)
        qd_k from a = -g at the world; body forces f_b = I_b a_b + v_b x* (I_b v_b) (x*: the cross
        product of motion on force); backward, each dof's subtree's forces summed and projected on
        it, S_k . f. Both passes, and M's subtree sums, as products with the tree's static 0/1
        ancestry matrices (a few batched ops instead of one per body: 2x faster on CPU),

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
        # int32, JAX's index type: with int64 index arrays a jit trace that follows one in the other
        # x64 mode fails (seen on JAX 0.10.2; tests/test_arm.py runs both)
        qpos=np.array([j[3] for row in joints for j in row], dtype=np.int32),
        dof=np.array(dofs, dtype=np.int32),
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


def _quat_mat(q) -> np.ndarray:
    """(3, 3) rotation of a wxyz quaternion (NumPy, float64: the tables' constants)."""
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, dtype=np.float64))
    return out.reshape(3, 3)


def _skew(v) -> np.ndarray:
    """(3, 3) K with K u = v x u (NumPy)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _kinematics(t: ArmTables, q):
    """q (n,) -> body positions (B, 3), rotations (B, 3, 3), joint anchors and axes (n, 3) (world).
    Every constant is cast to q's dtype: JAX 0.10.2 reuses a NumPy constant's conversion across x64
    modes, so an uncast one traced in float32 first stays float32-rounded in a later float64 trace."""
    const = lambda x: jnp.asarray(x, q.dtype)  # noqa: E731
    xpos, xmat = [], []
    anchors, axes = [None] * len(t.dof), [None] * len(t.dof)
    for i, p in enumerate(t.parent):
        if p < 0:
            pos, mat = const(t.pos[i]), const(_quat_mat(t.quat[i]))
        else:
            pos, mat = xpos[p] + xmat[p] @ const(t.pos[i]), xmat[p] @ const(_quat_mat(t.quat[i]))
        for kind, anchor, axis, _, k, q0 in t.joints[i]:
            world_anchor = pos + mat @ const(anchor)
            world_axis = mat @ const(axis)
            anchors[k], axes[k] = world_anchor, world_axis
            if kind == "hinge":  # Rodrigues: I + sin(a) K + (1 - cos(a)) K^2 about the joint's axis
                angle, skew = q[k] - q0, _skew(axis)
                turn = const(np.eye(3)) + jnp.sin(angle) * const(skew) + (1.0 - jnp.cos(angle)) * const(skew @ skew)
                mat = mat @ turn
                pos = world_anchor - mat @ const(anchor)
            else:
                pos = pos + world_axis * (q[k] - q0)
        xpos.append(pos)
        xmat.append(mat)
    return jnp.stack(xpos), jnp.stack(xmat), jnp.stack(anchors), jnp.stack(axes)


def _point_jacobian(t: ArmTables, anchors, axes, body: int, point):
    """(6, n) linear and angular Jacobian of a point fixed to ``body``."""
    mask, hinge = jnp.asarray(t.ancestors[body], dtype=anchors.dtype)[:, None], _hinges(t)[:, None]
    lin = jnp.where(hinge, jnp.cross(axes, point - anchors), axes) * mask
    ang = jnp.where(hinge, axes, 0.0) * mask
    return jnp.concatenate([lin.T, ang.T])


def _hinges(t: ArmTables) -> np.ndarray:
    """(n,) bool: dof k is a hinge (else a slide)."""
    return np.array([kind == "hinge" for row in t.joints for kind, *_ in row])


def _dof_body(t: ArmTables) -> np.ndarray:
    """(n,) index of each dof's body."""
    return np.array([b for b, row in enumerate(t.joints) for _ in row], dtype=int)


def _massive(t: ArmTables) -> np.ndarray:
    """Indices of the bodies that enter M and qfrc_bias: neither welded to the world (the mount) nor
    massless."""
    moving = t.ancestors.any(axis=1)
    return np.flatnonzero(moving & ((t.mass > 0.0) | t.inertia.any(axis=1)))


class _Inertia(NamedTuple):
    """Spatial inertias about the reference point, world axes (MuJoCo's cinert); leading axes batch."""

    mass: jax.Array  # () [kg]
    moment: jax.Array  # (3,) mass * (COM - reference point) [kg m]
    rot: jax.Array  # (3, 3) rotational inertia about the reference point [kg m^2]


def _times(inertia: _Inertia, ang, lin):
    """I (ang, lin): a motion vector's momentum (torque about the point (3,), force (3,))."""
    torque = jnp.einsum("...ij,...j->...i", inertia.rot, ang) + jnp.cross(inertia.moment, lin)
    return torque, inertia.mass[..., None] * lin - jnp.cross(inertia.moment, ang)


class _Tree(NamedTuple):
    """One kinematics pass over the tree at q: what the site, M and the bias are computed from."""

    xpos: jax.Array  # (B, 3) body frames [m]
    xmat: jax.Array  # (B, 3, 3)
    anchors: jax.Array  # (n, 3) joint anchors [m]
    axes: jax.Array  # (n, 3) joint axes (unit)
    ang: jax.Array  # (n, 3) S_k's angular part (hinge: axis; slide: 0)
    lin: jax.Array  # (n, 3) S_k's linear part at the reference point (hinge: axis x (point - anchor); slide: axis)
    inertia: _Inertia  # (C,) leading: the bodies of :func:`_massive`


def _tree(t: ArmTables, q) -> _Tree:
    """Body poses, dof motion axes and body inertias at q (n,), about the root body's origin."""
    xpos, xmat, anchors, axes = _kinematics(t, q)
    point = xpos[0]  # any point will do; one on the robot has float32 round-off 3x below the world origin's
    hinge = _hinges(t)[:, None]
    ang = jnp.where(hinge, axes, 0.0)
    lin = jnp.where(hinge, jnp.cross(axes, point - anchors), axes)
    bodies = _massive(t)
    turn = jnp.stack([xmat[b] for b in bodies])  # (C, 3, 3)
    principal = np.stack([_quat_mat(t.iquat[b]) * t.inertia[b] @ _quat_mat(t.iquat[b]).T for b in bodies])
    com = jnp.stack([xpos[b] for b in bodies]) + jnp.einsum("cij,cj->ci", turn, jnp.asarray(t.ipos[bodies], q.dtype))
    offset = com - point  # (C, 3)
    parallel = jnp.sum(offset**2, -1)[:, None, None] * jnp.eye(3, dtype=q.dtype) - offset[:, :, None] * offset[:, None]
    mass = jnp.asarray(t.mass[bodies], q.dtype)
    about_com = turn @ jnp.asarray(principal, q.dtype) @ jnp.swapaxes(turn, 1, 2)
    inertia = _Inertia(mass, mass[:, None] * offset, about_com + mass[:, None, None] * parallel)  # Steiner
    return _Tree(xpos, xmat, anchors, axes, ang, lin, inertia)


def _crb(t: ArmTables, tree: _Tree, dtype) -> jax.Array:
    """M (n, n) by composite rigid bodies: Ic of dof j's body, the sum of its subtree's inertias."""
    subtree = jnp.asarray(t.ancestors[_massive(t)].T, dtype)  # (n, C): dof j moves body c
    composite = jax.tree.map(lambda x: jnp.tensordot(subtree, x, 1), tree.inertia)  # (n,) leading
    torque, force = _times(composite, tree.ang, tree.lin)  # (n, 3) each: Ic_body(j) S_j
    products = tree.ang @ torque.T + tree.lin @ force.T  # [i, j] = S_i . Ic_body(j) S_j
    deeper = t.ancestors[_dof_body(t)].T  # [i, j]: dof i moves dof j's body, so Ic_body(j) is the one of M_ij
    full = jnp.where(deeper, products, jnp.where(deeper.T, products.T, 0.0))
    return full + jnp.diag(jnp.asarray(t.armature, dtype))


def _rne(t: ArmTables, tree: _Tree, qd) -> jax.Array:
    """qfrc_bias (n,) by recursive Newton-Euler with qdd = 0 and gravity as the world's acceleration.
    The recursions are unrolled into sums over static 0/1 matrices: forward, a body's velocity is
    the sum of S_k qd_k over the dofs that move it; backward, a dof's force the sum over the bodies
    it moves."""
    bodies = _massive(t)
    moves = jnp.asarray(t.ancestors[bodies], qd.dtype)  # (C, n): dof k moves body c
    k = np.arange(len(qd))
    # [k, j]: dof j comes before k and moves k's body (the dofs of its ancestors and those before it in it)
    before = jnp.asarray(t.ancestors[_dof_body(t)] & (k[None, :] < k[:, None]), qd.dtype)
    w_k, v_k = tree.ang * qd[:, None], tree.lin * qd[:, None]  # (n, 3) each
    w_before, v_before = before @ w_k, before @ v_k  # the velocity S_k's body has before dof k moves it
    dw_k = jnp.cross(w_before, tree.ang) * qd[:, None]  # MuJoCo's cdof_dot qd: (v x S_k) qd_k
    dv_k = (jnp.cross(w_before, tree.lin) + jnp.cross(v_before, tree.ang)) * qd[:, None]
    w, v = moves @ w_k, moves @ v_k  # (C, 3) each: body velocities
    dw, dv = moves @ dw_k, moves @ dv_k - jnp.asarray(t.gravity, qd.dtype)  # accelerations, gravity as the base's
    torque, force = _times(tree.inertia, dw, dv)
    h_ang, h_lin = _times(tree.inertia, w, v)  # momentum; v x* h: MuJoCo's crossForce
    torque = torque + jnp.cross(w, h_ang) + jnp.cross(v, h_lin)
    force = force + jnp.cross(w, h_lin)
    return jnp.sum(tree.ang * (moves.T @ torque) + tree.lin * (moves.T @ force), axis=1)


def mass_matrix(t: ArmTables, q) -> jax.Array:
    """The tree's joint-space inertia (n, n) at q (n,) [kg m^2], armature included (MuJoCo's qM)."""
    return _crb(t, _tree(t, q), q.dtype)


def bias(t: ArmTables, q, qd) -> jax.Array:
    """MuJoCo's ``qfrc_bias`` of the tree (n,) at q, qd (n,): Coriolis, centrifugal and gravity."""
    return _rne(t, _tree(t, q), qd)


def _site(t: ArmTables, tree: _Tree, dtype):
    b = t.site_body
    pos = tree.xpos[b] + tree.xmat[b] @ jnp.asarray(t.site_pos, dtype)
    mat = tree.xmat[b] @ jnp.asarray(_quat_mat(t.site_quat), dtype)
    return pos, mat, _point_jacobian(t, tree.anchors, tree.axes, b, pos)


def site_pose(t: ArmTables, q):
    """The site's world position (3,), rotation (3, 3) and Jacobian (6, n) at q."""
    return _site(t, _tree(t, q), q.dtype)


def dynamics(t: ArmTables, qpos, qvel):
    """From the model's full qpos (nq,) and qvel (nv,): the tree's q, qd (n,), the site's pose and
    Jacobian, M (n, n) and qfrc_bias (n,), from one kinematics pass."""
    q, qd = qpos[t.qpos], qvel[t.dof]
    tree = _tree(t, q)
    pos, mat, jac = _site(t, tree, q.dtype)
    return q, qd, pos, mat, jac, _crb(t, tree, q.dtype), _rne(t, tree, qd)
