"""The privileged scripted expert on LIBERO's own scenes: in the port (batched, jitted) and, one
episode at a time, in the original LIBERO.

    ok, when, actions, state = libero_expert.rollout(env, episodes)     # env: LiberoEnv
    result = libero_expert.run_reference("libero_object", 0, episodes=range(5))

The expert is ``envs_mjx.expert``'s phase machine (approach, descend, close, lift, move, lower,
release, retreat; retries after an empty grasp or a dropped object), reading ground truth every
step. This module gives it LIBERO's ground truth and geometry:

- :class:`Tables` (NumPy, once per scene): each object's root body ``<o>_main``, the box of its
  collision geoms (group 0) in the body frame, which body axis points up at the initial state
  (LIBERO lays many objects on their side: a can's axis is its body y), the fixtures, robosuite's
  grip site and finger joints, the arm's tree (for the hand's velocity) and, per geom, which
  tracked body it belongs to (for ``touching``).
- :func:`privileged` (pure, batched; NumPy or JAX arrays): ``envs_mjx.env.Privileged`` from MuJoCo
  data of LIBERO's model. Object positions are the centres of their collision boxes, object
  orientations the yaw of their first horizontal box axis (what the grasp needs), the hand's pose
  and velocity the grip site's, ``touching`` from the contact list.
- :func:`task_consts`: the expert's constants from the BDDL goal. Pick-and-place goals are solved:
  ``In(object, region)`` (LIBERO-Object: into the basket, down into the region's box) and
  ``On(object, object | region)`` (onto the top face of the object's box or the region's site:
  LIBERO-Spatial's bowl on the plate, LIBERO-Goal's put-on tasks; a flat target On a table region,
  LIBERO-Goal's plate to the front of the stove, is slid there, pinched by its rim:
  :class:`Slide`), TurnOn of a knob that turns about the vertical (the stove: grasp
  its lever from above, turn the wrist; :func:`act_skill`), Open of a drawer (the hand level,
  pointing into the cabinet, pinches the handle bar from above and below and pulls) and In a
  drawer's region (:attr:`Task.chained`: open the drawer, then pick and place past the cabinet's
  front). Other goals raise :class:`UnsupportedGoal`.
- Body grasps close where the open hand has room (:func:`grasp_shift`): a flat box beside a tall
  bottle is taken off its centre, along its long side. A carried object that swings in the hand
  is not given up while both fingers touch it (:func:`make_policy`).
- A rim that leans (LIBERO-Spatial's bowl settles half off its ramekin, ~50 deg) is pinched where
  its wall stands upright, at the side of the tilt (:func:`rim_direction`, :func:`rim_shift`), and
  turned level in the hand before it is set down (:func:`level_rotation`). A lift starts slow and
  goes on at carrying speed once the object has left its support (:data:`LIFT_SLOW`).

The hand's frame is robosuite's grip site: pointing down at yaw 0 its x axis is the world's y,
and the fingers close along its x axis (``expert.TaskConsts.down`` / ``finger_axis``).

In the original LIBERO (:func:`run_reference`) the expert runs closed loop through
``envs_mjx.reference.Drive``: after each ``env.step`` the worker returns robosuite's flattened
state, which is set into a C MuJoCo ``MjData`` of the port's model (the same model as the
original's, field for field: ``python -m envs_mjx.crosscheck --scene``) with that episode's
fixture poses, and :func:`privileged` reads it as it reads the port's data.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import time
from collections.abc import Iterable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from tqdm import tqdm

from envs_mjx import arm, expert, libero_data, libero_scene, osc, reference, rotations, warp_graphs
from envs_mjx.env import Privileged
from envs_mjx.replay import NACONMAX

__all__ = [
    "RIM_CATEGORIES",
    "Tables",
    "UnsupportedGoal",
    "make_policy",
    "privileged",
    "rollout",
    "run_reference",
    "tables",
    "task_consts",
]

#: Object categories grasped by the rim (pinching one wall), not across the body.
RIM_CATEGORIES = ("akita_black_bowl", "white_bowl", "glazed_rim_porcelain_ramekin", "plate")
#: Collision geoms (robosuite: group 0; visual meshes are group 1).
COLLISION_GROUP = 0
GRIP_SITE = "gripper0_grip_site"
OSC_POS_SCALE, OSC_ROT_SCALE = osc.OSCConfig.pos_output_max, osc.OSCConfig.ori_output_max  # per full action
FINGER_JOINTS = ("gripper0_finger_joint1", "gripper0_finger_joint2")
FINGER_BODIES = ("gripper0_leftfinger", "gripper0_rightfinger")
ROBOT_BASE = "robot0_base"
HAND_BODY = "gripper0_right_gripper"  # the gripper's root: the hand, its fingers and their pads
#: Points sampled on each of the open hand's collision boxes: per axis (finger axis, across, up).
HAND_GRID = (7, 3, 3)


#: The expert's settings on LIBERO's scenes: rim grasps pinch the wall 10 mm inside the collision
#: box's edge and 18 mm below its top (LIBERO's bowls are compound boxes; at the primitive scenes'
#: 4 mm and 12 mm one finger missed the wall of a bowl on the stove, and a bowl lifted off a
#: ramekin slipped out).
CONFIG = expert.ExpertConfig(rim_inset=0.010, rim_below_top=0.018, close_on_grip=True)


class UnsupportedGoal(ValueError):
    """The task's goal is not one the scripted expert solves (several conjuncts, a door, ...)."""


class Tables(NamedTuple):
    """What :func:`privileged` reads of one LIBERO scene (NumPy; static: close over it in jit).
    K objects (LIBERO's order), F fixtures."""

    objects: tuple[str, ...]
    object_bodies: np.ndarray  # (K,) root body ids
    object_dof: np.ndarray  # (K,) dof address of each object's free joint
    box_centre: np.ndarray  # (K, 3) collision box centre in the body frame [m]
    box_axes: np.ndarray  # (K, 3) body axes (indices) along the grasp frame's x, y, z (z: up)
    box_half: np.ndarray  # (K, 3) half extents along those axes [m]
    box_up_sign: np.ndarray  # (K,) +1 or -1: the sign of body axis box_axes[:, 2] that pointed up
    fixtures: tuple[str, ...]
    fixture_bodies: np.ndarray  # (F,)
    grip_site: int
    finger_qpos: np.ndarray  # (2,)
    geom_track: np.ndarray  # (ngeom,) tracked body index (objects, fixtures, left, right finger) or -1
    tree: arm.ArmTables  # the robot, for the grip site's velocity
    obstacles: np.ndarray  # (G,) collision geoms that are not the robot's (what a finger may hit)
    obstacle_box: np.ndarray  # (G, 2, 3) each one's box in its geom frame: centre, half extents [m]
    hand_points: np.ndarray  # (P, 3) points on the open hand's collision boxes, from the grip site
    # along (finger axis, across it, world z) with the hand pointing down [m]


def _subtree(m: mujoco.MjModel, root: int) -> np.ndarray:
    """(nbody,) bool: bodies in the subtree of ``root``."""
    inside = np.zeros(m.nbody, bool)
    inside[root] = True
    for b in range(root + 1, m.nbody):  # parents come first in MuJoCo's body order
        inside[b] = inside[m.body_parentid[b]]
    return inside


def collision_box(m: mujoco.MjModel, d: mujoco.MjData, body: int) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half) of the box around the body subtree's collision geoms, in the body frame."""
    geoms = np.flatnonzero(_subtree(m, body)[m.geom_bodyid] & (m.geom_group == COLLISION_GROUP))
    if not geoms.size:
        raise ValueError(f"body {m.body(body).name!r} has no collision geoms (group {COLLISION_GROUP})")
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T  # (8, 3)
    rot, origin = d.xmat[body].reshape(3, 3), d.xpos[body]
    points = []
    for g in geoms:
        centre, half = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        world = d.geom_xpos[g] + (centre + corners * half) @ d.geom_xmat[g].reshape(3, 3).T
        points.append((world - origin) @ rot)  # into the body frame
    points = np.concatenate(points)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2, (hi - lo) / 2


def tables(scene: libero_scene.LiberoScene, init_state: np.ndarray) -> Tables:
    """:class:`Tables` of a compiled scene; ``init_state`` (1 + nq + nv) is a LIBERO initial state
    of the task, which says which body axis of each object points up."""
    m = scene.model
    d = mujoco.MjData(m)
    d.qpos[:] = init_state[1 : 1 + m.nq]
    mujoco.mj_forward(m, d)
    body = lambda name: m.body(name).id  # noqa: E731
    objects, fixtures = tuple(scene.objects), tuple(scene.fixtures)
    obj_bodies = np.array([body(f"{o}_main") for o in objects], np.int32)
    centres, halves, axes, signs, dofs = [], [], [], [], []
    for b in obj_bodies:
        if m.body_jntnum[b] < 1 or m.jnt_type[m.body_jntadr[b]] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"object body {m.body(b).name!r} has no free joint")
        centre, half = collision_box(m, d, b)
        up = int(np.argmax(np.abs(d.xmat[b].reshape(3, 3)[2])))  # the body axis nearest world z
        rest = [a for a in range(3) if a != up]
        centres.append(centre)
        axes.append([*rest, up])
        halves.append(half[[*rest, up]])
        signs.append(1.0 if d.xmat[b].reshape(3, 3)[2, up] >= 0 else -1.0)
        dofs.append(m.jnt_dofadr[m.body_jntadr[b]])
    fix_bodies = np.array([body(f"{f}_main") for f in fixtures], np.int32)
    tracked = [*obj_bodies, *fix_bodies, body(FINGER_BODIES[0]), body(FINGER_BODIES[1])]
    geom_track = np.full(m.ngeom, -1, np.int32)
    for i, b in enumerate(tracked):
        geom_track[_subtree(m, b)[m.geom_bodyid] & (geom_track < 0)] = i
    robot = _subtree(m, body(ROBOT_BASE))
    collide = (m.geom_group == COLLISION_GROUP) & ((m.geom_contype | m.geom_conaffinity) > 0)
    obstacles = np.flatnonzero(collide & ~robot[m.geom_bodyid] & (m.geom_bodyid > 0))
    cfg = osc.OSCConfig()
    return Tables(
        objects=objects,
        object_bodies=obj_bodies,
        object_dof=np.array(dofs, np.int32),
        box_centre=np.array(centres),
        box_axes=np.array(axes, np.int32),
        box_half=np.array(halves),
        box_up_sign=np.array(signs),
        fixtures=fixtures,
        fixture_bodies=fix_bodies,
        grip_site=m.site(GRIP_SITE).id,
        finger_qpos=np.array([m.jnt_qposadr[m.joint(j).id] for j in FINGER_JOINTS], np.int32),
        geom_track=geom_track,
        tree=arm.tables(m, cfg.robot_root, GRIP_SITE),
        obstacles=obstacles.astype(np.int32),
        obstacle_box=m.geom_aabb[obstacles].reshape(-1, 2, 3).copy(),
        hand_points=_hand_points(m, d),
    )


