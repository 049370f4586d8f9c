"""LIBERO's scenes compiled from LIBERO's own assets: the MuJoCo model the original LIBERO builds.

    scene = libero_scene.build("libero_object", 0)
    scene.model            # mujoco.MjModel in LIBERO's joint order: its initial states load directly
    scene.objects          # movable objects, LIBERO's order ("alphabet_soup_1", ...)
    scene.fixtures         # fixtures, LIBERO's order ("wooden_cabinet_1", ...)

The original builds a scene by assembling MJCF trees (robosuite 1.4's ``MujocoXML`` merging,
LIBERO's problem classes, arenas and object classes) and compiling the result; this module makes
the same tree from the same files, following the rules in :mod:`envs_mjx.mjcf`:

1. the world template (robosuite's ``base.xml``: solver options, ``timestep`` 2 ms);
2. the arena of the task's problem class (LIBERO's ``scenes/*.xml`` with its floor and wall
   textures; the table sized and placed as LIBERO's ``TableArena``), the problem class's cameras
   (``agentview`` ...), and one box site per workspace region of the BDDL file;
3. robosuite's Panda (``robot0_``: joint damping, friction loss, armature as robosuite sets them)
   with its mount (``mount0_``; LIBERO's floor scenes use robosuite's null mount) and the Panda
   gripper (``gripper0_``), its base placed where the problem class puts it;
4. the BDDL file's objects, then its fixtures, each from its asset file (``<name>_`` prefix,
   root body ``<name>_main``; objects get a free joint ``<name>_joint0`` with damping 0.0005,
   fixtures none);

then places the fixtures as LIBERO's ``reset`` does with openpi's seed (:mod:`envs_mjx.libero_place`)
and hides what the original hides after compiling. ``tests/test_libero_scene.py`` checks the
compiled model field by field against the original's own (``python -m envs_mjx.reference
--save-xml``).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import re
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

from envs_mjx import bddl, cli, libero_data, libero_place, mjcf
from envs_mjx.bddl import ProblemClass, TaskSpec

__all__ = ["LiberoScene", "ObjectKind", "Layout", "LAYOUTS", "build", "compile_xml", "object_kind"]

#: robosuite's physics step (``macros.SIMULATION_TIMESTEP``) [s].
TIMESTEP = 0.002
#: Panda joint damping LIBERO's MountedPanda / OnTheGroundPanda set (forced) [N m s/rad].
PANDA_DAMPING = (0.1, 0.1, 0.1, 0.1, 0.1, 0.01, 0.01)
#: robosuite's ``RobotModel`` defaults for joints that set none: friction loss, damping [N m (s)/rad].
ROBOT_FRICTIONLOSS = 0.1
ROBOT_DAMPING = 0.1
#: Free-joint damping of LIBERO's movable objects [N s/m].
OBJECT_JOINT_DAMPING = "0.0005"
#: The robot's root body (robosuite's Panda, prefixed).
ROBOT_ROOT = "robot0_base"


@dataclasses.dataclass(frozen=True)
class Layout:
    """What one LIBERO problem class fixes about a scene (``libero/envs/problems/*.py``).

    Attributes:
        workspace: the fixture name the BDDL regions of the workspace target (``"floor"``,
            ``"main_table"``); also the skipped fixture category's instance.
        workspace_category: the fixture category LIBERO does not load as an object.
        arena: ``"floor"`` (``EmptyArena``) or ``"table"`` (``TableArena``).
        scene_xml: the arena file under the assets folder.
        mounted: robosuite's Rethink mount under the Panda (False: robosuite's null mount).
        workspace_offset: the problem class's workspace origin [m].
        z_offset: height above the workspace surface that placements start at [m].
        table_full_size: the table's full extents (table arenas) [m].
        table_friction: the table's sliding, torsional, rolling friction.
        cameras: camera name -> (pos [m], quat wxyz) the problem class sets.
        floor_style, wall_style: LIBERO's texture styles (``arenas/style.py``).
    """

    workspace: str
    workspace_category: str
    arena: str
    scene_xml: str
    mounted: bool
    workspace_offset: tuple[float, float, float]
    z_offset: float
    cameras: dict
    table_full_size: tuple[float, float, float] | None = None
    table_friction: tuple[float, float, float] = (0.6, 0.005, 0.0001)
    floor_style: str = "light-gray"
    wall_style: str = "light-gray-plaster"

    def robot_base(self) -> np.ndarray:
        """Where the problem class puts the robot's base (``base_xpos_offset``) [m]."""
        if self.arena == "floor":
            return np.array((-0.6, 0, 0), dtype=object)
        return np.array((-0.16 - self.table_full_size[0] / 2, 0, 0), dtype=object)


# The agent-view camera of both tabletop and floor scenes looks down at the workspace with the
# same tilt; LIBERO's values, verbatim.
_AGENTVIEW_QUAT = (0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349)
_GALLERY = ((2.844547668904445, 2.1279684793440667, 3.128616846013882),
            (0.42261379957199097, 0.23374411463737488, 0.41646939516067505, 0.7702690958976746))  # fmt: skip

LAYOUTS: dict[ProblemClass, Layout] = {
    ProblemClass.FLOOR: Layout(
        workspace="floor",
        workspace_category="floor",
        arena="floor",
        scene_xml="scenes/libero_floor_base_style.xml",
        mounted=False,
        workspace_offset=(0, 0, -0.035),
        z_offset=-0.025,
        cameras={
            "agentview": (
                (0.8965773716836134, 5.216182733499864e-07, 0.65),
                (0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979),
            ),
            "frontview": ((1.0, 0.0, 0.65), (0.56, 0.43, 0.43, 0.56)),
            "galleryview": _GALLERY,
        },
    ),
    ProblemClass.TABLETOP: Layout(
        workspace="main_table",
        workspace_category="table",
        arena="table",
        scene_xml="scenes/libero_tabletop_base_style.xml",
        mounted=True,
        workspace_offset=(0, 0, 0.90),
        z_offset=0.01 - 0.05,
        table_full_size=(1.0, 1.2, 0.05),
        cameras={
            "agentview": ((0.6586131746834771, 0.0, 1.6103500240372423), _AGENTVIEW_QUAT),
            "frontview": ((1.0, 0.0, 1.48), (0.56, 0.43, 0.43, 0.56)),
            "galleryview": _GALLERY,
        },
    ),
}


@dataclasses.dataclass(frozen=True)
class ObjectKind:
    """How LIBERO makes one object category (its class in ``libero/envs/objects``).

    Attributes:
        category: BDDL category, e.g. ``"akita_black_bowl"``.
        xml: the asset file, relative to the assets folder.
        rotation: the class's placement rotation range (min, max) [rad], or per-axis ranges.
        rotation_axis: the axis that rotation turns about (None: several, per ``rotation``).
    """

    category: str
    xml: str
    rotation: tuple | dict
    rotation_axis: str | None


_HALF_PI = np.pi / 2
# Families: the asset folder and the family's default placement rotation (LIBERO's base classes).
_FAMILIES = {
    "hope": ("stable_hope_objects/{c}/{c}.xml", (_HALF_PI, _HALF_PI), "x"),
    "scanned": ("stable_scanned_objects/{c}/{c}.xml", (_HALF_PI, _HALF_PI), "x"),
    "turbosquid": ("turbosquid_objects/{c}/{c}.xml", (0, 0), "x"),
    "articulated": ("articulated_objects/{c}.xml", (np.pi / 4, _HALF_PI), "x"),
}
# category -> family, and the classes that override their family's rotation (LIBERO's values).
_CATEGORIES = {
    **dict.fromkeys(
        ("alphabet_soup", "bbq_sauce", "butter", "chocolate_pudding", "cookies", "cream_cheese", "ketchup",
         "milk", "new_salad_dressing", "orange_juice", "salad_dressing", "tomato_sauce"), "hope"),
    **dict.fromkeys(
        ("akita_black_bowl", "basket", "chefmate_8_frypan", "glazed_rim_porcelain_ramekin", "plate",
         "white_bowl"), "scanned"),
    **dict.fromkeys(
        ("black_book", "desk_caddy", "moka_pot", "porcelain_mug", "red_coffee_mug", "white_yellow_mug",
         "wine_bottle", "wine_rack", "wooden_tray", "wooden_two_layer_shelf", "yellow_book"), "turbosquid"),
    **dict.fromkeys(("flat_stove", "microwave", "white_cabinet", "wooden_cabinet"), "articulated"),
}  # fmt: skip
_UPRIGHT = {"x": (_HALF_PI, _HALF_PI), "z": (_HALF_PI, _HALF_PI)}  # one draw per axis
_ROTATIONS = {
    "alphabet_soup": ((_HALF_PI, _HALF_PI), "z"),
    "tomato_sauce": ((_HALF_PI, _HALF_PI), "z"),
    "ketchup": (_UPRIGHT, None),
    "salad_dressing": (_UPRIGHT, None),
    "milk": (_UPRIGHT, "x"),
    "orange_juice": (_UPRIGHT, "x"),
    "butter": ((0.0, 0.0), "x"),
    "chocolate_pudding": ((0.0, 0.0), "x"),
    "cream_cheese": ((0.0, 0.0), "x"),
    "new_salad_dressing": ({"x": (_HALF_PI, _HALF_PI), "z": (_HALF_PI, _HALF_PI)}, None),
    "black_book": ((-_HALF_PI, -np.pi / 4), "x"),
    "yellow_book": ((-_HALF_PI, -np.pi / 4), "x"),
    "porcelain_mug": ((-_HALF_PI, -_HALF_PI), "x"),
    "red_coffee_mug": ((-_HALF_PI, -_HALF_PI), "x"),
    "white_yellow_mug": ((-_HALF_PI, -_HALF_PI), "x"),
    "flat_stove": ((0, 0), "y"),
}


def object_kind(category: str) -> ObjectKind:
    """LIBERO's recipe for ``category``; a clear error for a category it has no class for here."""
    family = _CATEGORIES.get(category)
    if family is None:
        raise ValueError(
            f"object category {category!r} is not one the port can build yet; known: {', '.join(sorted(_CATEGORIES))}"
        )
    pattern, rotation, axis = _FAMILIES[family]
    rotation, axis = _ROTATIONS.get(category, (rotation, axis))
    return ObjectKind(category, pattern.format(c=category), rotation, axis)


@dataclasses.dataclass(frozen=True)
class LiberoScene:
    """One LIBERO task's compiled scene.

    Attributes:
        suite: e.g. ``"libero_object"``.
        task_index: the task's index in LIBERO's benchmark order.
        stem: the BDDL file's stem (LIBERO's task name).
        spec: the parsed BDDL task.
        language: LIBERO's ``task.language`` (what openpi sends as the prompt).
        model: the compiled model, fixtures placed.
        xml: the MJCF it was compiled from (fixture poses as compiled, before placement).
        objects: movable objects, LIBERO's order; root body ``<name>_main``, free joint
            ``<name>_joint0``.
        fixtures: fixtures (no free joint), LIBERO's order, the floor / table excluded.
        kinds: category recipe per object and fixture name.
        sources: the MJCF files the scene was assembled from.
    """

    suite: str
    task_index: int
    stem: str
    spec: TaskSpec
    language: str
    model: mujoco.MjModel
    xml: str
    objects: tuple[str, ...]
    fixtures: tuple[str, ...]
    kinds: dict
    sources: tuple[str, ...] = ()

    def root_body(self, name: str) -> str:
        return f"{name}_main"

    # The closed loop's names (as ``envs_mjx.scene.Scene``'s): what to move, where, whose goal.
    @property
    def movable(self) -> tuple[str, ...]:
        return self.objects

    @property
    def target(self) -> str | None:
        """The pick-and-place goal's first argument (the object to move); None for other goals."""
        pair = self._pick_and_place()
        return pair[0] if pair else None

    @property
    def goal(self) -> str | None:
        """Its second argument: an object or a region's full name; None for other goals."""
        pair = self._pick_and_place()
        return pair[1] if pair else None

    @property
    def goal_owner(self) -> str | None:
        """The object or fixture the goal belongs to (the goal object itself, or the target of the
        goal region, e.g. ``basket_1`` for ``basket_1_contain_region``); None for a region of the
        floor or table, which has no body to move."""
        goal = self.goal
        if goal is None:
            return None
        if goal in self.objects or goal in self.fixtures:
            return goal
        region = self.spec.regions.get(goal)
        if region is not None and (region.target in self.objects or region.target in self.fixtures):
            return region.target
        return None

    def _pick_and_place(self) -> tuple[str, str] | None:
        goal = self.spec.goal
        if len(goal) == 1 and goal[0].name in ("in", "on") and len(goal[0].args) == 2:
            return goal[0].args[0], goal[0].args[1]
        return None


# --------------------------------------------------------------------------
# The parts
# --------------------------------------------------------------------------


def _named_part(path, prefix: str, collision_rgba) -> tuple[mjcf.Part, dict]:
    """robosuite's ``MujocoXMLModel``: unnamed geoms named ``g<k>_col`` / ``g<k>_vis`` (counted
    per kind, depth first), every name prefixed, collision geoms recoloured. Returns the part and
    {root_body, joints (elements), base_offset}."""
    part = mjcf.Part.load(path)
    counters = {"col": 0, "vis": 0}
    for geom in part.root.iter("geom"):
        if geom.get("name") is None:
            kind = {None: "col", "0": "col", "1": "vis"}.get(geom.get("group"))
            if kind is None:
                raise ValueError(f"{path}: unnamed geom of group {geom.get('group')}; robosuite names only 0 / 1")
            geom.set("name", f"g{counters[kind]}_{kind}")
            counters[kind] += 1
    roots = list(part.worldbody.findall("body"))
    if len(roots) != 1:
        raise ValueError(f"{path}: expected one root body, found {len(roots)}")
    joints = [j for j in part.worldbody.iter("joint") if j.get("joint") is None and j.get("joint1") is None]
    info = {"root": roots[0], "joints": joints, "base_offset": mjcf.floats(roots[0].get("pos", "0 0 0"))}
    mjcf.add_prefix(part.root, prefix)
    mjcf.recolor_collision_geoms(part.worldbody, collision_rgba)
    return part, info


#: robosuite's model files every scene loads, relative to ``libero_data.robot_dir()``.
ROBOT_MODELS = (
    "robots/panda/robot.xml",
    "mounts/rethink_mount.xml",
    "mounts/null_mount.xml",
    "grippers/panda_gripper.xml",
)


def _robot(layout: Layout) -> mjcf.Part:
    """robosuite's Panda as LIBERO loads it: joints' defaults, mount, gripper, base placed."""
    root = libero_data.robot_dir()
    robot, info = _named_part(root / ROBOT_MODELS[0], "robot0_", mjcf.ROBOT_COLLISION_COLOR)
    joints = info["joints"]
    dof = len(joints)
    defaults = {
        "frictionloss": [ROBOT_FRICTIONLOSS] * dof,
        "damping": [ROBOT_DAMPING] * dof,
        "armature": [5.0 / (i + 1) for i in range(dof)],  # robosuite's RobotModel default
    }
    for attribute, values in defaults.items():
        for joint, value in zip(joints, values):
            if joint.get(attribute) is None:
                joint.set(attribute, mjcf.fmt([value]))
    for joint, value in zip(joints, PANDA_DAMPING, strict=True):
        joint.set("damping", mjcf.fmt([value]))

    if layout.mounted:
        mount, mount_info = _named_part(root / "mounts/rethink_mount.xml", "mount0_", mjcf.MOUNT_COLLISION_COLOR)
        mount_top = np.array((0, 0, -0.01))  # RethinkMount.top_offset [m]
    else:
        mount, mount_info = _named_part(root / "mounts/null_mount.xml", "mount0_", mjcf.MOUNT_COLLISION_COLOR)
        mount_top = np.array((0, 0, 0))
    mount_info["root"].set("pos", mjcf.fmt(info["base_offset"] - mount_top))
    robot.merge(mount, into_body=info["root"].get("name"))
    gripper, _ = _named_part(root / "grippers/panda_gripper.xml", "gripper0_", mjcf.GRIPPER_COLLISION_COLOR)
    robot.merge(gripper, into_body="robot0_right_hand")
    bottom = (mount_info["base_offset"] - mount_top) + info["base_offset"]
    info["root"].set("pos", mjcf.fmt(layout.robot_base() - bottom))
    return robot


def _texture_file(old: str, style_file: str) -> str:
    return "/".join(old.split("/")[:-1] + [style_file])


_FLOOR_STYLES = {"light-gray": "light-gray-floor-tile.png"}
_WALL_STYLES = {"light-gray-plaster": "light-gray-plaster.png"}


def _arena(layout: Layout, spec: TaskSpec) -> tuple[mjcf.Part, ET.Element]:
    """LIBERO's arena for the problem class -> (part, the body workspace regions go into)."""
    part = mjcf.Part.load(libero_data.assets_dir() / layout.scene_xml)
    floor = part.worldbody.find("./geom[@name='floor']")
    mjcf.recolor_collision_geoms(
        part.worldbody, mjcf.ENVIRONMENT_COLLISION_COLOR, exclude=lambda e: e.get("name") == "floor"
    )
    if layout.arena == "table":
        full = np.array(layout.table_full_size)
        half = full / 2
        offset = layout.workspace_offset
        bottom = np.zeros(3)
        center = bottom + np.array([0, 0, -half[2]]) + offset
        table = part.worldbody.find("./body[@name='table']")
        floor.set("pos", mjcf.fmt(bottom))
        table.set("pos", mjcf.fmt(center))
        collision = table.find("./geom[@name='table_collision']")
        collision.set("size", mjcf.fmt(half))
        collision.set("friction", mjcf.fmt(layout.table_friction))
        table.find("./geom[@name='table_visual']").set("size", mjcf.fmt(half))
        table.find("./site[@name='table_top']").set("pos", mjcf.fmt(np.array([0, 0, half[2]])))
        for k, (dx, dy) in enumerate(((0.1, 0.1), (-0.1, 0.1), (-0.1, -0.1), (0.1, -0.1))):
            leg = table.find(f"./geom[@name='table_leg{k + 1}_visual']")
            x = 0
            if half[0] > abs(dx * 2.0):
                x += np.sign(dx) * half[0] - dx
            y = 0
            if half[1] > abs(dy * 2.0):
                y += np.sign(dy) * half[1] - dy
            z = (offset[2] - half[2]) / 2.0
            leg.set("pos", mjcf.fmt([x, y, -z]))
            leg.set("size", mjcf.fmt([0.025, z]))
        region_body = table
    else:
        region_body = part.worldbody.find("./body[@name='floor']")
    for name, style, styles in (
        ("texplane", layout.floor_style, _FLOOR_STYLES),
        ("tex-wall", layout.wall_style, _WALL_STYLES),
    ):
        texture = part.asset.find(f"./texture[@name='{name}']")
        texture.set("file", _texture_file(texture.get("file"), styles[style]))
    # Arena.set_origin([0, 0, 0]) rewrites every top-level position (same values, robosuite's format).
    for node in part.worldbody.findall("./*[@pos]"):
        node.set("pos", mjcf.fmt(mjcf.floats(node.get("pos")) + np.zeros(3)))
    for camera, (pos, quat) in layout.cameras.items():
        found = mjcf.find(part.worldbody, "camera", name=camera)
        if found is None:
            part.worldbody.append(mjcf.element("camera", name=camera, pos=pos, quat=quat))
        else:
            found.set("pos", mjcf.fmt(pos))
            found.set("quat", mjcf.fmt(quat))
    return part, region_body


def _workspace_sites(layout: Layout, spec: TaskSpec, body: ET.Element) -> None:
    """One box site per workspace region (LIBERO's ``TargetZone``): centred on the range, 7 mm
    half-height, 2 cm up; coloured with the region's rgba (default invisible blue)."""
    for full_name, region in spec.regions.items():
        if layout.workspace not in full_name:
            continue
        if not region.ranges:
            raise ValueError(f"{spec.path}: workspace region {full_name} has no :ranges")
        x0, y0, x1, y1 = region.ranges[0]
        size = ((x1 - x0) / 2, (y1 - y0) / 2, 0.007)
        pos = ((x1 + x0) / 2, (y1 + y0) / 2, 0.02)
        rgba = region.rgba if region.rgba is not None else (0, 0, 1, 0)
        body.append(
            mjcf.element("site", name=full_name, pos=pos, quat=(1, 0, 0, 0), rgba=list(rgba), size=size, type="box")
        )


def _object(name: str, kind: ObjectKind, free: bool) -> tuple[mjcf.Part, ET.Element]:
    """robosuite's ``MujocoXMLObject`` with LIBERO's settings (``obj_type="all"``, no duplicated
    collision geoms): the file's ``object`` body renamed ``main``, geoms of groups 0 / 1 kept
    (unnamed ones named ``g<i>``), the free joint (objects) and ``default_site`` added, every name
    prefixed ``<name>_``. Returns (part for its assets, the body to add to the world)."""
    part = mjcf.Part.load(libero_data.assets_dir() / kind.xml)
    source = part.worldbody.find("./body/body[@name='object']")
    if source is None:
        raise ValueError(f"{part.path}: no <body name='object'> under the root body")
    obj = ET.fromstring(ET.tostring(source))
    obj.set("name", "main")
    pairs = [(parent, child) for parent in obj.iter() for child in parent if child.tag == "geom"]
    pairs = _geoms_depth_first(obj)
    for i, (parent, geom) in enumerate(pairs):
        if geom.get("group") is None or int(geom.get("group")) not in (0, 1):
            parent.remove(geom)
        elif geom.get("name") is None:
            geom.set("name", f"g{i}")
    if free:
        obj.append(mjcf.element("joint", type="free", damping=OBJECT_JOINT_DAMPING, name="joint0"))
    obj.append(
        mjcf.element(
            "site", pos="0 0 0", size="0.002 0.002 0.002", rgba="1 0 0 0", type="sphere", group="0", name="default_site"
        )
    )
    prefix = f"{name}_"
    mjcf.add_prefix(obj, prefix)
    mjcf.add_prefix(part.root, prefix)
    return part, obj


def _geoms_depth_first(root: ET.Element, parent: ET.Element | None = None) -> list:
    pairs = []
    if parent is not None and root.tag == "geom":
        pairs.append((parent, root))
    for child in root:
        pairs += _geoms_depth_first(child, root)
    return pairs


def _grouped(names: dict[str, str]) -> list[tuple[str, str]]:
    """(instance, category) in LIBERO's order: categories in first-seen order, each category's
    instances in declaration order. (LIBERO's parser would keep only the last list of a category
    declared on two lines; none of the five suites' 130 files does that, and ``TaskSpec`` keeps
    instances, not declaration lines.)"""
    by_category: dict[str, list[str]] = {}
    for instance, category in names.items():
        by_category.setdefault(category, []).append(instance)
    return [(i, c) for c, instances in by_category.items() for i in instances]


# --------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------


def compile_xml(spec: TaskSpec) -> tuple[str, tuple[str, ...], tuple[str, ...], dict, tuple[str, ...]]:
    """The MJCF the original compiles for ``spec`` -> (xml, objects, fixtures, kinds, the MJCF
    files it was assembled from)."""
    layout = LAYOUTS.get(spec.problem_class)
    if layout is None:
        raise ValueError(
            f"{spec.path}: problem class {spec.problem_class.value} is not built yet; the port builds "
            f"{', '.join(p.value for p in LAYOUTS)} (LIBERO-Object, -Spatial, -Goal)"
        )
    world = mjcf.Part.load(libero_data.robot_dir() / "base.xml")
    world.root.find("option").set("timestep", f"{TIMESTEP}")
    arena, region_body = _arena(layout, spec)
    objects = [(n, c) for n, c in _grouped(spec.objects)]
    fixtures = [(n, c) for n, c in _grouped(spec.fixtures) if c != layout.workspace_category]
    _workspace_sites(layout, spec, region_body)
    world.merge(arena)
    world.merge(_robot(layout))
    kinds, sources = {}, []
    for name, category in objects + fixtures:
        kinds[name] = object_kind(category)
        part, body = _object(name, kinds[name], free=(name, category) in objects)
        world.merge_assets(part.asset)
        world.worldbody.append(body)
        sources.append(part.path)
    robot_dir = libero_data.robot_dir()
    sources += [world.path, arena.path, *(str(robot_dir / f) for f in ROBOT_MODELS)]
    return world.to_string(), tuple(n for n, _ in objects), tuple(n for n, _ in fixtures), kinds, tuple(sources)


@functools.lru_cache(maxsize=64)
def _compiled(suite: str, task_index: int) -> tuple:
    stems = libero_data.task_order(suite)
    if not 0 <= task_index < len(stems):
        raise ValueError(f"{suite} has tasks 0..{len(stems) - 1}; got {task_index}")
    spec = bddl.load_task(suite, stems[task_index])
    return (stems[task_index], spec, *compile_xml(spec))


def hide_marker_sites(model: mujoco.MjModel, roots: tuple[str, ...]) -> None:
    """What robosuite's reset does to marker sites (``visualize`` with every setting off: each
    model's ``set_sites_visibility``): every visible site of the robot (its gripper included) and
    of each object and fixture gets its alpha negated; the arena's sites are left alone."""
    root_ids = {model.body(name).id for name in roots}
    for i in range(model.nsite):
        if model.body_rootid[model.site_bodyid[i]] in root_ids and model.site_rgba[i, 3] > 0:
            model.site_rgba[i, 3] = -model.site_rgba[i, 3]


def build(suite: str, task_index: int, episode: int | None = 0) -> LiberoScene:
    """LIBERO's scene for task ``task_index`` of ``suite`` (LIBERO's benchmark order), its fixtures
    where openpi's episode ``episode`` has them (the ``episode + 1``-th ``env.reset()`` after
    ``env.seed(7)``: :mod:`envs_mjx.libero_place`); ``episode=None`` keeps the compiled poses."""
    stem, spec, xml, objects, fixtures, kinds, sources = _compiled(suite, task_index)
    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        raise ValueError(f"{suite} task {task_index} ({stem}): MuJoCo rejected the compiled scene: {err}") from err
    hide_marker_sites(model, (ROBOT_ROOT, *(f"{name}_main" for name in objects + fixtures)))
    scene = LiberoScene(
        suite=suite,
        task_index=task_index,
        stem=stem,
        spec=spec,
        language=libero_data.task_language(stem),
        model=model,
        xml=xml,
        objects=objects,
        fixtures=fixtures,
        kinds=kinds,
        sources=sources,
    )
    if episode is None:
        return scene
    poses = libero_place.episode_fixtures(scene, episode, model=model)
    return dataclasses.replace(scene, model=libero_place.place(model, poses))


# --------------------------------------------------------------------------
# Comparing two compiled models
# --------------------------------------------------------------------------

#: Model fields that legitimately differ between two builds of the same scene: where the asset
#: files live (path strings and their addresses) and the names buffer's layout.
PATH_FIELDS = frozenset({"mesh_pathadr", "tex_pathadr", "hfield_pathadr", "skin_pathadr", "npaths", "nbuffer"})
#: Model fields derived from a fixture's pose that robosuite leaves stale when it moves a fixture
#: after compiling (they do not enter the dynamics of a static body).
STALE_AFTER_PLACEMENT = frozenset(
    {"body_ipos", "body_iquat", "body_sameframe", "cam_poscom0", "light_poscom0", "cam_pos0", "light_pos0"}
)

_COUNTS = ("nq", "nv", "nu", "nbody", "njnt", "ngeom", "nsite", "ncam", "nlight", "nmesh", "nmat", "ntex", "neq", "ntendon", "nsensor")  # fmt: skip
_NAMED = {"body": "nbody", "joint": "njnt", "geom": "ngeom", "site": "nsite", "camera": "ncam", "light": "nlight",
          "mesh": "nmesh", "material": "nmat", "texture": "ntex", "actuator": "nu"}  # fmt: skip


def names(model: mujoco.MjModel, kind: str) -> list[str]:
    """Names of every element of ``kind`` ("body", "geom", ...), in model order."""
    obj = mujoco.mju_str2Type(kind)
    return [mujoco.mj_id2name(model, obj, i) for i in range(getattr(model, _NAMED[kind]))]


def model_differences(model: mujoco.MjModel, other: mujoco.MjModel, ignore=PATH_FIELDS, atol: float = 0.0) -> dict:
    """Where two compiled models differ: {"counts" | "<kind> names" | field: description}.

    Compares element counts, the names of bodies, joints, geoms, sites, cameras, lights, meshes,
    materials, textures and actuators in order, and every numeric array of the model (options
    included) by max |difference| (> ``atol``). Empty when the models are the same up to
    ``ignore``.
    """
    out: dict = {}
    counts = {c: (getattr(model, c), getattr(other, c)) for c in _COUNTS if getattr(model, c) != getattr(other, c)}
    if counts:
        return {"counts": counts}
    for kind in _NAMED:
        a, b = names(model, kind), names(other, kind)
        if a != b:
            first = next(i for i, (x, y) in enumerate(zip(a, b)) if x != y)
            out[f"{kind} names"] = f"first difference at {first}: {a[first]!r} vs {b[first]!r}"
    for holder, prefix in ((model, ""), (model.opt, "opt."), (model.vis.global_, "vis.global.")):
        twin = other if holder is model else other.opt if prefix == "opt." else other.vis.global_
        for field in dir(holder):
            if field.startswith("_") or prefix + field in ignore or field in ignore:
                continue
            try:
                a, b = getattr(holder, field), getattr(twin, field)
            except Exception:  # noqa: BLE001 - properties some builds lack
                continue
            if isinstance(a, (int, float)) and not isinstance(a, bool):
                a, b = np.asarray(a), np.asarray(b)
            if not isinstance(a, np.ndarray) or not np.issubdtype(a.dtype, np.number):
                continue
            if a.shape != b.shape:
                out[prefix + field] = f"shape {a.shape} vs {b.shape}"
                continue
            if a.size:
                d = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
                if d > atol:
                    out[prefix + field] = d
    return out


# --------------------------------------------------------------------------
# Command line: summaries and cache packs
# --------------------------------------------------------------------------


def pack_members(scenes) -> dict[str, pathlib.Path]:
    """The cache files a set of scenes needs -> {path in the pack: file}: their BDDL files,
    initial states and LIBERO's task map, every mesh and texture their models load, and each
    cache folder's marker files; paths relative to the cache root (``libero_data.cache_root``), so
    unpacking the pack there gives a cache that builds exactly these scenes."""
    entries = (libero_data.DATA, libero_data.ASSETS, libero_data.ROBOT)
    roots = {entry: libero_data.ensure(entry).resolve() for entry in entries}
    members: dict[str, pathlib.Path] = {}

    def add(path: pathlib.Path) -> None:
        path = pathlib.Path(path).resolve()
        for entry, root in roots.items():
            if path.is_relative_to(root):
                if path.is_dir():
                    for f in sorted(p for p in path.rglob("*") if p.is_file()):
                        add(f)
                else:
                    members[f"{entry.folder}/{path.relative_to(root).as_posix()}"] = path
                return
        raise ValueError(f"{path} lies outside LIBERO's cache folders; cannot pack it")

    for entry, root in roots.items():
        for marker in entry.markers:
            if (root / marker).is_file():
                add(root / marker)
    data = roots[libero_data.DATA]
    add(data / libero_data.TASK_MAP_FILE)
    for scene in scenes:
        add(pathlib.Path(scene.spec.path))
        add(data / libero_data.INIT_FOLDER / scene.suite / f"{scene.stem}{libero_data.INIT_STATES_SUFFIX}")
        for file in (*scene.sources, *re.findall(r'file="([^"]+)"', scene.xml)):
            add(pathlib.Path(file))
    return members


def write_pack(scenes, out: pathlib.Path) -> dict:
    """A ``.tar.xz`` of :func:`pack_members` (atomic write). Returns {files, bytes, packed_bytes}."""
    import tarfile
    import tempfile

    members = pack_members(scenes)
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=out.parent, prefix=f".{out.name}.", delete=False) as tmp:
        with tarfile.open(fileobj=tmp, mode="w:xz") as tar:
            for name, path in sorted(members.items()):
                tar.add(path, arcname=name)
    os.replace(tmp.name, out)
    return {
        "files": len(members),
        "bytes": sum(p.stat().st_size for p in members.values()),
        "packed_bytes": out.stat().st_size,
    }


def _parser():
    ap = cli.parser(
        "Compile LIBERO's scenes from LIBERO's assets; print one JSON line per task.\n\n"
        "    python -m envs_mjx.libero_scene --suite libero_goal --tasks 0,3\n"
        "    python -m envs_mjx.libero_scene --suite libero_object --tasks 0 --pack scenes.tar.xz\n\n"
        "--pack writes the part of the cache those scenes need (task files, initial states, meshes,\n"
        "textures) as a .tar.xz; `tar xJf PACK -C $VLA_CORRECTOR_DATA` on another machine gives a\n"
        "cache that builds them (no download).",
        prog="python -m envs_mjx.libero_scene",
    )
    ap.add_argument("--suite", required=True, choices=[s for s in libero_data.SUITES])
    ap.add_argument("--tasks", default=None, help="comma-separated task indices (default: all of the suite)")
    ap.add_argument("--pack", default=None, help="write the scenes' cache files to this .tar.xz")
    ap.add_argument("--xml", default=None, help="also write each compiled MJCF to DIR/<suite>_<task>.xml")
    return ap


@cli.command
def main(argv=None) -> int:
    import json

    args = _parser().parse_args(argv)
    with cli.bad_input(ValueError, libero_data.LiberoDataError):
        count = len(libero_data.task_order(args.suite))
        tasks = list(range(count)) if args.tasks is None else [int(t) for t in args.tasks.split(",")]
        bad = [t for t in tasks if not 0 <= t < count]
        if bad:
            raise ValueError(f"--tasks {args.tasks}: {args.suite} has tasks 0..{count - 1}")
        scenes = [build(args.suite, t) for t in tasks]
    for scene in scenes:
        m = scene.model
        if args.xml:
            folder = pathlib.Path(args.xml)
            folder.mkdir(parents=True, exist_ok=True)
            (folder / f"{scene.suite}_{scene.task_index}.xml").write_text(scene.xml, encoding="utf-8")
        print(json.dumps({
            "suite": scene.suite, "task": scene.task_index, "name": scene.stem, "language": scene.language,
            "nq": m.nq, "nv": m.nv, "nbody": m.nbody, "ngeom": m.ngeom, "nmesh": m.nmesh, "ntex": m.ntex,
            "objects": list(scene.objects), "fixtures": list(scene.fixtures),
        }))  # fmt: skip
    if args.pack:
        print(json.dumps({"pack": args.pack, **write_pack(scenes, pathlib.Path(args.pack))}))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
