"""LIBERO's goal predicates and success test, in JAX over a batch of MJX-Warp data of LIBERO's model.

    python -m envs_mjx.libero_predicates --suite libero_goal --tasks 0-9
        # the cross-check: this module against the original LIBERO on the same states, on the
        # scenes envs_mjx.libero_scene compiles (LIBERO's assets: python -m envs_mjx.libero_data
        # --assets, --robot) and the reference venv (python -m envs_mjx.reference --create)

    goal = libero_predicates.build(mj_model, bddl.load_task(suite, stem))   # NumPy tables, once
    terms = goal.goal_terms(data)     # (N, G) bool, one column per goal conjunct
    done = goal.success(data)         # (N,) bool, their conjunction

`data` is a batch of N worlds (`jax.vmap` over `mjx.make_data(m, impl="warp", naconmax=...)`,
after `mjx.forward` or `mjx.step`); both functions are pure and jittable. The model is the one
LIBERO builds (robosuite's MJCF, or the port's scene compiler's copy of it): only LIBERO's names
are read from it (object / fixture ``o``'s root body ``<o>_main``, region sites by their full name).

Semantics are those of LIBERO 0.1 (``libero/libero/envs``: ``predicates/base_predicates.py``,
``object_states/base_object_states.py``, ``objects/site_object.py``, ``objects/target_zones.py``,
``objects/articulated_objects.py``, ``bddl_base_domain.py``), evaluated on the same state:

- Positions are body origins (``body_xpos`` of ``<o>_main``), never centres of mass; regions are
  sites (``site_xpos``, ``site_xmat``, ``site_size`` = LIBERO's ``SiteObject.size``).
- In(A, R), R a region: ``R.in_box``: with h = |R_site @ size| (LIBERO's "hacky" transform: the
  rotation applied to the size vector, then the absolute value; not |R_site| @ size),
  site_pos - h - (0, 0, IN_Z_MARGIN) < pos_A < site_pos + h, strict, every axis. No contact:
  a site's ``check_contact`` is always True.
- On(A, B), B an object or fixture: ``B.check_ontop(A)``: z_B <= z_A, A and B in contact, and
  |xy_A - xy_B| < ON_XY_DIST.
- On(A, R), R a region: ``R.under``: d = R_site @ (pos_A - site_pos) (the matrix itself, not its
  transpose, as LIBERO writes it), size_z - UNDER_Z_LO < d_z < size_z + UNDER_HEIGHT and
  |d_x| < size_x, |d_y| < size_y; and, unless R is a table / floor zone (a ``TargetZone``, no
  parent), A in contact with R's parent object.
- Contact (robosuite's ``check_contact``): any contact of MuJoCo's list (every row, whatever its
  distance) between a ``contact_geoms`` geom of one and one of the other. An entity's
  ``contact_geoms`` are the geoms of group 0 in the subtree of its root body (robosuite keeps the
  geoms whose XML group is absent or 0).
- Open / Close / TurnOn / TurnOff of an object or fixture: its category's thresholds
  (:data:`ARTICULATION`) on the qpos of every joint in its subtree; Open and TurnOn: any joint
  passes; Close and TurnOff: all do (an object without joints is closed, never open). Of a region
  (a drawer's site): the joints of the body holding the site (never the free joint robosuite adds
  to a root body), with the parent's thresholds.
- Up(A): z_A >= UP_Z.
- success: the conjunction of every goal conjunct (``_check_success``).

Contacts come from MJX-Warp's global contact buffer (rows < ``nacon``, world ``contact__worldid``),
so the batch must be one device's worlds and ``naconmax`` large enough for all of them: a scene's
resting contacts (~210 per world on LIBERO-Object) beyond the buffer are dropped and a contact
term may then read False. :func:`contact_overflow` says when that happened. MJX-Warp collides
in float32: a contact shallower than ~1e-6 m (an object left at rest by float64 physics, LIBERO's
stiff solref 0.001 leaves ~1e-7 m) can read as no contact; at rest under MJX-Warp's own physics
the contact holds (measured: the wine bottle on the cabinet, 300 of 300 substeps after the first).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs_mjx import bddl, cli, libero_data

__all__ = [
    "ARTICULATION",
    "IN_Z_MARGIN",
    "ON_XY_DIST",
    "TABLE_ZONES",
    "UNDER_HEIGHT",
    "UNDER_Z_LO",
    "UP_Z",
    "Goal",
    "Term",
    "build",
    "compare_entities",
    "contact_overflow",
    "crosscheck_task",
    "evaluate",
    "goal_names",
    "in_region",
    "joint_test",
    "main",
    "on_object",
    "on_region",
    "probe_states",
    "up",
]

IN_Z_MARGIN = 0.01  # m, SiteObject.in_box lowers the box's floor by this (an object resting on the bottom)
ON_XY_DIST = 0.03  # m, ObjectState.check_ontop's horizontal tolerance between the two body origins
UNDER_Z_LO = 0.005  # m, SiteObject.under accepts an origin this far below the site's top face
UNDER_HEIGHT = 0.10  # m, SiteObject.under's other_height: an origin up to this above the top face
UP_Z = 1.0  # m, Up's world height of the body origin

#: LIBERO's articulated categories (objects/articulated_objects.py): predicate -> (comparison, qpos
#: threshold [rad or m]) that one joint must pass. The thresholds are the ends of LIBERO's
#: ``default_*_ranges`` its methods compare against (max of the open range where the joint opens
#: negative, min where positive, ...), with the comparison as LIBERO writes it (strict except TurnOn).
ARTICULATION: dict[str, dict[str, tuple[str, float]]] = {
    "microwave": {"open": ("<", -1.3), "close": (">", -0.005)},  # door hinge opens negative [rad]
    "short_cabinet": {"open": (">", 0.10), "close": ("<", 0.0)},  # drawers slide out positive [m]
    "short_fridge": {"open": (">", 2.0), "close": ("<", 0.0)},  # door hinge [rad]
    # drawers slide out negative [m]; "closed" is strictly positive qpos, so exactly 0 is not closed
    "wooden_cabinet": {"open": ("<", -0.14), "close": (">", 0.0)},
    "yellow_cabinet": {"open": ("<", -0.14), "close": (">", 0.0)},
    "white_cabinet": {"open": ("<", -0.14), "close": (">", 0.0)},
    "flat_stove": {"turnon": (">=", 0.5), "turnoff": ("<", 0.0)},  # knob hinge [rad]
    "yellow_stove": {"turnon": (">=", 0.5), "turnoff": ("<", 0.0)},
}

#: Problem class -> the substring LIBERO's ``_load_sites_in_arena`` looks for in a region's full
#: name: such regions are ``TargetZone`` sites on the table / floor, with no parent to touch.
TABLE_ZONES: dict[bddl.ProblemClass, str] = {
    bddl.ProblemClass.FLOOR: "floor",
    bddl.ProblemClass.TABLETOP: "main_table",
    bddl.ProblemClass.KITCHEN: "kitchen_table",
    bddl.ProblemClass.LIVING_ROOM: "living_room_table",
    bddl.ProblemClass.STUDY: "study_table",
}

# How each articulation predicate folds its joints (ObjectState / SiteObjectState): any or all.
_FOLD = {"open": "any", "close": "all", "turnon": "any", "turnoff": "all"}
_OPS = {"<": jnp.less, ">": jnp.greater, ">=": jnp.greater_equal, "<=": jnp.less_equal}


# --------------------------------------------------------------------------
# The predicates, one world-batch each
# --------------------------------------------------------------------------


def in_region(pos, site_pos, site_mat, size):
    """LIBERO's ``SiteObject.in_box``: pos (N, 3) [m] inside a site (site_pos (N, 3) [m], site_mat
    (N, 3, 3), size (3,) half-extents [m]) -> (N,) bool."""
    half = jnp.abs(jnp.einsum("nij,j->ni", site_mat, size))
    lo = (site_pos - half).at[:, 2].add(-IN_Z_MARGIN)
    return jnp.all((pos > lo) & (pos < site_pos + half), axis=-1)


def on_object(pos_a, pos_b, touching):
    """LIBERO's ``ObjectState.check_ontop`` (A on B): pos_a, pos_b (N, 3) [m], touching (N,) bool
    -> (N,) bool."""
    near = jnp.linalg.norm(pos_a[:, :2] - pos_b[:, :2], axis=-1) < ON_XY_DIST
    return (pos_b[:, 2] <= pos_a[:, 2]) & touching & near


def on_region(pos, site_pos, site_mat, size, touching):
    """LIBERO's ``SiteObject.under`` and, for a region with a parent, contact with it: pos (N, 3)
    [m], site_pos (N, 3) [m], site_mat (N, 3, 3), size (3,) [m], touching (N,) bool (all True for a
    table zone) -> (N,) bool."""
    d = jnp.einsum("nij,nj->ni", site_mat, pos - site_pos)  # R @ d, as LIBERO writes it
    z_ok = (d[:, 2] > size[2] - UNDER_Z_LO) & (d[:, 2] < size[2] + UNDER_HEIGHT)
    xy_ok = (jnp.abs(d[:, 0]) < size[0]) & (jnp.abs(d[:, 1]) < size[1])
    return z_ok & xy_ok & touching


def joint_test(qpos, op: str, threshold: float, fold: str):
    """LIBERO's articulation test: qpos (N, J) of the entity's joints, each compared with
    ``threshold`` by ``op``; ``fold`` "any" (Open, TurnOn) or "all" (Close, TurnOff) -> (N,) bool."""
    ok = _OPS[op](qpos, threshold)
    return jnp.any(ok, axis=-1) if fold == "any" else jnp.all(ok, axis=-1)


def up(pos):
    """LIBERO's Up: pos (N, 3) [m] -> (N,) bool, the origin at or above UP_Z."""
    return pos[:, 2] >= UP_Z