def _hand_points(m: mujoco.MjModel, home: mujoco.MjData) -> np.ndarray:
    """:attr:`Tables.hand_points` from data ``home`` at a pose with the hand pointing down (LIBERO's
    initial states): the gripper's collision boxes with its fingers opened to their limit, sampled
    on a :data:`HAND_GRID` grid each (the finger pads lie inside the fingers' boxes: skipped)."""
    d = mujoco.MjData(m)
    d.qpos[:] = home.qpos
    for name in FINGER_JOINTS:
        j = m.joint(name).id
        lo, hi = m.jnt_range[j]
        d.qpos[m.jnt_qposadr[j]] = hi if abs(hi) >= abs(lo) else lo  # open: the end away from closed (0)
    mujoco.mj_forward(m, d)
    finger = d.xaxis[m.joint(FINGER_JOINTS[0]).id]
    finger = finger / np.linalg.norm(finger)
    frame = np.stack([finger, np.cross([0.0, 0.0, 1.0], finger), [0.0, 0.0, 1.0]])  # rows: finger, across, up
    site = d.site_xpos[m.site(GRIP_SITE).id]
    pads = {m.body(f"{j}_tip").id for j in FINGER_JOINTS}
    geoms = np.flatnonzero(
        _subtree(m, m.body(HAND_BODY).id)[m.geom_bodyid]
        & (m.geom_group == COLLISION_GROUP)
        & ((m.geom_contype | m.geom_conaffinity) > 0)
    )
    grid = np.stack(np.meshgrid(*[np.linspace(-1, 1, n) for n in HAND_GRID], indexing="ij"), -1).reshape(-1, 3)
    points = []
    for g in geoms:
        if m.geom_bodyid[g] in pads:
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = frame @ (d.geom_xpos[g] + rot @ m.geom_aabb[g, :3] - site)
        half = np.abs(frame @ rot) @ m.geom_aabb[g, 3:]
        points.append(centre + grid * half)
    return np.concatenate(points)


def touching(t: Tables, geoms, world, valid, n: int):
    """(n, T, T) bool, T = K + F + 2: tracked bodies in contact, from contact rows ``geoms`` (C, 2)
    geom ids, ``world`` (C,) their world, ``valid`` (C,) bool."""
    size = len(t.objects) + len(t.fixtures) + 2
    track = jnp.asarray(t.geom_track)
    a, b = track[geoms[:, 0]], track[geoms[:, 1]]
    keep = valid & (a >= 0) & (b >= 0)
    w = jnp.where(keep, world, n)  # dropped rows go past the end
    table = jnp.zeros((n, size, size), bool)
    table = table.at[w, a, b].set(True, mode="drop")
    return table | jnp.swapaxes(table, 1, 2)


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)], axis=-1)


def privileged(t: Tables, d, contacts) -> Privileged:
    """``Privileged`` of N worlds from MuJoCo data ``d`` of LIBERO's model (fields xpos (N, nbody,
    3), xmat (N, nbody, 3, 3) or (N, nbody, 9), site_xpos, site_xmat, qpos, qvel; MJX or NumPy) and
    ``contacts`` = (geoms (C, 2), world (C,), valid (C,)): see the module docstring."""
    n = d.qpos.shape[0]
    xmat = jnp.reshape(d.xmat, (n, -1, 3, 3))
    rot = xmat[:, t.object_bodies]  # (N, K, 3, 3)
    centre = d.xpos[:, t.object_bodies] + jnp.einsum("nkij,kj->nki", rot, jnp.asarray(t.box_centre))
    first = jnp.take_along_axis(rot, jnp.asarray(t.box_axes[:, 0])[None, :, None, None], axis=3)[..., 0]
    yaw = jnp.arctan2(first[..., 1], first[..., 0])
    dof = jnp.asarray(t.object_dof)[:, None] + jnp.arange(3)
    site_mat = jnp.reshape(d.site_xmat, (n, -1, 3, 3))[:, t.grip_site]
    q, qd = d.qpos[:, t.tree.qpos], d.qvel[:, t.tree.dof]
    jac = jax.vmap(lambda q: arm.site_pose(t.tree, q)[2])(q)
    fix = d.xpos[:, t.fixture_bodies]
    fix_mat = xmat[:, t.fixture_bodies]
    return Privileged(
        obj_pos=centre,
        obj_quat=_yaw_quat(yaw),
        obj_vel=d.qvel[:, dof],
        fixture_pos=fix,
        fixture_yaw=jnp.arctan2(fix_mat[..., 1, 0], fix_mat[..., 0, 0]),
        goal_pos=jnp.zeros((n, 3)),  # set by the task: goal_position
        eef_pos=d.site_xpos[:, t.grip_site],
        eef_mat=site_mat,
        eef_vel=jnp.einsum("nij,nj->ni", jac[:, :3], qd),
        fingers=d.qpos[:, t.finger_qpos],
        touching=touching(t, *contacts, n),
    )


def mjx_contacts(d):
    """(geoms, world, valid) of MJX-Warp data's global contact buffer."""
    impl = d._impl
    geoms = impl.contact__geom
    return geoms, impl.contact__worldid, jnp.arange(geoms.shape[0]) < impl.nacon[0]


def mujoco_contacts(d: mujoco.MjData, rows: int = NACONMAX):
    """(geoms, world, valid) of one C MuJoCo data's contacts (world 0), padded to ``rows`` rows
    (a fixed shape: jit compiles once); contacts beyond it are dropped."""
    geoms = np.zeros((rows, 2), np.int32)
    n = min(d.ncon, rows)
    geoms[:n] = np.asarray(d.contact.geom[:n], np.int32).reshape(-1, 2)
    return geoms, np.zeros(rows, np.int32), np.arange(rows) < n


# --------------------------------------------------------------------------
# The task
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Task:
    """A LIBERO task as the expert sees it: its constants and where its goal is."""

    consts: expert.TaskConsts
    goal_kind: str  # "site" | "object" ("none" for a skill)
    goal_index: int  # site id, or index into Tables.objects
    # An articulation (open a drawer, turn a knob): the goal itself (goal_kind "none"), or what comes
    # before the pick-and-place (open the drawer the goal region is in); None: a pick-and-place.
    skill: Skill | None = None
    # A flat target slid along the table into its region, held by the rim, instead of carried.
    slide: Slide | None = None

    @property
    def chained(self) -> bool:
        """The skill first, then the pick-and-place (:data:`CHAIN_PHASE`)."""
        return self.skill is not None and self.goal_kind != "none"


class Skill(NamedTuple):
    """Open a drawer (``pull``) or turn a knob (``twist``): grasp a handle geom and drive a joint."""

    kind: str  # "pull" | "twist"
    geom: int  # the handle bar / knob lever
    qpos: int  # the joint's qpos address
    goal_q: float  # drive the joint to this value
    sign: float  # +1: goal_q above the joint's start, -1: below
    direction: tuple[float, float, float]  # pull: where the handle goes (world); twist: the hinge axis
    pinch: tuple[float, float]  # twist: finger axis (world xy unit); pull: (0, 0), the fingers close vertically
    offset: tuple[float, float, float]  # grip site - handle geom centre at the grasp (world) [m]
    approach_z: (
        float  # m: twist: the grip site's height while it comes over the lever (above the fixture); pull: unused
    )
    hand: tuple | None = None  # pull: the grip site's rotation (columns: its axes, world) at the grasp
    # Pull before a place into the drawer: the fixture frame's front face along the pull [m] (it
    # covers the drawer's back part: the object goes past it) and the region's half along the pull.
    frame_front: float = -np.inf
    region_half: float = 0.0
    # pull: the box of the drawer's collision geoms (world axes) from the handle's centre [m]
    drawer_box: tuple = ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))


def _hand(scene: libero_scene.LiberoScene, t: Tables, d: mujoco.MjData) -> dict:
    """The expert constants that do not depend on the goal: hand frame, robot base, surface."""
    m = scene.model
    centres = np.asarray(privileged(t, _batched(d), mujoco_contacts(d)).obj_pos[0])
    grip = d.site_xmat[t.grip_site].reshape(3, 3)
    down = np.round(grip)  # robosuite's Panda at LIBERO's home pose: x -> world y, z down
    if abs(abs(np.linalg.det(down)) - 1) > 1e-6 or down[2, 2] != -1:
        raise ValueError(f"{scene.stem}: the hand does not point down at the initial state ({grip.round(2)})")
    finger = np.round(grip.T @ d.xaxis[m.joint(FINGER_JOINTS[0]).id])
    return {
        "robot_xy": tuple(float(v) for v in d.xpos[m.body(ROBOT_BASE).id, :2]),
        # The support surface: the lowest object bottom at the initial state.
        "surface_z": float(np.min(centres[:, 2] - t.box_half[:, 2])),
        "down": tuple(map(tuple, down.tolist())),
        "finger_axis": tuple(float(v) for v in np.abs(finger)),
    }


