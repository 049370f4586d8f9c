"""train.demos: the expert's demonstrations for train.policy. Fast: the prompt segments from the
teacher's outputs, the per-episode draws and noise, bad input. Slow (one generation on LIBERO-Object
task 0: 3 episodes of 40 steps streamed through 2 worlds, two target-shift episodes and one
nominal, --look-again, killed while writing its second shard and rerun): the files train.policy
reads, labels that are the expert's clean actions on the executed (noised) trajectory, recovery
segments with the teacher's directive, the rise to look again after the shift, an episode refilled into a world equal to it run from the batch's start, a
resume that streams only the episodes missing, a rerun that adds nothing, and train.policy on the
result; and one 45-step episode with every event's directive the other side's (--counterfactual 1),
which the expert follows. Fast also: the counterfactual draws and the expert told to follow them."""

import contextlib
import io
import json
import os

import h5py
import numpy as np
import pytest

from corrector import prompts
from corrector.stages import Stage
from corrector.teacher import RECOVERY_STAGE, Failure
from envs_mjx import cli
from train import demos
from train import policy as train_policy

SUITE = "libero_object"
INSTRUCTION = "pick up the alphabet soup and place it in the basket"  # LIBERO-Object task 0
# train.policy's model at 16 px working resolution, 8 channels (tests/test_bc_policy.py's): seconds to train.
TINY = {"pool": 14, "channels": [8, 8], "strides": [2, 2], "groups": 4, "keypoints": 4, "embed": 16, "text_layers": 1,
        "text_heads": 2, "state_hidden": 8, "hidden": 32}  # fmt: skip
STEPS = 40  # the expert's reach on task 0 takes ~20 steps: a shift and the re-approach fit
# Episodes 0 and 2 get a target shift (positions 0 and 2: (j x golden ratio) mod 1 < 0.5), 1 none.
ARGS = ["--suite", SUITE, "--tasks", "0", "--init-states", "0:3", "--worlds", "2", "--max-steps", str(STEPS),
        "--kinds", "target_shift", "--recovery-fraction", "0.5", "--keep-failed",
        "--compression", "lzf", "--look-again"]  # fmt: skip
FIRST, SECOND = "task00_part0000.hdf5", "task00_part0001.hdf5"


# ---- labels, draws, noise (no simulation) ---------------------------------------------------------


def test_a_segment_runs_from_the_step_after_an_event_for_the_budget_or_until_the_stage_passes():
    n = 40
    failure, stage, rec = np.zeros(n, int), np.zeros(n, int), np.zeros(n, int)
    stage[4:] = Stage.ALIGN
    failure[6], rec[6], stage[6:10] = Failure.TARGET_MOVED, Stage.APPROACH, Stage.APPROACH  # back to the reach
    stage[10:20] = Stage.GRASP
    failure[14] = Failure.TIMEOUT  # raised by a timer: no recovery behaviour to label
    failure[20], rec[20], stage[20:30] = Failure.EMPTY_GRASP, Stage.GRASP, Stage.APPROACH
    failure[24], rec[24] = Failure.TARGET_MOVED, Stage.APPROACH  # a new event takes over with its stage
    stage[30:] = Stage.ALIGN
    segs = demos.segments(failure, stage, rec, horizon=100, span="stage")
    # Row t is after action t: the event of row 6 labels observations 7 on; stage ALIGN at row 10
    # (observation 11) has passed APPROACH.
    assert segs == [
        demos.Segment(0, 7, -1, 0),
        demos.Segment(7, 11, Stage.APPROACH, Failure.TARGET_MOVED),
        demos.Segment(11, 21, -1, 0),
        demos.Segment(21, 25, Stage.GRASP, Failure.EMPTY_GRASP),
        demos.Segment(25, 31, Stage.APPROACH, Failure.TARGET_MOVED),
        demos.Segment(31, 40, -1, 0),
    ]
    # At most `horizon` steps after the event; SUCCESS closes any.
    assert demos.segments(failure, stage, rec, horizon=2, span="stage")[1] == demos.Segment(7, 9, Stage.APPROACH, 1)
    # As the loop sends it (the default span): for the horizon whatever the stage, a new event
    # restarting it with its own stage (the TIMEOUT at 14 does not).
    assert demos.segments(failure, stage, rec, horizon=100) == [
        demos.Segment(0, 7, -1, 0),
        demos.Segment(7, 21, Stage.APPROACH, Failure.TARGET_MOVED),
        demos.Segment(21, 25, Stage.GRASP, Failure.EMPTY_GRASP),
        demos.Segment(25, 40, Stage.APPROACH, Failure.TARGET_MOVED),
    ]
    assert demos.segments(failure[:20], stage[:20], rec[:20], horizon=5) == [
        demos.Segment(0, 7, -1, 0),
        demos.Segment(7, 12, Stage.APPROACH, Failure.TARGET_MOVED),
        demos.Segment(12, 20, -1, 0),
    ]
    with pytest.raises(ValueError, match="directive span"):
        demos.segments(failure, stage, rec, horizon=5, span="forever")
    stage[8:] = Stage.SUCCESS
    assert demos.segments(failure[:12], stage[:12], rec[:12], 100, span="stage")[1:] == [
        demos.Segment(7, 9, Stage.APPROACH, 1),
        demos.Segment(9, 12, -1, 0),
    ]


