"""Primitive-geometry stand-ins for LIBERO's object and fixture categories.

LIBERO's meshes are not shipped, so each category is a few boxes / cylinders with LIBERO's
collision extents (measured from LIBERO's asset XMLs at their LIBERO scale, upright as LIBERO places
them), its dominant texture colour, LIBERO's density (100 kg/m^3) and friction (0.95). Body origins
of movable objects are at the geometric centre, so the position predicates (In / On) see the same
point LIBERO's do up to a few millimetres.

Each builder adds geoms (and sites, joints, child bodies for articulated fixtures) to a body whose
pose the scene compiler has already set, and returns an `ObjectInfo` describing what the scene
compiler, the expert and the predicates need to know.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import mujoco

GEOM = mujoco.mjtGeom
# kg/m^3. LIBERO uses 100, which makes a soup can weigh 23 g; MuJoCo's soft-contact impedance scales
# with the bodies' mass, and at that mass pads sink ~2 cm into a grasped can. 400 gives 90-300 g
# items (HOPE's real ones weigh 100-400 g) and grasps that hold.
DENSITY = 400.0
FRICTION = (0.95, 0.005, 0.0001)  # LIBERO's sliding friction; small torsional/rolling
VISUAL = dict(contype=0, conaffinity=0, group=1, density=0.0)  # render-only geoms


@dataclasses.dataclass(frozen=True)
class ObjectInfo:
    """What the rest of the package knows about a built object.

    half_extents: (3,) half-size of the upright bounding box [m]; origin at its centre for
      movable objects, at the bottom centre for fixtures.
    radius: footprint radius used for non-overlapping placement [m].
    grasp: how the expert grasps it: "body" (close across the body, jaw along the narrow
      horizontal axis) or "rim" (pinch a wall of a bowl-like object).
    grasp_width: jaw gap needed to pass around the grasped part [m].
    top: height of the top surface above the origin [m] (things placed on it rest here).
    sites: names (without the instance prefix) of region sites the builder added.
    movable: free body (object) or fixed (fixture).
    """

    category: str
    half_extents: tuple[float, float, float]
    radius: float
    grasp: str = "body"
    grasp_width: float = 0.0
    top: float = 0.0
    sites: tuple[str, ...] = ()
    movable: bool = True


Builder = Callable[[mujoco.MjsBody, str], ObjectInfo]
_REGISTRY: dict[str, Builder] = {}


def _register(*categories: str):
    def deco(fn):
        for c in categories:
            _REGISTRY[c] = fn
        return fn

    return deco


def categories() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def build(category: str, body: mujoco.MjsBody, name: str) -> ObjectInfo:
    """Adds the stand-in of `category` to `body`; `name` prefixes its geoms and sites."""
    try:
        builder = _REGISTRY[category]
    except KeyError:
        raise ValueError(
            f"no stand-in geometry for object category {category!r}; known categories: "
            f"{', '.join(categories())}. Add one in envs_mjx/objects.py."
        ) from None
    return builder(body, name, category)


def _col(body, name, type_, size, pos=(0, 0, 0), rgba=(0.5, 0.5, 0.5, 1), quat=(1, 0, 0, 0), **kw):
    kw.setdefault("density", DENSITY)
    return body.add_geom(
        name=name,
        type=type_,
        size=list(size) + [0] * (3 - len(size)),
        pos=list(pos),
        quat=list(quat),
        rgba=list(rgba),
        friction=list(FRICTION),
        condim=3,
        **kw,
    )


def _vis(body, type_, size, pos=(0, 0, 0), rgba=(0.5, 0.5, 0.5, 1), quat=(1, 0, 0, 0)):
    return body.add_geom(
        type=type_, size=list(size) + [0] * (3 - len(size)), pos=list(pos), quat=list(quat), rgba=list(rgba), **VISUAL
    )


# --- grocery items (HOPE objects in LIBERO-Object) -------------------------------------------
# (half extents x, y, z [m], body colour, accent colour) at LIBERO's scale, upright.
_CANS = {
    "alphabet_soup": (0.031, 0.038, (0.43, 0.32, 0.20, 1), (0.15, 0.30, 0.65, 1)),
    "tomato_sauce": (0.031, 0.038, (0.80, 0.15, 0.10, 1), (0.45, 0.55, 0.35, 1)),
}
_BOXES = {
    "cream_cheese": ((0.0405, 0.0215, 0.009), (0.41, 0.44, 0.51, 1), (0.9, 0.9, 0.9, 1)),
    "butter": ((0.038, 0.020, 0.0085), (0.60, 0.12, 0.05, 1), (0.8, 0.8, 0.8, 1)),
    "chocolate_pudding": ((0.040, 0.023, 0.0135), (0.35, 0.22, 0.12, 1), (0.41, 0.44, 0.51, 1)),
    "cookies": ((0.0415, 0.031, 0.0095), (0.60, 0.15, 0.05, 1), (0.7, 0.7, 0.7, 1)),
}
_BOTTLES = {  # body box + cap cylinder; the cap is part of the height
    "bbq_sauce": ((0.0145, 0.0235, 0.0535), (0.30, 0.08, 0.02, 1), (0.1, 0.1, 0.1, 1)),
    "salad_dressing": ((0.018, 0.0265, 0.073), (0.85, 0.85, 0.80, 1), (0.06, 0.26, 0.13, 1)),
    "ketchup": ((0.0185, 0.028, 0.073), (0.70, 0.12, 0.03, 1), (0.95, 0.95, 0.95, 1)),
}
_CARTONS = {
    "milk": ((0.0265, 0.0265, 0.0655), (0.95, 0.95, 0.95, 1), (0.55, 0.10, 0.05, 1)),
    "orange_juice": ((0.0265, 0.0265, 0.0655), (0.95, 0.55, 0.10, 1), (0.95, 0.95, 0.95, 1)),
}


@_register(*_CANS)
def _can(body, name, category):
    r, hz, rgba, accent = _CANS[category]
    # Collision: an octagonal prism of two boxes (apothem r). MJX-Warp's box-cylinder contacts
    # squirt a squeezed cylinder out of the jaws; box-box contacts hold it.
    for i, yaw in enumerate((0.0, math.pi / 4)):
        _col(
            body,
            f"{name}_g{i}",
            GEOM.mjGEOM_BOX,
            (r, r * math.tan(math.pi / 8) * 1.0 + 1e-4, hz),
            quat=(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)),
            rgba=rgba,
            group=3,
        )
        _col(
            body,
            f"{name}_g{i + 2}",
            GEOM.mjGEOM_BOX,
            (r * math.tan(math.pi / 8) + 1e-4, r, hz),
            quat=(math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)),
            rgba=rgba,
            group=3,
        )
    _vis(body, GEOM.mjGEOM_CYLINDER, (r, hz), rgba=rgba)
    _vis(body, GEOM.mjGEOM_CYLINDER, (r + 0.0005, hz * 0.45), rgba=accent)  # label band
    return ObjectInfo(category, (r, r, hz), radius=r, grasp_width=2 * r, top=hz)


@_register(*_BOXES)
def _box(body, name, category):
    half, rgba, accent = _BOXES[category]
    _col(body, f"{name}_g0", GEOM.mjGEOM_BOX, half, rgba=rgba)
    _vis(body, GEOM.mjGEOM_BOX, (half[0] * 0.6, half[1] * 0.6, 0.0005), pos=(0, 0, half[2]), rgba=accent)
    return ObjectInfo(
        category, half, radius=math.hypot(half[0], half[1]), grasp_width=2 * min(half[0], half[1]), top=half[2]
    )


@_register(*_BOTTLES)
def _bottle(body, name, category):
    (hx, hy, hz), rgba, accent = _BOTTLES[category]
    body_h = hz * 0.82  # shoulder height fraction of the bottle
    _col(body, f"{name}_g0", GEOM.mjGEOM_BOX, (hx, hy, body_h), pos=(0, 0, -hz + body_h), rgba=rgba)
    cap_r, cap_h = 0.6 * min(hx, hy), hz - body_h
    _col(body, f"{name}_g1", GEOM.mjGEOM_CYLINDER, (cap_r, cap_h), pos=(0, 0, hz - cap_h), rgba=accent)
    return ObjectInfo(category, (hx, hy, hz), radius=math.hypot(hx, hy), grasp_width=2 * min(hx, hy), top=hz)


@_register(*_CARTONS)
def _carton(body, name, category):
    (hx, hy, hz), rgba, accent = _CARTONS[category]
    roof = 0.012  # m, gable roof height
    _col(body, f"{name}_g0", GEOM.mjGEOM_BOX, (hx, hy, hz - roof / 2), pos=(0, 0, -roof / 2), rgba=rgba)
    _vis(body, GEOM.mjGEOM_BOX, (hx, hy * 0.7, roof / 2), pos=(0, 0, hz - roof / 2), rgba=accent)
    return ObjectInfo(category, (hx, hy, hz), radius=math.hypot(hx, hy), grasp_width=2 * hx, top=hz)


# --- bowls, ramekin, plate ---------------------------------------------------------------------
def _ring(body, name, radius, wall, half_h, z, n, rgba, extra_kw=None):
    """n wall boxes around a circle of `radius` (centre of the wall) [m]."""
    half_len = radius * math.tan(math.pi / n) + wall  # overlap the joints slightly
    for i in range(n):
        a = 2 * math.pi * i / n
        quat = (math.cos(a / 2), 0, 0, math.sin(a / 2))
        _col(
            body,
            f"{name}_w{i}",
            GEOM.mjGEOM_BOX,
            (wall, half_len, half_h),
            pos=(radius * math.cos(a), radius * math.sin(a), z),
            quat=quat,
            rgba=rgba,
            **(extra_kw or {}),
        )


_BOWLS = {  # outer radius, half height, wall half-thickness [m], colour
    "akita_black_bowl": (0.0535, 0.0253, 0.004, (0.05, 0.05, 0.05, 1)),
    "glazed_rim_porcelain_ramekin": (0.0445, 0.021, 0.004, (0.91, 0.93, 0.94, 1)),
}


@_register(*_BOWLS)
def _bowl(body, name, category):
    r, hz, wall, rgba = _BOWLS[category]
    base_h = 0.004
    # The floor spans the walls, so a bowl stacked on a narrower ramekin rests on its rim instead of
    # swallowing it (and lifting it along).
    _col(body, f"{name}_base", GEOM.mjGEOM_CYLINDER, (r - 2 * wall, base_h), pos=(0, 0, -hz + base_h), rgba=rgba)
    _ring(body, name, r - wall, wall, hz - base_h, base_h, 8, rgba)
    return ObjectInfo(category, (r, r, hz), radius=r, grasp="rim", grasp_width=4 * wall, top=hz)


@_register("plate")
def _plate(body, name, category):
    r, hz = 0.069, 0.0095
    rgba = (0.95, 0.95, 0.95, 1)
    _col(body, f"{name}_base", GEOM.mjGEOM_CYLINDER, (r * 0.85, 0.003), pos=(0, 0, -hz + 0.003), rgba=rgba)
    _ring(body, name, r - 0.006, 0.006, 0.004, -hz + 0.009, 8, rgba)
    return ObjectInfo(category, (r, r, hz), radius=r, grasp="rim", grasp_width=0.03, top=-hz + 0.006)


@_register("basket")
def _basket(body, name, category):
    hx, hy, hz = 0.0785, 0.085, 0.071
    wall = 0.006
    rgba = (0.60, 0.45, 0.30, 1)
    _col(body, f"{name}_floor", GEOM.mjGEOM_BOX, (hx, hy, 0.004), pos=(0, 0, -hz + 0.004), rgba=rgba)
    for i, (px, py, sx, sy) in enumerate(
        [(hx - wall, 0, wall, hy), (-hx + wall, 0, wall, hy), (0, hy - wall, hx, wall), (0, -hy + wall, hx, wall)]
    ):
        _col(body, f"{name}_w{i}", GEOM.mjGEOM_BOX, (sx, sy, hz), pos=(px, py, 0), rgba=rgba)
    # LIBERO's contain_region: half-size (0.061, 0.061, 0.069), centred 0.072 m above the bottom.
    body.add_site(
        name=f"{name}_contain_region",
        type=GEOM.mjGEOM_BOX,
        size=[0.061, 0.061, 0.069],
        pos=[0, 0, -hz + 0.072],
        rgba=[0, 1, 0, 0],
    )
    return ObjectInfo(
        category,
        (hx, hy, hz),
        radius=math.hypot(hx, hy),
        grasp="rim",
        grasp_width=0.03,
        top=-hz + 0.008,
        sites=("contain_region",),
    )


# --- fixtures -----------------------------------------------------------------------------------
@_register("flat_stove")
def _flat_stove(body, name, category):
    """Origin at the knob end, bottom of the stove; the burner plate is 0.15 m along +x."""
    metal, dark = (0.42, 0.42, 0.42, 1), (0.08, 0.08, 0.08, 1)
    _col(body, f"{name}_plate", GEOM.mjGEOM_BOX, (0.095, 0.095, 0.0125), pos=(0.15, 0, 0.0125), rgba=metal, density=0)
    _vis(body, GEOM.mjGEOM_CYLINDER, (0.06, 0.001), pos=(0.15, 0, 0.0255), rgba=(0.55, 0.1, 0.05, 1))
    _vis(body, GEOM.mjGEOM_CYLINDER, (0.015, 0.01), pos=(0.04, 0, 0.01), rgba=dark)
    body.add_site(
        name=f"{name}_cook_region",
        type=GEOM.mjGEOM_BOX,
        size=[0.075, 0.075, 0.0025],
        pos=[0.15, 0, 0.025],
        rgba=[1, 0, 0, 0],
    )
    return ObjectInfo(category, (0.25, 0.095, 0.0125), radius=0.2, top=0.025, sites=("cook_region",), movable=False)


# Wooden cabinet: three drawers sliding along local +y (opening is negative q, toward -y).
CABINET_DRAWER_RANGE = (-0.16, 0.01)  # m, LIBERO's drawer joint range
CABINET_OPEN_BELOW = -0.14  # m: Open(drawer) holds for q < this (LIBERO)
CABINET_CLOSED_ABOVE = 0.0  # m: Close(drawer) holds for q > this (LIBERO)
_CAB = dict(hx=0.127, hy=0.110, hz=0.111, wall=0.006)
_LEVELS = {"bottom": 0.011, "middle": 0.080, "top": 0.149}  # drawer bottom height [m]
_LEVEL_H = 0.068  # m, drawer height


@_register("wooden_cabinet")
def _wooden_cabinet(body, name, category):
    wood, dark = (0.30, 0.22, 0.15, 1), (0.15, 0.12, 0.09, 1)
    hx, hy, hz, w = _CAB["hx"], _CAB["hy"], _CAB["hz"], _CAB["wall"]
    kw = dict(density=0)
    _col(body, f"{name}_top", GEOM.mjGEOM_BOX, (hx, hy, w), pos=(0, 0, 2 * hz - w), rgba=wood, **kw)
    _col(body, f"{name}_bottom", GEOM.mjGEOM_BOX, (hx, hy, w), pos=(0, 0, w), rgba=wood, **kw)
    _col(body, f"{name}_back", GEOM.mjGEOM_BOX, (hx, w, hz), pos=(0, hy - w, hz), rgba=wood, **kw)
    for s in (-1, 1):
        _col(body, f"{name}_side{s + 1}", GEOM.mjGEOM_BOX, (w, hy, hz), pos=(s * (hx - w), 0, hz), rgba=wood, **kw)
    dx, dy = hx - 2 * w - 0.002, hy - w - 0.004  # drawer half extents inside the carcass
    for level, z0 in _LEVELS.items():
        drawer = body.add_body(name=f"{name}_{level}_drawer", pos=[0, -0.002, z0])
        drawer.add_joint(
            name=f"{name}_{level}_level",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=[0, 1, 0],
            range=list(CABINET_DRAWER_RANGE),
            damping=50.0,
            armature=0.5,
        )
        dkw = dict(density=200.0)
        _col(drawer, f"{name}_{level}_floor", GEOM.mjGEOM_BOX, (dx, dy, 0.003), pos=(0, 0, 0.003), rgba=wood, **dkw)
        _col(
            drawer,
            f"{name}_{level}_front",
            GEOM.mjGEOM_BOX,
            (dx + w, 0.006, _LEVEL_H / 2),
            pos=(0, -dy - 0.006, _LEVEL_H / 2),
            rgba=dark,
            **dkw,
        )
        _col(
            drawer,
            f"{name}_{level}_rear",
            GEOM.mjGEOM_BOX,
            (dx, 0.004, _LEVEL_H / 2 - 0.01),
            pos=(0, dy - 0.004, _LEVEL_H / 2 - 0.01),
            rgba=wood,
            **dkw,
        )
        for s in (-1, 1):
            _col(
                drawer,
                f"{name}_{level}_side{s + 1}",
                GEOM.mjGEOM_BOX,
                (0.004, dy, _LEVEL_H / 2 - 0.01),
                pos=(s * (dx - 0.004), 0, _LEVEL_H / 2 - 0.01),
                rgba=wood,
                **dkw,
            )
        _vis(drawer, GEOM.mjGEOM_BOX, (0.03, 0.006, 0.006), pos=(0, -dy - 0.018, _LEVEL_H / 2), rgba=(0.7, 0.7, 0.7, 1))
        # LIBERO's {level}_region: the drawer's interior, moving with the drawer.
        drawer.add_site(
            name=f"{name}_{level}_region",
            type=GEOM.mjGEOM_BOX,
            size=[dx - 0.01, dy - 0.01, 0.03],
            pos=[0, 0, 0.036],
            rgba=[0, 0, 1, 0],
        )
    body.add_site(
        name=f"{name}_top_side",
        type=GEOM.mjGEOM_BOX,
        size=[hx - 0.005, hy - 0.015, 0.0015],
        pos=[0, 0, 2 * hz],
        rgba=[0, 0, 1, 0],
    )
    sites = tuple(f"{lv}_region" for lv in _LEVELS) + ("top_side",)
    return ObjectInfo(category, (hx, hy, hz), radius=math.hypot(hx, hy), top=2 * hz, sites=sites, movable=False)