def task_consts(scene: libero_scene.LiberoScene, t: Tables, init_state: np.ndarray) -> Task:
    """The expert's task (module docstring): a pick-and-place, or an articulation skill for an
    Open / TurnOn goal; UnsupportedGoal else."""
    spec, m = scene.spec, scene.model
    goal = spec.goal
    d = mujoco.MjData(m)
    d.qpos[:] = init_state[1 : 1 + m.nq]
    mujoco.mj_forward(m, d)
    hand = _hand(scene, t, d)
    if len(goal) == 1 and goal[0].name in ("open", "turnon"):
        consts = expert.TaskConsts(0, (0.0, 0.0, 0.0), "body", False, 0.0, None, **hand)
        return Task(consts, "none", -1, _skill(scene, d))
    if len(goal) != 1 or goal[0].name not in ("in", "on") or len(goal[0].args) != 2:
        raise UnsupportedGoal(
            f"{scene.stem}: goal {[(p.name, *p.args) for p in goal]} is not a single pick-and-place (In / On) "
            "of one object or a single Open / TurnOn; the scripted expert does not solve it yet"
        )
    what, where = goal[0].args
    skill = None
    if what not in t.objects:
        raise UnsupportedGoal(f"{scene.stem}: {what!r} is not a movable object of the scene")
    target = t.objects.index(what)
    category = spec.objects[what]
    if where in t.objects:
        goal_kind, goal_index = "object", t.objects.index(where)
        goal_half_z = float(t.box_half[goal_index, 2])
    else:
        goal_kind, goal_index = "site", m.site(where).id
        goal_half_z = float(m.site_size[goal_index, 2])
        if goal[0].name == "in":
            # In: LIBERO's in_box, whose box has the half extents |R_site @ size| in the world (a
            # drawer's region is turned: its z size, 10 cm, lies along the world's x; its height is 6 cm).
            rot = d.site_xmat[goal_index].reshape(3, 3)
            goal_half_z = float(np.abs(rot @ m.site_size[goal_index])[2])
        holder = m.site_bodyid[goal_index]
        joints = range(m.body_jntadr[holder], m.body_jntadr[holder] + m.body_jntnum[holder])
        if any(m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE for j in joints):
            skill = _drawer_skill(scene, d, goal_index)  # a region in a drawer: open it first
    consts = expert.TaskConsts(
        target=target,
        half=tuple(float(h) for h in t.box_half[target]),
        grasp="rim" if category in RIM_CATEGORIES else "body",
        # In: down into the region's box (its floor is the site's bottom face); On: onto the top
        # face of the object's box or of the region (LIBERO's SiteObject.under).
        goal_is_site=goal[0].name == "in",
        goal_half_z=goal_half_z,
        rim_dir=None,
        **hand,
    )
    slide = _slide(scene, t, target, goal_index) if skill is None and goal_kind == "site" else None
    return Task(consts, goal_kind, goal_index, skill, slide)


#: A target no taller than this [m] (its collision box) and wider on its narrow side than
#: :data:`SLIDE_MIN_WIDTH`, whose goal is a region of the table, is slid there along the table,
#: pinched by its rim, not lifted. LIBERO-Goal's plate (1.9 cm tall, 13.8 cm across; its rim a ring
#: of thin slabs rising 1.6 cm outward) slid out of the pinch as the lift began on initial states 2,
#: 3, 4 and 6 of 0-9 in the original LIBERO; slid, it reached the stove's front on all 50. Pushing it
#: from behind does not fit there: the cabinet's drawer handles, 3 to 6 cm behind the plate on the
#: line to the region, stood in the way of the hand and the wrist above it on initial states 0-3.
SLIDE_MAX_HEIGHT = 0.03
SLIDE_MIN_WIDTH = 0.08  # m: the open hand's reach (7.7 cm between robosuite's Panda pads): no body grasp
#: control steps in a phase of the slide (from the lift on) before it moves on, its tolerances
#: fixed: the hand drags the plate, and the cream cheese it pushes ahead, at ~3 mm per step, and
#: act_one's 60 (its tolerances widening meanwhile) ended the slide 20 cm along the 26 to
#: LIBERO-Goal's stove front, the plate 5 cm off the region.
SLIDE_TIMEOUT = 150


class Slide(NamedTuple):
    """Slide the target into a table region: the pick-and-place with the carry at the height where
    the target's bottom sits on the region's top (:func:`make_policy`)."""

    body: int  # the target's root body: LIBERO's On reads its origin
    site: int  # the region's site
    size: tuple[float, float, float]  # the region's size (LIBERO's SiteObject.size) [m]


def _slide(scene: libero_scene.LiberoScene, t: Tables, target: int, site: int) -> Slide | None:
    """The slide (:data:`SLIDE_MAX_HEIGHT`, :data:`SLIDE_MIN_WIDTH`) of a flat target whose goal is
    On a table region (LIBERO's ``TargetZone``: an area of the table, no parent to touch) at
    ``site``; None for any other goal."""
    from envs_mjx import libero_predicates

    m = scene.model
    (term,) = libero_predicates.build(m, scene.spec).terms
    hx, hy, hz = t.box_half[target]
    table_region = term.kind == "on_region" and term.site == site and term.contact < 0
    if not (table_region and 2 * hz <= SLIDE_MAX_HEIGHT and 2 * min(hx, hy) > SLIDE_MIN_WIDTH):
        return None
    return Slide(int(t.object_bodies[target]), int(site), tuple(float(v) for v in m.site_size[site]))


def slide_done(task: Task, d):
    """(N,) bool: LIBERO's On of the slid target on its table region (``libero_predicates.on_region``
    on its root body's origin; a table region needs no contact)."""
    from envs_mjx import libero_predicates

    sl = task.slide
    n = d.qpos.shape[0]
    site_mat = jnp.reshape(d.site_xmat, (n, -1, 3, 3))[:, sl.site]
    return libero_predicates.on_region(
        d.xpos[:, sl.body], d.site_xpos[:, sl.site], site_mat, jnp.asarray(sl.size), jnp.ones(n, bool)
    )


#: Articulation skills: how far past LIBERO's threshold to drive the joint, where the fingers go.
SKILL_MARGIN = {"pull": 0.015, "twist": 0.25}  # m, rad
HANDLE_PAD_Z = 0.01  # m the grip site sits above a knob lever's centre (twist)
#: Pull: the hand points into the drawer's front, level, its fingers pinching the handle bar from
#: above and below (a hand pointing down does not fit: the gap behind LIBERO's cabinet handles is
#: 1.6 cm, its fingers 1.4 to 2.6 cm thick along their closing axis).
PULL_PAD_DEPTH = 0.004  # m: the pads' centre lies this far behind the grip site; it goes this far past
# the bar's centre so that the pads cover the bar's depth (the fingertips stay 1 cm off the front)
PULL_RISE = 0.015  # m the grip site sits above the bar's centre: the level hand reaches 10.5 cm
# below it, and a plate before the drawer (LIBERO-Goal's, 1.8 cm tall) must pass under (the lower
# finger still opens 1.5 cm below the bar)
PULL_STANDOFF = 0.06  # m in front of the grasp along the pull: where the hand comes down, level
PULL_ABOVE = 0.10  # m above that point: the level hand comes over it at this height (over the bowls),
# and leaves at this height over the retreat point (over the opened drawer)
PULL_OVER_TOL = 0.02  # m: the hand comes down once over the standoff point (xy) within this
PULL_RETREAT = 0.10  # m back along the pull after the release
SKILL_WORK_SPEED = 0.5  # max |action| on translation while pulling or turning
RETREAT_TURN_SPEED = 0.5  # max |action| on rotation while a pull's hand turns down over the drawer: at
# full speed the grip site drifted ~6 cm, and the retreat spent ~15 steps taking it back
APPROACH_RADIUS = 0.12  # m: fixture geoms this near the grasp (xy) the hand comes over (twist)
APPROACH_ABOVE = 0.06  # m above their top


def _world_half(m: mujoco.MjModel, d: mujoco.MjData, g: int) -> np.ndarray:
    return np.abs(d.geom_xmat[g].reshape(3, 3)) @ m.geom_aabb[g, 3:]


def _skill(scene: libero_scene.LiberoScene, d: mujoco.MjData) -> Skill:
    """The Open / TurnOn goal's joint, handle and grasp (:func:`_joint_skill`)."""
    from envs_mjx import libero_predicates

    m = scene.model
    (term,) = libero_predicates.build(m, scene.spec).terms
    if term.kind != "joints" or len(term.qpos) != 1:
        raise UnsupportedGoal(f"{scene.stem}: the goal drives {len(term.qpos)} joints; the expert drives one")
    j = int(np.flatnonzero(m.jnt_qposadr == int(term.qpos[0]))[0])
    return _joint_skill(scene, d, j, term.op, term.threshold)


