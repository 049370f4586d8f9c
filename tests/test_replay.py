"""envs_mjx.replay and envs_mjx.libero_obs, the port side: bad input exits 2 before any scene is
compiled; a replay writes LIBERO's observation names with the right shapes, its row 0 is the
initial state's kinematics (as LIBERO's set_init_state leaves it), and openpi's state vector is
openpi's. Tests that need LIBERO's scene build it with envs_mjx.libero_scene and skip without
LIBERO's assets and robosuite's models in the cache (``needs_assets``, tests/conftest.py)."""

from __future__ import annotations

import functools
import json
import math

import mujoco
import numpy as np
import pytest

from envs_mjx import crosscheck, libero_data, libero_obs, reference, replay

SUITE, TASK = "libero_object", 0


@functools.cache
def compiled_scene():
    """The replay's scene of SUITE task TASK, compiled once per session (a few seconds)."""
    return replay._scene(SUITE, TASK)


@pytest.fixture
def actions_file(tmp_path):
    def write(array, name="a.npy"):
        path = tmp_path / name
        np.save(path, array)
        return str(path)

    return write


def _argv(tmp_path, actions, **overrides):
    args = {
        "--suite": SUITE,
        "--task": str(TASK),
        "--init": "0",
        "--actions": actions,
        "--out": str(tmp_path / "r.npz"),
    }
    args.update(overrides)
    return [x for kv in args.items() for x in kv]


@pytest.mark.parametrize(
    "overrides, says",
    [
        ({"--suite": "libero_nowhere"}, "--suite"),
        ({"--task": "10"}, "tasks 0..9"),
        ({"--task": "no_such_task"}, "BDDL stems"),
        ({"--init": "50"}, "initial states 0..49"),
        ({"--out": "r.txt"}, ".npz"),
    ],
)
def test_bad_request_exits_2_saying_what_to_pass(overrides, says, tmp_path, actions_file, capsys):
    assert replay.main(_argv(tmp_path, actions_file(np.zeros((3, 7))), **overrides)) == 2
    assert says in capsys.readouterr().err


@pytest.mark.parametrize(
    "array, says",
    [
        (np.zeros((3, 6)), "shape (3, 6)"),
        (np.zeros(7), "shape (7,)"),
        (np.array([[0.0] * 6 + [np.nan]]), "non-finite"),
        (np.zeros((3, 7), dtype=np.int64), "dtype int64"),
        (np.zeros((1001, 7)), "T <= 1000"),
    ],
)
def test_malformed_actions_exit_2(array, says, tmp_path, actions_file, capsys):
    assert replay.main(_argv(tmp_path, actions_file(array))) == 2
    assert says in capsys.readouterr().err


def test_actions_that_are_not_npy_exit_2(tmp_path, capsys):
    text = tmp_path / "a.npy"
    text.write_text("0 0 0 0 0 0 1\n")
    archive = tmp_path / "b.npz"
    np.savez(archive, a=np.zeros((2, 7)))
    for path, says in ((text, "not a .npy"), (archive, ".npz archive"), (tmp_path / "missing.npy", "does not exist")):
        assert replay.main(_argv(tmp_path, str(path))) == 2
        assert says in capsys.readouterr().err


def test_missing_assets_exit_2_saying_what_to_fetch(tmp_path, actions_file, capsys, monkeypatch):
    monkeypatch.setattr(libero_data, "available", lambda entry: False)
    assert replay.main(_argv(tmp_path, actions_file(np.zeros((3, 7))))) == 2
    err = capsys.readouterr().err
    assert "python -m envs_mjx.libero_data --assets" in err and "--robot" in err
    monkeypatch.setattr(reference, "ensure_venv", lambda: None)
    assert crosscheck.main(["--replay", "--suite", SUITE, "--inits", "0,1"]) == 2
    assert "python -m envs_mjx.libero_data --assets" in capsys.readouterr().err


def test_crosscheck_replay_refuses_an_unknown_init_before_the_reference_runs(capsys, monkeypatch):
    monkeypatch.setattr(reference, "ensure_venv", lambda: pytest.fail("the reference venv was touched"))
    assert crosscheck.main(["--replay", "--suite", SUITE, "--inits", "0,60"]) == 2
    assert "initial states 0..49" in capsys.readouterr().err