# --------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Term:
    """One goal conjunct, resolved against the model (indices into it; -1: unused).

    kind: "in" (A in a region), "on_object", "on_region", "joints" (Open / Close / TurnOn /
    TurnOff), "up". body: A's root body (the object moved); other_body: B's (on_object);
    site: the region's site; contact: row of :attr:`Goal.contact_a` / ``contact_b`` whose contact
    the term needs; qpos: qpos addresses of the tested joints; op, threshold, fold: their test.
    """

    predicate: str
    args: tuple[str, ...]
    kind: str
    body: int = -1
    other_body: int = -1
    site: int = -1
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    contact: int = -1
    qpos: tuple[int, ...] = ()
    op: str = ""
    threshold: float = 0.0
    fold: str = ""


@dataclasses.dataclass(frozen=True)
class Goal:
    """A task's goal over LIBERO's model: NumPy tables built once by :func:`build`, and the pure
    functions over a batch of N worlds' MJX data.

    terms: the G conjuncts in BDDL order. contact_a, contact_b: (Q, ngeom) bool, the two geom sets
    of each contact query (robosuite's ``contact_geoms`` of two entities). entities: what each goal
    argument resolved to (names; :meth:`describe`).
    """

    terms: tuple[Term, ...]
    contact_a: np.ndarray
    contact_b: np.ndarray
    entities: dict

    def contacts(self, d) -> jax.Array:
        """(N, Q) bool: per world, whether each contact query's two geom sets touch (any contact
        row of MJX-Warp's buffer between them, in either order)."""
        n = d.qpos.shape[0]
        q = self.contact_a.shape[0]
        if q == 0:
            return jnp.zeros((n, 0), bool)
        impl = d._impl
        g = impl.contact__geom  # (C, 2) geom ids, all worlds' contacts laid end to end
        valid = jnp.arange(g.shape[0]) < impl.nacon[0]
        a, b = jnp.asarray(self.contact_a), jnp.asarray(self.contact_b)
        hit = (a[:, g[:, 0]] & b[:, g[:, 1]]) | (b[:, g[:, 0]] & a[:, g[:, 1]])  # (Q, C)
        w = jnp.where(valid, impl.contact__worldid, n)  # invalid rows go past the end and drop
        table = jnp.zeros((n, q), jnp.int32).at[w].add(hit.T.astype(jnp.int32), mode="drop")
        return table > 0

    def goal_terms(self, d) -> jax.Array:
        """(N, G) bool: LIBERO's ``_eval_predicate`` of each goal conjunct, per world."""
        touching = self.contacts(d)
        cols = [self._term(t, d, touching) for t in self.terms]
        return jnp.stack(cols, axis=-1)

    def success(self, d) -> jax.Array:
        """(N,) bool: LIBERO's ``_check_success``, the conjunction of :meth:`goal_terms`."""
        return jnp.all(self.goal_terms(d), axis=-1)

    def _term(self, t: Term, d, touching) -> jax.Array:
        n = d.qpos.shape[0]
        contact = touching[:, t.contact] if t.contact >= 0 else jnp.ones(n, bool)
        if t.kind == "in":
            return in_region(d.xpos[:, t.body], d.site_xpos[:, t.site], d.site_xmat[:, t.site], jnp.asarray(t.size))
        if t.kind == "on_object":
            return on_object(d.xpos[:, t.body], d.xpos[:, t.other_body], contact)
        if t.kind == "on_region":
            site_pos, site_mat = d.site_xpos[:, t.site], d.site_xmat[:, t.site]
            return on_region(d.xpos[:, t.body], site_pos, site_mat, jnp.asarray(t.size), contact)
        if t.kind == "joints":
            return joint_test(d.qpos[:, np.asarray(t.qpos, np.int32)], t.op, t.threshold, t.fold)
        if t.kind == "up":
            pos = d.site_xpos[:, t.site] if t.site >= 0 else d.xpos[:, t.body]
            return up(pos)
        raise AssertionError(t.kind)

    def describe(self) -> dict:
        """Each goal argument as this module resolved it, in the layout of the reference worker's
        ``entities`` (``reference_worker.goal_entities``), for comparing the two."""
        return self.entities


