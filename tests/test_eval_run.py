"""eval.run on CPU: a small grid killed after its first batch and resumed gives the records of an
uninterrupted run; the same grid over a loopback websocket gives the same records; a no_assist
world in a mixed batch equals the same episode in a no_assist-only batch; bad inputs exit 2 before
any env is built; the per-world monitor masks and forwards; eval.video's replay of a stored episode
reproduces it; every episode records its observable onsets, also through refilled worlds."""

import dataclasses
import json
import os
import socket
import types

import numpy as np
import pytest

from corrector import monitors
from eval import run, stats, store

# 1 task x 2 configs x 2 conditions x 2 seeds = 8 episodes in 2 batches of 4 worlds. 20 steps are
# enough for the target shift (steps 5..20) and a Rule + Prompt trigger; recovery is cut to 10.
GRID = [
    "--suites",
    "libero_object",
    "--tasks",
    "0",
    "--configs",
    "no_assist,rule_prompt",
    "--conditions",
    "clean,combined",
    "--episodes-per-condition",
    "2",
    "--max-steps",
    "20",
    "--recovery-budget",
    "10",
    "--max-worlds",
    "4",
]


class Killed(Exception):
    pass


def what_happened(folder) -> list[dict]:
    """The stored records without how they ran (wall time, batch size, device, time of day)."""
    with store.Store.open(str(folder)) as s:
        return [{k: v for k, v in r.items() if k not in store.RUN_COLUMNS} for r in s.records()]


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    assert run.main(GRID + ["--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def uninterrupted(full_run):
    return what_happened(full_run)


def test_the_grid_is_stored_once_per_key(uninterrupted):
    keys = {(r["config"], r["condition"], r["seed"]) for r in uninterrupted}
    assert len(uninterrupted) == 8 and len(keys) == 8
    by = {(r["config"], r["condition"], r["seed"]): r for r in uninterrupted}
    for seed in (0, 1):  # configurations of a seed share the perturbation schedule
        assert (
            by[("no_assist", "combined", seed)]["perturbation"] == by[("rule_prompt", "combined", seed)]["perturbation"]
        )
        assert by[("no_assist", "combined", seed)]["perturbation"]["target_shift"]["outcome"] == "applied"
    assert all(r["n_triggers"] == 0 for r in uninterrupted if r["config"] == "no_assist")
    assert any(r["n_triggers"] > 0 and r["recovery_actions"] > 0 for r in uninterrupted if r["config"] == "rule_prompt")
    assert all(r["n_triggers"] == len(r["triggers"]) for r in uninterrupted)
    assert by[("rule_prompt", "clean", 1)]["episode"] == run.episode_id(0, "rule_prompt", "clean", 1)
    # Onsets, recorded in every configuration: env steps of the episode, increasing; none in clean
    # episodes; the target shift shows at the step it was applied; a seed's two configurations see
    # the same onsets until the first trigger parts their courses.
    for r in uninterrupted:
        assert r["onsets"] == sorted(set(r["onsets"])) and all(1 <= s <= r["steps"] for s in r["onsets"])
    for seed in (0, 1):
        assert by[("no_assist", "clean", seed)]["onsets"] == by[("rule_prompt", "clean", seed)]["onsets"] == []
        na, rp = by[("no_assist", "combined", seed)], by[("rule_prompt", "combined", seed)]
        assert na["onsets"][0] == na["perturbation"]["target_shift"]["step"]
        first = rp["triggers"][0]["step"] if rp["triggers"] else rp["steps"] + 1
        assert [s for s in rp["onsets"] if s < first] == [s for s in na["onsets"] if s < first]
    fired = [r for r in uninterrupted if r["triggers"]]
    assert fired and all(r["triggers"][0]["step"] >= r["onsets"][0] for r in fired)  # the rule fires after an onset
    (row,) = [
        g
        for g in stats.gate_diagnostics(uninterrupted)
        if g["scope"] == "libero_object" and g["condition"] == "combined"
    ]
    assert row["precision_rule"] == "onset" and row["triggers_before_onset"] == 0.0


def test_a_killed_run_resumes_to_the_same_records(tmp_path, uninterrupted, capsys):
    out = str(tmp_path / "killed")

    def kill(committed):
        raise Killed(committed)

    with pytest.raises(Killed):
        run.main(GRID + ["--out", out], after_batch=kill)
    assert len(what_happened(out)) == 4  # the first batch, committed whole
    capsys.readouterr()
    assert run.main(GRID + ["--out", out]) == 0
    assert last_json(capsys)["episodes_run"] == 4
    assert what_happened(out) == uninterrupted
    assert run.main(GRID + ["--out", out]) == 0  # nothing left to do
    summary = last_json(capsys)
    assert summary["episodes_run"] == 0 and summary["episodes"] == 8


def test_raising_episodes_per_condition_adds_seeds_to_a_folder(tmp_path, uninterrupted, capsys):
    """A folder of 1 episode per condition, rerun with 2, runs only seed 1 and then holds the grid."""
    out = str(tmp_path / "grow")
    small = list(GRID)
    small[small.index("--episodes-per-condition") + 1] = "1"
    assert run.main(small + ["--out", out]) == 0
    assert {r["seed"] for r in what_happened(out)} == {0}
    capsys.readouterr()
    assert run.main(GRID + ["--out", out]) == 0
    assert last_json(capsys)["episodes_run"] == 4
    grown = what_happened(out)
    key = lambda r: (r["config"], r["condition"], r["seed"])  # noqa: E731
    assert sorted(map(key, grown)) == sorted(map(key, uninterrupted))
    assert grown == uninterrupted
    with store.Store.open(out) as s:
        assert s.protocol()["episodes_per_condition"] == 2
    assert run.main(small + ["--out", out]) == 0  # a smaller count reads what is there
    assert last_json(capsys)["episodes_run"] == 0
    with store.Store.open(out) as s:
        assert s.protocol()["episodes_per_condition"] == 2


@pytest.mark.slow
def test_refilling_worlds_gives_the_records_of_separate_batches(tmp_path, uninterrupted, capsys):
    """The grid's 8 episodes streamed through 3 worlds (each finished world takes the next episode)
    give the records of two separate batches of 4."""
    out = str(tmp_path / "refill")
    grid = GRID[:-1] + ["3", "--refill"]
    assert run.main(grid + ["--out", out]) == 0
    assert "8 episodes in 3 worlds" in capsys.readouterr().err
    assert what_happened(out) == uninterrupted


@pytest.mark.slow
def test_a_refilled_stream_commits_as_it_goes_and_resumes(tmp_path, uninterrupted, capsys, monkeypatch):
    """Killed at its first commit (the first episodes to end), a refilled stream keeps those
    episodes; the rerun runs only the rest and the folder then holds the uninterrupted records."""
    monkeypatch.setattr(run, "COMMIT_EVERY_S", 0.0)
    out = str(tmp_path / "refill_killed")
    grid = GRID[:-1] + ["3", "--refill", "--out", out]

    def kill(committed):
        raise Killed(committed)

    with pytest.raises(Killed):
        run.main(grid, after_batch=kill)
    kept = len(what_happened(out))
    assert 0 < kept < 8
    capsys.readouterr()
    assert run.main(grid) == 0
    assert last_json(capsys)["episodes_run"] == 8 - kept
    assert what_happened(out) == uninterrupted


def test_a_no_assist_world_in_a_mixed_batch_equals_it_alone(full_run, uninterrupted):
    """The same episodes without any monitor, at other world positions, with a padding world."""
    from corrector.policy.scripted import ScriptedPolicy

    with store.Store.open(str(full_run)) as s:
        proto = s.protocol()
    env = run.get_env("libero_object", 0, 4)
    keys = [("no_assist", "combined", 1), ("no_assist", "clean", 0), ("no_assist", "combined", 0)]
    alone = run.run_batch(
        env, ScriptedPolicy(), 0, keys, run.loop_config(proto, "libero_object"), run.perturb_config(proto)
    )
    mixed = {(r["config"], r["condition"], r["seed"]): r for r in uninterrupted}
    for k, r in zip(keys, alone):
        m = mixed[k]
        fields = ("success", "steps", "perturbation", "triggers", "recovery_actions", "episode", "onsets")
        assert {f: r[f] for f in fields} == {f: m[f] for f in fields}


def test_the_grid_over_a_loopback_websocket_gives_the_same_records(tmp_path, uninterrupted):
    from corrector.policy.scripted import ScriptedPolicy
    from corrector.policy.server import serve

    out = str(tmp_path / "ws")
    with serve(ScriptedPolicy(), "127.0.0.1", 0) as server:
        assert run.main(GRID + ["--out", out, "--policy", f"ws://127.0.0.1:{server.port}"]) == 0
    assert what_happened(out) == uninterrupted


@pytest.mark.slow
def test_learned_prompt_triggers_only_in_its_own_worlds(tmp_path, capsys):
    """A checkpoint whose risk is always high fires at the 4th monitor call (step 8) of its worlds;
    the no_assist worlds of the same batch never see a trigger."""
    pytest.importorskip("corrector.learned")
    import jax
    import jax.numpy as jnp

    from corrector import checkpoint, verifiers
    from corrector.stages import Stage

    m = verifiers.make("gru")
    m.heads.risk.bias[...] = jnp.full(1, 10.0)
    m.heads.stage.bias[...] = 20.0 * jax.nn.one_hot(int(Stage.ALIGN), 5)
    ckpt = checkpoint.save(str(tmp_path / "ck"), m, "gru", {"sample_every": 2, "gate": {"interval": 2}})
    out = str(tmp_path / "learned")
    args = [
        "--configs",
        "no_assist,learned_prompt",
        "--conditions",
        "clean",
        "--episodes-per-condition",
        "2",
        "--max-steps",
        "12",
        "--recovery-budget",
        "5",
        "--max-worlds",
        "4",
        "--verifier",
        ckpt,
        "--out",
        out,
    ]
    assert run.main(args) == 0
    recs = what_happened(out)
    assert [(r["config"], r["triggers"]) for r in recs] == [("learned_prompt", [{"stage": "ALIGN", "step": 8}])] * 2 + [
        ("no_assist", [])
    ] * 2
    with store.Store.open(out) as s:
        assert s.protocol()["verifier"]["sha256"] == run.checkpoint_hash(ckpt)
    # Streamed through 2 refilled worlds: each episode's gate and GRU restart with it.
    refilled = str(tmp_path / "learned_refill")
    assert run.main(args[:-5] + ["2", "--refill", "--verifier", ckpt, "--out", refilled]) == 0
    assert what_happened(refilled) == recs

    # The checkpoint moved (another machine): the folder resumes, pinned by the bytes, not the path.
    import shutil

    moved = shutil.copytree(ckpt, str(tmp_path / "elsewhere"))
    assert run.main(args[:-3] + [moved, "--out", out]) == 0
    assert what_happened(out) == recs
    with store.Store.open(out) as s:
        assert s.protocol()["verifier_path"] == os.path.abspath(moved)
    m.heads.risk.bias[...] = jnp.full(1, -10.0)  # other weights: refused
    other = checkpoint.save(str(tmp_path / "other"), m, "gru", {"sample_every": 2, "gate": {"interval": 2}})
    assert run.main(args[:-3] + [other, "--out", out]) == 2
    assert "verifier" in capsys.readouterr().err


def test_report_video_replays_a_stored_episode(full_run, uninterrupted, tmp_path):
    """eval.video re-simulates a Rule + Prompt episode of the run into a GIF with its alarm strip."""
    from PIL import Image

    from corrector.policy.scripted import ScriptedPolicy
    from eval import video

    fired = [r for r in uninterrupted if r["config"] == "rule_prompt" and r["triggers"]]
    assert fired, "the combined perturbations should make the teacher fire in some Rule + Prompt episode"
    stored = fired[0]
    env = run.get_env("libero_object", 0, 4)  # the run's env; padding fills the other worlds
    v = video.replay(
        str(full_run),
        f"libero_object:0:rule_prompt:{stored['condition']}:{stored['seed']}",
        str(tmp_path),
        ScriptedPolicy(),
        env,
    )
    assert v["matches_store"]
    assert v["tau"] == run.task_monitor(env, "rule_prompt", None).gate_cfg.tau  # the rule gate's threshold
    md = video.videos_markdown([v])
    assert f"![{os.path.basename(v['path'])}]" in md and "the replay matches the stored record" in md
    steps = f"step {stored['steps']}" if stored["success"] else f"after {stored['steps']} steps"
    assert md.count(steps) == 2 and md.count(f"step {stored['triggers'][0]['step']}, ") == 2  # stored and replay
    gif = Image.open(v["path"])
    assert gif.n_frames == stored["steps"] // video.FRAME_EVERY
    assert gif.size == (
        2 * 112 * video.VIDEO_SCALE,
        112 * video.VIDEO_SCALE + video.CAPTION_HEIGHT + video.STRIP_HEIGHT,
    )
    with pytest.raises(ValueError, match="suite:task:config:condition:seed"):
        video.parse_video("libero_object:0:rule_prompt")


def test_report_videos_section_says_when_a_replay_differs():
    from eval import video

    stored = {"success": True, "steps": 81, "triggers": [{"step": 40, "stage": "GRASP"}], "device": "cuda:0"}
    replay = {"success": False, "steps": 280, "triggers": []}
    md = video.videos_markdown(
        [
            {
                "path": "out/video_x.gif",
                "matches_store": False,
                "stored": stored,
                "record": replay,
                "replay_device": "cpu",
            }
        ]
    )
    assert "- stored: success at step 81, 1 trigger (step 40, GRASP), on cuda:0" in md
    assert "- replay: failure after 280 steps, 0 triggers, on cpu; the replay differs from the stored record" in md


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--suites", "libero_nope"], "unknown suite 'libero_nope'"),
        (["--conditions", "clean,earthquake"], "unknown perturbation condition 'earthquake'"),
        (["--configs", "no_assist,magic"], "unknown configuration(s) 'magic'"),
        (["--configs", "learned_prompt"], "pass --verifier PATH"),
        (["--configs", "learned_prompt", "--verifier", "/nonexistent/ckpt"], "/nonexistent/ckpt does not exist"),
        (["--tasks", "0,1", "--episodes-per-condition", "3"], "pass a multiple of 2"),
        (["--tasks", "12"], "libero_object has tasks 0..9"),
        (["--shard", "2/2"], "0 <= I < N"),
        (["--shard", "half"], "--shard must be I/N"),
        (["--tasks", "0", "--shard", "1/2"], "gets no task"),
        (["--policy", "scripted:notice_prob=2"], "notice_prob must be in [0, 1]"),
    ],
)
def test_bad_input_exits_2_before_building_anything(no_envs, tmp_path, monkeypatch, capsys, extra, message):
    out = tmp_path / "never"
    assert run.main(["--out", str(out)] + extra) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err
    assert not out.exists()