def test_draws_are_a_function_of_the_episode_and_spread_the_fraction():
    cfg = demos.DemoConfig(recovery_fraction=0.3, seed=1)
    allowed = ("target_shift", "drop")
    d = demos.draw(cfg, 2, range(50), range(50), allowed)
    picked = d.kind != demos.NOMINAL
    assert picked.sum() == 15  # 30% of 50, spread by the golden-ratio sequence
    assert set(d.kind[picked]) == {demos.TARGET_SHIFT, demos.DROP}
    assert (d.share >= 0.2).all() and (d.share < 0.8).all() and set(d.close_at) <= {1, 2}
    assert (d.height >= 0.03).all() and (d.height < 0.10).all()
    # The same episode at another place of a batch draws the same kind, moment and close step.
    again = demos.draw(cfg, 2, [7, 3], [7, 3], allowed)
    for field in ("kind", "share", "close_at", "height"):
        np.testing.assert_array_equal(getattr(again, field), getattr(d, field)[[7, 3]])
    assert (demos.draw(cfg, 2, range(50), range(50), ()).kind == demos.NOMINAL).all()  # a task without any
    assert (demos.draw(demos.DemoConfig(recovery_fraction=0.0), 2, range(9), range(9), allowed).kind == 0).all()


def test_kind_weights_repeat_a_kind_and_draw_it_that_much_more_often():
    assert demos.parse_kinds("drop,target_shift:3") == ("target_shift",) * 3 + ("drop",)
    assert demos.parse_kinds("goal_shift,goal_shift") == ("goal_shift", "goal_shift")
    for bad in ("target_shift:0", "target_shift:x", "teleport", ",", "drop:1.5"):
        with pytest.raises(ValueError, match="pass some of"):
            demos.parse_kinds(bad)
    gen = object.__new__(demos.Generator)
    gen.allowed = ("target_shift", "drop")  # what a task allows, in its order
    assert gen.kinds(demos.parse_kinds("target_shift:3,drop,goal_shift")) == ("target_shift",) * 3 + ("drop",)
    assert gen.kinds(demos.KINDS[1:]) == ("target_shift", "drop")  # unweighted: as before
    cfg = demos.DemoConfig(recovery_fraction=1.0)
    d = demos.draw(cfg, 0, range(400), range(400), gen.kinds(demos.parse_kinds("target_shift:3,drop")))
    share = (d.kind == demos.TARGET_SHIFT).mean()
    assert 0.68 < share < 0.82 and set(d.kind) == {demos.TARGET_SHIFT, demos.DROP}


def test_a_counterfactual_directive_is_the_other_sides_drawn_per_episode_and_step():
    import jax.numpy as jnp

    n = 600
    keys, t, fired = demos.episode_keys(0, 2, np.arange(n)), np.full(n, 9), np.ones(n, bool)

    def draw(stage, p, step=t, on=fired):
        c, s = demos.counter_directive(keys, jnp.asarray(step), jnp.full(n, int(stage), jnp.int32), jnp.asarray(on), p)
        return np.asarray(c), np.asarray(s)

    c, s = draw(Stage.APPROACH, 0.3)
    assert 0.24 < c.mean() < 0.36  # the share asked for
    assert (s[c] == Stage.PLACE).all() and (s[~c] == Stage.APPROACH).all()  # a pick-side event: the place's
    c2, s2 = draw(Stage.PLACE, 0.3)
    assert (c2 == c).all()  # the same draw, whatever the stage: a function of (episode, step)
    assert set(s2[c2].tolist()) == {int(x) for x in demos.PICK_SIDE} and (s2[~c2] == Stage.PLACE).all()
    assert (draw(Stage.APPROACH, 0.3, step=t + 1)[0] != c).any()  # another step, another draw
    assert draw(Stage.GRASP, 1.0)[0].all() and not draw(Stage.GRASP, 0.0)[0].any()
    assert not draw(Stage.APPROACH, 1.0, on=~fired)[0].any()  # no event, no directive
    cu, su = draw(Stage.UNKNOWN_FAILURE, 1.0)  # names no side: keeps its own
    assert not cu.any() and (su == Stage.UNKNOWN_FAILURE).all()