def contact_overflow(d, naconmax: int) -> jax.Array:
    """() bool: whether MJX-Warp's contact buffer (``naconmax`` rows for the whole batch) filled
    up, so contacts may have been dropped and contact terms read False."""
    return d._impl.nacon[0] >= naconmax


class _Resolver:
    """Maps LIBERO's names to model indices the way LIBERO resolves them."""

    def __init__(self, m: mujoco.MjModel, spec: bddl.TaskSpec):
        self.m, self.spec = m, spec
        self.zone = TABLE_ZONES[spec.problem_class]
        self.instances = {**spec.fixtures, **spec.objects}  # instance -> category

    def _fail(self, message: str):
        raise ValueError(f"{self.spec.suite}/{self.spec.name}: {message}")

    def body(self, instance: str) -> int:
        name = f"{instance}_main"
        bid = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            self._fail(f"the model has no body {name!r} (LIBERO's root body of {instance!r})")
        return bid

    def site(self, region: str) -> int:
        sid = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_SITE, region)
        if sid < 0:
            self._fail(f"the model has no site {region!r} (LIBERO's site of that region)")
        return sid

    def is_region(self, name: str) -> bool:
        if name in self.spec.regions:
            return True
        if name in self.instances:
            return False
        self._fail(f"{name!r} is neither an object, a fixture nor a region of the task")

    def subtree(self, bid: int) -> np.ndarray:
        """(nbody,) bool: ``bid`` and its descendants."""
        inside = np.zeros(self.m.nbody, bool)
        inside[bid] = True
        for b in range(bid + 1, self.m.nbody):  # MuJoCo orders bodies parents first
            inside[b] = inside[self.m.body_parentid[b]]
        return inside

    def contact_geoms(self, bid: int) -> np.ndarray:
        """(ngeom,) bool: robosuite's ``contact_geoms`` of the entity rooted at ``bid``."""
        return self.subtree(bid)[self.m.geom_bodyid] & (self.m.geom_group == 0)

    def subtree_joints(self, bid: int) -> list[int]:
        return [j for j in range(self.m.njnt) if self.subtree(bid)[self.m.jnt_bodyid[j]]]

    def site_joints(self, sid: int) -> list[int]:
        """LIBERO's ``SiteObject.joints``: the joints of the body holding the site, as the object's
        own XML declares them, i.e. without the free joint robosuite adds to an object's root body
        (whose XML body the site usually sits on, merged into the root by robosuite)."""
        bid = int(self.m.site_bodyid[sid])
        joints = range(self.m.body_jntadr[bid], self.m.body_jntadr[bid] + self.m.body_jntnum[bid])
        return [j for j in joints if self.m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE]

    def parent_of_site(self, sid: int) -> str:
        """The object or fixture whose subtree holds the site (LIBERO's ``SiteObject.parent_name``)."""
        bid = int(self.m.site_bodyid[sid])
        for instance in self.instances:
            root = mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_BODY, f"{instance}_main")
            if root >= 0 and self.subtree(root)[bid]:
                return instance
        self._fail(f"site {self.m.site(sid).name!r} belongs to no object or fixture of the task")

    def names(self, kind, ids) -> list[str]:
        return [mujoco.mj_id2name(self.m, kind, int(i)) for i in ids]


