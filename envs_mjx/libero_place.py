"""What LIBERO's ``env.reset()`` draws from NumPy's global RNG, replayed exactly, in NumPy only.

    draws = libero_place.reset_draws(scene, seed=7, resets=3)   # episodes 0, 1, 2 of openpi's eval
    draws[e].fixtures["wooden_cabinet_1"]                       # (pos (3,) [m], quat (4,) wxyz)
    model = libero_place.place(scene.model, draws[e].fixtures)  # a copy, fixtures where reset e put them

openpi's LIBERO evaluation builds the env once per task, calls ``env.seed(7)`` (``np.random.seed``)
and then, for episode e, ``env.reset()`` and ``env.set_init_state(init_states[e])``. The initial
state overwrites every joint, so of what a reset samples only the fixtures' root-body poses
(``model.body_pos`` / ``body_quat`` of ``<fixture>_main``) survive into the episode; but every draw of
every earlier reset moves the stream, so episode e's fixtures are those of the (e + 1)-th reset
after seeding, and all of it has to be replayed. One reset of the original (robosuite 1.4's
``MujocoEnv.reset`` with ``hard_reset=True``, LIBERO's ``BDDLBaseDomain._reset_internal``) draws,
in this order:

1. ``robot.reset``: ``np.random.randn(7)`` for the Panda's initial joint noise (drawn even though
   openpi's ``initialization_noise=None`` makes its magnitude 0; the polar method's spare normal
   stays cached in the RNG across resets);
2. the Open/Close/TurnOn/TurnOff samplers of the BDDL ``:init`` predicates, one ``uniform`` each:
   LIBERO appends them to a list that is never cleared at every model load, so reset k (k = 1, 2,
   ...) runs k + 1 copies of them (the constructor's load and each reset's hard-reset load);
3. the placement samplers, one per ``(On x <workspace region>)`` in ``:init`` order: fixtures with
   LIBERO's ``MultiRegionRandomSampler`` (region index, x, y, yaw; no rejection), objects with
   ``TableRegionSampler`` (x, y shrunk by the object's horizontal radius, rejected while they
   overlap anything placed before them, then the rotation);
4. after ``mj_step1``, the conditional samplers: objects on a fixture's / object's site
   (``SiteRegionRandomSampler``) then inside one (``InSiteRegionRandomSampler``), whose rejection
   tests use the site's world position in the freshly loaded model (fixtures at their compiled
   poses, drawers and knobs at the values step 2 set); then objects on objects
   (``ObjectBasedSampler``).

A placement that fails 5000 times raises robosuite's ``RandomizationError`` and LIBERO's
``ControlEnv.reset`` starts the whole reset again (another model load, hence one more copy of the
step-2 samplers); that is replayed too. The objects' geometry comes from their asset files as
robosuite's ``MujocoXMLObject`` reads it (``horizontal_radius_site`` / ``bottom_site`` /
``top_site`` of the file's root body). ``tests/test_libero_place.py`` checks the result against
the original (``envs_mjx.reference.fixture_poses``): poses, object placements, joint values and the
RNG's full state after every reset.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from envs_mjx import cli, libero_data
from envs_mjx.bddl import ProblemClass

__all__ = ["Footprint", "ResetDraw", "OPENPI_SEED", "reset_draws", "episode_fixtures", "place"]

#: openpi's ``examples/libero/main.py`` seed (``env.seed(7)``).
OPENPI_SEED = 7
#: Length of robosuite's Panda ``init_qpos``: ``robot.reset`` draws this many normals.
PANDA_DOF = 7
#: robosuite's / LIBERO's placement attempts per object before ``RandomizationError``.
RETRIES = 5000
#: Resets LIBERO's ``ControlEnv.reset`` is allowed here before we call the scene unplaceable
#: (the original would loop forever).
MAX_RESET_ATTEMPTS = 100
#: ``TableRegionSampler``'s / ``ObjectBasedSampler``'s default ``z_offset`` [m] (LIBERO passes none).
OBJECT_Z_OFFSET = 0.01
#: robosuite's ``transform_utils.EPS``: a quaternion with a smaller squared norm maps to identity.
_QUAT_EPS = np.finfo(float).eps * 4.0
#: Names LIBERO keeps no object state for (``_generate_object_state_wrapper``'s skip list).
_NO_STATE = ("main_table", "floor", "countertop", "coffee_table")
#: Articulation sampling ranges of the articulated categories the port builds (LIBERO's
#: ``default_<state>_ranges``) [m for slides, rad for hinges].
ARTICULATION = {
    "wooden_cabinet": {"open": (-0.16, -0.14), "close": (0.0, 0.005)},
    "white_cabinet": {"open": (-0.16, -0.14), "close": (0.0, 0.005)},
    "microwave": {"open": (-2.094, -1.3), "close": (-0.005, 0.0)},
    "flat_stove": {"turnon": (0.5, 2.1), "turnoff": (-0.005, 0.0)},
}
#: Problem classes this module replays (both place objects with ``TableRegionSampler``).
SUPPORTED = (ProblemClass.FLOOR, ProblemClass.TABLETOP)
_WORKSPACE_CATEGORIES = {ProblemClass.FLOOR: "floor", ProblemClass.TABLETOP: "table"}


@dataclasses.dataclass(frozen=True)
class Footprint:
    """An object's placement geometry as robosuite reads it from the asset file.

    Attributes:
        radius: ``horizontal_radius_site``'s x [m].
        bottom: ``bottom_site``'s position (3,) [m]; placements use its z.
        top: ``top_site``'s position (3,) [m].
    """

    radius: np.float64
    bottom: np.ndarray
    top: np.ndarray


@dataclasses.dataclass(frozen=True)
class ResetDraw:
    """What one ``env.reset()`` of the original leaves, before ``set_init_state``.

    Attributes:
        fixtures: fixture -> (pos (3,) [m], quat (4,) w, x, y, z) of its root body ``<f>_main``.
        objects: movable object -> (pos (3,) [m], quat (4,)) as written into its free joint's qpos
            (LIBERO's object samplers build x, y, z, w-ordered quaternions and robosuite writes them
            as w, x, y, z; the initial state overwrites them anyway).
        joints: joint -> value [m or rad] the Open/Close/TurnOn/TurnOff samplers left.
        attempts: reset attempts this reset took (> 1 when a placement failed and
            ``ControlEnv.reset`` started again).
        rng_state: NumPy's legacy RNG state after the reset (``RandomState.get_state()``).
    """

    fixtures: dict
    objects: dict
    joints: dict
    attempts: int
    rng_state: tuple


# --------------------------------------------------------------------------
# What the scene's files say
# --------------------------------------------------------------------------


def _floats(text: str) -> np.ndarray:
    """robosuite's ``string_to_array``."""
    return np.array([float(x) for x in text.strip().split(" ")])