def test_dart_noise_is_seeded_per_episode_and_step_and_spares_the_gripper():
    keys = demos.episode_keys(0, 1, np.arange(400))
    t = np.full(400, 5)
    eps = np.asarray(demos.dart_noise(keys, t, 0.1))
    assert eps.shape == (400, 7) and (eps[:, 6] == 0).all()
    assert abs(eps[:, :6].std() - 0.1) < 0.01 and abs(eps[:, :6].mean()) < 0.01
    np.testing.assert_array_equal(eps, np.asarray(demos.dart_noise(keys, t, 0.1)))
    assert not np.allclose(eps, np.asarray(demos.dart_noise(keys, t + 1, 0.1)))  # another step, other noise
    assert not np.allclose(eps, np.asarray(demos.dart_noise(demos.episode_keys(1, 1, np.arange(400)), t, 0.1)))


def _triggers(n, kind, placing=None):
    """Triggers of n worlds of one kind, none fired: a 5 cm drop height, rest at z 0.9."""
    import jax.numpy as jnp

    f = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
    return demos.Triggers(
        kind=jnp.full(n, kind, jnp.int32),
        share=f([0.5] * n),
        close_at=jnp.ones(n, jnp.int32),
        height=f([0.05] * n),
        rest=f([[0.0, 0.0, 0.9]] * n),
        reach0=f([0.3] * n),
        carry0=f([-1.0] * n),
        fired_at=jnp.full(n, -1, jnp.int32),
        open_left=jnp.zeros(n, jnp.int32),
        placing=jnp.zeros(n, bool) if placing is None else jnp.asarray(placing),
        looking=jnp.zeros(n, bool),
        look_z=f([0.25] * n),
    )


def test_the_expert_follows_a_counterfactual_directive_then_takes_the_task_up_again():
    """Generator._follow (no simulation), every event counterfactual (p = 1). Worlds: a goal shift
    while carrying (carry side: told to start the pick over); a target shift (pick side: told to
    place); a commanded place whose retreat has ended; one still retreating; a nominal world at
    DONE; a timer's TIMEOUT (no event)."""
    import types

    import jax.numpy as jnp

    from envs_mjx import expert

    P = expert.Phase
    gen = object.__new__(demos.Generator)
    gen.place_offset = 0
    phase = [P.MOVE, P.APPROACH, P.DONE, P.RETREAT, P.DONE, P.LIFT]
    es = expert.init_state(6).replace(phase=jnp.asarray(phase, jnp.int32), timer=jnp.full(6, 5, jnp.int32))
    trig = _triggers(6, demos.NOMINAL, placing=[False, False, True, True, False, False])
    F = Failure
    failure = [F.GOAL_MOVED, F.TARGET_MOVED, F.NONE, F.NONE, F.NONE, F.TIMEOUT]
    stage = [RECOVERY_STAGE.get(f, Stage.APPROACH) for f in failure]
    out = types.SimpleNamespace(failure=jnp.asarray(failure, jnp.int32), recovery_stage=jnp.asarray(stage, jnp.int32))
    keys = demos.episode_keys(0, 0, np.arange(6))
    fired = np.asarray([f not in (F.NONE, F.TIMEOUT) for f in failure])  # observable_events
    es2, trig2, commanded, directive = gen._follow(es, trig, keys, jnp.full(6, 30), out, fired, 1.0)
    assert np.asarray(commanded).tolist() == [True, True, False, False, False, False]
    directive = np.asarray(directive)
    assert directive[0] in [int(s) for s in demos.PICK_SIDE] and directive[1] == Stage.PLACE
    assert np.asarray(es2.phase).tolist() == [P.APPROACH, P.MOVE, P.APPROACH, P.RETREAT, P.DONE, P.LIFT]
    assert np.asarray(es2.timer).tolist() == [0, 0, 0, 5, 5, 5]
    assert np.asarray(trig2.placing).tolist() == [False, True, False, True, False, False]
    # An event during a commanded place (p = 0: none drawn) keeps it going with its directive, the
    # expert's phase as it was; without one it ends at DONE as above.
    trig = _triggers(6, demos.NOMINAL, placing=[True] * 6)
    es3, trig3, commanded, directive = gen._follow(es, trig, keys, jnp.full(6, 30), out, fired, 0.0)
    assert np.asarray(commanded).tolist() == [True, True, False, False, False, False]
    assert np.asarray(directive).tolist() == [Stage.PLACE, Stage.PLACE] + stage[2:]
    assert np.asarray(es3.phase).tolist() == [P.MOVE, P.APPROACH, P.APPROACH, P.RETREAT, P.APPROACH, P.LIFT]
    assert np.asarray(trig3.placing).tolist() == [True, True, False, True, False, True]
    # An event that keeps its own directive (p = 0) outside a commanded place: nothing changes.
    trig = _triggers(6, demos.NOMINAL)
    es4, trig4, commanded, directive = gen._follow(es, trig, keys, jnp.full(6, 30), out, fired, 0.0)
    assert not np.asarray(commanded).any() and (np.asarray(directive) == np.asarray(stage)).all()
    assert np.asarray(es4.phase).tolist() == phase and not np.asarray(trig4.placing).any()