def test_an_unreachable_policy_server_exits_2(no_envs, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(run, "PROBE_TIMEOUT_S", 0.3)
    with socket.socket() as s:  # a loopback port that was free a moment ago and is closed now
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    assert run.main(["--out", str(tmp_path / "never"), "--policy", f"ws://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert f"could not connect to ws://127.0.0.1:{port}" in err and "is the server running?" in err


def test_a_folder_of_another_protocol_exits_2_naming_the_settings(no_envs, tmp_path, monkeypatch, capsys):
    out = str(tmp_path / "other")
    from corrector import loop
    from envs_mjx import perturb

    with store.Store.open(
        out, run.protocol(loop.LoopConfig(max_steps=30), perturb.PerturbConfig(), "scripted", 2, None, "0")
    ):
        pass
    assert run.main(["--out", out, "--max-steps", "20", "--episodes-per-condition", "2"]) == 2
    err = capsys.readouterr().err
    assert "another protocol" in err and "loop.max_steps: stored 30, requested 20" in err and "new --out" in err
    assert "tasks" not in err.replace("--tasks", "")  # only what differs is named


def test_another_server_behind_the_same_address_is_refused(no_envs, tmp_path, monkeypatch, capsys):
    """The folder records the policy's identity (the server's metadata): a different server on the
    same ws:// address cannot mix its episodes into it."""
    from corrector import loop
    from corrector.policy.noop import NoopPolicy
    from corrector.policy.scripted import ScriptedPolicy
    from corrector.policy.server import serve
    from envs_mjx import perturb

    out = str(tmp_path / "ws")
    with serve(ScriptedPolicy(), "127.0.0.1", 0) as server:
        uri = f"ws://127.0.0.1:{server.port}"
        proto = run.protocol(
            dataclasses.replace(loop.LoopConfig(max_steps=None), max_steps=20, recovery_budget=10),
            perturb.PerturbConfig(),
            uri,
            2,
            None,
            "0",
            run.identity(NoopPolicy()),
        )
        with store.Store.open(out, proto):
            pass
        assert run.main(GRID + ["--out", out, "--policy", uri]) == 2
    err = capsys.readouterr().err
    assert "another protocol" in err and 'policy_identity.policy: stored "noop", requested "scripted"' in err


def test_a_second_writer_of_a_folder_is_refused_at_start(no_envs, tmp_path, monkeypatch, capsys):
    out = str(tmp_path / "busy")
    with store.Store.open(out, {}) as s, s.writer():
        assert run.main(GRID + ["--out", out]) == 2
    assert "another process is writing" in capsys.readouterr().err


def test_per_world_monitor_masks_triggers_and_forwards_on_step():
    from corrector.hooks import Monitor

    seen = []

    class Rule(Monitor):
        def reset(self, env, state):
            seen.append(("reset", state))

        def on_step(self, env, state, success, executed=None):
            seen.append(("rule", success, executed))

        def __call__(self, env, state, t):
            return np.ones(env.nworld, bool), np.full(env.nworld, 2), [f"rule{i}" for i in range(env.nworld)]

    class Learned(Monitor):
        period = 4  # a class attribute overrides Monitor's property

        def on_step(self, env, state, success, executed=None):
            seen.append(("learned", success, executed))

        def __call__(self, env, state, t):
            return np.ones(env.nworld, bool), np.full(env.nworld, 3), None

    env = types.SimpleNamespace(nworld=4)
    mon = monitors.PerWorld(
        {"no_assist": None, "rule_prompt": Rule(), "learned_prompt": Learned()},
        ["no_assist", "rule_prompt", "learned_prompt", "rule_prompt"],
    )
    mon.reset(env, "s0")
    mon.on_step(env, "s1", "ok", "act")
    trig, route, ctx = mon(env, "s1", 2)
    assert seen == [("reset", "s0"), ("rule", "ok", "act"), ("learned", "ok", "act")]
    assert trig.tolist() == [False, True, True, True]
    assert route[1:].tolist() == [2, 3, 2]
    assert ctx == [None, "rule1", None, "rule3"]
    assert mon.period == 4
    with pytest.raises(TypeError, match="do not subclass corrector.hooks.Monitor"):
        monitors.PerWorld({"rule_prompt": lambda env, state, t: None}, ["rule_prompt"])


DEVICES_SCRIPT = """
import json, sys
from eval import run
from tests.test_eval_run import GRID, what_happened
args = [a for a in GRID if a not in ("--max-worlds", "4")]
one = run.main(args + ["--max-worlds", "2", "--devices", "1", "--out", sys.argv[1] + "/one"])
four = run.main(args + ["--max-worlds", "8", "--devices", "all", "--out", sys.argv[1] + "/four"])
print(json.dumps({"rc": [one, four], "one": what_happened(sys.argv[1] + "/one"),
                  "four": what_happened(sys.argv[1] + "/four")}))
"""


def test_shards_partition_the_grid_and_keep_its_seeds():
    whole = run.make_plan("libero_object,libero_spatial", None, "no_assist,rule_prompt", "clean,combined", 20)
    shards = [
        run.make_plan("libero_object,libero_spatial", None, "no_assist,rule_prompt", "clean,combined", 20, (i, 3))
        for i in range(3)
    ]
    for suite in whole.suites:
        got = [run._grid_keys(p, suite) for p in shards]
        assert set.union(*got) == run._grid_keys(whole, suite) and sum(map(len, got)) == len(
            run._grid_keys(whole, suite)
        )
        assert [p.run_tasks(suite) for p in shards] == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
        assert all(p.seeds_per_task(suite) == 2 for p in shards)
    assert sum(p.total() for p in shards) == whole.total() == 2 * 10 * 2 * 2 * 2


@pytest.mark.slow  # runs eval.run in a subprocess (four host devices), which the conftest guard cannot see
def test_devices_all_gives_the_records_of_one_device(tmp_path):
    """Four host-platform devices (XLA_FLAGS): one batch of 8 worlds split 2 per device gives the
    records of one device running the same pieces as batches of 2."""
    import subprocess
    import sys

    env = {
        **os.environ,
        "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
        "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    }
    p = subprocess.run(
        [sys.executable, "-c", DEVICES_SCRIPT, str(tmp_path)], env=env, capture_output=True, text=True, timeout=1200
    )
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["rc"] == [0, 0]
    assert len(out["four"]) == 8 and out["four"] == out["one"]
    with store.Store.open(str(tmp_path / "four")) as s:
        rows = s.conn.execute("SELECT DISTINCT batch_worlds, device FROM episodes").fetchall()
    assert rows == [(8, "4 x cpu")]


def test_devices_flag_is_checked(capsys):
    assert run.main(GRID + ["--devices", "99", "--out", "/tmp/never"]) == 2
    assert "local device" in capsys.readouterr().err
    assert run.main(GRID + ["--devices", "two", "--out", "/tmp/never"]) == 2
    assert "count or 'all'" in capsys.readouterr().err


def test_folders_of_one_protocol_merge_into_the_whole_grid(tmp_path, uninterrupted, capsys):
    """Two shares of the grid (one condition each, as two hosts would run them) pooled with
    `eval.store merge` give the uninterrupted run's records; merging again adds nothing; a
    folder of another protocol or a conflicting record is refused."""
    import shutil
    import sqlite3

    grid = [a for a in GRID]
    i = grid.index("--conditions")
    for cond in ("clean", "combined"):
        share = grid[: i + 1] + [cond] + grid[i + 2 :]
        assert run.main(share + ["--out", str(tmp_path / cond)]) == 0
    capsys.readouterr()
    merged = str(tmp_path / "all")
    assert store.main(["merge", merged, str(tmp_path / "clean"), str(tmp_path / "combined")]) == 0
    assert last_json(capsys)["added"] == 8
    assert what_happened(merged) == uninterrupted
    assert store.merge(merged, [str(tmp_path / "clean")]) == 0

    other = grid[: i + 1] + ["clean"] + grid[i + 2 :]
    other[other.index("--max-steps") + 1] = "12"
    assert run.main(other + ["--out", str(tmp_path / "short")]) == 0
    with pytest.raises(store.ProtocolMismatch, match="max_steps"):
        store.merge(merged, [str(tmp_path / "short")])

    bad = shutil.copytree(tmp_path / "clean", tmp_path / "bad")
    with sqlite3.connect(str(bad / store.FILENAME)) as c:
        c.execute("UPDATE episodes SET success = 1 - success WHERE seed = 0 AND config = 'no_assist'")
    assert store.main(["merge", merged, str(bad)]) == 2
    assert "different records" in capsys.readouterr().err


def test_the_refill_stream_order_names_every_condition():
    from envs_mjx import perturb

    assert sorted(run.STREAM_ORDER) == sorted(perturb.CONDITIONS)


@pytest.mark.slow
def test_a_policy_outage_stores_no_failures_and_a_rerun_completes_the_grid(
    tmp_path, uninterrupted, monkeypatch, capsys
):
    """The server dies after the first batch: the second batch's episodes are not stored as failures,
    the run stops (exit 3) naming the error, and once a server is back a rerun gives the whole grid."""
    from corrector.policy import client
    from corrector.policy.scripted import ScriptedPolicy
    from corrector.policy.server import serve

    monkeypatch.setattr(client, "CONNECT_TIMEOUT_S", 1.0)  # the dead server's one wait, kept short
    out = str(tmp_path / "outage")
    server = serve(ScriptedPolicy(), "127.0.0.1", 0)
    port = server.port
    argv = GRID + ["--out", out, "--policy", f"ws://127.0.0.1:{port}", "--max-policy-errors", "0"]
    assert run.main(argv, after_batch=lambda n: server.close() if n == 1 else None) == 3
    captured = capsys.readouterr()
    result = json.loads(captured.out.strip().splitlines()[-1])
    assert result["stopped_early"] and result["policy_failures"] > 0
    assert "could not be run" in captured.err and "none of them was stored" in captured.err
    stored = what_happened(out)
    assert len(stored) == 4 and all(r["policy_error"] is None for r in stored)
    assert stored == [r for r in uninterrupted if r in stored]
    with serve(ScriptedPolicy(), "127.0.0.1", port):
        assert run.main(argv) == 0
    assert what_happened(out) == uninterrupted