@functools.lru_cache(maxsize=128)
def _asset(xml: str) -> ET.Element:
    return ET.parse(libero_data.assets_dir() / xml).getroot()


@functools.lru_cache(maxsize=128)
def footprint(xml: str) -> Footprint:
    """The placement geometry of the asset ``xml`` (relative to the assets folder)."""
    top_body = _asset(xml).find("worldbody/body")
    sites = {s.get("name"): s for s in top_body.findall("site")}
    missing = [n for n in ("horizontal_radius_site", "bottom_site", "top_site") if n not in sites]
    if missing:
        raise ValueError(f"{xml}: its root body lacks {', '.join(missing)}; robosuite needs them to place it")
    return Footprint(
        radius=_floats(sites["horizontal_radius_site"].get("pos"))[0],
        bottom=_floats(sites["bottom_site"].get("pos")),
        top=_floats(sites["top_site"].get("pos")),
    )


def _object_joints(xml: str, prefix: str) -> tuple[str, ...]:
    """robosuite's ``MujocoXMLObject.joints`` of a fixture: every named joint under ``object``."""
    body = _asset(xml).find("worldbody/body/body[@name='object']")
    return tuple(prefix + j.get("name") for j in body.iter("joint") if j.get("name") is not None)


def _object_sites(xml: str, prefix: str) -> dict[str, tuple]:
    """LIBERO's ``SiteObject`` search (``_load_sites_in_arena``) in one asset: site full name ->
    (size array or None, joints). Walks the root body's descendants in document order and stops at
    the first one with no site below it; a site keeps the direct joints of the last body visited
    that holds it."""
    found: dict[str, tuple] = {}
    for part in _asset(xml).find("worldbody/body").findall(".//body"):
        sites = part.findall(".//site")
        if not sites:
            break
        joints = tuple(prefix + j.get("name") for j in part.findall("./joint"))
        for site in sites:
            if site.get("name") is not None:
                size = site.get("size")
                found[prefix + site.get("name")] = (None if size is None else _floats(size), joints)
    return found