def test_looking_again_the_expert_rises_to_its_start_height_then_re_approaches():
    """Generator._look (no simulation): worlds looking at 5 cm, 24 cm and 0.5 cm below the start
    height (0.25 m) and one not looking."""
    import types

    import jax.numpy as jnp

    from envs_mjx import expert

    gen = object.__new__(demos.Generator)
    trig = _triggers(4, demos.NOMINAL).replace(looking=jnp.asarray([True, True, True, False]))
    priv = types.SimpleNamespace(eef_pos=jnp.asarray([[0.1, 0.0, z] for z in (0.20, 0.01, 0.245, 0.10)], jnp.float32))
    label = jnp.full((4, 7), 0.3, jnp.float32)
    es = expert.init_state(4).replace(timer=jnp.full(4, 7, jnp.int32))
    es_next = es.replace(phase=jnp.full(4, int(expert.Phase.DESCEND), jnp.int32), timer=jnp.full(4, 8, jnp.int32))
    label, es_next, trig = gen._look(label, es, es_next, trig, priv)
    label = np.asarray(label)
    np.testing.assert_allclose(label[0], [0, 0, 0.8, 0, 0, 0, -1], atol=1e-6)  # 0.8 x 5 cm / 5 cm per unit
    np.testing.assert_allclose(label[1], [0, 0, 1.0, 0, 0, 0, -1])  # clipped
    assert (label[2:] == np.float32(0.3)).all()  # within LOOK_TOL: over; not looking: the expert's own
    assert np.asarray(trig.looking).tolist() == [True, True, False, False]
    assert np.asarray(es_next.phase).tolist() == [expert.Phase.APPROACH] * 2 + [expert.Phase.DESCEND] * 2
    assert np.asarray(es_next.timer).tolist() == [0, 0, 8, 8]  # the expert waits, its timers at rest


def test_a_drop_fires_at_a_drawn_rise_or_for_a_slid_target_a_drawn_travel():
    """The drop's trigger (Generator._due, no simulation): a lifted target once it rose the drawn
    height; a slid one (LIBERO-Goal's plate, never lifted) once it travelled that far on the table."""
    import types

    import jax.numpy as jnp

    from envs_mjx import expert

    def due(slide, obj):
        gen = object.__new__(demos.Generator)
        gen.cfg, gen.target, gen.place_offset = demos.DemoConfig(), 0, 0
        gen.task = types.SimpleNamespace(slide=slide)
        f = lambda x: jnp.asarray(np.asarray(x, np.float32))  # noqa: E731
        trig = _triggers(3, demos.DROP)
        es = expert.init_state(3).replace(phase=jnp.full(3, int(expert.Phase.LIFT), jnp.int32))
        priv = types.SimpleNamespace(obj_pos=f(obj)[:, None], eef_pos=f(obj), goal_pos=f([[0.5, 0.5, 0.9]] * 3))
        trig, _, _ = gen._due(trig, es, priv, jnp.full(3, 7, jnp.int32), jnp.ones(3, bool))
        return np.asarray(trig.fired_at), np.asarray(trig.open_left)

    # Worlds: risen 6 cm in place; slid 6 cm at rest height; risen 2 cm and slid 3 cm.
    obj = [[0.0, 0.0, 0.96], [0.06, 0.0, 0.9], [0.0, 0.03, 0.92]]
    fired, open_left = due(None, obj)
    assert fired.tolist() == [7, -1, -1] and open_left.tolist() == [8, 0, 0]
    assert due(object(), obj)[0].tolist() == [-1, 7, -1]


# ---- bad input -----------------------------------------------------------------------------------