def _drawer_skill(scene: libero_scene.LiberoScene, d: mujoco.MjData, site: int) -> Skill:
    """The pull that opens the drawer holding region ``site`` past LIBERO's Open threshold of its
    fixture's category (``libero_predicates.ARTICULATION``); UnsupportedGoal if it is no drawer."""
    from envs_mjx import libero_predicates

    m = scene.model
    holder = m.site_bodyid[site]
    joints = list(range(m.body_jntadr[holder], m.body_jntadr[holder] + m.body_jntnum[holder]))
    slides = [j for j in joints if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE]
    root = holder
    while m.body_parentid[root] != 0:
        root = m.body_parentid[root]
    fixture = m.body(root).name.removesuffix("_main")
    rule = libero_predicates.ARTICULATION.get(scene.spec.fixtures.get(fixture, ""), {}).get("open")
    if len(slides) != 1 or len(joints) != 1 or rule is None:
        raise UnsupportedGoal(
            f"{scene.stem}: region {m.site(site).name!r} is inside a part of {fixture!r} that is no drawer the "
            "expert opens (one slide joint of a fixture with an Open threshold)"
        )
    sk = _joint_skill(scene, d, slides[0], *rule)
    pull = np.asarray(sk.direction)
    moving = np.zeros(m.nbody, bool)
    for j in range(m.njnt):
        moving |= _subtree(m, m.jnt_bodyid[j])
    frame = np.flatnonzero(
        _subtree(m, root)[m.geom_bodyid] & ~moving[m.geom_bodyid] & (m.geom_group == COLLISION_GROUP)
    )
    front = max(float(d.geom_xpos[g] @ pull + _world_half(m, d, g) @ np.abs(pull)) for g in frame)
    region_half = float(np.abs(d.site_xmat[site].reshape(3, 3).T @ pull) @ m.site_size[site])
    return sk._replace(frame_front=front, region_half=region_half)


def _joint_skill(scene: libero_scene.LiberoScene, d: mujoco.MjData, j: int, op: str, threshold: float) -> Skill:
    """Drive joint ``j`` past ``threshold`` (``op`` "<" or ">"): a slide joint by pulling its
    body's handle bar (the geom farthest along the pull) with the hand level (:data:`PULL_PAD_DEPTH`),
    a hinge about z by twisting its lever (the body's highest geom) from above."""
    m = scene.model
    qadr = int(m.jnt_qposadr[j])
    sign = -1.0 if op.startswith("<") else 1.0
    body = m.jnt_bodyid[j]
    geoms = np.flatnonzero((m.geom_bodyid == body) & (m.geom_group == COLLISION_GROUP))
    axis = d.xaxis[j].copy()
    lo, hi = m.jnt_range[j]
    root = body
    while m.body_parentid[root] != 0:
        root = m.body_parentid[root]  # the fixture's root body
    fixture = np.flatnonzero(_subtree(m, root)[m.geom_bodyid] & (m.geom_group == COLLISION_GROUP))
    if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
        kind = "pull"
        pull = sign * axis
        if abs(pull[2]) > 0.1:
            raise UnsupportedGoal(f"{scene.stem}: joint {m.joint(j).name!r} slides out of the level ({pull.round(2)})")
        pull = np.array([pull[0], pull[1], 0.0]) / np.linalg.norm(pull[:2])
        handle = int(geoms[np.argmax(d.geom_xpos[geoms] @ pull)])
        offset, direction = -PULL_PAD_DEPTH * pull + np.array([0.0, 0.0, PULL_RISE]), pull
        hand = _level_hand(scene, d, pull)
        pinch = (0.0, 0.0)  # the fingers close vertically
        approach_z = float(d.geom_xpos[handle, 2])
    elif m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE and abs(axis[2]) > 0.9:
        kind = "twist"
        tops = d.geom_xpos[geoms, 2] + np.array([_world_half(m, d, g)[2] for g in geoms])
        handle = int(geoms[np.argmax(tops)])
        half = _world_half(m, d, handle)
        pinch = (1.0, 0.0) if half[0] <= half[1] else (0.0, 1.0)
        offset, direction = np.array([0.0, 0.0, HANDLE_PAD_Z]), axis
        sign = sign * float(np.sign(axis[2]))  # the hand turns about world z
        hand = None
        approach_z = _approach_z(m, d, fixture, d.geom_xpos[handle] + offset)
    else:
        raise UnsupportedGoal(f"{scene.stem}: joint {m.joint(j).name!r} is neither a drawer slide nor a knob about z")
    goal_q = threshold + (-1 if op.startswith("<") else 1) * SKILL_MARGIN[kind]
    goal_q = float(np.clip(goal_q, lo + 1e-3, hi - 1e-3))
    corners = [d.geom_xpos[g] + sgn * _world_half(m, d, g) for g in geoms for sgn in (-1.0, 1.0)]
    box = (
        tuple((np.min(corners, 0) - d.geom_xpos[handle]).tolist()),
        tuple((np.max(corners, 0) - d.geom_xpos[handle]).tolist()),
    )
    return Skill(
        kind, handle, qadr, goal_q, sign, tuple(direction.tolist()), pinch, tuple(offset.tolist()), approach_z, hand,
        drawer_box=box,
    )  # fmt: skip


def _level_hand(scene: libero_scene.LiberoScene, d: mujoco.MjData, pull: np.ndarray) -> tuple:
    """The grip site's rotation (columns: its axes in the world) pointing level along -``pull``
    into a drawer's front, fingers closing vertically: of the two such (fingers up or down), the
    nearer the hand's at ``d``."""
    m = scene.model
    now = d.site_xmat[m.site(GRIP_SITE).id].reshape(3, 3)
    finger = now.T @ d.xaxis[m.joint(FINGER_JOINTS[0]).id]  # the finger axis in the site frame
    k = int(np.argmax(np.abs(finger)))  # the site axis the fingers close along (x for robosuite's)
    r = 1 - k  # the third axis (k is 0 or 1: z points to the fingertips)
    best, angle = None, np.inf
    for up in (1.0, -1.0):
        axes = np.zeros((3, 3))
        axes[:, 2], axes[:, k] = -pull, (0.0, 0.0, up)
        axes[:, r] = np.cross(axes[:, (r + 1) % 3], axes[:, (r + 2) % 3])
        err = np.arccos(np.clip((np.trace(now.T @ axes) - 1) / 2, -1.0, 1.0))
        if err < angle:
            best, angle = axes, err
    return tuple(map(tuple, best.tolist()))


def _approach_z(m: mujoco.MjModel, d: mujoco.MjData, geoms: np.ndarray, grasp: np.ndarray) -> float:
    """The height the hand comes over a grasp point at: above the fixture's geoms near it."""
    near = np.linalg.norm(d.geom_xpos[geoms, :2] - grasp[:2], axis=1) < APPROACH_RADIUS
    tops = d.geom_xpos[geoms, 2] + np.array([_world_half(m, d, g)[2] for g in geoms])
    return float(max(tops[near].max(initial=-np.inf) + APPROACH_ABOVE, grasp[2]))


class SkillPhase(enum.IntEnum):
    APPROACH = 0  # pull: level, PULL_STANDOFF in front of the handle; twist: above the lever
    DESCEND = 1  # onto the grasp point (pull: straight in along -pull)
    CLOSE = 2
    WORK = 3  # pull the drawer out / turn the knob
    RELEASE = 4
    RETREAT = 5  # pull: back along the pull PULL_RETREAT, then up PULL_ABOVE, turning down; twist: up
    DONE = 6


#: A chained task's pick-and-place phases: expert.Phase + this (after SkillPhase's).
CHAIN_PHASE = len(SkillPhase)


