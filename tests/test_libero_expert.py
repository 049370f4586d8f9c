"""envs_mjx.libero_expert: the expert's view of LIBERO's scenes. The tables read LIBERO's objects
as they lie (a can on its side: its up axis is a body axis other than z), privileged() reads the
grip site, fingers, contacts and goal from MuJoCo data, the task's constants come from the BDDL
goal (a drawer goal: a level pull of its handle, alone or before the place into the drawer; a body
grasp moves along a flat box away from a neighbour; a flat plate bound for a table region is slid,
pinched beside or behind, held at the region's height and taken again if it ends off the region),
and goals the expert does not solve are refused by name. C MuJoCo only (no MJX compile)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import mujoco
import numpy as np
import pytest

from envs_mjx import expert, libero_data, libero_expert, rotations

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
    np.testing.assert_allclose(np.asarray(p.goal_pos[0]), d.site_xpos[m.site("basket_1_contain_region").id], atol=1e-6)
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
    """A region in a part that is no drawer (the stove's cook region) is not opened: refused, named."""
    scene, _, _ = libero_expert.setup("libero_goal", 3)
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    with pytest.raises(libero_expert.UnsupportedGoal, match="flat_stove_1_cook_region"):
        libero_expert._drawer_skill(scene, d, m.site("flat_stove_1_cook_region").id)


def test_open_the_drawer_is_a_level_pull_of_its_handle():
    scene, _, task = libero_expert.setup("libero_goal", 0)  # open the middle drawer
    sk, m = task.skill, scene.model
    assert task.goal_kind == "none" and not task.chained
    assert sk.kind == "pull" and m.body(m.geom_bodyid[sk.geom]).name == "wooden_cabinet_1_cabinet_middle"
    # LIBERO's Open of a wooden cabinet: its slide joint below -0.14 m (drawers slide out negative).
    assert sk.sign == -1.0 and sk.goal_q < -0.14
    # The hand points level into the cabinet (its z against the pull), fingers closing vertically.
    hand = np.asarray(sk.hand)
    np.testing.assert_allclose(hand[:, 2], -np.asarray(sk.direction), atol=1e-9)
    np.testing.assert_allclose(np.abs(hand[:, 0]), [0, 0, 1], atol=1e-9)
    assert np.linalg.det(hand) == pytest.approx(1.0)
    assert sk.offset[2] == pytest.approx(libero_expert.PULL_RISE)


def test_put_in_the_drawer_opens_it_first():
    scene, t, task = libero_expert.setup("libero_goal", 3)  # open the top drawer and put the bowl inside
    sk, m = task.skill, scene.model
    assert task.chained and task.goal_kind == "site"
    assert t.objects[task.consts.target] == "akita_black_bowl_1" and task.consts.grasp == "rim"
    assert m.body(m.geom_bodyid[sk.geom]).name == "wooden_cabinet_1_cabinet_top" and sk.goal_q < -0.14
    # The bowl is aimed past the cabinet's front (its top covers the drawer's back), inside the region.
    assert sk.frame_front > -np.inf and 0.05 < sk.region_half < 0.1
    init = libero_data.init_states("libero_goal", scene.stem)[0]
    d = mujoco.MjData(m)
    d.qpos[:] = init[1 : 1 + m.nq]
    d.qpos[sk.qpos] = -0.10  # the drawer pulled open, less than the pull does: the aim moves out
    mujoco.mj_forward(m, d)
    p = _priv(t, task, d)
    pull = np.asarray(sk.direction)
    aim = float(np.asarray(p.goal_pos[0]) @ pull)
    site = float(d.site_xpos[task.goal_index] @ pull)
    assert aim >= sk.frame_front + max(task.consts.half[:2]) - 1e-6
    assert site + 0.01 < aim <= site + sk.region_half


def test_chained_policy_starts_with_the_pull():
    """A chained task's first action heads for the drawer's handle, not for the bowl."""
    scene, t, task = libero_expert.setup("libero_goal", 3)
    m = scene.model
    init = libero_data.init_states("libero_goal", scene.stem)[0]
    d = mujoco.MjData(m)
    d.qpos[:] = init[1 : 1 + m.nq]
    mujoco.mj_forward(m, d)
    act = libero_expert.make_policy(t, task)
    a, es = act(libero_expert._batched(d), libero_expert.mujoco_contacts(d), expert.init_state(1))
    a = np.asarray(a[0])
    to_handle = d.geom_xpos[task.skill.geom] - d.site_xpos[t.grip_site]
    assert a[6] == -1.0 and np.dot(a[:2], to_handle[:2]) > 0
    assert int(es.phase[0]) == libero_expert.SkillPhase.APPROACH < libero_expert.CHAIN_PHASE


def test_body_grasp_moves_along_the_box_away_from_a_neighbour():
    """LIBERO-Object's cream cheese (a flat box) beside a tall bottle: the grasp point moves along
    the box's long side, away from the bottle, by at most its long half minus its narrow half."""
    scene, t, task = libero_expert.setup("libero_object", 1)
    m, k = scene.model, task.consts
    init = libero_data.init_states("libero_object", scene.stem)[1]
    d = mujoco.MjData(m)
    d.qpos[:] = init[1 : 1 + m.nq]
    mujoco.mj_forward(m, d)
    b = libero_expert._batched(d)
    p = libero_expert.privileged(t, b, libero_expert.mujoco_contacts(d))
    centre = np.asarray(p.obj_pos[0, k.target])
    yaw = rotations.quat_yaw(p.obj_quat[:, k.target])
    shift = np.asarray(libero_expert.grasp_shift(t, k, b, p.obj_pos[:, k.target], yaw)[0])
    bottle = np.asarray(p.obj_pos[0, t.objects.index("tomato_sauce_1")])
    hx, hy, _ = k.half
    assert shift[2] == 0 and 0 < np.linalg.norm(shift) <= hx - hy + 1e-6
    assert np.linalg.norm((centre + shift - bottle)[:2]) > np.linalg.norm((centre - bottle)[:2])
    # A can is never pinched off its axis.
    can = dataclasses.replace(k, target=t.objects.index("alphabet_soup_1"), half=tuple(t.box_half[2]))
    pos = p.obj_pos[:, can.target]
    assert np.abs(np.asarray(libero_expert.grasp_shift(t, can, b, pos, yaw))).max() == 0


def test_turn_on_the_stove_is_a_twist_of_its_lever():
    scene, _, task = libero_expert.setup("libero_goal", 7)  # turn on the stove
    sk = task.skill
    m = scene.model
    assert sk.kind == "twist" and m.body(m.geom_bodyid[sk.geom]).name == "flat_stove_1_button"
    assert sk.goal_q > 0.5 and sk.sign == 1.0  # LIBERO's TurnOn: the knob's joint >= 0.5 rad
    # The lever is long along world x: the fingers pinch across it, along y.
    assert abs(sk.pinch[1]) == 1.0
    assert sk.approach_z > scene.model.geom_aabb[sk.geom, 5]


def _finger_touches(t, k, p):
    """(both, one): `p.touching` with both fingers on the target, and with the left one only."""
    left = len(t.objects) + len(t.fixtures)
    both = np.zeros(p.touching.shape, bool)
    both[0, k.target, [left, left + 1]] = both[0, [left, left + 1], k.target] = True
    one = both.copy()
    one[0, k.target, left + 1] = one[0, left + 1, k.target] = False
    return both, one


def test_a_carried_object_is_given_up_only_when_it_left_the_fingers():
    """expert.act_one gives a carried object up once it moved lost_dist in the hand; a bowl pinched
    by its wall swings that far while both fingers still hold it: the carry goes on, re-anchored."""
    _, t, task, d = _object0()
    k = task.consts
    p = _priv(t, task, d)
    held, one_finger = _finger_touches(t, k, p)
    state = expert.ExpertState(
        phase=np.array([expert.Phase.MOVE]), timer=np.array([5]), offset=np.zeros((1, 3)), grasp_z=np.zeros(1)
    )
    lost = state.replace(phase=np.array([expert.Phase.APPROACH]), timer=np.array([0]))
    kept = libero_expert._still_held(t, k, p.replace(touching=held), state, lost)
    assert int(kept.phase[0]) == expert.Phase.MOVE and int(kept.timer[0]) == 6
    np.testing.assert_allclose(np.asarray(kept.offset[0]), np.asarray(p.obj_pos[0, k.target] - p.eef_pos[0]), atol=1e-6)
    gone = libero_expert._still_held(t, k, p.replace(touching=one_finger), state, lost)
    assert int(gone.phase[0]) == expert.Phase.APPROACH


def test_the_close_ends_when_both_fingers_touch_the_target():
    """On LIBERO's scenes CLOSE ends at the first step both fingers touch the target (after
    min_close_steps), not after close_steps of a hand standing still and closed; one finger, or
    too early, it goes on closing; the primitive scenes' expert keeps the fixed count."""
    _, t, task, d = _object0()
    k = task.consts
    p = _priv(t, task, d)
    both, one = _finger_touches(t, k, p)
    cfg = libero_expert.CONFIG
    assert cfg.close_on_grip and not expert.ExpertConfig().close_on_grip

    def next_phase(touching, timer, c=cfg):
        s = expert.ExpertState(
            phase=np.array([expert.Phase.CLOSE]), timer=np.array([timer]), offset=np.zeros((1, 3)), grasp_z=np.zeros(1)
        )
        one_world = jax.tree.map(lambda x: x[0], p.replace(touching=touching))
        _, new = expert.act_one(one_world, jax.tree.map(lambda x: x[0], s), k, c)
        return int(new.phase)

    m = cfg.min_close_steps
    assert next_phase(both, m) == expert.Phase.LIFT
    assert next_phase(both, m - 1) == expert.Phase.CLOSE
    assert next_phase(one, m) == expert.Phase.CLOSE
    assert next_phase(both, m, dataclasses.replace(cfg, close_on_grip=False)) == expert.Phase.CLOSE


def _tilted_bowl(angle_deg: float):
    """LIBERO-Spatial task 5 (the bowl on the ramekin) from initial state 0, the bowl turned by
    ``angle_deg`` about the world's x axis (as it leans once it slid half off the ramekin)."""
    scene, t, task = libero_expert.setup("libero_spatial", 5)
    m, k = scene.model, task.consts
    d = mujoco.MjData(m)
    d.qpos[:] = libero_data.init_states("libero_spatial", scene.stem)[0][1 : 1 + m.nq]
    adr = m.jnt_qposadr[m.body_jntadr[t.object_bodies[k.target]]]
    turn = np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.array([1.0, 0.0, 0.0]), np.radians(angle_deg))
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, turn, d.qpos[adr + 3 : adr + 7].copy())
    d.qpos[adr + 3 : adr + 7] = quat
    mujoco.mj_forward(m, d)
    return t, task, d


