"""envs_mjx.libero_expert: the expert's view of LIBERO's scenes. The tables read LIBERO's objects
as they lie (a can on its side: its up axis is a body axis other than z), privileged() reads the
grip site, fingers, contacts and goal from MuJoCo data, the task's constants come from the BDDL
goal, and goals the expert does not solve are refused by name. C MuJoCo only (no MJX compile)."""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytest

from envs_mjx import expert, libero_data, libero_expert

pytestmark = pytest.mark.needs_assets


@functools.cache
def _object0():
    scene, t, task = libero_expert.setup("libero_object", 0)
    init = libero_data.init_states("libero_object", scene.stem)[0]
    d = mujoco.MjData(scene.model)
    d.qpos[:] = init[1 : 1 + scene.model.nq]
    mujoco.mj_forward(scene.model, d)
    return scene, t, task, d


def _priv(t, task, d):
    priv = libero_expert.privileged(t, libero_expert._batched(d), libero_expert.mujoco_contacts(d))
    return libero_expert.goal_position(task, libero_expert._batched(d), priv)


def test_objects_are_read_as_they_lie():
    scene, t, _, d = _object0()
    m = scene.model
    k = t.objects.index("alphabet_soup_1")
    # LIBERO lays the can with its body y axis up: the grasp frame's z is body axis 1.
    assert t.box_axes[k, 2] == 1
    up = d.xmat[t.object_bodies[k]].reshape(3, 3)[:, t.box_axes[k, 2]]
    assert abs(up[2]) > 0.99
    # A can: round footprint, taller than wide, a few cm across.
    hx, hy, hz = t.box_half[k]
    assert abs(hx - hy) < 2e-3 and hz > hx and 0.02 < hx < 0.05
    assert len(t.geom_track) == m.ngeom and set(np.unique(t.geom_track)) >= {-1, 0}


def test_privileged_reads_the_hand_goal_and_contacts():
    scene, t, task, d = _object0()
    m = scene.model
    p = _priv(t, task, d)
    np.testing.assert_allclose(np.asarray(p.eef_pos[0]), d.site_xpos[m.site("gripper0_grip_site").id], atol=1e-6)
    np.testing.assert_allclose(np.asarray(p.fingers[0]), d.qpos[t.finger_qpos], atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(p.goal_pos[0]), d.site_xpos[m.site("basket_1_contain_region").id], atol=1e-6
    )
    assert np.abs(np.asarray(p.eef_vel)).max() < 1e-6  # LIBERO's initial states are at rest
    touching = np.asarray(p.touching[0])
    assert (touching == touching.T).all()
    fingers = slice(len(t.objects) + len(t.fixtures), None)
    assert not touching[fingers].any()  # the open hand touches nothing at the start
    # The contact table agrees with MuJoCo's own contact list.
    pairs = {tuple(sorted(int(t.geom_track[g]) for g in c.geom)) for c in d.contact[: d.ncon]} if d.ncon else set()
    for a, b in pairs:
        if a >= 0 and b >= 0:
            assert touching[a, b]


def test_task_consts_from_the_goal():
    scene, t, task, _ = _object0()
    k = task.consts
    assert t.objects[k.target] == "alphabet_soup_1" and k.grasp == "body"
    assert k.goal_is_site and task.goal_kind == "site"
    assert k.goal_half_z == pytest.approx(scene.model.site_size[task.goal_index, 2])
    # robosuite's hand at LIBERO's home pose: its x axis along world y, z down; fingers along x.
    np.testing.assert_array_equal(np.asarray(k.down), [[0, 1, 0], [1, 0, 0], [0, 0, -1]])
    assert k.finger_axis == (1.0, 0.0, 0.0)


def test_expert_aims_at_the_target_first():
    """The first action heads for a point above the can, gripper open."""
    scene, t, task, d = _object0()
    act = libero_expert.make_policy(t, task)
    a, es = act(libero_expert._batched(d), libero_expert.mujoco_contacts(d), expert.init_state(1))
    a = np.asarray(a[0])
    p = _priv(t, task, d)
    to_target = np.asarray(p.obj_pos[0, task.consts.target] - p.eef_pos[0])[:2]
    assert a[6] == -1.0 and np.dot(a[:2], to_target) > 0
    assert int(es.phase[0]) == expert.Phase.APPROACH


def test_unsupported_goals_are_refused_by_name():
    with pytest.raises(libero_expert.UnsupportedGoal, match="open"):
        libero_expert.setup("libero_goal", 0)  # open the middle drawer: not solved yet


def test_turn_on_the_stove_is_a_twist_of_its_lever():
    scene, _, task = libero_expert.setup("libero_goal", 7)  # turn on the stove
    sk = task.skill
    m = scene.model
    assert sk.kind == "twist" and m.body(m.geom_bodyid[sk.geom]).name == "flat_stove_1_button"
    assert sk.goal_q > 0.5 and sk.sign == 1.0  # LIBERO's TurnOn: the knob's joint >= 0.5 rad
    # The lever is long along world x: the fingers pinch across it, along y.
    assert abs(sk.pinch[1]) == 1.0
    assert sk.approach_z > scene.model.geom_aabb[sk.geom, 5]
