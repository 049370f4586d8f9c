"""train.dataset and train.verifier on a tiny synthetic collection in train.collect's HDF5 layout."""

import json
import os
import types

import jax.numpy as jnp
import numpy as np
import pytest

from corrector import loop
from train import collect, dataset
from train import verifier as tv

T = 40  # samples per episode (80 env steps)


def fake_collection(folder, episodes=30, seed=0, shard_size=10):
    """Episodes where the agent view turns red in the 10 env steps up to a teacher failure event (half
    of them have one) and the wrist view's brightness encodes the stage: a separable signal."""
    rng = np.random.default_rng(seed)
    os.makedirs(folder, exist_ok=True)
    manifest = {"args": {"suite": "fake", "sample_every": collect.SAMPLE_EVERY}, "shards": {}}
    for e0 in range(0, episodes, shard_size):
        eps = list(range(e0, min(e0 + shard_size, episodes)))
        bufs, records = [], []
        for e in eps:
            t = collect.SAMPLE_EVERY * np.arange(1, T + 1)
            failure = np.zeros(T, np.int8)
            if e % 2:
                failure[rng.integers(12, T - 2)] = 2
            tf = t[failure != 0]
            red = np.array([bool(len(tf)) and 0 <= tf[0] - x <= 10 for x in t])
            stage = np.minimum(np.arange(T) // 8, 5).astype(np.int8)
            agent = np.zeros((T, 112, 112, 3), np.uint8)
            agent[..., 0] = np.where(red, 200, 40)[:, None, None] + rng.integers(0, 20, T)[:, None, None]
            agent[..., 1] = 90
            wrist = np.zeros((T, 112, 112, 3), np.uint8)
            wrist[..., 2] = (30 + 40 * stage)[:, None, None]
            bufs.append(
                {
                    "agentview_rgb": list(agent),
                    "eye_in_hand_rgb": list(wrist),
                    "state": list(rng.normal(0, 0.1, (T, 8)).astype(np.float32)),
                    "actions": list(rng.uniform(-1, 1, (T, 7)).astype(np.float32)),
                    "stage": list(stage),
                    "failure": list(failure),
                    "t": list(t),
                }
            )
            records.append(
                loop.EpisodeRecord(
                    seed=e,
                    condition="clean",
                    success=not e % 2,
                    steps=2 * T,
                    perturbation={},
                    triggers=[],
                    recovery_actions=0,
                )
            )
        name = f"shard_0_{e0}.hdf5"
        collect.write_shard(
            os.path.join(folder, name),
            "fake",
            0,
            "put the soup in the basket",
            eps,
            records,
            types.SimpleNamespace(buf=bufs),
            ["no_assist"] * len(eps),
        )
        manifest["shards"][name] = {
            "task": 0,
            "episodes": eps,
            "success": [r.success for r in records],
            "samples": [T] * len(eps),
        }
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        json.dump(manifest, f)
    return folder


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return fake_collection(str(tmp_path_factory.mktemp("collection")))


def test_risk_labels_horizon_and_exclusion():
    t = 2 * np.arange(1, 21)  # env steps 2 .. 40
    failure = np.zeros(20, np.int8)
    failure[14] = 3  # an event recorded at env step 30
    lab = dataset.risk_labels(t, failure, horizon=10, exclusion=20)
    # distance 30 - t: <= 10 -> 1 (t 20..30), 12..20 -> excluded (t 10..18), > 20 -> 0; after: no event -> 0
    want = np.where(t < 10, 0, np.where(t < 20, -1, np.where(t <= 30, 1, 0)))
    np.testing.assert_array_equal(lab, want)
    np.testing.assert_array_equal(dataset.stage_targets(np.array([0, 4, 5, 6])), [0, 4, -1, -1])


def test_onset_labels_run_from_the_observable_onset_to_recovery():
    from corrector.stages import Stage
    from corrector.teacher import Failure

    A, L, G, M, P, S = (
        int(x) for x in (Stage.APPROACH, Stage.ALIGN, Stage.GRASP, Stage.MOVE, Stage.PLACE, Stage.SUCCESS)
    )
    stage = np.array([A, A, A, A, L, L, G, G, M, A, A, L, G, M, P, P, P, S])
    failure = np.zeros(len(stage), np.int8)
    failure[2] = Failure.TARGET_MOVED  # the shift shows at sample 2; nothing before it is positive
    failure[7] = Failure.TIMEOUT  # a timer, not an observable onset
    failure[9] = Failure.DROPPED  # back to APPROACH; positive until the re-reach aligns (sample 11)
    failure[15] = Failure.MISPLACED  # positive until SUCCESS
    want = [0, 0, 1, 1, 0, 0, 0, 0, 0, 1, 1, 0, 0, 0, 0, 1, 1, 0]
    np.testing.assert_array_equal(dataset.onset_labels(failure, stage), want)
    ep = dataset.Episode(
        "k",
        0,
        0,
        "combined",
        "no_assist",
        True,
        np.zeros((18, 123), np.float32),
        stage,
        failure,
        2 * np.arange(1, 19, dtype=np.int32),
        seed=3,
    )
    np.testing.assert_array_equal(ep.onsets(), [6, 20, 32])  # env steps of samples 2, 9, 15
    part = dataset.make_part([ep], dataset.WindowConfig(labels="onset"))
    np.testing.assert_array_equal(part.risk, want)
    np.testing.assert_array_equal(part.t, ep.t)
    np.testing.assert_array_equal(part.padded(part.risk, -1)[0], want)
    with pytest.raises(ValueError, match="unknown label rule 'early'"):
        dataset.WindowConfig(labels="early")


def _episodes(tasks, seeds):
    z = np.zeros(4, np.int8)
    return [
        dataset.Episode(
            f"e{i}",
            int(k),
            i,
            "clean",
            "no_assist",
            True,
            np.zeros((4, 123), np.float32),
            z,
            z,
            2 * np.arange(1, 5, dtype=np.int32),
            seed=int(s),
        )
        for i, (k, s) in enumerate(zip(tasks, seeds))
    ]


def test_split_by_seed_and_by_task():
    # ten tasks sharing seeds 0..5: a seed split keeps every seed's episodes in one part
    eps = _episodes(np.repeat(np.arange(10), 6), np.tile(np.arange(6), 10))
    parts = dataset.split_indices(eps, dataset.WindowConfig(split_by="seed"))
    seeds = [{eps[i].seed for i in p} for p in parts]
    assert (
        sum(len(p) for p in parts) == 60
        and all(seeds)
        and not (seeds[0] & seeds[1] or seeds[0] & seeds[2] or seeds[1] & seeds[2])
    )
    # by task: tasks 8 and 9 held out whole, the rest split by seed into train and validation
    eps = _episodes(np.repeat(np.arange(10), 6), np.arange(60))
    tr, va, te = dataset.split_indices(eps, dataset.WindowConfig(split_by="task", test_tasks=(8, 9)))
    assert {eps[i].task for i in te} == {8, 9} and not {eps[i].task for i in (*tr, *va)} & {8, 9}
    assert len(tr) + len(va) == 48 and 0.7 < len(tr) / 48 < 0.8
    drawn = dataset.split_indices(eps, dataset.WindowConfig(split_by="task"))[2]
    assert len({eps[i].task for i in drawn}) == dataset.HELD_OUT_TASKS
    with pytest.raises(dataset.DatasetError, match="held-out tasks \\[11\\]"):
        dataset.split_indices(eps, dataset.WindowConfig(split_by="task", test_tasks=(11,)))
    with pytest.raises(dataset.DatasetError, match="2 distinct seed"):
        dataset.split_indices(_episodes([0] * 6, [0, 1] * 3), dataset.WindowConfig(split_by="seed"))
    with pytest.raises(dataset.DatasetError, match="do not record their seed"):
        dataset.split_indices(_episodes([0] * 6, [-1] * 6), dataset.WindowConfig(split_by="seed"))


def test_temperature_fit_and_fold():
    rng = np.random.default_rng(0)
    z = rng.normal(0, 3, 20000)
    y = (rng.random(20000) < 1 / (1 + np.exp(-z / 2.5))).astype(float)  # true temperature 2.5
    assert abs(tv.fit_temperature(z, y) - 2.5) < 0.15
    assert tv.fit_temperature(z, np.ones_like(z)) == 1.0
    from corrector import verifiers
    from corrector.verifier import Inputs

    model = verifiers.make("gru", seed=0)
    x = Inputs.split(jnp.asarray(rng.normal(size=(2, 5, 123)), jnp.float32))
    before = np.asarray(model(x)[0])
    tv.fold_temperature(model, 4.0)
    np.testing.assert_allclose(np.asarray(model(x)[0]), before / 4.0, rtol=1e-5, atol=1e-6)


def test_sequence_objective_trains_as_deployed(data_dir, tmp_path):
    out = str(tmp_path / "seq")
    args = [
        "--data",
        data_dir,
        "--out",
        out,
        "--epochs",
        "4",
        "--latency-calls",
        "5",
        "--objective",
        "sequences",
        "--class-weight",
        "balanced",
        "--select",
        "loss",
        "--patience",
        "2",
        "--temperature",
        "--batch",
        "8",
    ]
    assert tv.main(args, progress=False) == 0
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert m["test_streaming"]["auroc"] > 0.95 and m["pos_weight"] > 1 and m["temperature"] != 1.0
    log = json.load(open(os.path.join(out, "train_log.json")))
    assert m["best_epoch"] == 1 + int(np.argmin([r["val_loss"] for r in log]))
    from corrector import checkpoint

    _, meta = checkpoint.load(out)
    assert meta["temperature"] == m["temperature"] and meta["objective"] == "sequences"


def test_k_run_scores_are_the_highest_tau_that_triggers():
    risk = np.array([[0.1, 0.8, 0.9, 0.7, 0.2, 0.95, 0.95, 0.1], [0.5] * 8])
    t = 2 * np.arange(1, 9)
    s = tv.k_run_scores(risk, t, np.array([8, 2]), k=3, interval=2)
    # episode 0: best run of 3 is (0.8, 0.9, 0.7) -> 0.7; episode 1 has 2 samples, shorter than k
    np.testing.assert_allclose(s, [0.7, -np.inf])
    from corrector.gate import GateConfig

    for tau in (0.69, 0.7, 0.71):  # the gate agrees: it fires at tau <= 0.7 only
        fired = tv.simulate_gate(GateConfig(tau=tau, k=3), risk[:1], np.zeros((1, 8, 5)), t, np.array([8]))
        assert bool(fired[0]) == (tau <= 0.7)


def test_conformal_alarm_bounds_false_alarms_on_validation(data_dir, tmp_path):
    out = str(tmp_path / "conf")
    args = [
        "--data",
        data_dir,
        "--out",
        out,
        "--epochs",
        "2",
        "--latency-calls",
        "5",
        "--alarm",
        "conformal",
        "--alpha",
        "0.2",
        "--bootstrap",
        "50",
    ]
    assert tv.main(args, progress=False) == 0
    m = json.load(open(os.path.join(out, "metrics.json")))
    g = m["gate"]
    assert g["alarm"] == "conformal" and (g["gate"]["k"], g["gate"]["cooldown"]) == (4, 10)
    assert g["gate"]["tau"] > g["conformal_threshold"] or g["gate"]["tau"] == 1.0
    e = m["test_episodes"]
    assert e["episodes"]["all"] == m["episodes"]["test"] and e["step_auroc"]["low"] <= e["step_auroc"]["estimate"]
    assert "## Episodes (test, alarm `conformal`, alpha 0.2" in open(os.path.join(out, "metrics.md")).read()
    assert tv.main([*args[:-2], "--bootstrap", "0"], progress=False) == 2


def test_windows_split_and_normalisation(data_dir):
    eps = dataset.read_collection(data_dir)
    assert len(eps) == 30 and eps[3].inputs.shape == (T, 123)
    np.testing.assert_allclose(eps[0].inputs[:, 48 + 1], 90 / 255, atol=1e-6)  # agent-view green mean
    s = dataset.make_splits(eps, dataset.WindowConfig(seed=1))
    keys = [{e.key for e in p.episodes} for p in (s.train, s.val, s.test)]
    assert [len(k) for k in keys] == [18, 6, 6] and not (keys[0] & keys[1] or keys[0] & keys[2] or keys[1] & keys[2])
    p = s.train
    # window of sample 2 of episode 1: edge-padded with sample 0, ending at sample 2
    o = p.offsets[1]
    np.testing.assert_array_equal(p.index[o + 2], o + np.array([0, 0, 0, 0, 0, 0, 1, 2]))
    np.testing.assert_array_equal(p.index[o + 20], o + np.arange(13, 21))
    np.testing.assert_allclose(s.mean, p.table.mean(0), rtol=1e-5, atol=1e-6)
    assert (s.std >= dataset.STD_FLOOR).all() and s.std[48 + 1] == dataset.STD_FLOOR  # constant green


def test_corrupt_and_inconsistent_shards_are_named(tmp_path):
    d = fake_collection(str(tmp_path / "c"), episodes=4, shard_size=2)
    bad = os.path.join(d, "shard_0_2.hdf5")
    with open(bad, "r+b") as f:  # truncated
        f.truncate(os.path.getsize(bad) // 3)
    with pytest.raises(dataset.DatasetError, match="shard_0_2.hdf5.*rerun train.collect"):
        dataset.read_collection(d)
    os.remove(bad)
    with pytest.raises(dataset.DatasetError, match="shard_0_2.hdf5 is listed in manifest.json but missing"):
        dataset.read_collection(d)
    man = json.load(open(os.path.join(d, "manifest.json")))
    del man["shards"]["shard_0_2.hdf5"]
    man["shards"]["shard_0_0.hdf5"]["episodes"] = [0, 1, 7]
    json.dump(man, open(os.path.join(d, "manifest.json"), "w"))
    with pytest.raises(dataset.DatasetError, match="shard_0_0.hdf5 holds episodes"):
        dataset.read_collection(d)
    man["shards"] = {}
    json.dump(man, open(os.path.join(d, "manifest.json"), "w"))
    with pytest.raises(dataset.DatasetError, match="no finished shards"):
        dataset.read_collection(d)


def test_command_line_errors(tmp_path, capsys):
    assert tv.main(["--data", str(tmp_path / "none"), "--out", str(tmp_path / "r")]) == 2
    assert "no collection folder" in capsys.readouterr().err
    assert tv.main(["--data", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    assert "manifest.json does not exist" in capsys.readouterr().err
    assert tv.main(["--data", str(tmp_path), "--out", str(tmp_path / "r"), "--model", "lstm"]) == 2
    assert "unknown verifier 'lstm'" in capsys.readouterr().err


def test_gate_simulation_matches_corrector_gate():
    from corrector.gate import GateConfig

    risk = np.array([[0.9, 0.9, 0.9, 0.9, 0.9, 0.9, 0.1, 0.9], [0.1] * 8])
    probs = np.full((2, 8, 5), 0.2)
    t = 2 * np.arange(1, 9)
    fired = tv.simulate_gate(GateConfig(tau=0.4, k=2, cooldown=2, interval=2), risk, probs, t, np.array([8, 8]))
    # streak 2 at t 4 -> trigger; t 6, 8 cool down while the streak counts again (2 at t 8) -> t 10
    assert fired == [[4, 10], []]
    # interval 4: samples at t 4, 8, 12, 16 only; the length cuts the first episode after t 8
    fired = tv.simulate_gate(GateConfig(tau=0.4, k=2, cooldown=0, interval=4), risk, probs, t, np.array([4, 8]))
    assert fired == [[8], []]
    s = tv.trigger_scores([[4, 60], []], [np.array([20]), np.array([30])], tolerance=20)
    assert s["trigger_precision"] == 0.5 and s["event_recall"] == 0.5 and s["triggers"] == 2 and s["events"] == 2


@pytest.fixture(scope="module")
def ablation_run(data_dir, tmp_path_factory):
    """One `--ablations` run (all five input configurations, 3 epochs), shared by the tests below."""
    out = str(tmp_path_factory.mktemp("runs") / "abl")
    rc = tv.main(
        ["--data", data_dir, "--out", out, "--epochs", "3", "--latency-calls", "20", "--ablations"], progress=False
    )
    assert rc == 0
    return out


def test_train_separable_signal_and_load(data_dir, ablation_run):
    out = os.path.join(ablation_run, "full")
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert m["test"]["auroc"] > 0.95 and m["test"]["auprc"] > 0.8, m["test"]
    assert m["test"]["stage_accuracy"] > 0.9
    assert m["test_streaming"]["auroc"] > 0.95
    assert set(m["gate"]["gate"]) == {"tau", "k", "cooldown", "interval"}
    assert m["latency"]["p50_ms"] > 0 and m["latency"]["calls"] == 20
    assert len(json.load(open(os.path.join(out, "train_log.json")))) == 3
    md = open(os.path.join(out, "metrics.md")).read()
    assert "| Windows (paper protocol) |" in md and "AUPRC" in md
    # The checkpoint rebuilds the model with identical outputs and carries threshold and gate.
    from corrector import checkpoint, metrics

    model, meta = checkpoint.load(out)  # the run folder resolves to its checkpoint/
    assert meta["threshold"] == m["threshold"] and meta["gate"] == m["gate"]["gate"]
    data = dataset.make_splits(dataset.read_collection(data_dir), dataset.WindowConfig())
    risk, _ = tv.predict_windows(model, data.test)
    lab = data.test.risk >= 0
    assert metrics.roc_auc(data.test.risk[lab], risk[lab]) == m["test"]["auroc"]


def test_ablations_write_the_papers_table(ablation_run):
    table = json.load(open(os.path.join(ablation_run, "ablation.json")))["rows"]
    assert list(table) == ["single_frame", "agent_view_only", "vision_only", "state_action_only", "full"]
    # the signal is in the agent view; state and action are noise
    assert table["agent_view_only"]["auroc"] > 0.95 and table["state_action_only"]["auroc"] < 0.8
    lines = open(os.path.join(ablation_run, "ablation.md")).read().splitlines()
    rows = [ln.split(" | ")[0].strip("| ") for ln in lines if ln.startswith("| ") and "---" not in ln][1:]
    assert rows == ["Single frame", "Agent view only", "Vision only", "State-action only", "Temporal + fusion"]
    for m in table:
        assert os.path.exists(os.path.join(ablation_run, m, "checkpoint", "verifier.json"))


def test_single_run_prints_its_summary(data_dir, tmp_path, capsys):
    out = str(tmp_path / "one")
    assert (
        tv.main(
            [
                "--data",
                data_dir,
                "--out",
                out,
                "--epochs",
                "1",
                "--latency-calls",
                "5",
                "--model",
                "tcn",
                "--mask",
                "vision_only",
            ],
            progress=False,
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    m = json.load(open(os.path.join(out, "metrics.json")))
    assert summary["test"] == m["test"] and summary["checkpoint"].endswith("checkpoint")
    assert m["model"] == "tcn" and m["mask"] == "vision_only"


def test_label_timing_figure(data_dir, tmp_path, capsys):
    from train import label_figure

    out = str(tmp_path / "labels.png")
    assert label_figure.main(["--data", data_dir, "--out", out, "--episodes", "4"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert os.path.getsize(out) > 10_000 and r["path"] == out
    eps = dataset.read_collection(data_dir)
    want = np.concatenate([dataset.onset_labels(e.failure, e.stage) for e in eps])
    assert r["positive_share"]["onset"] == pytest.approx((want == 1).mean())
    assert label_figure.main(["--data", data_dir, "--out", out, "--episodes", "0"]) == 2
