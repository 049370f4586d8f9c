"""Scene compiler: every LIBERO-Object / LIBERO-Spatial task compiles (MuJoCo only: fast)."""

import numpy as np
import pytest

from envs_mjx import bddl, objects, scene, suites

ALL = [(s, i) for s in ("libero_object", "libero_spatial") for i in range(10)]


@pytest.mark.parametrize("suite,i", ALL)
def test_task_compiles_with_every_object_and_region(suite, i):
    task = suites.load(suite, i)
    sc = scene.build_scene(task)
    m = sc.model
    for inst in task.objects:
        assert m.body(inst).id > 0
    assert sc.target in task.objects
    placed = {p.name for p in sc.plan if p.kind != "joint"}
    assert placed == set(sc.infos)
    assert m.camera("agentview").id >= 0 and m.camera("robot0_eye_in_hand").id >= 0


def test_layouts_are_liberos():
    obj = scene.build_scene(suites.load("libero_object", 0))
    spa = scene.build_scene(suites.load("libero_spatial", 0))
    np.testing.assert_allclose(obj.model.body("link0").pos, (-0.6, 0, 0))
    np.testing.assert_allclose(spa.model.body("link0").pos, (-0.66, 0, 0.912))
    np.testing.assert_allclose(spa.model.camera("agentview").pos, (0.65861, 0, 1.61035))


def test_region_sites_have_bddl_extents():
    task = suites.load("libero_object", 0)
    sc = scene.build_scene(task)
    site = sc.model.site("floor_bin_region")
    np.testing.assert_allclose(site.size[:2], (0.01, 0.01), atol=1e-9)
    np.testing.assert_allclose(sc.model.site_pos[site.id][:2], (0.0, 0.26), atol=1e-9)


def test_drawer_task_opens_the_drawer_and_places_inside():
    sc = scene.build_scene(suites.load("libero_spatial", 4))
    kinds = {(p.kind, p.name) for p in sc.plan}
    assert ("joint", "wooden_cabinet_1_top_level") in kinds
    assert ("inside", "akita_black_bowl_1") in kinds


def test_unknown_category_is_a_clear_error():
    with pytest.raises(ValueError, match="no stand-in geometry for object category 'moka_pot'"):
        objects.build("moka_pot", None, "x")


def test_unsupported_problem_class_is_a_clear_error():
    task = bddl.load_task("libero_10", bddl.suite_files("libero_10")[0].name.removesuffix(".bddl"))
    with pytest.raises(ValueError, match="has no scene layout yet"):
        scene.build_scene(task)