def test_a_tilted_rim_is_pinched_where_its_wall_stands_upright():
    """A bowl leaning 50 deg about x: its rim axis is read tilted, the pinch goes to a wall along the
    tilt's hinge (x), where the wall stands upright, the grasp point moves onto the tilted rim, and
    the carry's level turn rotates the axis back toward world z. Level, nothing of this applies."""
    t, task, d = _tilted_bowl(50.0)
    k = task.consts
    b = libero_expert._batched(d)
    axis, tilted = libero_expert.rim_axis(t, k, b)
    axis = np.asarray(axis[0])
    assert bool(tilted[0]) and abs(np.degrees(np.arccos(axis[2])) - 50.0) < 1.0 and abs(axis[0]) < 1e-3
    p = _priv(t, task, d)
    centre = p.obj_pos[:, k.target]
    u = np.asarray(libero_expert.rim_direction(t, k, b, centre))
    assert abs(u[0, 1]) < np.sin(np.radians(30.0))  # along x (the hinge), not up or down the tilt
    shift = np.asarray(libero_expert.rim_shift(t, k, b, centre, u))
    assert np.linalg.norm(shift) > 5e-3
    state = expert.ExpertState(
        phase=np.array([expert.Phase.MOVE]), timer=np.zeros(1, int), offset=np.zeros((1, 3)), grasp_z=np.zeros(1)
    )
    drot, on = libero_expert.level_rotation(t, k, b, p, state)
    assert bool(on[0])
    # The turn is about up x z: it takes the axis toward z (a small rotation along it raises up_z).
    step = np.asarray(drot[0]) * libero_expert.OSC_ROT_SCALE
    w = np.linalg.norm(step)
    turned = axis * np.cos(w) + np.cross(step / w, axis) * np.sin(w)
    assert turned[2] > axis[2] + 1e-3
    reach = state.replace(phase=np.array([expert.Phase.APPROACH]))
    assert not bool(libero_expert.level_rotation(t, k, b, p, reach)[1][0])  # not before the carry

    t, task, d = _tilted_bowl(0.0)
    b = libero_expert._batched(d)
    p = _priv(t, task, d)
    centre = p.obj_pos[:, k.target]
    assert not bool(libero_expert.rim_axis(t, k, b)[1][0])
    u = libero_expert.rim_direction(t, k, b, centre)
    assert np.abs(np.asarray(libero_expert.rim_shift(t, k, b, centre, u))).max() == 0


