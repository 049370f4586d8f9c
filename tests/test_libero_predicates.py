"""Tests of envs_mjx/libero_predicates.py: LIBERO's goal predicates over LIBERO's own model.

The predicate functions are checked on hand-made arrays (fast lane). The tables and the MJX-Warp
tests run on LIBERO's models as ``envs_mjx.libero_scene.build`` compiles them and skip without
LIBERO's assets and robosuite's models in the cache (``needs_assets``, tests/conftest.py:
``python -m envs_mjx.libero_data --assets``, ``--robot``); the MJX tests are ``slow`` (one CPU
compile per model, ~30-60 s). The comparison with the original LIBERO also needs the reference
venv (skipped without it):

    python -m envs_mjx.libero_predicates --suite libero_goal --tasks 0-9
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from envs_mjx import bddl, libero_data
from envs_mjx import libero_predicates as lp


@functools.cache
def _scene(suite: str, task: int):
    from envs_mjx import libero_scene

    return libero_scene.build(suite, task)


def model_and_spec(suite: str, task: int):
    """LIBERO's compiled model of the task and its BDDL spec (tests using it: ``needs_assets``)."""
    scene = _scene(suite, task)
    return scene.model, scene.spec


def yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def batch(*rows):
    return np.asarray(rows, np.float32)


# --------------------------------------------------------------------------
# The predicates on hand-made arrays
# --------------------------------------------------------------------------


def test_in_region_box_bounds_and_floor_margin():
    site, mat, size = batch([0.0, 0.0, 1.0]), np.eye(3, dtype=np.float32)[None], np.array([0.1, 0.05, 0.02])
    pos = batch(
        [0.09, 0.04, 1.0],  # inside
        [0.11, 0.0, 1.0],  # past x
        [0.0, 0.06, 1.0],  # past y
        [0.0, 0.0, 1.0 - 0.02 - 0.005],  # below the floor, within LIBERO's 1 cm margin
        [0.0, 0.0, 1.0 - 0.02 - 0.015],  # below the margin
        [0.0, 0.0, 1.0 + 0.021],  # above the top: no margin there
    )
    n = len(pos)
    got = np.asarray(lp.in_region(pos, np.repeat(site, n, 0), np.repeat(mat, n, 0), size))
    assert got.tolist() == [True, False, False, True, False, False]


def test_in_region_uses_abs_of_rotated_size_not_abs_rotation():
    """LIBERO's half-extent is |R @ size|: at 45 degrees of yaw a (0.1, 0.02) box spans 0.0566 m
    in x (|R| @ size would give 0.0849 m), so 7 cm off in x is outside."""
    size = np.array([0.1, 0.02, 0.05])
    mat = yaw(np.pi / 4)[None].astype(np.float32)
    half = np.abs(mat[0] @ size)
    assert half[0] == pytest.approx(0.0566, abs=1e-4)
    got = lp.in_region(batch([0.07, 0.0, 0.0], [0.05, 0.0, 0.0]), np.zeros((2, 3)), np.repeat(mat, 2, 0), size)
    assert np.asarray(got).tolist() == [False, True]


def test_on_object_needs_contact_height_order_and_xy_within_3cm():
    b = batch([0.0, 0.0, 0.9], [0.0, 0.0, 0.9], [0.0, 0.0, 0.9], [0.0, 0.0, 0.9])
    a = batch([0.029, 0.0, 0.91], [0.031, 0.0, 0.91], [0.0, 0.0, 0.89], [0.0, 0.0, 0.91])
    touching = np.array([True, True, True, False])
    assert np.asarray(lp.on_object(a, b, touching)).tolist() == [True, False, False, False]


def test_on_region_z_band_and_footprint():
    size = np.array([0.075, 0.075, 0.0025])
    site, mat = np.zeros((5, 3), np.float32), np.repeat(np.eye(3, dtype=np.float32)[None], 5, 0)
    pos = batch(
        [0.07, 0.0, 0.0],  # origin on the site's mid-plane: within size_z - 5 mm
        [0.0, 0.0, 0.0025 + 0.099],  # near the top of the 10 cm band
        [0.0, 0.0, 0.0025 + 0.101],  # above it
        [0.0, 0.0, 0.0025 - 0.006],  # below the band's 5 mm floor
        [0.08, 0.0, 0.01],  # outside the footprint
    )
    touching = np.ones(5, bool)
    assert np.asarray(lp.on_region(pos, site, mat, size, touching)).tolist() == [True, True, False, False, False]
    assert not np.asarray(lp.on_region(pos, site, mat, size, ~touching)).any()