# --------------------------------------------------------------------------
# The samplers
# --------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Sampler:
    """One placement sampler as LIBERO configures it.

    kind: "fixture" (MultiRegionRandomSampler), "region" (TableRegionSampler), "on_site"
    (SiteRegionRandomSampler), "in_site" (InSiteRegionRandomSampler), "on_object"
    (ObjectBasedSampler).
    """

    kind: str
    name: str
    footprint: Footprint
    x_ranges: tuple
    y_ranges: tuple
    rotation: object
    axis: str | None
    reference: str | None = None
    site: str | None = None


@dataclasses.dataclass(frozen=True)
class _Plan:
    """Everything one reset replays, built once per scene."""

    workspace_offset: tuple
    fixture_z_offset: float
    properties: tuple  # (low, high, joints) per Open/Close/TurnOn/TurnOff sampler, :init order
    main: tuple  # _Sampler, :init order
    conditional: tuple  # on_site samplers, then in_site ones
    on_objects: tuple


def _rotation(kind) -> tuple:
    return kind.rotation, kind.rotation_axis


def _plan(scene) -> _Plan:
    """LIBERO's ``_add_placement_initializer`` for ``scene`` (a ``libero_scene.LiberoScene``)."""
    from envs_mjx.libero_scene import LAYOUTS  # libero_scene imports this module

    spec = scene.spec
    if spec.problem_class not in SUPPORTED:
        raise ValueError(
            f"{spec.path}: problem class {spec.problem_class.value} is not replayed; libero_place "
            f"replays {', '.join(p.value for p in SUPPORTED)} (LIBERO-Object, -Spatial, -Goal)"
        )
    layout = LAYOUTS[spec.problem_class]
    objects, fixtures = set(scene.objects), set(scene.fixtures)
    regions = spec.regions
    sites: dict[str, tuple] = {}
    for name in (*scene.objects, *scene.fixtures):  # LIBERO searches objects, then fixtures
        for site, (size, joints) in _object_sites(scene.kinds[name].xml, f"{name}_").items():
            sites[site] = (size, joints, name)
    states = {n for n in (*scene.objects, *scene.fixtures) if n not in _NO_STATE} | set(sites)

    def site_of(region: str, predicate) -> tuple:
        if region not in sites or sites[region][0] is None:
            raise ValueError(f"{spec.path}: {predicate} needs a sized site {region!r} in its target's asset")
        return sites[region]

    properties, main, on_sites, in_sites, on_objects = [], [], [], [], []
    for predicate in spec.init:
        verb, args = predicate.name, predicate.args
        if verb == "on" and args[1] in objects:
            kind = scene.kinds[args[0]]
            rotation, axis = _rotation(kind)
            on_objects.append(
                _Sampler(
                    "on_object",
                    args[0],
                    footprint(kind.xml),
                    ((0.0, 0.0),),
                    ((0.0, 0.0),),
                    rotation,
                    axis,
                    reference=args[1],
                )
            )
            continue
        if verb == "in" and args[1] in regions:
            kind = scene.kinds[args[0]]
            rotation, axis = _rotation(kind)
            site_of(args[1], predicate)
            in_sites.append(
                _Sampler("in_site", args[0], footprint(kind.xml), ((0, 0),), ((0, 0),), rotation, axis,
                         reference=regions[args[1]].target, site=args[1])
            )  # fmt: skip
            continue
        if verb == "on" and args[1] in regions:
            region = regions[args[1]]
            if region.target in objects or region.target in fixtures:
                kind = scene.kinds[args[0]]
                rotation, axis = _rotation(kind)
                size = site_of(args[1], predicate)[0]
                on_sites.append(
                    _Sampler("on_site", args[0], footprint(kind.xml), ((-size[0] / 2, size[0] / 2),),
                             ((-size[1] / 2, size[1] / 2),), rotation, axis, reference=region.target, site=args[1])
                )  # fmt: skip
                continue
            x_ranges = tuple((r[0], r[2]) for r in region.ranges)
            y_ranges = tuple((r[1], r[3]) for r in region.ranges)
            if not x_ranges:
                raise ValueError(f"{spec.path}: {predicate}: region {args[1]} has no :ranges")
            if args[0] in fixtures:
                yaw = list(region.yaw_rotation[-1]) if region.yaw_rotation else [0, 0]  # LIBERO keeps the last
                main.append(
                    _Sampler("fixture", args[0], footprint(scene.kinds[args[0]].xml), x_ranges, y_ranges, yaw, "z")
                )
            elif args[0] in objects:
                kind = scene.kinds[args[0]]
                rotation, axis = _rotation(kind)
                main.append(_Sampler("region", args[0], footprint(kind.xml), x_ranges, y_ranges, rotation, axis))
            else:
                raise ValueError(f"{spec.path}: {predicate}: {args[0]!r} is neither an object nor a fixture")
        if verb in ("open", "close", "turnon", "turnoff") and args[0] in states:
            if args[0] in sites:
                _, joints, owner = sites[args[0]]
            else:
                owner = args[0]
                joints = _object_joints(scene.kinds[owner].xml, f"{owner}_")
            category = scene.kinds[owner].category
            ranges = ARTICULATION.get(category, {}).get(verb)
            if ranges is None:
                known = "; ".join(f"{c}: {', '.join(r)}" for c, r in ARTICULATION.items())
                raise ValueError(f"{spec.path}: {predicate}: no {verb} range for {category!r} (known: {known})")
            properties.append((ranges[0], ranges[1], joints))
    return _Plan(
        workspace_offset=tuple(layout.workspace_offset),
        fixture_z_offset=layout.z_offset,
        properties=tuple(properties),
        main=tuple(main),
        conditional=tuple(on_sites + in_sites),
        on_objects=tuple(on_objects),
    )