@functools.cache
def _goal5():
    """LIBERO-Goal task 5 (push the plate to the front of the stove) at its initial state 0."""
    scene, t, task = libero_expert.setup("libero_goal", 5)
    d = mujoco.MjData(scene.model)
    d.qpos[:] = libero_data.init_states("libero_goal", scene.stem)[0][1 : 1 + scene.model.nq]
    mujoco.mj_forward(scene.model, d)
    return scene, t, task, d


def test_a_flat_target_on_a_table_region_is_slid():
    """The plate (1.9 cm tall, 13.8 cm across) to a table region is slid; a bowl onto the plate or
    onto the stove's region (a fixture's), a bottle onto the cabinet's top are carried, and so is a
    plate-sized target that stands taller or one the open hand spans."""
    scene, t, task, _ = _goal5()
    m, k = scene.model, task.consts
    assert task.slide is not None and task.skill is None
    assert m.body(task.slide.body).name == "plate_1_main" == f"{t.objects[k.target]}_main"
    assert m.site(task.slide.site).name == "main_table_stove_front_region"
    for other in (1, 2, 8):  # bowl on the stove's cook region, bottle on the cabinet, bowl on the plate
        assert libero_expert.setup("libero_goal", other)[2].slide is None
    plate = t.box_half[k.target]
    taller = t._replace(box_half=t.box_half.copy())
    taller.box_half[k.target] = (*plate[:2], libero_expert.SLIDE_MAX_HEIGHT / 2 + 1e-3)
    assert libero_expert._slide(scene, taller, k.target, task.goal_index) is None
    narrow = t._replace(box_half=t.box_half.copy())
    narrow.box_half[k.target] = (plate[0], libero_expert.SLIDE_MIN_WIDTH / 2 - 1e-3, plate[2])
    assert libero_expert._slide(scene, narrow, k.target, task.goal_index) is None
    assert libero_expert._slide(scene, t, k.target, task.goal_index) == task.slide