def _openpi_quat2axisangle(quat):
    """openpi's examples/libero/main.py `_quat2axisangle`, verbatim in behaviour (xyzw)."""
    quat = np.array(quat, dtype=np.float64)
    quat[3] = min(max(quat[3], -1.0), 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def test_openpi_state_is_openpis_without_sign_flip():
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(6, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    quats[0] = [0.0, 0.0, 0.0, 1.0]  # identity: zero vector
    quats[1, 3] = -abs(quats[1, 3])  # w < 0: openpi does not flip it
    quats[1] /= np.linalg.norm(quats[1])
    obs = {
        "robot0_eef_pos": rng.normal(size=(6, 3)),
        "robot0_eef_quat": quats,
        "robot0_gripper_qpos": rng.normal(size=(6, 2)),
    }
    state = np.asarray(libero_obs.openpi_state({k: np.float32(v) for k, v in obs.items()}))
    assert state.shape == (6, 8)
    expected = np.stack([_openpi_quat2axisangle(q) for q in quats])
    np.testing.assert_allclose(state[:, 3:6], expected, atol=2e-4)
    np.testing.assert_allclose(state[:, :3], obs["robot0_eef_pos"], atol=1e-6)
    np.testing.assert_allclose(state[:, 6:], obs["robot0_gripper_qpos"], atol=1e-6)
    assert np.linalg.norm(state[1, 3:6]) > math.pi  # the long way round, as openpi sends it


def test_tables_refuse_a_model_without_robosuites_panda():
    model = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='1'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="gripper0_grip_site"):
        libero_obs.tables(model, ())


@pytest.mark.needs_assets
def test_render_model_linearises_only_srgb_textures():
    model = compiled_scene().model
    out = libero_obs.render_model(model)
    srgb = model.tex_colorspace == libero_obs.SRGB
    assert srgb.any() and (~srgb).any()
    for t in range(model.ntex):
        a, n = model.tex_adr[t], model.tex_width[t] * model.tex_height[t] * model.tex_nchannel[t]
        before, after = model.tex_data[a : a + n], out.tex_data[a : a + n]
        if srgb[t]:
            assert after.mean() < before.mean() - 5  # sRGB -> linear darkens mid tones
            assert after.max() <= before.max()
        else:
            np.testing.assert_array_equal(after, before)


def test_render_model_scales_textured_specular_by_the_mean_texel():
    # OpenGL's GL_MODULATE multiplies the specular term by the texel; MJX-Warp adds it unmodulated.
    model = mujoco.MjModel.from_xml_string("""
        <mujoco><asset>
          <texture name="t" type="2d" builtin="flat" rgb1="0.2 0.4 0.6" width="4" height="4" colorspace="linear"/>
          <material name="shiny" texture="t" specular="0.5" shininess="0.5"/>
          <material name="plain" specular="0.5" shininess="0.5"/>
          <material name="matte" texture="t" specular="0.2" shininess="0"/>
        </asset><worldbody>
          <geom size="0.1" material="shiny"/><geom size="0.1" material="plain"/><geom size="0.1" material="matte"/>
        </worldbody></mujoco>""")
    out = libero_obs.render_model(model)
    shiny, plain, matte = (
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, n) for n in ("shiny", "plain", "matte")
    )
    np.testing.assert_allclose(out.mat_specular[shiny], 0.5 * 102 / 255, rtol=1e-6)  # texels 51, 102, 153 of 255
    assert out.mat_specular[plain] == pytest.approx(0.5)  # no texture: nothing modulates it
    assert out.mat_specular[matte] == 0 and out.mat_emission[matte] > 0  # shininess 0: folded into emission
    np.testing.assert_allclose(model.mat_specular[[shiny, plain, matte]], [0.5, 0.5, 0.2], rtol=1e-6)  # left alone


