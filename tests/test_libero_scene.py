"""LIBERO's scenes compiled here (`envs_mjx.libero_scene`, `envs_mjx.mjcf`).

The MJCF rules are tested on small trees. The scene tests need LIBERO's assets and robosuite's
robot models in the cache (``python -m envs_mjx.libero_data --assets`` and ``--robot``, ~550 MB
of downloads) and skip without them, or download them with VLA_CORRECTOR_TEST_ASSETS=1. The
comparison with the original's own model needs the reference venv (slow).
"""

from __future__ import annotations

import textwrap
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from envs_mjx import bddl, libero_data, libero_scene, mjcf, reference

SUITES = ("libero_object", "libero_spatial", "libero_goal")
ALL_TASKS = [(s, t) for s in SUITES for t in range(10)]

needs_assets = pytest.mark.needs_assets  # tests/conftest.py: skipped without the cached assets
needs_venv = pytest.mark.skipif(
    not reference.venv_ready(), reason="no reference venv: python -m envs_mjx.reference --create"
)


def _part(tmp_path, text: str) -> mjcf.Part:
    path = tmp_path / "part.xml"
    path.write_text(textwrap.dedent(text))
    return mjcf.Part.load(path)


def test_defaults_are_inlined_by_class_only(tmp_path):
    part = _part(
        tmp_path,
        """
        <mujoco><default><geom rgba="1 1 1 1"/><default class="c"><geom friction="2 0 0" rgba="0 1 0 1"/></default></default>
        <asset><mesh name="m" file="meshes/a.stl"/></asset>
        <worldbody><body name="b"><geom name="plain"/><geom name="classed" class="c" rgba="0 0 1 1"/></body></worldbody></mujoco>
        """,
    )
    plain, classed = part.worldbody.iter("geom")
    assert part.root.find("default") is None
    assert plain.attrib == {"name": "plain"}  # top-level defaults are dropped, as robosuite drops them
    assert classed.get("friction") == "2 0 0" and classed.get("rgba") == "0 0 1 1" and "class" not in classed.attrib
    assert part.asset.find("mesh").get("file") == str(tmp_path / "meshes/a.stl")
    for name in mjcf.SECTIONS:
        assert part.root.find(name) is not None


def test_undefined_class_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="undefined default class 'x'"):
        _part(tmp_path, '<mujoco><worldbody><geom class="x"/></worldbody></mujoco>')


def test_prefix_skips_prefixed_names_and_renames_references():
    root = ET.fromstring('<body name="a"><geom name="p_g" mesh="m" material="mat"/><joint name="j"/></body>')
    mjcf.add_prefix(root, "p_")
    assert [e.get("name") for e in root.iter()] == ["p_a", "p_g", "p_j"]
    geom = root.find("geom")
    assert geom.get("mesh") == "p_m" and geom.get("material") == "p_mat"


def test_merge_appends_bodies_and_skips_duplicate_assets(tmp_path):
    a = _part(
        tmp_path,
        '<mujoco><asset><texture name="t" builtin="flat"/></asset><worldbody><body name="root"/></worldbody></mujoco>',
    )
    (tmp_path / "b.xml").write_text(
        '<mujoco><asset><texture name="t" builtin="checker"/><material name="m"/></asset>'
        '<worldbody><body name="child"/></worldbody><actuator><motor name="u" joint="j"/></actuator></mujoco>'
    )
    a.merge(mjcf.Part.load(tmp_path / "b.xml"), into_body="root")
    assert [b.get("name") for b in a.body("root")] == ["child"]
    assert [(x.tag, x.get("name"), x.get("builtin")) for x in a.asset] == [
        ("texture", "t", "flat"),
        ("material", "m", None),
    ]
    assert [x.get("name") for x in a.section("actuator")] == ["u"]


def test_collision_geoms_recoloured_and_numbers_written_as_robosuite():
    root = ET.fromstring('<worldbody><geom name="c" material="x"/><geom name="v" group="1" material="x"/></worldbody>')
    mjcf.recolor_collision_geoms(root, mjcf.OBJECT_COLLISION_COLOR)
    c, v = root
    assert c.get("rgba") == "0.5 0 0 1" and "material" not in c.attrib and v.get("material") == "x"
    assert mjcf.fmt(np.array([0.1 + 0.2, -0.6])) == "0.30000000000000004 -0.6"