def test_articulation_thresholds_as_libero_writes_them():
    cabinet, stove, microwave = (
        lp.ARTICULATION["wooden_cabinet"],
        lp.ARTICULATION["flat_stove"],
        lp.ARTICULATION["microwave"],
    )
    q = np.array([[-0.15], [-0.14], [-0.13], [0.0], [0.001]], np.float32)
    assert np.asarray(lp.joint_test(q, *cabinet["open"], "any")).tolist() == [True, False, False, False, False]
    # closed is strictly positive qpos: a drawer at exactly 0 is not closed in LIBERO
    assert np.asarray(lp.joint_test(q, *cabinet["close"], "all")).tolist() == [False, False, False, False, True]
    knob = np.array([[0.49], [0.5], [0.6]], np.float32)
    assert np.asarray(lp.joint_test(knob, *stove["turnon"], "any")).tolist() == [False, True, True]
    door = np.array([[-1.4], [-1.2], [-0.004], [-0.006]], np.float32)
    assert np.asarray(lp.joint_test(door, *microwave["open"], "any")).tolist() == [True, False, False, False]
    assert np.asarray(lp.joint_test(door, *microwave["close"], "all")).tolist() == [False, False, True, False]
    both = np.array([[0.001, 0.0], [0.001, 0.002]], np.float32)  # Close folds with all, Open with any
    assert np.asarray(lp.joint_test(both, *cabinet["close"], "all")).tolist() == [False, True]


# --------------------------------------------------------------------------
# Tables against LIBERO's model (no MJX)
# --------------------------------------------------------------------------


@pytest.mark.needs_assets
def test_tables_resolve_libero_names():
    m, spec = model_and_spec("libero_goal", 0)
    (open_term,) = lp.build(m, spec).terms  # Open(wooden_cabinet_1_middle_region)
    middle = m.joint("wooden_cabinet_1_middle_level")
    assert open_term.kind == "joints" and open_term.qpos == (int(middle.qposadr[0]),)
    assert (open_term.op, open_term.threshold, open_term.fold) == ("<", -0.14, "any")

    on_stove = lp.build(m, bddl.load_task("libero_goal", libero_data.task_order("libero_goal")[1]))
    (term,) = on_stove.terms  # On(akita_black_bowl_1, flat_stove_1_cook_region): needs stove contact
    assert term.kind == "on_region" and term.contact == 0
    stove_geoms = {m.geom(g).name for g in np.flatnonzero(on_stove.contact_a[0])}
    assert stove_geoms and all(name.startswith("flat_stove_1") for name in stove_geoms)

    table_zone = lp.build(m, bddl.load_task("libero_goal", libero_data.task_order("libero_goal")[5]))
    (term,) = table_zone.terms  # On(plate_1, main_table_stove_front_region): a TargetZone, no contact
    assert term.kind == "on_region" and term.contact == -1
    assert table_zone.describe()["main_table_stove_front_region"]["class"] == "TargetZone"


@pytest.mark.needs_assets
def test_build_refuses_what_libero_cannot_evaluate():
    m, spec = model_and_spec("libero_goal", 0)
    bad = dataclasses.replace(spec, goal=(bddl.Predicate("in", ("akita_black_bowl_1", "plate_1")),))
    with pytest.raises(ValueError, match="In only for an object in a region"):
        lp.build(m, bad)
    bad = dataclasses.replace(spec, goal=(bddl.Predicate("turnon", ("wooden_cabinet_1",)),))
    with pytest.raises(ValueError, match="no such test"):
        lp.build(m, bad)


# --------------------------------------------------------------------------
# On MJX-Warp (slow: one CPU compile per model)
# --------------------------------------------------------------------------


def settled_states(m, spec, *labels_wanted):
    states, labels = lp.probe_states(m, spec, libero_data.init_states(spec.suite, spec.name), n_init=1)
    rows = [labels.index(next(label for label in labels if label.endswith(w))) for w in labels_wanted]
    return states[rows]