@pytest.mark.slow
@pytest.mark.needs_assets
def test_replay_writes_libero_names_and_starts_at_the_init_states_kinematics(tmp_path, actions_file, capsys):
    actions = np.zeros((2, 7))
    actions[:, 2] = 0.5  # up
    actions[:, 6] = 1.0  # close
    out = tmp_path / "r.npz"
    assert replay.main(_argv(tmp_path, actions_file(actions), **{"--init": "3", "--out": str(out)})) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    scene = compiled_scene()
    assert line["language"] == libero_data.task_language(scene.stem) == scene.language
    assert line["objects"] == list(scene.objects) and "alphabet_soup_1" in scene.objects
    r = np.load(out)
    m = scene.model
    shapes = {
        "robot0_eef_pos": (3, 3),
        "robot0_eef_quat": (3, 4),
        "robot0_gripper_qpos": (3, 2),
        "robot0_joint_pos": (3, 7),
        "state_robot0_eef_pos": (3, 3),
        "openpi_state": (3, 8),
        "state": (3, 1 + m.nq + m.nv),
        "success": (3,),
        "actions": (2, 7),
        "language": (),
        **{f"{o}_pos": (3, 3) for o in scene.objects},
        **{f"{o}_quat": (3, 4) for o in scene.objects},
        **{f"{p}{c}_image": (256, 256, 3) for p in ("init_", "") for c in ("agentview", "robot0_eye_in_hand")},
    }
    for key, shape in shapes.items():
        assert r[key].shape == shape, key
    assert r["agentview_image"].dtype == np.uint8
    assert r["success"].dtype == bool and not r["success"].any()  # the soup starts outside the basket
    assert line["success"] is False and line["first_success_step"] is None

    # Row 0: the initial state's forward kinematics, as set_init_state's mj_forward leaves it.
    state = libero_data.init_states(SUITE, scene.stem)[3]
    d = mujoco.MjData(m)
    d.qpos[:] = state[1 : 1 + m.nq]
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(r["robot0_eef_pos"][0], d.site(m.site("gripper0_grip_site").id).xpos, atol=1e-5)
    np.testing.assert_allclose(
        r["robot0_eef_quat"][0], d.xquat[m.body("robot0_right_hand").id][[1, 2, 3, 0]], atol=1e-5
    )
    fingers = [m.jnt_qposadr[m.joint(n).id] for n in ("gripper0_finger_joint1", "gripper0_finger_joint2")]
    np.testing.assert_allclose(r["robot0_gripper_qpos"][0], state[1 + np.array(fingers)], atol=1e-6)
    for o in scene.objects:
        np.testing.assert_allclose(r[f"{o}_pos"][0], d.xpos[m.body(f"{o}_main").id], atol=1e-5)
    np.testing.assert_allclose(r["state"][0], state, atol=1e-5)
    # The actions act: the hand rises (~1 cm per step at 0.5), the fingers close.
    assert r["robot0_eef_pos"][2, 2] - r["robot0_eef_pos"][0, 2] > 0.005
    assert r["robot0_gripper_qpos"][2, 0] < r["robot0_gripper_qpos"][0, 0]
    # Collision geoms hidden, LIBERO's lighting: not a blank or saturated frame.
    assert 60 < r["init_agentview_image"].mean() < 150


# LIBERO-Spatial task 5's ramekin landing (its wall segment g3 and the table, as C MuJoCo has them 66
# substeps after LIBERO's initial state 0): a thin box tilted 8.6 deg, 2-3 mm into the table.
WALL_ON_TABLE = """<mujoco><worldbody>
  <geom name="table" type="box" size="0.5 0.6 0.025" pos="0 0 0.875"/>
  <body pos="-0.23504 0.20071 0.91810" quat="-0.013410 -0.074587 -0.001054 0.997124"><freejoint/>
    <geom name="wall" type="box" size="0.0026 0.00948 0.02085"/></body>
</worldbody></mujoco>"""


@pytest.mark.slow
def test_warp_model_finds_c_mujocos_box_box_contacts_and_leaves_the_model_as_it_was():
    """C MuJoCo's mjc_BoxBox gives the wall's four corners in the table; MJX-Warp's analytic
    box-box ("primitive", LIBERO's) the same four at the same depths, its GJK ("convex") two."""
    import jax
    from mujoco import mjx

    m = mujoco.MjModel.from_xml_string(WALL_ON_TABLE)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    c_depths = np.sort([d.contact[i].dist for i in range(d.ncon)])
    flags = m.opt.disableflags
    depths = {}
    for box_box in replay.BOX_BOX:
        mx = replay.warp_model(m, box_box)
        assert m.opt.disableflags == flags  # the caller's model untouched
        dx = jax.jit(mjx.forward)(mx, mjx.make_data(m, impl="warp", naconmax=16, njmax=64))
        n = int(np.asarray(dx._impl.nacon).reshape(-1)[0])
        depths[box_box] = np.sort(np.asarray(dx._impl.contact__dist)[:n])
    assert len(c_depths) == 4 and np.allclose(depths["primitive"], c_depths, atol=1e-6)
    assert len(depths["convex"]) == 2
    with pytest.raises(ValueError, match="box_box 'gjk'; choose from primitive, convex"):
        replay.warp_model(m, "gjk")