def test_unknown_category_and_problem_class_say_what_is_built():
    with pytest.raises(ValueError, match="not one the port can build yet; known: akita_black_bowl"):
        libero_scene.object_kind("flying_saucer")


@needs_assets
def test_kitchen_scenes_are_refused_clearly():
    spec = bddl.load_task("libero_10", libero_data.task_order("libero_10")[0])
    if spec.problem_class in libero_scene.LAYOUTS:
        pytest.skip("this task's problem class is built")
    with pytest.raises(ValueError, match="is not built yet; the port builds"):
        libero_scene.compile_xml(spec)


@needs_assets
@pytest.mark.parametrize("suite,task", ALL_TASKS)
def test_scene_is_liberos_layout(suite, task):
    scene = libero_scene.build(suite, task)
    m = scene.model
    states = libero_data.init_states(suite, scene.stem)
    assert states.shape[1] == 1 + m.nq + m.nv  # LIBERO's initial states load directly
    joints = libero_scene.names(m, "joint")
    arm = [f"robot0_joint{i}" for i in range(1, 8)] + ["gripper0_finger_joint1", "gripper0_finger_joint2"]
    assert joints[:9] == arm
    assert joints[9 : 9 + len(scene.objects)] == [f"{o}_joint0" for o in scene.objects]
    for name in scene.objects:
        j = m.joint(f"{name}_joint0")
        assert j.type == mujoco.mjtJoint.mjJNT_FREE and j.damping[0] == 0.0005
        body = m.body(f"{name}_main").id
        collide = [g for g in range(m.ngeom) if m.geom_bodyid[g] == body and m.geom_contype[g] and m.geom_group[g] == 0]
        assert collide, f"{name} has no collision geom"
    for name in scene.fixtures:
        assert f"{name}_joint0" not in joints  # fixtures get no free joint
        assert all(m.joint(j).type != mujoco.mjtJoint.mjJNT_FREE for j in joints if j.startswith(name))
    # robosuite's cameras: LIBERO's agent view (the problem class's pose) and the wrist camera.
    agent, wrist = m.camera("agentview"), m.camera("robot0_eye_in_hand")
    layout = libero_scene.LAYOUTS[scene.spec.problem_class]
    np.testing.assert_allclose(agent.pos, layout.cameras["agentview"][0])
    assert agent.fovy[0] == 45.0 and wrist.fovy[0] == 75.0
    # The arm's links collide (robosuite's collision meshes, group 0).
    colliding = {m.body(m.geom_bodyid[g]).name for g in range(m.ngeom) if m.geom_contype[g] and m.geom_group[g] == 0}
    assert {f"robot0_link{i}" for i in range(7)} <= colliding  # link7 has visual meshes only
    assert m.opt.timestep == 0.002 and m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC and m.opt.impratio == 20
    # The robot's marker sites are hidden as robosuite's reset hides them.
    assert m.site("gripper0_grip_site").rgba[3] < 0
    assert scene.language == libero_data.task_language(scene.stem)


@needs_assets
def test_workspace_regions_are_sites_on_the_workspace():
    scene = libero_scene.build("libero_goal", 0)
    region = scene.spec.regions["main_table_plate_region"]
    x0, y0, x1, y1 = region.ranges[0]
    site = scene.model.site("main_table_plate_region")
    np.testing.assert_allclose(site.size, [(x1 - x0) / 2, (y1 - y0) / 2, 0.007])
    np.testing.assert_allclose(site.pos, [(x0 + x1) / 2, (y0 + y1) / 2, 0.02])
    assert scene.model.body(scene.model.site_bodyid[site.id]).name == "table"


@pytest.mark.slow
@needs_assets
@needs_venv
@pytest.mark.parametrize("suite,task", [("libero_object", 7), ("libero_spatial", 4), ("libero_goal", 8)])
def test_scene_equals_the_originals_model(suite, task, tmp_path):
    """Every numeric field of the compiled model, fixture poses included, equals the one the
    original builds (robosuite's MJCF with the fixture poses of openpi's first reset after
    ``env.seed(7)``), paths aside."""
    from envs_mjx import crosscheck

    r = crosscheck.scene_check(suite, task, tmp_path)
    assert r["identical"], r["differences"]