@pytest.mark.needs_assets
@pytest.mark.parametrize(
    "change, message",
    [
        (["--suite", "libero_90"], "the port builds libero_object, libero_spatial, libero_goal"),
        (["--tasks", "10"], "libero_object has tasks 0..9; got 10"),
        (["--init-states", "5:3"], "expected A:B"),
        (["--init-states", "0:60"], "initial states 0..49"),
        (["--placements", "mixed", "--init-states", "1049:1051"], "initial states 0..1049"),  # 50 + 1000 placements
        (["--recovery-fraction", "1.5"], "not a fraction"),
        (["--counterfactual", "-0.2"], "--counterfactual -0.2 is not a fraction"),
        (["--dart", "-0.1"], "noise sigma >= 0"),
        (["--kinds", "target_shift,teleport"], "pass some of target_shift"),
        (["--worlds", "0"], "must be >= 1"),
    ],
)
def test_bad_input_exits_2_with_a_message(tmp_path, capsys, change, message):
    argv = list(ARGS) + change  # a flag given twice: argparse takes the last
    assert demos.main(argv + ["--out", str(tmp_path / "d")], progress=False) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert not (tmp_path / "d").exists()


@pytest.mark.needs_assets
def test_a_folder_of_other_settings_or_another_writer_is_refused_untouched(tmp_path, capsys):
    out = tmp_path / "d"
    cfg, *_ = demos.parse_args(ARGS + ["--out", str(out)])
    demos.open_folder(str(out), cfg)  # a new folder: its manifest records the settings
    before = (out / "manifest.json").read_bytes()
    assert demos.main(ARGS + ["--dart", "0.3", "--out", str(out)], progress=False) == 2
    assert "other settings (dart differ)" in capsys.readouterr().err
    assert demos.main(ARGS + ["--placements", "mixed", "--out", str(out)], progress=False) == 2
    assert "other settings (placements differ)" in capsys.readouterr().err
    assert (out / "manifest.json").read_bytes() == before
    mixed, *_ = demos.parse_args(
        ARGS + ["--placements", "mixed", "--init-states", "49:51", "--repeats", "2", "--out", str(out)]
    )
    assert mixed.placements == "mixed" and demos.plan(mixed) == [49, 50, 1099, 1100]  # rows of a 1050-row table
    other = tmp_path / "o"
    train_policy.write_demos(str(other), [], SUITE)  # a folder train.demos did not make
    assert demos.main(ARGS + ["--out", str(other)], progress=False) == 2
    assert "not made by train.demos" in capsys.readouterr().err
    (tmp_path / "f").write_text("x")
    assert demos.main(ARGS + ["--out", str(tmp_path / "f")], progress=False) == 2
    assert "is a file" in capsys.readouterr().err


# ---- one generation on LIBERO's scene ------------------------------------------------------------


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """The generation: episodes 0 and 1 start in worlds 0 and 1 and end together at the cap, then
    episode 2 refills world 0 while world 1 idles. The run is killed (Ctrl-C) as it writes its
    second shard, after the first (episodes 0, 1); that shard, episode 2 as the refilled world ran
    it, goes to a side folder instead. The rerun then streams episode 2 alone, from the batch's
    start. -> {out, argv, side, killed (exit status), shards (names the killed run wrote), after_kill
    (manifest and first shard's bytes and mtime then), summary (the rerun's JSON line)}."""
    root = tmp_path_factory.mktemp("demos")
    out, side = root / "object", root / "refilled"
    argv = ARGS + ["--out", str(out)]
    write, shards = demos.write_demos, []

    def killed_at_second(folder, shard_demos, suite, shard=None, info=None, compression="gzip"):
        shards.append(shard)
        if len(shards) == 1:
            return write(folder, shard_demos, suite, shard=shard, info=info, compression=compression)
        write(str(side), shard_demos, suite, shard=shard, info=info, compression=compression)
        raise KeyboardInterrupt

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(demos, "write_demos", killed_at_second)
        killed = demos.main(argv, progress=False)
    after_kill = {
        "files": sorted(os.listdir(out)),
        "manifest": json.loads((out / "manifest.json").read_text()),
        "first": (out / FIRST).read_bytes(),
        "mtime": os.path.getmtime(out / FIRST),
    }
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert demos.main(argv, progress=False) == 0
    summary = json.loads(stdout.getvalue().strip().splitlines()[-1])
    return {"out": out, "argv": argv, "side": side, "killed": killed, "shards": shards, "after_kill": after_kill,
            "summary": summary}  # fmt: skip


def _episodes(out, shard=None):
    """{episode: [demo groups' (attrs, datasets) in segment order]} of the folder's shards (or one)."""
    eps: dict[int, list] = {}
    names = [shard] if shard else json.loads((out / "manifest.json").read_text())["shards"]
    for shard_name in names:
        with h5py.File(out / shard_name) as f:
            for name in f["data"]:
                g = f["data"][name]
                keys = ("obs/state", "obs/agentview_rgb", "obs/eye_in_hand_rgb", "actions", "executed_actions",
                        "labels/stage", "labels/failure", "labels/t")  # fmt: skip
                rows = {k.removeprefix("obs/"): g[k][()] for k in keys}
                eps.setdefault(int(g.attrs["episode"]), []).append((dict(g.attrs), rows))
    return {e: sorted(v, key=lambda x: x[0]["segment"]) for e, v in eps.items()}