def act_skill(
    p: Privileged,
    q,
    handle,
    s: expert.ExpertState,
    k: expert.TaskConsts,
    sk: Skill,
    cfg: expert.ExpertConfig,
    leave=None,
):
    """One world's step of an articulation skill: privileged state ``p`` (unbatched), the joint's
    value ``q`` and the handle geom's centre ``handle`` (3,) -> (action (7,), new state). A pull
    leaves with the hand pointing down: ``leave`` (3, 3), the grip site's rotation that comes next
    (a chained pick-and-place's grasp: the hand turns over the opened drawer, not beside it), else
    ``k.down``."""
    eef, rot = p.eef_pos, p.eef_mat
    grasp = handle + jnp.asarray(sk.offset)
    direction = jnp.asarray(sk.direction)
    phase, timer = s.phase, s.timer
    if sk.kind == "pull":
        rot_goal = jnp.asarray(sk.hand, rot.dtype)
        hand_yaw = 0.0
        front = grasp + PULL_STANDOFF * direction
        over = jnp.linalg.norm((front - eef)[:2]) < PULL_OVER_TOL
        approach = jnp.where(over, front, front.at[2].add(PULL_ABOVE))  # over it, then down
        work = eef + 0.05 * direction
        # Out in front of the opened handle, then up; turning down once half way up.
        out = grasp + PULL_RETREAT * direction
        risen = (phase == SkillPhase.RETREAT) & (eef[2] > grasp[2] + PULL_ABOVE / 2)
        leaving = risen | ((eef - grasp) @ direction > PULL_RETREAT - PULL_OVER_TOL)
        retreat = jnp.where(leaving, out.at[2].add(PULL_ABOVE), out)
        rot_goal = jnp.where(risen, jnp.asarray(k.down if leave is None else leave, rot.dtype), rot_goal)
    else:
        down = jnp.asarray(k.down, rot.dtype)
        rel = rot @ down.T
        hand_yaw = jnp.arctan2(rel[1, 0], rel[0, 0])
        yaw_grasp = expert._yaw_for_axis(jnp.asarray(sk.pinch), hand_yaw, k)
        # While turning, the hand's yaw goal runs ahead of where it is (s.offset[0]: the yaw at the close).
        turned = s.offset[0] + sk.sign * (jnp.abs(sk.goal_q - q) + 0.3)
        yaw_goal = jnp.where(phase == SkillPhase.WORK, turned, yaw_grasp)
        cy, sy = jnp.cos(yaw_goal), jnp.sin(yaw_goal)
        rot_goal = jnp.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]) @ down
        front = approach = grasp.at[2].set(jnp.maximum(grasp[2] + cfg.hover, sk.approach_z))
        work = grasp
        retreat = front  # up over the lever
    targets = jnp.stack([approach, grasp, grasp, work, eef, retreat, eef])  # by SkillPhase
    err = targets[phase] - eef
    rot_err = jnp.linalg.norm(rotations.rot_error(rot_goal, rot))
    timeout = timer >= cfg.phase_timeout
    grow = 1.0 + timer / cfg.tol_growth
    reached = sk.sign * (q - sk.goal_q) >= 0
    # pull: the hand must be down in front of the handle; twist: over it (the height is the approach's)
    to_front = front - eef
    gap = jnp.linalg.norm(to_front) / 2 if sk.kind == "pull" else jnp.linalg.norm(to_front[:2])
    arrived = (gap < grow * cfg.reach_tol) & (rot_err < grow * cfg.rot_tol)
    nxt = phase
    nxt = jnp.where((phase == SkillPhase.APPROACH) & (arrived | timeout), SkillPhase.DESCEND, nxt)
    nxt = jnp.where(
        (phase == SkillPhase.DESCEND) & ((jnp.linalg.norm(err) < grow * cfg.descend_tol) | timeout),
        SkillPhase.CLOSE,
        nxt,
    )
    # The full count (not cfg.close_on_grip): fingers touching a handle bar on both sides still
    # slip off it under the pull until they have closed on it for longer (LIBERO-Goal 0, state 1).
    nxt = jnp.where((phase == SkillPhase.CLOSE) & (timer >= cfg.close_steps), SkillPhase.WORK, nxt)
    nxt = jnp.where((phase == SkillPhase.WORK) & reached, SkillPhase.RELEASE, nxt)
    nxt = jnp.where((phase == SkillPhase.WORK) & ~reached & timeout, SkillPhase.APPROACH, nxt)  # slipped: again
    nxt = jnp.where((phase == SkillPhase.RELEASE) & (timer >= cfg.release_steps), SkillPhase.RETREAT, nxt)
    left = jnp.linalg.norm(err) < 0.02
    if sk.kind == "pull" and leave is None:
        left = left & (rot_err < grow * cfg.rot_tol)  # and turned down
    # (before a pick-and-place, its approach goes on turning the hand on the way to the object)
    nxt = jnp.where((phase == SkillPhase.RETREAT) & (left | timeout), SkillPhase.DONE, nxt)
    closing = (phase == SkillPhase.CLOSE) & (nxt == SkillPhase.WORK)
    offset = jnp.where(closing, jnp.array([hand_yaw, 0.0, 0.0]), s.offset)
    limit = jnp.where(
        phase == SkillPhase.WORK, SKILL_WORK_SPEED, jnp.where(phase == SkillPhase.DESCEND, cfg.descend_speed, 1.0)
    )
    dpos = jnp.clip(cfg.pos_gain * err / OSC_POS_SCALE, -limit, limit)
    turn = jnp.where(phase == SkillPhase.RETREAT, RETREAT_TURN_SPEED, 1.0) if sk.kind == "pull" else 1.0
    drot = jnp.clip(cfg.rot_gain * rotations.rot_error(rot_goal, rot) / OSC_ROT_SCALE, -turn, turn)
    grip = jnp.where((phase == SkillPhase.CLOSE) | (phase == SkillPhase.WORK), 1.0, -1.0)
    action = jnp.concatenate([dpos, drot, grip[None]])
    new = expert.ExpertState(
        phase=nxt.astype(jnp.int32),
        timer=jnp.where(nxt == phase, timer + 1, 0).astype(jnp.int32),
        offset=offset,
        grasp_z=s.grasp_z,
    )
    return action, new


#: Rim grasps: the directions tried around the rim, and how much room the outer finger wants.
RIM_DIRECTIONS = 16
RIM_CLEARANCE = 0.03  # m: more room than this does not make a direction better
RIM_FINGER_OUT = 0.045  # m beyond the grasp point: the open outer finger (4 cm out, 1 cm thick)
RIM_FINGER_SIDE = (-0.01, 0.0, 0.01)  # m across the finger (it is ~2 cm wide)
RIM_FINGER_HEIGHTS = (0.0, 0.03, 0.06)  # m above the grasp point: the finger and the hand above it
RIM_TURN_COST = 0.002  # m of clearance per radian away from the robot: prefer the near wall
#: A rim whose axis leans more than this from the vertical is tilted [rad] (LIBERO-Spatial's bowl
#: on the ramekin slides half off it as it settles and leans ~50 deg on the ramekin's edge).
RIM_TILT_MIN = np.radians(10.0)
#: m of clearance per radian that a tilted rim's wall leans at the pinch: level fingers slip off a
#: leaning wall (pinched toward the robot, the tilted bowl was pushed off the ramekin, then taken
#: again), so the pinch goes where the wall stands upright, at the tilt's side, unless it is blocked.
RIM_LEAN_COST = 0.05
#: m of clearance per unit of the pinch's direction along the slide (its cosine): a plate pinched at
#: the rim ahead of its centre (the inner finger then drags it by the rim's sloping inner face)
#: slipped out of the fingers within ~8 steps of the slide, five times on LIBERO-Goal's initial
#: state 2; pinched beside it (initial states 0, 1), it slid to the region at the first grasp.
SLIDE_AHEAD_COST = 0.03
#: rad: a hand leaning this far from pointing down while it holds a rim target has turned it level
#: (level_rotation), and goes on holding it so.
LEVEL_HAND_TILT = np.radians(5.0)


def _box_distance(points, centre, mat, box):
    """Distance from points (..., P, 3) to G oriented boxes (geom pos (G, 3), mat (G, 3, 3), box
    (G, 2, 3)) -> (..., P, G), negative inside."""
    local = jnp.einsum("gji,...pgj->...pgi", mat, points[..., :, None, :] - centre) - box[:, 0]
    q = jnp.abs(local) - box[:, 1]
    return jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(jnp.max(q, axis=-1), 0.0)


def _obstacle_distance(t: Tables, d, points):
    """(distance (N, P, G) from points (N, P, 3) to every obstacle geom's box, negative inside,
    the geoms' rotations (N, G, 3, 3))."""
    g = jnp.asarray(t.obstacles)
    geom_mat = jnp.reshape(d.geom_xmat, (points.shape[0], -1, 3, 3))[:, g]
    dist = jax.vmap(_box_distance, in_axes=(0, 0, 0, None))(
        points, d.geom_xpos[:, g], geom_mat, jnp.asarray(t.obstacle_box)
    )
    return dist, geom_mat


def _rim_up(t: Tables, k: expert.TaskConsts, d):
    """(N, 3) unit: the target's rim axis, the body axis that pointed up at the initial state
    (:attr:`Tables.box_up_sign`), as it points now."""
    n = d.qpos.shape[0]
    rot = jnp.reshape(d.xmat, (n, -1, 3, 3))[:, t.object_bodies[k.target]]
    return rot[:, :, t.box_axes[k.target, 2]] * t.box_up_sign[k.target]


def rim_axis(t: Tables, k: expert.TaskConsts, d, level=False):
    """((N, 3) unit, (N,) bool): the target's rim axis (:func:`_rim_up`) and whether it leans more
    than :data:`RIM_TILT_MIN` from the vertical; world z where it does not, or where ``level``
    (N,) bool says to read it level (the rim is then read as it always was)."""
    up = _rim_up(t, k, d)
    tilted = (up[:, 2] < np.cos(RIM_TILT_MIN)) & ~jnp.asarray(level)
    return jnp.where(tilted[:, None], up, jnp.array([0.0, 0.0, 1.0])), tilted


def _rim_pads(k: expert.TaskConsts, centre, axis, u, cfg: expert.ExpertConfig):
    """(pads (N, A, 3), lean (N, A) rad): where the pads pinch the rim of the target (centre (N, 3),
    rim axis (N, 3)) at the wall whose outward normal lies along the horizontal directions u (N, A,
    2): ``rim_inset`` inside the rim's outer edge and ``rim_below_top`` below its top, along the
    tilted rim; and how far the wall leans from the vertical there (0 all round a level rim)."""
    nxy, nz = axis[:, None, :2], axis[:, None, 2:]
    along = jnp.sum(u * nxy, axis=-1, keepdims=True)  # the rim's radial direction rises by -along / nz
    radial = jnp.concatenate([u, -along / nz], axis=-1)
    radial = radial / jnp.linalg.norm(radial, axis=-1, keepdims=True)
    pads = centre[:, None] + (k.half[0] - cfg.rim_inset) * radial + (k.half[2] - cfg.rim_below_top) * axis[:, None]
    return pads, jnp.arctan2(jnp.abs(along[..., 0]), nz[..., 0])