def test_slide_done_is_libero_on_of_the_table_region():
    """The plate's origin on the region's centre, resting on the table: On; 1 cm past the region's
    half in x: not; at the initial state: not."""
    scene, t, task, d0 = _goal5()
    m, sl = scene.model, task.slide
    adr = m.jnt_qposadr[m.body_jntadr[sl.body]]
    b = libero_expert._batched(d0)
    assert not bool(libero_expert.slide_done(task, b)[0])
    d = mujoco.MjData(m)
    d.qpos[:] = d0.qpos
    site = d0.site_xpos[sl.site]
    for dx, on in ((0.0, True), (sl.size[0] + 0.01, False)):
        d.qpos[adr : adr + 3] = site + np.array([dx, 0.0, sl.size[2]])  # origin just above the site's top
        mujoco.mj_forward(m, d)
        assert bool(libero_expert.slide_done(task, libero_expert._batched(d))[0]) is on


def test_a_slid_rim_is_pinched_beside_or_behind_not_ahead():
    """Pretend the plate slides the way the unconstrained pinch faces: the pinch moves beside or
    behind its centre (a pinch ahead slipped out as the slide began)."""
    scene, t, task, d = _goal5()
    k = task.consts
    b = libero_expert._batched(d)
    centre = _priv(t, task, d).obj_pos[:, k.target]
    free = np.asarray(libero_expert.rim_direction(t, k, b, centre))
    slid = np.asarray(libero_expert.rim_direction(t, k, b, centre, slide=free))
    assert float(free[0] @ free[0]) == pytest.approx(1.0)
    assert float(slid[0] @ free[0]) <= np.cos(np.radians(60.0))


def test_the_slide_holds_the_target_down_and_takes_it_again():
    """From the lift on, the slid plate is carried where its bottom sits on the region's top (the
    hand holds its height where a carried target's rises), and a slide that ends off the region
    starts over, where a pick-and-place is done."""
    scene, t, task, d = _goal5()
    carried = dataclasses.replace(task, slide=None)
    slide_act, carry_act = libero_expert.make_policy(t, task), libero_expert.make_policy(t, carried)
    p = _priv(t, task, d)
    eef, obj = np.asarray(p.eef_pos[0]), np.asarray(p.obj_pos[0, task.consts.target])
    lift = expert.ExpertState(
        phase=np.array([expert.Phase.LIFT]), timer=np.zeros(1, np.int32), offset=(obj - eef)[None], grasp_z=eef[2:]
    )
    b, contacts = libero_expert._batched(d), libero_expert.mujoco_contacts(d)
    assert abs(float(slide_act(b, contacts, lift)[0][0, 2])) < 0.01 < 0.2 < float(carry_act(b, contacts, lift)[0][0, 2])
    over = lift.replace(phase=np.array([expert.Phase.RETREAT]), timer=np.array([libero_expert.SLIDE_TIMEOUT]))
    assert int(slide_act(b, contacts, over)[1].phase[0]) == expert.Phase.APPROACH
    assert int(carry_act(b, contacts, over)[1].phase[0]) == expert.Phase.DONE