@pytest.mark.slow
@pytest.mark.needs_assets
def test_generated_demos_are_what_train_policy_reads(generated):
    out = generated["out"]
    d = train_policy.read_demos(str(out), SUITE)
    assert d.agent.shape[1:] == (112, 112, 3) and d.agent.std() > 5 and d.wrist.std() > 5  # rendered views
    assert len(d.state) == 3 * STEPS  # --keep-failed: the three 40-step episodes, every step once
    man = json.loads((out / "manifest.json").read_text())
    assert (
        man["generator"]["by"] == "train.demos"
        and man["generator"]["dart"] == 0.1
        and man["generator"]["image_size"] == 112
    )
    assert sorted(man["shards"]) == [FIRST, SECOND]  # one per --worlds (2) episodes ended, one for the rest
    with h5py.File(out / FIRST) as f:  # --compression lzf
        assert f[f"data/demo_0/obs/{train_policy.VIEWS[0]}"].compression == "lzf"
    first, second = man["shards"][FIRST], man["shards"][SECOND]
    assert first["episodes"] == [0, 1] and first["kinds"] == ["target_shift", "nominal"]
    assert second["episodes"] == [2] and second["kinds"] == ["target_shift"] and second["episode_steps"] == [STEPS]
    eps = _episodes(out)
    assert sorted(eps) == [0, 1, 2]
    for e, segs in eps.items():
        t = np.concatenate([rows["labels/t"] for _, rows in segs])
        np.testing.assert_array_equal(t, np.arange(STEPS))  # the demos tile the episode in order
        assert [a["t0"] for a, _ in segs] == [rows["labels/t"][0] for _, rows in segs]
        assert all(a["task_name"] == "pick_up_the_alphabet_soup_and_place_it_in_the_basket" for a, _ in segs)
        assert all(a["init_state"] == e and a["episode_steps"] == STEPS and not a["success"] for a, _ in segs)


@pytest.mark.slow
@pytest.mark.needs_assets
def test_labels_are_the_experts_clean_actions_and_the_env_executed_them_plus_the_noise(generated):
    import jax.numpy as jnp

    from envs_mjx import expert, libero_expert

    out, argv = generated["out"], generated["argv"]
    eps = _episodes(out)
    label = np.stack([np.concatenate([r["actions"] for _, r in eps[e]]) for e in (0, 1)], 1)  # (T, 2, 7)
    executed = np.stack([np.concatenate([r["executed_actions"] for _, r in eps[e]]) for e in (0, 1)], 1)
    keys = demos.episode_keys(0, 0, [0, 1])  # --seed 0, task 0
    for t in range(STEPS):
        noise = np.asarray(demos.dart_noise(keys, np.full(2, t), 0.1))
        np.testing.assert_allclose(executed[t], np.clip(label[t] + noise, -1, 1), atol=1e-6)
    assert np.abs(executed[:, :, :6] - label[:, :, :6]).mean() > 0.05 and (executed[..., 6] == label[..., 6]).all()
    # The expert, run beside a replay of what was executed, asks for the stored labels: world 1
    # throughout, world 0 up to its target shift (the replay does not shift it). The replay is
    # another program, whose float32 rounding lets it drift from the recording (0.1 mm by step
    # 13): labels are compared where the replayed state is still the recorded one.
    cfg, *_ = demos.parse_args(argv)
    gen = demos.generator(cfg, 0)
    assert eps[0][0][0]["outcome"] == "applied"
    events = np.concatenate([r["labels/failure"] for _, r in eps[0]])
    fired = events.tolist().index(Failure.TARGET_MOVED)  # the step the shift came after
    recorded = np.stack([np.concatenate([r["state"] for _, r in eps[e]]) for e in (0, 1)], 1)  # (T, 2, 8)
    state, es = gen.env.reset(np.array([0, 1])), expert.init_state(2)
    compared = np.zeros(2, int)
    for t in range(STEPS):
        a, es = gen.act(state.data, libero_expert.mjx_contacts(state.data), es)
        a, s = np.asarray(a), np.asarray(gen.env.observe(state)["state"])
        for w in (0, 1):
            if (w == 1 or t <= fired) and np.abs(s[w] - recorded[t, w]).max() < 1e-4:  # 0.1 mm, 1e-4 rad
                np.testing.assert_allclose(a[w], label[t, w], atol=2e-3, err_msg=f"world {w}, step {t}")
                compared[w] += 1
        state = gen.env.step(state, jnp.asarray(executed[t]))
    assert (compared >= 10).all(), compared