def rim_direction(
    t: Tables, k: expert.TaskConsts, d, centre, cfg: expert.ExpertConfig = CONFIG, level=False, slide=None
):
    """(N, 2): of :data:`RIM_DIRECTIONS` directions around the target's rim (centre (N, 3)), the one
    whose outer finger and hand have the most room from every other collision geom (up to
    :data:`RIM_CLEARANCE`), nearest the robot among equals. A bowl against the stove, in a drawer
    or on a ramekin is pinched where the fingers fit. A tilted rim (:func:`rim_axis`) is pinched
    where its wall stands upright (:data:`RIM_LEAN_COST`): the directions then start at the side
    of the tilt, which the fingers, closing level, grip as they grip a level bowl's wall; where
    ``level`` (N,) bool, the rim is read level all the same (:func:`rim_axis`). A target slid along
    ``slide`` (N, 2) unit is pinched beside or behind its centre, not ahead (:data:`SLIDE_AHEAD_COST`)."""
    n = centre.shape[0]
    axis, tilted = rim_axis(t, k, d, level)
    start = jnp.where(tilted, jnp.arctan2(axis[:, 0], -axis[:, 1]), 0.0)  # (-n_y, n_x): level wall
    angle = start[:, None] + jnp.arange(RIM_DIRECTIONS) * (2 * jnp.pi / RIM_DIRECTIONS)  # (N, A)
    u = jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)  # (N, A, 2)
    pads, lean = _rim_pads(k, centre, axis, u, cfg)
    side = jnp.stack([-u[..., 1], u[..., 0]], axis=-1)  # (N, A, 2) across the finger
    across = jnp.asarray(RIM_FINGER_SIDE)
    xy = pads[:, :, None, :2] + RIM_FINGER_OUT * u[:, :, None] + across[:, None] * side[:, :, None]  # (N, A, S, 2)
    heights = jnp.asarray(RIM_FINGER_HEIGHTS)
    shape = (n, RIM_DIRECTIONS, len(RIM_FINGER_SIDE), len(RIM_FINGER_HEIGHTS))
    points = jnp.concatenate(
        [
            jnp.broadcast_to(xy[:, :, :, None], (*shape, 2)),
            jnp.broadcast_to((pads[:, :, None, None, 2] + heights)[..., None], (*shape, 1)),
        ],
        axis=-1,
    ).reshape(n, -1, 3)
    dist, _ = _obstacle_distance(t, d, points)
    own = jnp.asarray(t.geom_track[t.obstacles] == k.target)  # the target's own geoms never block
    dist = jnp.where(own, jnp.inf, dist).reshape(n, RIM_DIRECTIONS, -1).min(axis=-1)  # (N, A)
    to_robot = jnp.asarray(k.robot_xy) - centre[:, :2]
    turn = jnp.abs(jnp.angle(jnp.exp(1j * (angle - jnp.arctan2(to_robot[:, 1], to_robot[:, 0])[:, None]))))
    score = jnp.minimum(dist, RIM_CLEARANCE) - RIM_TURN_COST * turn - RIM_LEAN_COST * lean
    if slide is not None:
        score = score - SLIDE_AHEAD_COST * jnp.maximum(jnp.einsum("nai,ni->na", u, slide), 0.0)
    return jnp.take_along_axis(u, jnp.argmax(score, axis=-1)[:, None, None], axis=1)[:, 0]


def level_rotation(
    t: Tables, k: expert.TaskConsts, d, priv: Privileged, state: expert.ExpertState, cfg: expert.ExpertConfig = CONFIG
):
    """((N, 3) rotation action, (N,) bool where it replaces ``expert.act_one``'s): from the carry on
    (``state``: this step's; MOVE to RETREAT), the hand turns a rim target level (the rotation
    taking its rim axis to world z, at act_one's carrying half gain) where it leans more than
    :data:`RIM_TILT_MIN` in the hand, or where the hand already leans more than
    :data:`LEVEL_HAND_TILT` (it turned such a target level: it holds that pose to the end). A bowl
    taken at its tilted wall is set down level, where it stays (set down leaning, it fell flat 3 cm
    off the plate's centre, past LIBERO's On). Not while it is lifted: turned on its support it was
    pried out of the fingers, and the hand turning drifted ~9 cm, which the lift (it holds the
    hand's xy where it is) does not take back."""
    up = _rim_up(t, k, d)
    hand_tilt = jnp.arccos(jnp.clip(-priv.eef_mat[:, 2, 2], -1.0, 1.0))  # the hand points down at 0
    leans = (up[:, 2] < np.cos(RIM_TILT_MIN)) | (hand_tilt > LEVEL_HAND_TILT)
    on = (state.phase >= expert.Phase.MOVE) & (state.phase <= expert.Phase.RETREAT) & leans
    turn = jnp.cross(up, jnp.array([0.0, 0.0, 1.0]))  # about up x z, by the angle between them
    sin = jnp.linalg.norm(turn, axis=-1, keepdims=True)
    rotvec = turn * jnp.arctan2(sin, up[:, 2:]) / jnp.maximum(sin, 1e-9)
    return 0.5 * jnp.clip(cfg.rot_gain * rotvec / OSC_ROT_SCALE, -1.0, 1.0), on


def rim_shift(t: Tables, k: expert.TaskConsts, d, centre, u, cfg: expert.ExpertConfig = CONFIG):
    """(N, 3): what moves ``expert.act_one``'s rim grasp point (``rim_inset`` in from the target's
    box edge along u (N, 2), ``rim_below_top`` below its top: a level rim's) onto a tilted rim's
    (:func:`_rim_pads`); zero where the rim is level."""
    axis, tilted = rim_axis(t, k, d)
    pads, _ = _rim_pads(k, centre, axis, u[:, None], cfg)
    level = centre + jnp.concatenate(
        [(k.half[0] - cfg.rim_inset) * u, jnp.full_like(u[:, :1], k.half[2] - cfg.rim_below_top)], -1
    )
    return jnp.where(tilted[:, None], pads[:, 0] - level, 0.0)


#: Body grasps: where along the target's long side the fingers may close, and how that is chosen.
GRASP_SHIFTS = 9  # candidate grasp points, evenly from one end of the allowed range to the other
GRASP_PAD_HALF = 0.01  # m: half a finger pad's width (~1.6 cm), which stays on the object
GRASP_CLEARANCE = 0.02  # m: more room than this around the hand does not make a grasp point better
GRASP_SHIFT_COST = 0.2  # m of clearance per m off the centre: prefer the centre among equals
GRASP_SUPPORT = 0.005  # m: geoms whose top is this little above the target's bottom carry it
GRASP_BELOW_TOP = 0.035  # m below the object's top: expert.act_one's body grasp height


def grasp_shift(t: Tables, k: expert.TaskConsts, d, centre, yaw):
    """(N, 3): where along its long side (world xy) a body grasp pinches the target (centre (N, 3),
    yaw (N,) of its first box axis), from its centre: of :data:`GRASP_SHIFTS` points, the one whose
    open hand (:attr:`Tables.hand_points`) has the most room from every other collision geom (up to
    :data:`GRASP_CLEARANCE`) but what carries the target, nearest the centre among equals. A flat
    box beside a tall bottle is taken at its far end, where the hand clears the bottle. Only an
    elongated footprint is shifted (by at most its long half minus its narrow half: a can is not
    pinched off-centre), keeping the pads on the object."""
    n = centre.shape[0]
    hx, hy, hz = k.half
    narrow, long_ = (hy, hx) if hy <= hx else (hx, hy)
    reach = max(0.0, min(long_ - narrow, long_ - GRASP_PAD_HALF))
    c, sn = jnp.cos(yaw), jnp.sin(yaw)
    ax = jnp.stack([c, sn], axis=-1)  # (N, 2) the box's first axis
    ay = jnp.stack([-sn, c], axis=-1)
    finger, along = (ay, ax) if hy <= hx else (ax, ay)  # as expert.act_one closes: across the narrow side
    shifts = jnp.linspace(-reach, reach, GRASP_SHIFTS)  # (S,)
    grasp_z = jnp.maximum(centre[:, 2], centre[:, 2] + hz - GRASP_BELOW_TOP)
    base = jnp.concatenate([centre[:, :2], grasp_z[:, None]], axis=-1)  # (N, 3)
    across = jnp.stack([-finger[:, 1], finger[:, 0]], axis=-1)
    hp = jnp.asarray(t.hand_points)
    offset_xy = hp[:, 0, None] * finger[:, None] + hp[:, 1, None] * across[:, None]  # (N, P, 2)
    hand = jnp.concatenate([offset_xy, jnp.broadcast_to(hp[:, 2], (n, hp.shape[0]))[..., None]], axis=-1)
    move = jnp.concatenate([shifts[None, :, None] * along[:, None], jnp.zeros((n, GRASP_SHIFTS, 1))], axis=-1)
    points = (base[:, None, None] + move[:, :, None] + hand[:, None]).reshape(n, -1, 3)  # (N, S * P, 3)
    dist, geom_mat = _obstacle_distance(t, d, points)
    g, box = jnp.asarray(t.obstacles), jnp.asarray(t.obstacle_box)
    top = d.geom_xpos[:, g, 2] + jnp.einsum("ngj,gj->ng", geom_mat[:, :, 2], box[:, 0])
    top = top + jnp.einsum("ngj,gj->ng", jnp.abs(geom_mat[:, :, 2]), box[:, 1])
    ignore = jnp.asarray(t.geom_track[t.obstacles] == k.target) | (top < (centre[:, 2] - hz + GRASP_SUPPORT)[:, None])
    dist = jnp.where(ignore[:, None], jnp.inf, dist).reshape(n, GRASP_SHIFTS, -1).min(axis=-1)  # (N, S)
    score = jnp.minimum(dist, GRASP_CLEARANCE) - GRASP_SHIFT_COST * jnp.abs(shifts)
    best = shifts[jnp.argmax(score, axis=-1)]
    return jnp.concatenate([best[:, None] * along, jnp.zeros((n, 1))], axis=-1)


def _still_held(t: Tables, k: expert.TaskConsts, priv: Privileged, state: expert.ExpertState, new: expert.ExpertState):
    """``new`` (expert.act_one's next state) unless it gave the carried target up as lost while
    both fingers still touch it: a bowl pinched by its wall swings about the pinch while carried,
    moving its centre past ``lost_dist`` from where the grasp held it (LIBERO-Spatial's bowl out of
    the drawer). Then the carry goes on, from where the target now sits in the hand. Not while it
    is lifted: an object sliding out of the fingers then is a poor grasp, better taken again."""
    left = len(t.objects) + len(t.fixtures)
    held = priv.touching[:, k.target, left] & priv.touching[:, k.target, left + 1]
    carrying = (state.phase == expert.Phase.MOVE) | (state.phase == expert.Phase.LOWER)
    keep = carrying & (new.phase == expert.Phase.APPROACH) & held
    offset = priv.obj_pos[:, k.target] - priv.eef_pos
    return new.replace(
        phase=jnp.where(keep, state.phase, new.phase),
        timer=jnp.where(keep, state.timer + 1, new.timer),
        offset=jnp.where(keep[:, None], offset, new.offset),
    )