def build(m: mujoco.MjModel, spec: bddl.TaskSpec) -> Goal:
    """The task's goal resolved against LIBERO's model ``m``.

    Raises:
        ValueError: a name the goal uses has no body / site in ``m``, or the goal uses a predicate
            on arguments LIBERO itself cannot evaluate (In on an object, a joint test on a
            category without thresholds, ...); the message names the task and the argument.
    """
    r = _Resolver(m, spec)
    queries: list[tuple[np.ndarray, np.ndarray]] = []
    entities: dict = {}

    def query(a: np.ndarray, b: np.ndarray) -> int:
        queries.append((a, b))
        return len(queries) - 1

    def object_entity(name: str) -> int:
        bid = r.body(name)
        entities.setdefault(name, {
            "kind": "object",
            "fixture": name in spec.fixtures,
            "root_body": m.body(bid).name,
            "contact_geoms": r.names(mujoco.mjtObj.mjOBJ_GEOM, np.flatnonzero(r.contact_geoms(bid))),
            "joints": r.names(mujoco.mjtObj.mjOBJ_JOINT, r.subtree_joints(bid)),
        })  # fmt: skip
        return bid

    def region_entity(name: str) -> tuple[int, str | None]:
        sid = r.site(name)
        parent = None if r.zone in name else r.parent_of_site(sid)  # LIBERO's substring test
        joints = r.site_joints(sid)
        pgeoms = None if parent is None else np.flatnonzero(r.contact_geoms(r.body(parent)))
        entities.setdefault(name, {
            "kind": "site",
            "class": "TargetZone" if parent is None else "SiteObject",
            "size": m.site_size[sid].tolist(),
            "joints": r.names(mujoco.mjtObj.mjOBJ_JOINT, joints),
            "parent": parent,
            "parent_contact_geoms": None if pgeoms is None else r.names(mujoco.mjtObj.mjOBJ_GEOM, pgeoms),
        })  # fmt: skip
        return sid, parent

    def joint_rule(instance: str, predicate: str, what: str) -> tuple[str, float]:
        category = r.instances[instance]
        rule = ARTICULATION.get(category, {}).get(predicate)
        if rule is None:
            r._fail(f"{predicate} of {what}: LIBERO's {category!r} has no such test")
        return rule

    terms = []
    for p in spec.goal:
        name, args = p.name, tuple(p.args)
        if name == "in":
            a, region = args
            if r.is_region(a) or not r.is_region(region):
                r._fail(f"(In {a} {region}): LIBERO evaluates In only for an object in a region")
            sid, _ = region_entity(region)
            terms.append(Term(name, args, "in", body=object_entity(a), site=sid, size=tuple(m.site_size[sid])))
        elif name == "on":
            a, b = args
            if r.is_region(a):
                r._fail(f"(On {a} {b}): LIBERO evaluates On only for an object on something")
            body = object_entity(a)
            if r.is_region(b):
                sid, parent = region_entity(b)
                contact = -1 if parent is None else query(r.contact_geoms(r.body(parent)), r.contact_geoms(body))
                terms.append(Term(name, args, "on_region", body=body, site=sid, size=tuple(m.site_size[sid]),
                                  contact=contact))  # fmt: skip
            else:
                other = object_entity(b)
                contact = query(r.contact_geoms(other), r.contact_geoms(body))
                terms.append(Term(name, args, "on_object", body=body, other_body=other, contact=contact))
        elif name in _FOLD:
            (x,) = args
            if r.is_region(x):
                if name not in ("open", "close"):
                    r._fail(f"({name} {x}): LIBERO's regions have no {name} test")
                sid, parent = region_entity(x)
                if parent is None:
                    r._fail(f"({name} {x}): a table zone has no joints")
                op, thr = joint_rule(parent, name, x)
                joints = r.site_joints(sid)
            else:
                bid = object_entity(x)
                op, thr = joint_rule(x, name, x)
                joints = r.subtree_joints(bid)
            if any(m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_FREE, mujoco.mjtJoint.mjJNT_BALL) for j in joints):
                r._fail(f"({name} {x}): a free or ball joint among its joints (LIBERO compares one qpos each)")
            qpos = tuple(int(m.jnt_qposadr[j]) for j in joints)
            terms.append(Term(name, args, "joints", qpos=qpos, op=op, threshold=float(thr), fold=_FOLD[name]))
        elif name == "up":
            (x,) = args
            if r.is_region(x):
                terms.append(Term(name, args, "up", site=region_entity(x)[0]))
            else:
                terms.append(Term(name, args, "up", body=object_entity(x)))
        else:
            r._fail(f"goal predicate {name!r}: not one of LIBERO's goal predicates (in, on, open, close, ...)")

    ngeom = m.ngeom
    a = np.stack([q[0] for q in queries]) if queries else np.zeros((0, ngeom), bool)
    b = np.stack([q[1] for q in queries]) if queries else np.zeros((0, ngeom), bool)
    return Goal(terms=tuple(terms), contact_a=a, contact_b=b, entities=entities)