@pytest.mark.slow
@pytest.mark.needs_assets
def test_recovery_segments_carry_the_directive_of_the_teachers_recovery_stage(generated):
    eps = _episodes(generated["out"])
    prompt = {(e, a["segment"]): a["prompt"] for e, segs in eps.items() for a, _ in segs}
    assert all(prompt[(1, a["segment"])] == INSTRUCTION for a, _ in eps[1] if not a["failure"])
    recovering = [(e, k) for e, segs in eps.items() for k, (a, _) in enumerate(segs) if a["failure"]]
    assert (0, 1) in recovering and (2, 1) in recovering  # the shifted episodes: nominal, then the re-approach
    for e, k in recovering:
        attrs, rows = eps[e][k]
        before = eps[e][k - 1][1]
        event = Failure(int(before["labels/failure"][-1]))  # the teacher's event after the step before
        stage = RECOVERY_STAGE[event]
        assert attrs["failure"] == event.name.lower() and attrs["recovery_stage"] == stage.name.lower()
        assert not attrs["commanded"]  # --counterfactual 0: every event its own directive
        record = prompts.RecoveryRecord(stage, "alphabet soup", "basket")
        assert prompt[(e, k)] == prompts.recovery_prompt(INSTRUCTION, record)
        # It lasts the loop's recovery budget whatever the stage (the horizon, 100 steps, outlasts these
        # 40-step episodes): to the episode's end or the next event.
        assert k + 1 == len(eps[e]) or eps[e][k + 1][0]["failure"]
    for e in (0, 2):
        assert eps[e][1][0]["failure"] == "target_moved" and eps[e][1][0]["recovery_stage"] == "approach"


@pytest.mark.slow
@pytest.mark.needs_assets
def test_after_a_target_shift_the_expert_rises_to_look_again_then_re_approaches(generated):
    eps = _episodes(generated["out"])
    for e in (0, 2):
        (_, before), (attrs, rows) = eps[e][0], eps[e][1]
        assert attrs["failure"] == "target_moved"  # the re-approach directive from here on
        start = before["state"][0, 2]  # the hand's height at the episode's start
        z, act = rows["state"][:, 2], rows["actions"]
        up = np.flatnonzero(z >= start - demos.LOOK_TOL)
        n = up[0] if len(up) else len(z)  # the first step back at the start height
        assert 3 <= n < len(z), z  # a rise of a few steps from the event, then over
        assert (act[:n, 2] > 0).all() and (act[:n, [0, 1, 3, 4, 5]] == 0).all() and (act[:n, 6] == -1).all()
        assert z[n] > z[0] + 0.05  # it did rise
        assert (act[n:, [0, 1]] != 0).any()  # then the re-approach moves across


@pytest.mark.slow
@pytest.mark.needs_assets
def test_told_to_place_after_a_target_shift_the_expert_carries_to_the_goal_as_if_it_held_the_target(tmp_path):
    """--counterfactual 1: the target shift's event gets the place's directive (the other side's),
    and the expert's labels from the event on are a carry to the basket with the gripper closed,
    not the re-approach its own directive asks for. One world, LIBERO's state 0, 45 steps."""
    steps = 45
    argv = ["--suite", SUITE, "--tasks", "0", "--init-states", "0:1", "--worlds", "1", "--max-steps", str(steps),
            "--kinds", "target_shift", "--recovery-fraction", "1", "--counterfactual", "1", "--keep-failed",
            "--compression", "lzf", "--out", str(tmp_path / "cf")]  # fmt: skip
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert demos.main(argv, progress=False) == 0
    assert json.loads(stdout.getvalue().strip().splitlines()[-1])["commanded_segments"] == 1
    segs = _episodes(tmp_path / "cf")[0]
    assert [(a["failure"], a["recovery_stage"], a["commanded"]) for a, _ in segs] == [
        ("", "", False),
        ("target_moved", "place", True),
    ]
    record = prompts.RecoveryRecord(Stage.PLACE, "alphabet soup", "basket")
    assert segs[1][0]["prompt"] == prompts.recovery_prompt(INSTRUCTION, record)
    cfg, *_ = demos.parse_args(argv)
    gen = demos.generator(cfg, 0)  # the run's, cached
    basket = np.asarray(gen.env.privileged(gen.env.reset(np.array([0]))).goal_pos)[0, :2]
    rows = segs[1][1]
    hand = rows["state"][:, :2]  # robot0_eef_pos: the grip site, world frame
    near = np.linalg.norm(hand - basket, axis=-1)
    assert (rows["actions"][:, 6] == 1.0).all()  # closed from the event on: a carry (the re-approach opens)
    assert near[0] - near[-1] > 0.15 and near[-1] < 0.25, near  # ~30 steps of it toward the basket