def _slide_out(sk: Skill, k: expert.TaskConsts, d, priv: Privileged, phase, cfg: expert.ExpertConfig):
    """(N, 2): the action's xy added while the target is lifted (``phase``: expert.Phase) from under
    the opened drawer (its footprint over the target's, its bottom above the target's top): out
    along the pull until the target clears the drawer's front, so that it does not rise into it."""
    obj, r = priv.obj_pos[:, k.target], max(k.half[:2])
    handle = d.geom_xpos[:, sk.geom]
    lo, hi = handle + jnp.asarray(sk.drawer_box[0]), handle + jnp.asarray(sk.drawer_box[1])
    pull = jnp.asarray(sk.direction)
    over = jnp.all((obj[:, :2] + r > lo[:, :2]) & (obj[:, :2] - r < hi[:, :2]), axis=-1)
    below = obj[:, 2] + k.half[2] < lo[:, 2]
    front = jnp.max(jnp.stack([lo, hi], -1) * pull[None, :, None], axis=-1).sum(-1)  # the box's front along the pull
    need = front + DRAWER_PLACE_MARGIN - (obj @ pull - r)
    slide = (phase == expert.Phase.LIFT) & over & below & (need > 0)
    speed = jnp.clip(cfg.pos_gain * need / OSC_POS_SCALE, 0.0, cfg.carry_speed)
    return jnp.where(slide, speed, 0.0)[:, None] * pull[:2]


def _grasp_axis(task: Task, priv: Privileged):
    """(N, 2): the world axis the fingers close along on the task's target (``expert.act_one``'s):
    a rim grasp's direction (``priv.rim_dir``), else the narrow horizontal axis of the body."""
    k = task.consts
    if k.grasp == "rim":
        return priv.rim_dir
    yaw = rotations.quat_yaw(priv.obj_quat[:, k.target])
    c, sn = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.stack([-sn, c], -1) if k.half[1] <= k.half[0] else jnp.stack([c, sn], -1)


DRAWER_PLACE_MARGIN = 0.01  # m: between an object placed in a drawer and the cabinet's frame
#: m above the grasp: the lift goes at ``lift_speed`` (slow: a fast start makes rim grasps slip)
#: up to here, where the object has left its support and the grasp holds its weight, then at
#: ``carry_speed``, as the carry does (LIBERO-Goal's bowl rises 21 cm over the opened drawer).
LIFT_SLOW = 0.03


def goal_position(
    task: Task, d, priv: Privileged, t: Tables | None = None, cfg: expert.ExpertConfig = CONFIG, held=False
) -> Privileged:
    """``priv`` with ``goal_pos`` (N, 3) (the goal site's position or the goal object's centre)
    and, for a rim grasp when ``t`` is given, ``rim_dir`` (:func:`rim_direction`; read level
    where ``held`` (N,) bool: the expert carries the target, make_policy)."""
    if task.chained and task.skill.kind == "pull":
        # Into a drawer: past the frame's front by the object's half, inside the region (a drawer
        # the hand pushed back a little while it went for the object still takes it).
        sk, site = task.skill, d.site_xpos[:, task.goal_index]
        pull, half = jnp.asarray(sk.direction), max(task.consts.half[:2])
        past = jnp.clip(
            sk.frame_front + half + DRAWER_PLACE_MARGIN - site @ pull, 0.0, sk.region_half - DRAWER_PLACE_MARGIN
        )
        priv = priv.replace(goal_pos=site + past[:, None] * pull)
    elif task.goal_kind == "site":
        priv = priv.replace(goal_pos=d.site_xpos[:, task.goal_index])
    else:
        priv = priv.replace(goal_pos=priv.obj_pos[:, task.goal_index])
    if t is not None and task.consts.grasp == "rim":
        centre = priv.obj_pos[:, task.consts.target]
        slide = None
        if task.slide is not None:
            to_goal = (priv.goal_pos - centre)[:, :2]
            slide = to_goal / jnp.maximum(jnp.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-9)
        priv = priv.replace(rim_dir=rim_direction(t, task.consts, d, centre, cfg, held, slide))
    return priv


def _batched(d: mujoco.MjData):
    """One C MuJoCo data as a batch of one (the fields :func:`privileged` reads)."""
    fields = ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "qpos", "qvel")
    return _Data(**{f: np.asarray(getattr(d, f))[None] for f in fields})


class _Data(NamedTuple):
    xpos: np.ndarray
    xmat: np.ndarray
    geom_xpos: np.ndarray
    geom_xmat: np.ndarray
    site_xpos: np.ndarray
    site_xmat: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray


def pretend_held(k: expert.TaskConsts, priv: Privileged, state: expert.ExpertState, held) -> Privileged:
    """``priv`` with the target, in worlds ``held`` (N,) bool, where it would be in the hand: at the
    grip site plus the offset of the last grasp (``state.offset``). The expert then carries, lowers
    and releases as if it held it (``train.demos``' commanded place: it goes through the motions of
    a place whatever the hand holds) and sees nothing lost to retry for."""
    pos = priv.obj_pos[:, k.target]
    fake = jnp.where(held[:, None], priv.eef_pos + state.offset, pos)
    return priv.replace(obj_pos=priv.obj_pos.at[:, k.target].set(fake))