def compare_entities(ours: dict, theirs: dict, m: mujoco.MjModel) -> list[str]:
    """Differences between :meth:`Goal.describe` and the reference worker's ``entities`` that can
    change a predicate: sizes, joints, parents, and the *colliding* contact geoms (geoms with
    contype = conaffinity = 0 never appear in a contact, so listing them or not changes nothing).
    Returns one line per difference ([] when they agree)."""
    colliding = {
        mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        for g in range(m.ngeom)
        if m.geom_contype[g] or m.geom_conaffinity[g]
    }
    out = []
    for name, mine in ours.items():
        ref = theirs.get(name)
        if ref is None:
            out.append(f"{name}: not among the reference's goal entities")
            continue
        for key, value in mine.items():
            other = ref.get(key)
            if key.endswith("contact_geoms"):
                value = None if value is None else sorted(set(value) & colliding)
                other = None if other is None else sorted(set(other) & colliding)
            elif key == "size":
                if np.allclose(value, other, rtol=0, atol=1e-9):
                    continue
            if key in ref and value != other:
                out.append(f"{name}.{key}: port {value} vs LIBERO {other}")
    return out


def goal_names(spec: bddl.TaskSpec) -> Sequence[str]:
    """The goal's conjuncts as LIBERO lists them, e.g. ``"on(akita_black_bowl_1, plate_1)"``."""
    return [f"{p.name}({', '.join(p.args)})" for p in spec.goal]


# --------------------------------------------------------------------------
# Test states for the cross-check against the original (C MuJoCo, host side)
# --------------------------------------------------------------------------

SETTLE_SUBSTEPS = 400  # 0.8 s of 2 ms substeps: a dropped object comes to rest
DROP_HEIGHT = 0.03  # m, how far above its resting guess an object is released
LIFT = 0.20  # m, "lifted above the goal": far outside every region's z band
NEAR = 0.004  # m, a near miss: this far outside / inside a tolerance
JOINT_NEAR = 0.01  # m or rad, a joint this far on either side of a threshold
#: m, a settled object pushed this far into its support: LIBERO's stiff contacts (solref 0.001)
#: rest ~1e-7 m deep, below float32's resolution at 1 m (6e-8), where MJX-Warp may miss them
PRESS = 2e-5


def _free_joint(m: mujoco.MjModel, bid: int) -> tuple[int, int]:
    """(qpos address, dof address) of the free joint of root body ``bid``."""
    j = int(m.body_jntadr[bid])
    if m.body_jntnum[bid] < 1 or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
        raise ValueError(f"body {m.body(bid).name!r} has no free joint: it cannot be moved onto the goal")
    return int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j])


def _robot_qpos(m: mujoco.MjModel) -> np.ndarray:
    """qpos addresses of the robot's joints (robosuite's robot0_ / gripper0_ prefixes)."""
    joints = [j for j in range(m.njnt) if m.joint(j).name.startswith(("robot0_", "gripper0_"))]
    return np.asarray([m.jnt_qposadr[j] for j in joints], int)


class _Sim:
    """C MuJoCo on one flattened state [time, qpos, qvel]; the robot held still while settling."""

    def __init__(self, m: mujoco.MjModel, state: np.ndarray):
        self.m, self.d = m, mujoco.MjData(m)
        self.set(state)
        self.robot = _robot_qpos(m)
        self.robot_dof = np.asarray(
            [m.jnt_dofadr[j] for j in range(m.njnt) if m.joint(j).name.startswith(("robot0_", "gripper0_"))], int
        )

    def set(self, state: np.ndarray) -> None:
        m, d = self.m, self.d
        d.time, d.qpos[:], d.qvel[:] = state[0], state[1 : 1 + m.nq], state[1 + m.nq :]
        mujoco.mj_forward(m, d)

    def state(self) -> np.ndarray:
        return np.concatenate([[self.d.time], self.d.qpos, self.d.qvel])

    def move(self, bid: int, pos) -> None:
        """Puts free body ``bid``'s origin at ``pos`` (its orientation kept), at rest."""
        qadr, vadr = _free_joint(self.m, bid)
        self.d.qpos[qadr : qadr + 3] = pos
        self.d.qvel[vadr : vadr + 6] = 0.0
        mujoco.mj_forward(self.m, self.d)

    def settle(self, substeps: int = SETTLE_SUBSTEPS) -> None:
        """Zero-control physics with the robot's joints held where they are."""
        hold = self.d.qpos[self.robot].copy()
        self.d.ctrl[:] = 0.0
        for _ in range(substeps):
            mujoco.mj_step(self.m, self.d)
            self.d.qpos[self.robot] = hold
            self.d.qvel[self.robot_dof] = 0.0
        mujoco.mj_forward(self.m, self.d)