@pytest.mark.slow
@pytest.mark.needs_assets
def test_a_run_killed_between_shards_resumes_with_the_missing_episodes_only(generated):
    out, kill = generated["out"], generated["after_kill"]
    # Killed as it wrote its second shard: the first on disk and in the manifest, nothing half-written.
    assert generated["killed"] == cli.EXIT_INTERRUPTED and generated["shards"] == [FIRST, SECOND]
    assert kill["files"] == ["manifest.json", FIRST] and list(kill["manifest"]["shards"]) == [FIRST]
    assert kill["manifest"]["shards"][FIRST]["episodes"] == [0, 1]
    # The rerun streamed episode 2 alone, into a shard of the next name; the first is untouched.
    summary = generated["summary"]
    assert summary["written"] == 1 and summary["skipped"] == 2 and summary["episodes"] == 3 and summary["shards"] == 2
    assert (out / FIRST).read_bytes() == kill["first"] and os.path.getmtime(out / FIRST) == kill["mtime"]
    shards = json.loads((out / "manifest.json").read_text())["shards"]
    assert shards[FIRST] == kill["manifest"]["shards"][FIRST] and shards[SECOND]["episodes"] == [2]
    assert sorted(os.listdir(out)) == ["manifest.json", FIRST, SECOND]


@pytest.mark.slow
@pytest.mark.needs_assets
def test_an_episode_refilled_into_a_world_equals_it_run_from_the_batch_start(generated):
    # Episode 2 as the killed run streamed it (world 0 refilled at step 40, world 1 idle beside it)
    # and as the rerun ran it (world 0 from the batch's start): its own noise, step count and
    # perturbation timing (the shift fires again: world 0's last episode had fired its own).
    refilled = _episodes(generated["side"], SECOND)[2]
    fresh = _episodes(generated["out"], SECOND)[2]
    assert [a for a, _ in refilled] == [a for a, _ in fresh]  # prompts, segments, kind, outcome, steps
    assert fresh[0][0]["kind"] == "target_shift" and fresh[0][0]["outcome"] == "applied" and len(fresh) >= 2
    for (_, a), (_, b) in zip(refilled, fresh):
        for k in ("labels/stage", "labels/failure", "labels/t"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        # MJX-Warp's float32 rounding depends on the batch (world 1 idles beside one, runs beside the other).
        for k in ("state", "actions", "executed_actions"):
            np.testing.assert_allclose(a[k], b[k], atol=1e-4, err_msg=k)
        for k in ("agentview_rgb", "eye_in_hand_rgb"):
            assert np.abs(a[k].astype(int) - b[k]).mean() < 0.5, k


@pytest.mark.slow
@pytest.mark.needs_assets
def test_a_rerun_adds_nothing(generated, capsys):
    out, argv = generated["out"], generated["argv"]
    manifest, mtimes = (out / "manifest.json").read_bytes(), [os.path.getmtime(out / s) for s in (FIRST, SECOND)]
    capsys.readouterr()
    assert demos.main(argv, progress=False) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["written"] == 0 and summary["skipped"] == 3 and summary["episodes"] == 3
    assert summary["steps"] == 3 * STEPS and summary["recovery_segments"].get("approach", 0) >= 2
    assert summary["bytes_per_step"] > 0
    assert (out / "manifest.json").read_bytes() == manifest
    assert [os.path.getmtime(out / s) for s in (FIRST, SECOND)] == mtimes
    assert sorted(os.listdir(out)) == ["manifest.json", FIRST, SECOND]


@pytest.mark.slow
@pytest.mark.needs_assets
def test_train_policy_trains_on_them(generated, tmp_path, capsys):
    out = generated["out"]
    run = ["--suite", SUITE, "--data", str(out), "--out", str(tmp_path / "run"), "--model-config", json.dumps(TINY),
           "--steps", "2", "--batch", "4", "--eval-every", "2", "--save-every", "2", "--val-fraction", "0.25"]  # fmt: skip
    capsys.readouterr()
    assert train_policy.main(run, progress=False) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["complete"] and result["steps"] == 2 and np.isfinite(result["final"]["val_loss"])
    assert (tmp_path / "run" / "checkpoint").is_dir()


def test_shards_group_by_count_and_flush_by_time():
    ticks = iter(range(0, 1000, 10))  # a clock that advances 10 s per read
    assert [g for g, _ in demos.groups(range(7), 3)] == [[0, 1, 2], [3, 4, 5], [6]]
    got = list(demos.groups(range(7), 100, flush_s=15, clock=lambda: next(ticks)))
    assert [g for g, _ in got] == [[0, 1], [2, 3], [4, 5], [6]]  # each group once 15 s have passed since the last
    assert all(s >= 0 for _, s in got)
    assert list(demos.groups([], 3)) == []