def make_policy(t: Tables, task: Task, cfg: expert.ExpertConfig = CONFIG):
    """``act(d, contacts, expert_state) -> (actions (N, 7), expert_state)``, jitted. A chained task's
    phase runs through :class:`SkillPhase`, then ``expert.Phase`` + :data:`CHAIN_PHASE`. A
    pick-and-place that is no slide also takes ``held`` (N,) bool: those worlds act as if the target
    were in the hand (:func:`pretend_held`)."""
    k = task.consts
    place = jax.vmap(lambda p, s: expert.act_one(p, s, k, cfg))
    if task.slide is not None:
        # From the lift on, a slide's carry and place heights are where the target's bottom sits on
        # the region's top: no hover or clearance above it, no support surface below; the carry
        # goes on until the hand is where it puts the target on the region (SLIDE_TIMEOUT).
        slide_cfg = dataclasses.replace(
            cfg, hover=0.0, lift_clearance=0.0, place_clearance=0.0, tol_growth=0, phase_timeout=SLIDE_TIMEOUT
        )
        slide_k = dataclasses.replace(k, surface_z=-np.inf)
        place_slide = jax.vmap(lambda p, s: expert.act_one(p, s, slide_k, slide_cfg))
    # The same, lifting at carrying speed: once the lifted object has left its support (LIFT_SLOW).
    fast = dataclasses.replace(cfg, lift_speed=cfg.carry_speed)
    place_fast = jax.vmap(lambda p, s: expert.act_one(p, s, k, fast)[0])

    def carrying(phase):
        """(N,) bool: from the lift on (``phase``: expert.Phase), where act_one's hand follows the
        rim direction's yaw but no longer aims at it: the rim is read level then, as it always was
        (read tilted, a bowl sagging 10 deg in the hand made the direction jump about, and the hand
        turning after it wrenched the bowl out of the fingers)."""
        return phase >= expert.Phase.LIFT

    def pick_and_place(d, priv, state: expert.ExpertState):
        """``priv``: with the goal (:func:`goal_position`)."""
        # Up to the close the expert aims at a grasp point of ours as if it were the target's centre
        # (a body grasp's grasp_shift, a tilted rim's rim_shift); from the grasp on, the object's
        # offset in the hand is its centre's again.
        aiming = (state.phase <= expert.Phase.CLOSE)[:, None]
        centre = priv.obj_pos[:, k.target]

        def aim():
            if k.grasp == "rim":
                return rim_shift(t, k, d, centre, priv.rim_dir, cfg)
            return grasp_shift(t, k, d, centre, rotations.quat_yaw(priv.obj_quat[:, k.target]))

        # Skipped once no world aims any more: the search over grasp points is the costly part.
        shift = jnp.where(aiming, jax.lax.cond(jnp.any(aiming), aim, lambda: jnp.zeros_like(centre)), 0.0)
        aimed = priv.replace(obj_pos=priv.obj_pos.at[:, k.target].add(shift))
        if k.grasp == "rim":
            # A held rim target that leans (taken at its tilted wall): the hand keeps its yaw (the
            # rim read level points elsewhere, and turning to it wrenched the bowl off its ramekin).
            finger = jnp.einsum("nij,j->ni", priv.eef_mat, jnp.asarray(k.finger_axis))[:, :2]
            finger = finger / jnp.maximum(jnp.linalg.norm(finger, axis=-1, keepdims=True), 1e-9)
            # So does a slid one: its direction turns as the target slides off the line.
            hold = carrying(state.phase) & (rim_axis(t, k, d)[1] | (task.slide is not None))
            aimed = aimed.replace(rim_dir=jnp.where(hold[:, None], finger, aimed.rim_dir))
        action, new = place(aimed, state)
        risen = (state.phase == expert.Phase.LIFT) & (priv.eef_pos[:, 2] > state.grasp_z + LIFT_SLOW)
        action = jnp.where(risen[:, None], place_fast(aimed, state), action)
        if task.slide is not None:
            slid = state.phase >= expert.Phase.LIFT
            a_slide, s_slide = place_slide(aimed, state)
            action = jnp.where(slid[:, None], a_slide, action)
            new = jax.tree.map(
                lambda a, b: jnp.where(jnp.reshape(slid, (-1,) + (1,) * (a.ndim - 1)), a, b), s_slide, new
            )
        grasped = ((state.phase == expert.Phase.CLOSE) & (new.phase == expert.Phase.LIFT))[:, None]
        new = new.replace(offset=jnp.where(grasped, new.offset - shift, new.offset))
        if k.grasp == "rim":
            drot, level = level_rotation(t, k, d, priv, state, cfg)
            action = action.at[:, 3:6].set(jnp.where(level[:, None], drot, action[:, 3:6]))
        return action, _still_held(t, k, priv, state, new)

    if task.slide is not None:

        @jax.jit
        def act(d, contacts, state: expert.ExpertState):
            priv = goal_position(task, d, privileged(t, d, contacts), t, cfg, carrying(state.phase))
            # The target's centre goes where its origin, which LIBERO's On reads, sits on the region's centre.
            centre = priv.obj_pos[:, k.target]
            offset = (centre - d.xpos[:, task.slide.body]).at[:, 2].set(0.0)
            action, new = pick_and_place(d, priv.replace(goal_pos=priv.goal_pos + offset), state)
            # Set down short of the region (held back by what it pushed ahead): taken again.
            again = (new.phase == expert.Phase.DONE) & ~slide_done(task, d)
            return action, new.replace(phase=jnp.where(again, expert.Phase.APPROACH, new.phase))

        return act
    if task.skill is None:

        @jax.jit
        def act(d, contacts, state: expert.ExpertState, held=None):
            priv = goal_position(task, d, privileged(t, d, contacts), t, cfg, carrying(state.phase))
            if held is not None:
                priv = pretend_held(k, priv, state, held)
            return pick_and_place(d, priv, state)

        return act
    sk = task.skill
    skill = jax.vmap(lambda p, q, h, s: act_skill(p, q, h, s, k, sk, cfg))

    def articulate(d, priv, state: expert.ExpertState):
        return skill(priv, d.qpos[:, sk.qpos], d.geom_xpos[:, sk.geom], state)

    if not task.chained:

        @jax.jit
        def act(d, contacts, state: expert.ExpertState):
            return articulate(d, privileged(t, d, contacts), state)

        return act

    leave = jax.vmap(lambda p, s, q, h, r: act_skill(p, q, h, s, k, sk, cfg, r))
    down = jnp.asarray(k.down)

    @jax.jit
    def act(d, contacts, state: expert.ExpertState):
        priv = goal_position(task, d, privileged(t, d, contacts), t, cfg, carrying(state.phase - CHAIN_PHASE))
        # The hand leaves the opened drawer turned for the grasp that comes next.
        axis = _grasp_axis(task, priv)
        yaw = jax.vmap(lambda u: expert._yaw_for_axis(u, 0.0, k))(axis)
        c, sn, z, o = jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw), jnp.ones_like(yaw)
        turn = jnp.stack([jnp.stack([c, -sn, z], -1), jnp.stack([sn, c, z], -1), jnp.stack([z, z, o], -1)], -2)
        a_skill, s_skill = leave(priv, state, d.qpos[:, sk.qpos], d.geom_xpos[:, sk.geom], turn @ down)
        done = s_skill.phase == SkillPhase.DONE  # the skill is over: the pick-and-place starts
        s_skill = s_skill.replace(
            phase=jnp.where(done, CHAIN_PHASE, s_skill.phase), timer=jnp.where(done, 0, s_skill.timer)
        )
        a_place, s_place = pick_and_place(d, priv, state.replace(phase=state.phase - CHAIN_PHASE))
        slide = _slide_out(sk, k, d, priv, state.phase - CHAIN_PHASE, cfg)
        a_place = a_place.at[:, :2].set(jnp.clip(a_place[:, :2] + slide, -1.0, 1.0))
        s_place = s_place.replace(phase=s_place.phase + CHAIN_PHASE)
        first = state.phase < CHAIN_PHASE
        pick = lambda a, b: jnp.where(jnp.reshape(first, (-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        return pick(a_skill, a_place), jax.tree.map(pick, s_skill, s_place)

    return act


# --------------------------------------------------------------------------
# Rollouts: the port and the original
# --------------------------------------------------------------------------


def setup(suite: str, task: int | str) -> tuple[libero_scene.LiberoScene, Tables, Task]:
    """The scene (fixtures at episode 0's poses), its tables and the expert's task."""
    return _setup(suite, task)[:3]


def _setup(suite: str, task: int | str):
    """:func:`setup`, plus the fixture poses of openpi's 50 episodes (``libero_env.fixture_tables``)
    from the same build, as ``LiberoEnv`` places them."""
    from envs_mjx import libero_env

    index, stem = reference.resolve_task(suite, task)
    scene = libero_scene.build(suite, index, episode=None)
    body_pos, body_quat = libero_env.fixture_tables(scene)
    scene.model.body_pos[:], scene.model.body_quat[:] = body_pos[0], body_quat[0]
    init = libero_data.init_states(suite, stem)[0]
    t = tables(scene, init)
    return scene, t, task_consts(scene, t, init), (body_pos, body_quat)


def rollout(
    env,
    episodes,
    max_steps: int | None = None,
    cfg: expert.ExpertConfig = CONFIG,
    check_every: int = 10,
    progress: bool = False,
):
    """The expert on ``env`` (a ``LiberoEnv``) from ``env.reset(episodes)`` for up to ``max_steps``
    (default: openpi's cap for the suite). Each step is one jitted call (expert, env step, goal
    test); the loop stops early once every world has succeeded (checked every ``check_every``
    steps), as openpi's eval ends an episode at success.

    Returns (success (N,) bool: the goal held at some step, steps (N,) int32: the step after which
    it first held (max_steps where it never did), actions (N, T, 7) float32 as executed, T <=
    max_steps (a world's rows after its success step are what it did next), the final LiberoState).
    """
    steps = env.max_steps if max_steps is None else int(max_steps)
    init = env._init_states[0]
    t = tables(env.scene, init)
    task = task_consts(env.scene, t, init)
    act = make_policy(t, task, cfg)
    n = env.nworld

    # donated: outputs reuse the inputs' buffers, so on a GPU Warp replays its graphs (warp_graphs)
    @functools.partial(jax.jit, donate_argnums=(0, 1, 2, 3))
    def tick(state, es, done, when):
        a, es = act(state.data, mjx_contacts(state.data), es)
        state = env._step_fn(state, a)
        ok = env._success_fn(state)
        when = jnp.where(ok & ~done, state.t, when)
        return state, es, done | ok, when, a.astype(jnp.float32)

    state = env.reset(jnp.asarray(episodes, jnp.int32))
    es, done, when = expert.init_state(n), jnp.zeros(n, bool), jnp.full(n, steps, jnp.int32)
    actions = []
    bar = tqdm(total=steps, desc=f"expert {env.suite} task {env.task}", unit="step", disable=not progress, leave=False)
    for k in range(steps):
        state, es, done, when, a = tick(state, es, done, when)
        if k == 0:
            warp_graphs.cap()
        actions.append(a)
        bar.update()
        if (k + 1) % check_every == 0 and bool(jnp.all(done)):
            break
    bar.close()
    return done, when, jnp.stack(actions, axis=1), state


def executed_actions(actions: np.ndarray, steps: int, wait_steps: int, wait_action: Sequence[float]) -> np.ndarray:
    """(wait_steps + k, 7): the wait steps, then the expert's actions up to and including the step
    that first succeeded (``steps``; all of them when it never did): what the episode executed
    from its initial state, as openpi's eval stops at success."""
    waits = np.tile(np.asarray(wait_action, np.float64), (wait_steps, 1))
    return np.concatenate([waits, np.asarray(actions[: min(steps, len(actions))], np.float64)])


def run_reference(
    suite: str,
    task: int | str,
    episodes: Iterable[int],
    max_steps: int | None = None,
    cfg: expert.ExpertConfig = CONFIG,
    wait_steps: int = 10,
    wait_action: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0),
    progress=None,
) -> dict:
    """The expert closed loop in the original LIBERO (module docstring), episodes in order (the
    k-th gets openpi's episode k's fixture poses; pass ``range(n)`` to match openpi's eval).

    Returns {"episodes": [...], "success": [...], "steps": [...], "actions": [(T_e, 7) arrays as
    executed, wait steps included], "phases": [(T_e - wait_steps,) the expert's phase before each
    of its steps (a chained task's: :class:`SkillPhase`, then ``expert.Phase`` + :data:`CHAIN_PHASE`)],
    "seconds"}.
    """
    from envs_mjx import suites

    scene, t, tk, (body_pos, body_quat) = _setup(suite, task)
    steps_cap = suites.openpi_step_cap(suite) if max_steps is None else int(max_steps)
    m = scene.model
    act = make_policy(t, tk, cfg)
    d = mujoco.MjData(m)
    out = {"episodes": [], "success": [], "steps": [], "actions": [], "phases": []}
    start = time.time()
    with reference.Drive(suite, scene.task_index) as ref:
        for e in episodes:
            ok, state = ref.reset(e)
            m.body_pos[:], m.body_quat[:] = body_pos[ref.fixture_episode], body_quat[ref.fixture_episode]
            executed = []
            for _ in range(wait_steps):
                ok, state = ref.step(wait_action)
                executed.append(np.asarray(wait_action, np.float64))
            es = expert.init_state(1)
            first, phases = None, []
            for step in range(steps_cap):
                d.time, d.qpos[:], d.qvel[:] = state[0], state[1 : 1 + m.nq], state[1 + m.nq :]
                mujoco.mj_forward(m, d)
                phases.append(int(es.phase[0]))
                a, es = act(_batched(d), mujoco_contacts(d), es)
                a = np.asarray(a[0], np.float64)
                ok, state = ref.step(a)
                executed.append(a)
                if ok:
                    first = step + 1
                    break
            out["episodes"].append(int(e))
            out["success"].append(first is not None)
            out["steps"].append(first if first is not None else steps_cap)
            out["actions"].append(np.stack(executed))
            out["phases"].append(np.array(phases, np.int8))
            if progress is not None:
                progress(out)
    out["seconds"] = time.time() - start
    return out