class _PlacementFailed(Exception):
    """robosuite's ``RandomizationError``: an object found no valid place in 5000 attempts."""


def _axis_quat(angle, axis: str, order: str) -> np.ndarray:
    """Rotation by ``angle`` about ``axis`` as robosuite's samplers write it: w, x, y, z
    (``order="wxyz"``) or LIBERO's object samplers' x, y, z, w (``order="xyzw"``)."""
    c, s = np.cos(angle / 2), np.sin(angle / 2)
    vector = {"x": [s, 0, 0], "y": [0, s, 0], "z": [0, 0, s]}.get(axis)
    if vector is None:
        raise ValueError(f"rotation axis must be 'x', 'y' or 'z'; got {axis!r}")
    return np.array([c, *vector] if order == "wxyz" else [*vector, c])


def _quat_multiply(q1: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """robosuite's ``quat_multiply`` (x, y, z, w; float32 result)."""
    x0, y0, z0, w0 = q0
    x1, y1, z1, w1 = q1
    return np.array(
        (
            x1 * w0 + y1 * z0 - z1 * y0 + w1 * x0,
            -x1 * z0 + y1 * w0 + z1 * x0 + w1 * y0,
            x1 * y0 - y1 * x0 + z1 * w0 + w1 * z0,
            -x1 * x0 - y1 * y0 - z1 * z0 + w1 * w0,
        ),
        dtype=np.float32,
    )


def _quat_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """robosuite's ``quat2mat`` (computed in float32, as robosuite does)."""
    q = np.asarray(q_xyzw).astype(np.float32)[[3, 0, 1, 2]]  # w, x, y, z
    n = np.dot(q, q)
    if n < _QUAT_EPS:
        return np.identity(3)
    q *= math.sqrt(2.0 / n)
    p = np.outer(q, q)
    return np.array(
        [
            [1.0 - p[2, 2] - p[3, 3], p[1, 2] - p[3, 0], p[1, 3] + p[2, 0]],
            [p[1, 2] + p[3, 0], 1.0 - p[1, 1] - p[3, 3], p[2, 3] - p[1, 0]],
            [p[1, 3] - p[2, 0], p[2, 3] + p[1, 0], 1.0 - p[1, 1] - p[2, 2]],
        ]
    )


def _sample_quat(rng: np.random.RandomState, rotation, axis, order: str) -> np.ndarray:
    """A sampler's ``_sample_quat``: a range draws one uniform angle, None one in [0, 2 pi), a
    number none; LIBERO's object samplers also take {axis: range} (one draw per axis, composed)."""
    if isinstance(rotation, dict):
        if order != "xyzw":
            raise ValueError("per-axis rotations are only supported by LIBERO's object samplers")
        quat = np.array([0.0, 0.0, 0.0, 1.0])
        for key, interval in rotation.items():
            angle = rng.uniform(high=max(interval), low=min(interval))
            quat = _quat_multiply(_axis_quat(angle, key, "xyzw"), quat)
        return quat
    if rotation is None:
        angle = rng.uniform(high=2 * np.pi, low=0)
    elif isinstance(rotation, (tuple, list)):
        angle = rng.uniform(high=max(rotation), low=min(rotation))
    else:
        angle = rotation
    return _axis_quat(angle, axis, order)


def _blocked(placed: dict, x, y, z, fp: Footprint) -> bool:
    """robosuite's overlap test against every placement so far."""
    for (px, py, pz), _, other in placed.values():
        if np.linalg.norm((x - px, y - py)) <= other.radius + fp.radius and z - pz <= other.top[-1] - fp.bottom[-1]:
            return True
    return False


def _place(rng, placed: dict, s: _Sampler, *, base, z_offset, shrink, check, order, site_offset=None):
    """The shared attempt loop of LIBERO's samplers; adds ``s.name`` to ``placed``.

    base: the reference offset (3,) [m]; shrink: the radius the ranges shrink by (0 for none);
    check: whether to reject overlaps; site_offset: the rotated site position added (site samplers).
    """
    if s.name in placed:
        raise ValueError(f"{s.name} is placed twice by the BDDL :init (LIBERO asserts on this)")
    for _ in range(RETRIES):
        idx = rng.randint(len(s.x_ranges))
        low, high = s.x_ranges[idx]
        if shrink is not None:
            low, high = low + shrink, high - shrink
        x = rng.uniform(high=high, low=low) + base[0]
        low, high = s.y_ranges[idx]
        if shrink is not None:
            low, high = low + shrink, high - shrink
        y = rng.uniform(high=high, low=low) + base[1]
        z = z_offset + base[2]
        if site_offset is not None:  # robosuite's order of additions: sample + base + site
            x, y, z = x + site_offset[0], y + site_offset[1], z + site_offset[2]
        z -= s.footprint.bottom[-1]
        if check and _blocked(placed, x, y, z, s.footprint):
            continue
        placed[s.name] = ((x, y, z), _sample_quat(rng, s.rotation, s.axis, order), s.footprint)
        return
    if s.kind == "in_site":
        raise ValueError(f"{s.name}: the original stops in pdb here (InSiteRegionRandomSampler found no place)")
    raise _PlacementFailed(s.name)


def workspace(scene, floor_margin: float, table_margin: float) -> tuple:
    """((x_lo, y_lo), (x_hi, y_hi)) [m, world]: where objects may be moved to on a scene's surface,
    the union of the placement regions of its :init (objects and fixtures) widened by
    ``floor_margin``, and on a table kept ``table_margin`` inside the table top's edge."""
    plan = _plan(scene)
    base = np.asarray(plan.workspace_offset[:2], np.float64)
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for s in plan.main:
        for (x0, x1), (y0, y1) in zip(s.x_ranges, s.y_ranges):
            lo = np.minimum(lo, base + (x0, y0) - s.footprint.radius)
            hi = np.maximum(hi, base + (x1, y1) + s.footprint.radius)
    if not np.isfinite(lo).all():
        raise ValueError(f"{scene.stem}: no placement region in :init to take the workspace from")
    lo, hi = lo - floor_margin, hi + floor_margin
    top = _table_top(scene)
    if top is not None:
        lo, hi = np.maximum(lo, top[0] + table_margin), np.minimum(hi, top[1] - table_margin)
    return tuple(float(v) for v in lo), tuple(float(v) for v in hi)


def surface_z(scene) -> float:
    """Height [m, world] of the surface a scene's objects rest on: the table top, else the floor."""
    top = _table_top(scene)
    if top is not None:
        return top[2]
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return float(d.geom_xpos[m.geom("floor").id, 2])


def _table_top(scene) -> tuple[np.ndarray, np.ndarray, float] | None:
    """(lo, hi) xy and the height [m, world] of the table's collision box (LIBERO's
    ``table_collision``); None for a scene without a table."""
    if "table" not in scene.spec.fixtures.values():
        return None
    m = scene.model
    g = m.geom("table_collision").id
    if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
        raise ValueError("the table's collision geom is not a box")
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    half = np.abs(d.geom_xmat[g].reshape(3, 3)) @ m.geom_size[g]
    return d.geom_xpos[g, :2] - half[:2], d.geom_xpos[g, :2] + half[:2], float(d.geom_xpos[g, 2] + half[2])


def _sample_main(rng, plan: _Plan, placed: dict) -> None:
    for s in plan.main:
        if s.kind == "fixture":
            _place(rng, placed, s, base=plan.workspace_offset, z_offset=plan.fixture_z_offset, shrink=None,
                   check=False, order="wxyz")  # fmt: skip
        else:
            _place(rng, placed, s, base=plan.workspace_offset, z_offset=OBJECT_Z_OFFSET, shrink=s.footprint.radius,
                   check=True, order="xyzw")  # fmt: skip


def _site_positions(model: mujoco.MjModel, joints: dict, names) -> dict:
    """World positions of sites in the freshly loaded model after ``mj_step1``: qpos0, with the
    articulated joints at the sampled values."""
    data = mujoco.MjData(model)
    for joint, value in joints.items():
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        if jid < 0:
            raise ValueError(f"joint {joint!r} is not in the scene's model")
        data.qpos[model.jnt_qposadr[jid]] = value
    mujoco.mj_kinematics(model, data)
    out = {}
    for name in names:
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
        if sid < 0:
            raise ValueError(f"site {name!r} is not in the scene's model")
        out[name] = data.site_xpos[sid].copy()
    return out


def _sample_conditional(rng, plan: _Plan, placed: dict, site_xpos: dict) -> None:
    for s in plan.conditional:
        if s.reference not in placed:
            raise ValueError(f"{s.name}: its reference {s.reference} is not placed before it (LIBERO asserts)")
        ref_pos, ref_quat, ref_fp = placed[s.reference]
        base = np.array(ref_pos)
        if s.kind == "on_site":
            base += np.array((0, 0, ref_fp.top[-1]))
        offset = _quat_matrix(np.asarray(ref_quat)[[1, 2, 3, 0]]) @ site_xpos[s.site]
        _place(rng, placed, s, base=base, z_offset=0.0, shrink=s.footprint.radius if s.kind == "on_site" else 0,
               check=True, order="xyzw", site_offset=offset)  # fmt: skip
    for s in plan.on_objects:
        if s.reference not in placed:
            raise ValueError(f"{s.name}: its reference {s.reference} is not placed before it (LIBERO asserts)")
        ref_pos, _, ref_fp = placed[s.reference]
        base = np.array(ref_pos) + np.array((0, 0, ref_fp.top[-1]))
        _place(rng, placed, s, base=base, z_offset=OBJECT_Z_OFFSET, shrink=None, check=False, order="xyzw")


# --------------------------------------------------------------------------
# Resets
# --------------------------------------------------------------------------


def _attempt_reset(rng, plan: _Plan, loads: int, model) -> tuple[dict, dict] | None:
    """One try of ``_reset_internal``'s draws -> (placements, joint values), None if a placement
    failed (robosuite's ``RandomizationError``). ``loads``: model loads so far (copies of the
    property samplers)."""
    rng.randn(PANDA_DOF)
    joints: dict[str, float] = {}
    for _copy in range(loads):
        for low, high, names in plan.properties:
            value = rng.uniform(high=high, low=low)
            joints.update(dict.fromkeys(names, value))
    placed: dict = {}
    try:
        _sample_main(rng, plan, placed)
        site_xpos = _site_positions(model, joints, {s.site for s in plan.conditional}) if plan.conditional else {}
        _sample_conditional(rng, plan, placed, site_xpos)
    except _PlacementFailed:
        return None
    return placed, joints


def reset_draws(
    scene, seed: int = OPENPI_SEED, resets: int = 1, model: mujoco.MjModel | None = None
) -> list[ResetDraw]:
    """The first ``resets`` resets of the original after ``env.seed(seed)``; entry e is episode e's.

    Args:
        scene: a ``libero_scene.LiberoScene`` (Floor or Tabletop problem class).
        seed: the ``env.seed`` value (openpi: 7).
        resets: how many resets to replay (>= 1).
        model: the scene's model with the fixtures at their compiled poses, for the conditional
            samplers' site positions (default: compiled from ``scene.xml``; only needed when the
            task places objects on or in sites).

    Raises:
        ValueError: a problem class or BDDL construct this module does not replay, or a scene no
            reset can place.
    """
    if resets < 1:
        raise ValueError(f"resets must be >= 1; got {resets}")
    plan = _plan(scene)
    if plan.conditional and model is None:
        model = mujoco.MjModel.from_xml_string(scene.xml)
    fixtures = set(scene.fixtures)
    rng = np.random.RandomState(seed)
    loads = 1  # the constructor's model load appended the first copy of the property samplers
    out = []
    for _ in range(resets):
        attempts = 0
        while True:  # LIBERO's ControlEnv.reset: retry the whole reset on RandomizationError
            attempts += 1
            loads += 1  # the hard reset reloads the model, appending one more copy
            if attempts > MAX_RESET_ATTEMPTS:
                raise ValueError(f"{scene.stem}: no placement in {MAX_RESET_ATTEMPTS} reset attempts")
            attempt = _attempt_reset(rng, plan, loads, model)
            if attempt is not None:
                break
        placed, joints = attempt
        out.append(
            ResetDraw(
                fixtures={n: (np.array(p, dtype=np.float64), np.asarray(q, dtype=np.float64)) for n, (p, q, _) in placed.items() if n in fixtures},
                objects={n: (np.array(p, dtype=np.float64), np.asarray(q, dtype=np.float64)) for n, (p, q, _) in placed.items() if n not in fixtures},
                joints=joints,
                attempts=attempts,
                rng_state=rng.get_state(),
            )
        )  # fmt: skip
    return out


def episode_fixtures(scene, episode: int = 0, seed: int = OPENPI_SEED, model: mujoco.MjModel | None = None) -> dict:
    """Fixture poses of openpi's episode ``episode`` (its ``episode + 1``-th reset): fixture ->
    (pos (3,) [m], quat (4,) wxyz)."""
    if episode < 0:
        raise ValueError(f"episode must be >= 0; got {episode}")
    return reset_draws(scene, seed=seed, resets=episode + 1, model=model)[-1].fixtures


def place(model: mujoco.MjModel, poses: dict) -> mujoco.MjModel:
    """A copy of ``model`` with each fixture's root body ``<fixture>_main`` at ``poses[fixture]``
    ((pos (3,) [m], quat (4,) wxyz)), as LIBERO writes ``sim.model.body_pos`` / ``body_quat``."""
    placed = copy.copy(model)  # MjModel's copy is a deep one (mj_copyModel)
    for name, (pos, quat) in poses.items():
        bid = mujoco.mj_name2id(placed, mujoco.mjtObj.mjOBJ_BODY, f"{name}_main")
        if bid < 0:
            raise ValueError(f"fixture {name!r}: the model has no body {name}_main")
        placed.body_pos[bid] = pos
        placed.body_quat[bid] = quat
    return placed


# --------------------------------------------------------------------------
# Against the original
# --------------------------------------------------------------------------


def compare(draws: list[ResetDraw], reference: dict) -> dict:
    """Largest absolute differences between ``draws`` and the original's resets
    (``envs_mjx.reference.fixture_poses`` for as many resets): fixture pos [m] / quat, object
    placement pos [m] / quat, sampled joint values, and whether NumPy's RNG state after every reset
    is identical (``rng_equal``)."""
    resets = len(draws)
    if reference["body_pos"].shape[0] != resets:
        raise ValueError(f"the reference has {reference['body_pos'].shape[0]} resets; draws have {resets}")
    if set(reference["fixtures"]) != set(draws[0].fixtures):
        raise ValueError(f"fixtures differ: reference {reference['fixtures']}, port {sorted(draws[0].fixtures)}")
    if set(reference["objects"]) != set(draws[0].objects):
        raise ValueError(f"objects differ: reference {reference['objects']}, port {sorted(draws[0].objects)}")
    out = dict.fromkeys(("fixture_pos", "fixture_quat", "object_pos", "object_quat", "joints"), 0.0)
    rng_equal = True
    for r, draw in enumerate(draws):
        for i, name in enumerate(reference["fixtures"]):
            pos, quat = draw.fixtures[name]
            out["fixture_pos"] = max(out["fixture_pos"], float(np.abs(pos - reference["body_pos"][r, i]).max()))
            out["fixture_quat"] = max(out["fixture_quat"], float(np.abs(quat - reference["body_quat"][r, i]).max()))
        for i, name in enumerate(reference["objects"]):
            pos, quat = draw.objects[name]
            qpos = reference["object_qpos"][r, i]
            out["object_pos"] = max(out["object_pos"], float(np.abs(pos - qpos[:3]).max()))
            out["object_quat"] = max(out["object_quat"], float(np.abs(quat - qpos[3:]).max()))
        for joint, value in draw.joints.items():
            if joint not in reference["joints"]:
                raise ValueError(f"joint {joint!r} is not one of the reference's fixture joints")
            ref_value = reference["joint_qpos"][r, list(reference["joints"]).index(joint)]
            out["joints"] = max(out["joints"], abs(float(value) - float(ref_value)))
        _, key, pos, has_gauss, gauss = draw.rng_state
        rng_equal &= bool(
            np.array_equal(key, reference["rng_key"][r])
            and pos == reference["rng_pos"][r]
            and has_gauss == reference["rng_has_gauss"][r]
            and gauss == reference["rng_gauss"][r]
        )
    return {**out, "rng_equal": rng_equal}


def _parser():
    from envs_mjx import cli

    parser = cli.parser(__doc__, prog="python -m envs_mjx.libero_place")
    parser.add_argument("--suite", required=True, choices=libero_data.SUITES, help="LIBERO suite")
    parser.add_argument("--task", type=int, action="append", help="task index (repeatable; default: all)")
    parser.add_argument("--resets", type=int, default=1, help="resets after seeding (episodes 0..N-1; default 1)")
    parser.add_argument("--seed", type=int, default=OPENPI_SEED, help=f"env.seed (default {OPENPI_SEED}, openpi's)")
    parser.add_argument(
        "--check", action="store_true", help="also run the original (reference venv) and report the differences"
    )
    return parser


@cli.command
def main(argv=None) -> int:
    """Prints each task's fixture poses per reset (or, with --check, its differences to the original)."""
    from envs_mjx import libero_scene

    args = _parser().parse_args(argv)
    with cli.bad_input(ValueError):
        if args.resets < 1:
            raise ValueError(f"--resets must be >= 1; got {args.resets}")
        tasks = args.task if args.task else list(range(len(libero_data.task_order(args.suite))))
        scenes = [libero_scene.build(args.suite, t) for t in tasks]
    report = {}
    for task, scene in zip(tasks, scenes):
        draws = reset_draws(scene, seed=args.seed, resets=args.resets)
        if args.check:
            from envs_mjx import reference

            entry = compare(draws, reference.fixture_poses(args.suite, task, args.resets, seed=args.seed))
        else:
            entry = [{f: [p.tolist(), q.tolist()] for f, (p, q) in d.fixtures.items()} for d in draws]
        report[str(task)] = entry
        print(json.dumps({"task": task, "stem": scene.stem, "result": entry}), flush=True)
    cli.emit({"suite": args.suite, "seed": args.seed, "resets": args.resets, "tasks": report})
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