def probe_states(
    m: mujoco.MjModel, spec: bddl.TaskSpec, init_states: np.ndarray, n_init: int = 3
) -> tuple[np.ndarray, list[str]]:
    """Flattened states (S, 1 + nq + nv) exercising the goal both ways, and a label for each.

    LIBERO's first ``n_init`` initial states (goal False), then for each goal conjunct, from
    initial state 0 (C MuJoCo, robot held still; other conjuncts left as that state has them):

    - joint tests: the joints at threshold -/+ JOINT_NEAR, exactly at it, and at 0;
    - A on / in a goal: A dropped onto its goal (above the site along the site's own z axis, upright
      in that frame for a tilted site; a drawer pulled open first) and settled; the same pressed
      PRESS into its support; lifted LIFT and 1 cm; moved NEAR inside / outside each horizontal
      tolerance and each z bound.
    """
    goal = build(m, spec)
    instances = {**spec.fixtures, **spec.objects}
    base = init_states[0]
    states = list(init_states[:n_init])
    labels = [f"init {i}" for i in range(len(states))]
    sim = _Sim(m, base)
    d = sim.d

    def add(label: str) -> None:
        states.append(sim.state())
        labels.append(label)

    def open_drawer(t: Term) -> None:
        """A region inside a drawer: the drawer pulled open past LIBERO's threshold first."""
        parent = goal.entities.get(t.args[-1], {}).get("parent")
        rule = ARTICULATION.get(instances.get(parent, ""), {}).get("open")
        qadr = [int(m.jnt_qposadr[j]) for j in _Resolver(m, spec).site_joints(t.site)]
        if qadr and rule:
            op, threshold = rule
            d.qpos[qadr] = threshold + (-2 if op == "<" else 2) * JOINT_NEAR
            mujoco.mj_forward(m, d)

    for t in goal.terms:
        tag = f"{t.predicate}({', '.join(t.args)})"
        sim.set(base)
        if t.kind == "joints":
            q = np.asarray(t.qpos)
            for value in (t.threshold - JOINT_NEAR, t.threshold, t.threshold + JOINT_NEAR, 0.0):
                sim.set(base)
                d.qpos[q] = value
                mujoco.mj_forward(m, d)
                add(f"{tag}: joints at {value:+.3f}")
            continue
        if t.kind == "up":
            continue
        qadr, _ = _free_joint(m, t.body)
        if t.kind == "on_object":
            sim.move(t.body, d.xpos[t.other_body] + np.array([0.0, 0.0, DROP_HEIGHT]))
        else:
            open_drawer(t)
            size = np.asarray(t.size)
            site_pos, site_mat = d.site_xpos[t.site].copy(), d.site_xmat[t.site].reshape(3, 3).copy()
            # from mid-height inside a region taller than 10 cm (a drawer's or basket's inside),
            # else from a little above its top face, along the site's z axis
            rise = 0.0 if np.abs(site_mat @ size)[2] > 0.05 else size[2] + DROP_HEIGHT
            if site_mat[2, 2] < 0.99:  # a tilted site (the wine rack's): the object upright in its frame
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, _frame_with_z(site_mat[:, 2]).ravel())
                d.qpos[qadr + 3 : qadr + 7] = quat
            sim.move(t.body, site_pos + site_mat.T @ np.array([0.0, 0.0, rise]))
        sim.settle()
        settled, rest = sim.state(), d.xpos[t.body].copy()
        add(f"{tag}: dropped on the goal, settled")
        sim.move(t.body, rest - np.array([0.0, 0.0, PRESS]))
        add(f"{tag}: settled, pressed {PRESS * 1e6:.0f} um down")
        for lift in (LIFT, 0.01):
            sim.set(settled)
            sim.move(t.body, rest + np.array([0.0, 0.0, lift]))
            add(f"{tag}: settled, then lifted {lift} m")
        if t.kind == "on_object":
            other = d.xpos[t.other_body].copy()
            for dx in (ON_XY_DIST - NEAR, ON_XY_DIST + NEAR):
                sim.set(settled)
                sim.move(t.body, np.array([other[0] + dx, other[1], rest[2]]))
                add(f"{tag}: settled, origin {dx:.3f} m from the other's in x")
            continue
        site_pos, site_mat = d.site_xpos[t.site].copy(), d.site_xmat[t.site].reshape(3, 3).copy()
        if t.kind == "in":  # world-axis box of half-extent |R @ size|
            half = np.abs(site_mat @ size)
            moves = [(axis, site_pos[axis] + off, f"{'xyz'[axis]} at {off:+.3f} m from the site centre")
                     for axis in (0, 1) for off in (half[axis] - NEAR, half[axis] + NEAR)]  # fmt: skip
            floor = site_pos[2] - half[2] - IN_Z_MARGIN
            moves += [(2, floor + NEAR, "just above In's floor"), (2, floor - NEAR, "just below In's floor"),
                      (2, site_pos[2] + half[2] - NEAR, "just below the top"),
                      (2, site_pos[2] + half[2] + NEAR, "just above the top")]  # fmt: skip
            for axis, value, what in moves:
                sim.set(settled)
                pos = rest.copy()
                pos[axis] = value
                sim.move(t.body, pos)
                add(f"{tag}: settled, {what}")
        else:  # LIBERO's under frame: d = R @ (pos - site_pos), so pos = site_pos + R^T d
            d_rest = site_mat @ (rest - site_pos)
            bands = [(axis, sign * (size[axis] + off)) for axis in (0, 1) for sign in (1, -1) for off in (-NEAR, NEAR)]
            bands += [(2, size[2] - UNDER_Z_LO + NEAR), (2, size[2] - UNDER_Z_LO - NEAR),
                      (2, size[2] + UNDER_HEIGHT - NEAR), (2, size[2] + UNDER_HEIGHT + NEAR)]  # fmt: skip
            for axis, value in bands:
                sim.set(settled)
                target = d_rest.copy()
                target[axis] = value
                sim.move(t.body, site_pos + site_mat.T @ target)
                add(f"{tag}: settled, under's d_{'xyz'[axis]} at {value:+.4f} m")
    return np.stack(states), labels


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose third column is the unit vector ``z``."""
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z) if abs(z[1]) < 0.9 else np.cross([1.0, 0.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


# --------------------------------------------------------------------------
# The cross-check: this module on MJX-Warp against the original LIBERO
# --------------------------------------------------------------------------

NACON_PER_WORLD = 256  # contact rows per world: LIBERO scenes rest on ~210 (LIBERO-Object)
NJMAX = 1024  # constraint rows per world


def evaluate(m: mujoco.MjModel, goal: Goal, states: np.ndarray) -> dict[str, np.ndarray]:
    """This module on MJX-Warp (one world per state, ``mjx.forward``): ``success`` (S,) bool,
    ``terms`` (S, G) bool, ``contacts`` (S, Q) bool, ``overflow`` () bool (contact buffer full)."""
    from mujoco import mjx

    from envs_mjx.replay import warp_model

    n = len(states)
    mx = warp_model(m)
    naconmax = NACON_PER_WORLD * n
    d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=naconmax, njmax=NJMAX))(jnp.arange(n))
    d = d.replace(
        time=jnp.asarray(states[:, 0], d.time.dtype),
        qpos=jnp.asarray(states[:, 1 : 1 + m.nq], d.qpos.dtype),
        qvel=jnp.asarray(states[:, 1 + m.nq :], d.qvel.dtype),
    )

    @jax.jit
    def run(d):
        d = jax.vmap(mjx.forward, in_axes=(None, 0))(mx, d)
        terms = goal.goal_terms(d)
        return terms, jnp.all(terms, axis=-1), goal.contacts(d), contact_overflow(d, naconmax)

    terms, success, contacts, overflow = jax.device_get(run(d))
    return {"terms": terms, "success": success, "contacts": contacts, "overflow": bool(overflow)}


def in_reference_frame(m: mujoco.MjModel, suite: str, task: int) -> tuple[mujoco.MjModel, dict]:
    """``m`` (LIBERO's model of the task, e.g. ``libero_scene.build``'s) with every fixture's root
    body where the original's env has it (``reference.fixture_poses``: after ``env.seed`` and the
    one ``env.reset()`` that ``reference.goal_check``'s env also makes), and how far the fixtures
    were moved: {"pos_m": max |dpos| [m], "deg": max rotation [deg]} (0 when ``m`` had them there).

    Fixtures are not part of the state (``body_pos`` / ``body_quat`` are model fields), so a state
    built against one model's fixtures and evaluated in another's puts the objects in a different
    place relative to the fixtures' regions; built here, a state means the same in both simulators.
    """
    from envs_mjx import libero_place, reference

    ref = reference.fixture_poses(suite, task, 1)
    poses = {name: (ref["body_pos"][0, i], ref["body_quat"][0, i]) for i, name in enumerate(ref["fixtures"])}
    pos_m = deg = 0.0
    for name, (pos, quat) in poses.items():
        body = m.body(f"{name}_main")  # KeyError: the port's model lacks a fixture of the original's
        pos_m = max(pos_m, float(np.abs(body.pos - pos).max()))
        dot = abs(float(np.dot(body.quat, quat)) / (np.linalg.norm(body.quat) * np.linalg.norm(quat)))
        deg = max(deg, float(np.degrees(2 * np.arccos(min(dot, 1.0)))))
    return libero_place.place(m, poses), {"pos_m": pos_m, "deg": deg}


def crosscheck_task(m: mujoco.MjModel, suite: str, task: int, n_init: int = 3) -> dict:
    """States of :func:`probe_states` for one task through this module and the original LIBERO
    (``envs_mjx.reference.goal_check``); returns the agreement and every disagreeing state.

    ``m`` is the port's model of the task (``libero_scene.build(suite, task).model``). The states
    are built and evaluated with its fixtures moved where the original's env has them
    (:func:`in_reference_frame`; ``fixture_offset`` in the report says how far that was), so both
    simulators see the same scene and any disagreement is the predicates'."""
    from envs_mjx import reference

    stem = libero_data.task_order(suite)[task]
    spec = bddl.load_task(suite, stem)
    m, offset = in_reference_frame(m, suite, task)
    goal = build(m, spec)
    states, labels = probe_states(m, spec, libero_data.init_states(suite, stem), n_init=n_init)
    ours = evaluate(m, goal, states)
    ref = reference.goal_check(suite, task, states)
    theirs_terms = np.asarray(ref["terms"], bool)
    theirs = np.asarray(ref["success"], bool)
    differ = np.flatnonzero((ours["success"] != theirs) | (ours["terms"] != theirs_terms).any(axis=1))
    reasons = [_reason(m, goal, states[i], ours["terms"][i], theirs_terms[i]) for i in differ]
    return {
        "suite": suite,
        "task": task,
        "stem": stem,
        "goal": goal_names(spec),
        "states": len(states),
        "reference_true": int(theirs.sum()),
        "port_true": int(ours["success"].sum()),
        "agree": int(len(states) - len(differ)),
        "agreement": float(1 - len(differ) / len(states)),
        "contact_overflow": ours["overflow"],
        "fixture_offset": offset,
        "table_differences": compare_entities(goal.describe(), ref["entities"], m),
        "disagreements": [
            {
                "state": int(i),
                "label": labels[i],
                "port": ours["terms"][i].tolist(),
                "libero": theirs_terms[i].tolist(),
                "libero_contacts": ref["contacts"][i][:8],
                "reason": reason,
            }
            for i, reason in zip(differ, reasons)
        ],
        "unexplained": sum(reason is None for reason in reasons),
        "labels": [[label, bool(v)] for label, v in zip(labels, theirs)],
    }