@pytest.mark.slow
@pytest.mark.needs_assets
def test_object_in_basket_then_lifted():
    m, spec = model_and_spec("libero_object", 0)  # In(alphabet_soup_1, basket_1_contain_region)
    states = settled_states(m, spec, "init 0", "dropped on the goal, settled", "then lifted 0.2 m")
    goal = lp.build(m, spec)
    out = lp.evaluate(m, goal, states)
    assert not out["overflow"]
    assert out["success"].tolist() == [False, True, False]
    assert out["terms"].shape == (3, 1)


@pytest.mark.slow
@pytest.mark.needs_assets
def test_goal_scene_drawer_stove_and_contacts():
    """One libero_goal model (all ten tasks share it): a drawer past its threshold, the stove knob
    turned, a bowl settled on the plate and lifted 1 cm off it (no contact: On is False)."""
    m, open_spec = model_and_spec("libero_goal", 0)
    order = libero_data.task_order("libero_goal")
    on_spec = bddl.load_task("libero_goal", order[8])  # On(akita_black_bowl_1, plate_1)
    on_states = settled_states(m, on_spec, "dropped on the goal, settled", "then lifted 0.01 m")
    base = libero_data.init_states("libero_goal", open_spec.name)[0]
    drawer = 1 + int(m.joint("wooden_cabinet_1_middle_level").qposadr[0])
    knob = 1 + int(m.joint("flat_stove_1_button").qposadr[0])
    extra = np.repeat(base[None], 3, 0)
    extra[0, drawer] = -0.15  # pulled out past -0.14
    extra[1, drawer] = -0.13  # not far enough
    extra[2, knob] = 0.6  # turned past 0.5 rad
    states = np.concatenate([on_states, extra])

    import jax
    from mujoco import mjx

    mx = mjx.put_model(m, impl="warp")
    n = len(states)
    naconmax = lp.NACON_PER_WORLD * n
    d = jax.vmap(lambda _: mjx.make_data(m, impl="warp", naconmax=naconmax, njmax=lp.NJMAX))(np.arange(n))
    d = d.replace(qpos=states[:, 1 : 1 + m.nq].astype(np.float32), qvel=states[:, 1 + m.nq :].astype(np.float32))
    d = jax.jit(jax.vmap(mjx.forward, in_axes=(None, 0)))(mx, d)
    assert not bool(lp.contact_overflow(d, naconmax))
    on, opened, lit = (lp.build(m, bddl.load_task("libero_goal", order[k])) for k in (8, 0, 7))
    assert np.asarray(on.success(d)).tolist() == [True, False, False, False, False]
    assert np.asarray(opened.success(d)).tolist() == [False, False, True, False, False]
    assert np.asarray(lit.goal_terms(d))[:, 0].tolist() == [False, False, False, False, True]


@pytest.mark.slow
@pytest.mark.needs_assets
def test_agrees_with_the_original_libero():
    """The cross-check on one task: every probe state's goal terms equal LIBERO's own."""
    from envs_mjx import reference

    if not reference.venv_ready():
        pytest.skip("no reference venv: python -m envs_mjx.reference --create builds it (~2 GB)")
    m, _ = model_and_spec("libero_spatial", 0)
    report = lp.crosscheck_task(m, "libero_spatial", 0, n_init=2)
    assert report["table_differences"] == []
    assert report["disagreements"] == []
    assert 0 < report["reference_true"] < report["states"]


def test_reference_goal_check_validates_states():
    from envs_mjx import reference

    assert reference.check_states(np.zeros((2, 5)), 5).dtype == np.float64
    with pytest.raises(ValueError, match=r"expected \(S, 5\)"):
        reference.check_states(np.zeros((2, 4)), 5)
    with pytest.raises(ValueError, match="non-finite"):
        reference.check_states(np.full((1, 5), np.nan), 5)


def test_cli_refuses_bad_tasks_and_missing_assets(capsys, monkeypatch):
    assert lp.main(["--suite", "libero_goal", "--tasks", "8-10"]) == 2
    assert "tasks 0..9" in capsys.readouterr().err
    monkeypatch.setattr(libero_data, "available", lambda entry: False)
    assert lp.main(["--suite", "libero_goal", "--tasks", "0"]) == 2
    err = capsys.readouterr().err
    assert "python -m envs_mjx.libero_data --assets" in err and "--robot" in err
