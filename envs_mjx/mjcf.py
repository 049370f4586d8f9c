"""MJCF assembly as robosuite 1.4 does it: the rules that decide what LIBERO's compiled model is.

robosuite builds every LIBERO scene by editing XML trees before MuJoCo sees them, and several of
its rules change the model (not just names), so the port follows them exactly:

* Loading a file (``Part.load``): ``<default>`` classes are applied *inline* and the ``<default>``
  element is then dropped: an element with ``class="c"`` receives the attributes of class ``c``'s
  direct child of the same tag that it does not set itself; elements without a class get nothing
  (not even the file's top-level defaults), and nested classes are not inherited. Asset ``file``
  paths become absolute against the file's folder. The sections worldbody, actuator, sensor,
  asset, tendon, equality and contact are created (appended) when missing.
* Naming (``add_prefix``): every name-like attribute (``MUJOCO_NAMED_ATTRIBUTES``) that does not
  already start with the prefix gets it: bodies, geoms, joints, sites, meshes, materials,
  textures, actuators' targets.
* Colours (``recolor_collision_geoms``): geoms of group 0 (or without a group) are given one
  colour per model kind and lose their material.
* Merging (``Part.merge``): the other part's worldbody children are appended to a body (or the
  worldbody), assets are appended unless one of the same tag and name exists, actuators,
  sensors, tendons, equalities and contacts are appended.
* Numbers are written with ``str(float)`` (``array_to_string``), so they round-trip exactly.

Everything here is plain ``xml.etree.ElementTree`` work; nothing runs MuJoCo.
"""

from __future__ import annotations

import copy
import os
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Iterator

import numpy as np

#: Attributes robosuite treats as names or references to names (``mjcf_utils``).
NAMED_ATTRIBUTES = frozenset(
    {
        "class", "childclass", "name", "objname", "material", "texture", "joint", "joint1", "joint2",
        "jointinparent", "geom", "geom1", "geom2", "mesh", "fixed", "actuator", "tendon", "tendon1",
        "tendon2", "slidesite", "cranksite", "body", "body1", "body2", "hfield", "target", "prefix", "site",
    }
)  # fmt: skip
#: Sections every loaded part has (robosuite creates the missing ones, in this order, at the end).
SECTIONS = ("worldbody", "actuator", "sensor", "asset", "tendon", "equality", "contact")

# Collision-geom colours per model kind (robosuite's ``mjcf_utils``), RGBA.
ROBOT_COLLISION_COLOR = (0, 0.5, 0, 1)
MOUNT_COLLISION_COLOR = (0.5, 0.5, 0, 1)
GRIPPER_COLLISION_COLOR = (0, 0, 0.5, 1)
OBJECT_COLLISION_COLOR = (0.5, 0, 0, 1)
ENVIRONMENT_COLLISION_COLOR = (0.5, 0.5, 0, 1)


def fmt(values) -> str:
    """Numbers as robosuite writes them (``array_to_string``): ``str`` of each, space-separated."""
    return " ".join(f"{x}" for x in np.asarray(values, dtype=object).ravel())


def floats(text: str) -> np.ndarray:
    """An MJCF number list -> float64 array (``string_to_array``)."""
    return np.array([float(x) for x in text.strip().split(" ")])


def element(tag: str, **attributes) -> ET.Element:
    """A new element; numbers and sequences formatted as robosuite formats them, None dropped."""
    attrib = {}
    for key, value in attributes.items():
        if value is None:
            continue
        if isinstance(value, (list, tuple, np.ndarray)):
            attrib[key] = fmt(value)
        elif isinstance(value, bool):
            attrib[key] = str(value).lower()
        else:
            attrib[key] = str(value)
    return ET.Element(tag, attrib=attrib)


def add_prefix(root: ET.Element, prefix: str, exclude: Callable[[str], bool] | None = None) -> None:
    """Prefix every name-like attribute under ``root`` (inclusive) that lacks the prefix."""
    for node in root.iter():
        for attribute in NAMED_ATTRIBUTES:
            value = node.get(attribute)
            if value is not None and not value.startswith(prefix) and (exclude is None or not exclude(value)):
                node.set(attribute, prefix + value)