CONTACT_EDGE = 1e-6  # m, contacts shallower than this are below what float32 MJX-Warp resolves at ~1 m


def _reason(m: mujoco.MjModel, goal: Goal, state: np.ndarray, ours: np.ndarray, theirs: np.ndarray) -> str | None:
    """Why the port and LIBERO differ on a state, where it is a known limit; None otherwise.

    Known: a contact term whose C MuJoCo contacts (float64, this state) are all shallower than
    CONTACT_EDGE, which float32 collision cannot tell from a gap."""
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = state[1 : 1 + m.nq], state[1 + m.nq :]
    mujoco.mj_forward(m, d)
    for k in np.flatnonzero(ours != theirs):
        t = goal.terms[k]
        if t.contact < 0:
            return None
        a, b = goal.contact_a[t.contact], goal.contact_b[t.contact]
        depths = [c.dist for c in d.contact[: d.ncon] if (a[c.geom1] and b[c.geom2]) or (b[c.geom1] and a[c.geom2])]
        if not depths or min(depths) < -CONTACT_EDGE:
            return None
    return f"float32: the contact is {-min(depths):.1e} m deep in float64, under {CONTACT_EDGE:g} m"


def _tasks(text: str) -> list[int]:
    """Task indices of "0-9", "0,3,5" or "4"."""
    out = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def _parser():
    parser = cli.parser(__doc__, prog="python -m envs_mjx.libero_predicates")
    parser.add_argument("--suite", required=True, choices=libero_data.SUITES)
    parser.add_argument("--tasks", default="0-9", help="task indices: 0-9, 0,3,5 (default 0-9)")
    parser.add_argument("--init", type=int, default=3, help="LIBERO initial states among the test states (default 3)")
    parser.add_argument("--out", help="write the full report (JSON) here")
    return parser


