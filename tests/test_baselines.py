"""train.baselines on synthetic parts whose answer is known: a clock, a stage, an action pattern,
shifted image features; the harness's threshold and metrics; the command line."""

import json

import numpy as np
import pytest

from corrector import metrics
from corrector.stages import Stage
from corrector.verifier import INPUT_DIM, VISUAL_DIM
from train import baselines as tb
from train.dataset import Episode, WindowConfig, make_part, make_splits

T = 40  # samples per episode (80 env steps)
A0 = INPUT_DIM - 7  # column of the action's first component
# Tiny MLPs, few epochs: each fit is well under a second on CPU.
FAST = tb.BaselineConfig(hidden=(32,), epochs=25, batch=64, lr=3e-3)


def episode(i, inputs, failure_at=None, stage=None, success=None) -> Episode:
    """One episode of len(inputs) samples 2 env steps apart; a teacher failure event at sample
    `failure_at` (None: none, and then a success unless `success` says otherwise)."""
    n = len(inputs)
    failure = np.zeros(n, np.int8)
    if failure_at is not None:
        failure[failure_at] = 2
    return Episode(
        key=f"fake/demo_{i}",
        task=0,
        episode=i,
        condition="clean",
        config="no_assist",
        success=failure_at is None if success is None else success,
        inputs=np.asarray(inputs, np.float32),
        stage=(np.minimum(np.arange(n) // 8, 4) if stage is None else stage).astype(np.int8),
        failure=failure,
        t=(2 * np.arange(1, n + 1)).astype(np.int32),
    )


def auroc_of(baseline, part) -> float:
    """Test AUROC of a fitted baseline over the labelled samples of `part`."""
    lab = part.risk >= 0
    return metrics.roc_auc(part.risk[lab], baseline.score(part)[lab])


def clock_splits(n=40, seed=0):
    """Every episode fails at sample 29 (env step 60): the label is a function of time alone;
    inputs are noise."""
    rng = np.random.default_rng(seed)
    return make_splits([episode(i, rng.normal(size=(T, INPUT_DIM)), failure_at=29) for i in range(n)])


def stage_splits(n=40, seed=1):
    """Failures at random times in odd episodes; the teacher's stage is UNKNOWN_FAILURE exactly at the
    positive samples and SUCCESS over the last samples of successful episodes (both outside 0..4)."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        f = int(rng.integers(12, 36)) if i % 2 else None
        stage = np.minimum(np.arange(T) // 8, 4)
        if f is None:
            stage[-6:] = Stage.SUCCESS
        else:
            stage[f - 5 : f + 1] = Stage.UNKNOWN_FAILURE  # the samples within 10 env steps of the event
        eps.append(episode(i, rng.normal(size=(T, INPUT_DIM)), failure_at=f, stage=stage))
    return make_splits(eps)


def action_splits(n=40, seed=2):
    """Every episode fails, at a random time; action component 0 spikes at one sample only, the
    first positive one (5 samples before the event): visible in a window of 8, not in one sample."""
    rng = np.random.default_rng(seed)
    eps = []
    for i in range(n):
        x = rng.normal(size=(T, INPUT_DIM))
        f = int(rng.integers(12, 36))
        x[f - 5, A0] = 8.0
        eps.append(episode(i, x, failure_at=f))
    return make_splits(eps)


def test_window_rows_repeat_the_first_sample_and_stay_in_their_episode():
    rows = tb.window_rows(np.array([0, 3, 5]), 4)
    assert rows.tolist() == [[0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 2], [3, 3, 3, 3], [3, 3, 3, 4]]


def test_time_only_learns_the_clock_and_an_mlp_on_noise_does_not():
    data = clock_splits()
    time_only = tb.TimeOnly().fit(data.train)
    assert auroc_of(time_only, data.test) == pytest.approx(1.0)
    # Steps past the last training bin take that bin's rate (here a negative one).
    far = make_part([episode(0, np.zeros((3 * T, INPUT_DIM)), failure_at=29)], WindowConfig())
    assert time_only.score(far)[-1] == time_only.rates[max(time_only.rates)]
    mlp = tb.StateActionMLP(FAST).fit(data.train, data.val)
    assert abs(auroc_of(mlp, data.test) - 0.5) < 0.15


def test_evaluate_thresholds_on_validation_and_reports_test():
    data = clock_splits()
    r = tb.evaluate(tb.TimeOnly(), data)
    b = tb.TimeOnly().fit(data.train)
    lv, lt = data.val.risk >= 0, data.test.risk >= 0
    threshold, f1 = metrics.best_f1_threshold(data.val.risk[lv], b.score(data.val)[lv])
    assert (r["threshold"], r["val_f1_at_threshold"]) == (threshold, f1)
    assert r["test"] == metrics.binary_report(data.test.risk[lt], b.score(data.test)[lt], threshold)
    assert r["test"]["f1"] == 1.0 and r["test"]["n"] == int(lt.sum())


def test_stage_only_keeps_stages_outside_the_predicted_five_apart():
    data = stage_splits()
    s = tb.StageOnly().fit(data.train)
    assert s.rates[Stage.UNKNOWN_FAILURE] > 0.9 and s.rates[Stage.SUCCESS] < 0.1
    assert (data.train.stage[data.train.risk == 1] == -1).all()  # Part.stage alone could not tell them apart
    assert auroc_of(s, data.test) > 0.99
    assert auroc_of(tb.TimeOnly().fit(data.train), data.test) < 0.85


def test_action_window_sees_what_one_sample_does_not():
    data = action_splits()
    assert auroc_of(tb.ActionOnly(FAST).fit(data.train, data.val), data.test) > 0.9
    assert auroc_of(tb.StateActionMLP(FAST).fit(data.train, data.val), data.test) < 0.75  # 1 positive in 6


def test_mlp_training_is_deterministic_given_the_seed():
    data = clock_splits()
    a = tb.StateActionMLP(FAST).fit(data.train, data.val)
    b = tb.StateActionMLP(FAST).fit(data.train, data.val)
    c = tb.StateActionMLP(tb.BaselineConfig(**{**FAST.__dict__, "seed": 1})).fit(data.train, data.val)
    assert np.array_equal(a.score(data.test), b.score(data.test))
    assert not np.allclose(a.score(data.test), c.score(data.test))
    assert a.info()["pos_weight"] == pytest.approx(
        (data.train.risk == 0).sum() / (data.train.risk == 1).sum()
    )  # negatives / positives


def ood_parts(seed=3):
    """Training: 12 successful episodes with correlated image features, 6 failing ones whose features
    are shifted (they must not enter the reference). Probe: 4 episodes, the last 2 shifted."""
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(VISUAL_DIM, VISUAL_DIM)) * (rng.uniform(size=VISUAL_DIM) < 0.2)  # low-rank-ish mixing
    shift = np.zeros(INPUT_DIM)
    shift[:VISUAL_DIM] = 3.0 * rng.normal(size=VISUAL_DIM)

    def inputs(shifted):
        x = rng.normal(size=(T, INPUT_DIM))
        x[:, :VISUAL_DIM] = x[:, :VISUAL_DIM] @ mix + 0.3 * x[:, :VISUAL_DIM]
        return x + shift if shifted else x

    train = [episode(i, inputs(False)) for i in range(12)] + [
        episode(12 + i, inputs(True), failure_at=20) for i in range(6)
    ]
    probe = [episode(i, inputs(i >= 2)) for i in range(4)]
    return make_part(train, WindowConfig()), make_part(probe, WindowConfig())


@pytest.mark.parametrize("name", ["ood_mahalanobis", "ood_rnd"])
def test_ood_scores_rank_shifted_image_features_higher(name):
    train, probe = ood_parts()
    b = tb.make(name, FAST).fit(train)
    assert b.info()["n_fit"] == 12 * T and b.info()["fit_on"] == "negatives of successful episodes"
    s = b.score(probe)
    shifted = probe.episode >= 2
    assert metrics.roc_auc(shifted.astype(int), s) > 0.99


def test_ledoit_wolf_intensity():
    rng = np.random.default_rng(0)
    iso = rng.normal(size=(2000, 20))
    _, s_iso = tb.ledoit_wolf(iso - iso.mean(0))
    assert s_iso > 0.8  # the target (a multiple of I) is the truth: shrink nearly all the way
    corr = rng.normal(size=(2000, 1)) * 10 + rng.normal(size=(2000, 20))
    _, s_corr = tb.ledoit_wolf(corr - corr.mean(0))
    assert s_corr < 0.05  # one strong common factor, many samples: keep the sample covariance
    # The intensity against the definition, on a few samples.
    x = rng.normal(size=(7, 3))
    x -= x.mean(0)
    cov, s = tb.ledoit_wolf(x)
    S = x.T @ x / 7
    mu = np.trace(S) / 3
    d2 = ((S - mu * np.eye(3)) ** 2).sum()
    b2 = sum(((np.outer(v, v) - S) ** 2).sum() for v in x) / 7**2
    assert s == pytest.approx(min(b2, d2) / d2)
    assert np.allclose(cov, (1 - s) * S + s * mu * np.eye(3))


def test_cli_unknown_baseline_is_bad_input(tmp_path, capsys):
    rc = tb.main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o"), "--only", "time_only,nope"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "'nope'" in err and all(n in err for n in tb.BASELINES)
    assert not (tmp_path / "o").exists()


def test_cli_writes_the_table(tmp_path, capsys, monkeypatch):
    data = stage_splits()
    episodes = data.train.episodes + data.val.episodes + data.test.episodes
    monkeypatch.setattr(tb, "read_collection", lambda folder: episodes)
    ver = tmp_path / "metrics.json"
    ver.write_text(json.dumps({"model": "gru", "test": dict.fromkeys(tb.COLUMNS, 0.5)}))
    out = tmp_path / "o"
    argv = ["--data", "d", "--out", str(out), "--only", "time_only,stage_only", "--verifier", str(ver)]
    assert tb.main(argv) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(last["test"]) == ["time_only", "stage_only"] and last["test"]["stage_only"]["auroc"] > 0.99
    report = json.loads((out / "baselines.json").read_text())
    assert report["baselines"]["stage_only"]["test"]["auroc"] == last["test"]["stage_only"]["auroc"]
    md = (out / "baselines.md").read_text()
    rows = [ln for ln in md.splitlines() if ln.startswith("| ") and "---" not in ln][1:]
    assert [r.split(" | ")[0] for r in rows] == [
        "| Time only (clock)",
        "| Stage only (teacher stage)",
        "| Learned verifier (gru)",
    ]
    assert "**" in rows[1] and "| 50.0 | 50.0 | 50.0 | 50.0 | 0.500 | 0.500 |" in rows[2]