def is_collision(geom: ET.Element) -> bool:
    """robosuite's collision geoms: group 0 or no group."""
    return geom.get("group") in (None, "0")


def recolor_collision_geoms(root: ET.Element, rgba, exclude: Callable[[ET.Element], bool] | None = None) -> None:
    """Give every collision geom under ``root`` the colour ``rgba`` and no material."""
    for node in root.iter("geom"):
        if is_collision(node) and (exclude is None or not exclude(node)):
            node.set("rgba", fmt(rgba))
            node.attrib.pop("material", None)


def find(root: ET.Element, tag: str, **attributes) -> ET.Element | None:
    """The first element of ``tag`` under ``root`` (inclusive, depth first) with these attributes."""
    for node in root.iter(tag):
        if all(node.get(k) == v for k, v in attributes.items()):
            return node
    return None


def bodies_in_order(root: ET.Element) -> Iterator[ET.Element]:
    """Bodies under ``root`` (inclusive) depth first: MuJoCo's body order for one subtree."""
    return root.iter("body")


class Part:
    """One MJCF file as robosuite holds it (``MujocoXML``): a tree and its sections.

    Attributes:
        path: the file it was read from.
        root: the ``<mujoco>`` element.
        worldbody, asset, actuator, sensor, tendon, equality, contact: its sections.
    """

    def __init__(self, root: ET.Element, path: str):
        self.path = path
        self.root = root
        for name in SECTIONS:
            if root.find(name) is None:
                root.append(ET.Element(name))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Part:
        path = os.fspath(path)
        try:
            root = ET.parse(path).getroot()
        except (OSError, ET.ParseError) as err:
            raise ValueError(f"cannot read the MJCF file {path}: {err}") from err
        part = cls(root, path)
        default = root.find("default")
        if default is None:
            default = ET.Element("default")
            root.append(default)
        classes = {c.get("class"): {child.tag: child for child in c} for c in default}
        _inline_defaults(root, classes, path)
        root.remove(default)
        folder = os.path.abspath(os.path.dirname(path))
        for node in part.asset.findall("./*[@file]"):
            node.set("file", os.path.join(folder, node.get("file")))
        return part

    def section(self, name: str) -> ET.Element:
        return self.root.find(name)

    @property
    def worldbody(self) -> ET.Element:
        return self.section("worldbody")

    @property
    def asset(self) -> ET.Element:
        return self.section("asset")

    def body(self, name: str) -> ET.Element:
        found = find(self.worldbody, "body", name=name)
        if found is None:
            raise KeyError(f"{self.path}: no body named {name!r}")
        return found

    def merge_assets(self, assets: Iterable[ET.Element]) -> None:
        """Append each asset unless one of the same tag and name is already there."""
        mine = self.asset
        for asset in list(assets):
            if find(mine, asset.tag, name=asset.get("name")) is None:
                mine.append(asset)

    def merge(self, other: Part, into_body: str | None = None) -> None:
        """robosuite's ``MujocoXML.merge``: ``other``'s bodies go under ``into_body`` (a body
        name) or the worldbody; its assets, actuators, sensors, tendons, equalities and
        contacts follow."""
        target = self.worldbody if into_body is None else self.body(into_body)
        for body in list(other.worldbody):
            target.append(body)
        self.merge_assets(other.asset)
        for name in ("actuator", "sensor", "tendon", "equality", "contact"):
            for node in list(other.section(name)):
                self.section(name).append(node)

    def to_string(self) -> str:
        return ET.tostring(self.root, encoding="unicode")

    def copy(self) -> Part:
        return Part(copy.deepcopy(self.root), self.path)


def _inline_defaults(node: ET.Element, classes: dict, path: str) -> None:
    name = node.attrib.pop("class", None)
    if name is not None:
        if name not in classes:
            raise ValueError(f"{path}: <{node.tag}> uses the undefined default class {name!r}")
        attributes = classes[name].get(node.tag)
        if attributes is not None:
            for key, value in attributes.items():
                if node.get(key) is None:
                    node.set(key, value)
    for child in node:
        _inline_defaults(child, classes, path)