@cli.command
def main(argv: Sequence[str] | None = None) -> int:
    """Exit 0 when the tables agree and every disagreement is explained (:func:`_reason`), else 1.
    Exit 2 for bad input: task indices outside the suite, LIBERO's assets or robosuite's models
    not cached."""
    from envs_mjx import libero_scene

    args = _parser().parse_args(argv)
    with cli.bad_input(ValueError):
        tasks = _tasks(args.tasks)
        count = len(libero_data.task_order(args.suite))
        if not all(0 <= t < count for t in tasks):
            raise ValueError(f"--tasks {args.tasks}: {args.suite} has tasks 0..{count - 1}")
        if not (libero_data.available(libero_data.ASSETS) and libero_data.available(libero_data.ROBOT)):
            raise ValueError(
                "LIBERO's assets or robosuite's robot models are not cached: fetch them with python -m "
                "envs_mjx.libero_data --assets and python -m envs_mjx.libero_data --robot (~550 MB)"
            )
    reports = []
    for task in tasks:
        report = crosscheck_task(libero_scene.build(args.suite, task).model, args.suite, task, n_init=args.init)
        reports.append(report)
        moved = report["fixture_offset"]
        print(
            f"{args.suite} {task}: {report['agree']}/{report['states']} agree, LIBERO True on "
            f"{report['reference_true']}, tables {'ok' if not report['table_differences'] else report['table_differences']}, "
            f"fixtures moved to the original's by {moved['pos_m'] * 1000:.3g} mm / {moved['deg']:.3g} deg"
            + "".join(f"\n    differ: {x['label']}: {x['reason'] or 'UNEXPLAINED'}" for x in report["disagreements"]),
            flush=True,
        )
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(reports, indent=1) + "\n", encoding="utf-8")
    summary = {r["task"]: f"{r['agree']}/{r['states']}" for r in reports}
    unexplained = sum(r["unexplained"] for r in reports)
    tables_ok = all(not r["table_differences"] for r in reports)
    moved_mm = max((r["fixture_offset"]["pos_m"] * 1000 for r in reports), default=0.0)
    cli.emit({
        "suite": args.suite, "agreement": summary, "unexplained": unexplained, "tables_agree": tables_ok,
        "fixtures_moved_mm_max": moved_mm,
    })  # fmt: skip
    return 0 if unexplained == 0 and tables_ok else 1


if __name__ == "__main__":
    sys.exit(main())
