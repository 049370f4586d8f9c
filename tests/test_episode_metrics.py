"""corrector.metrics' episode-level detection metrics on small episodes worked out by hand."""

import math

import numpy as np
import pytest

from corrector import metrics as m

PAD = 9.0  # a padding value no valid sample reaches: it must never show up in a result


def test_running_max_and_episode_scores_ignore_padding():
    risk = [[0.1, 0.5, 0.2, PAD], [0.3, 0.1, 0.4, 0.2], [0.7, PAD, PAD, PAD]]
    lengths = [3, 4, 1]
    np.testing.assert_allclose(
        m.running_max(risk, lengths), [[0.1, 0.5, 0.5, 0.5], [0.3, 0.3, 0.4, 0.4], [0.7, 0.7, 0.7, 0.7]]
    )
    np.testing.assert_allclose(m.episode_scores(risk, lengths), [0.5, 0.4, 0.7])


def test_episode_auroc():
    # scores 0.5, 0.4, 0.7, 0.2; failed 0 and 3 vs successful 1 and 2: 0.5 > 0.4, 0.5 < 0.7,
    # 0.2 < 0.4, 0.2 < 0.7 -> 1 of 4
    risk = [[0.1, 0.5, 0.2, PAD], [0.3, 0.1, 0.4, 0.2], [0.7, PAD, PAD, PAD], [0.2, 0.1, PAD, PAD]]
    assert m.episode_auroc(risk, [3, 4, 1, 2], [True, False, False, True]) == 0.25
    assert math.isnan(m.episode_auroc(risk, [3, 4, 1, 2], [1, 1, 1, 1]))


def test_false_alarm_rate():
    fired = [[10], [], [4, 8], [], [30]]
    success = [True, True, False, True, True]  # successes 0, 1, 3, 4: triggers in 0 and 4
    assert m.false_alarm_rate(fired, success) == 0.5
    assert math.isnan(m.false_alarm_rate([[4]], [False]))


def test_detection_delays_credit_each_onset_before_the_next():
    # onset 10: first trigger in [10, 40) is 16 (6 fired before the onset); onset 40: 52
    np.testing.assert_array_equal(m.detection_delays([[6, 16, 30, 52]], [[10, 40]]), [6.0, 12.0])
    # the only trigger comes after the second onset: the first is missed, not detected 34 late
    np.testing.assert_array_equal(m.detection_delays([[44]], [[10, 40]]), [np.nan, 4.0])
    # a trigger at the onset's step detects it; triggers may come unsorted
    np.testing.assert_array_equal(m.detection_delays([[30, 8]], [[8]]), [0.0])


def test_detection_summary():
    fired = [[6, 16, 30, 52], [], [8], [4]]
    onsets = [[10, 40], [20], [8], []]  # delays 6, 12 | missed | 0 | no onset
    s = m.detection_summary(fired, onsets)
    # detected [0, 6, 12]: p90 at position 0.9 * 2 = 1.8 -> 6 + 0.8 * 6
    assert s["median"] == 6.0 and s["mean"] == 6.0 and s["p90"] == pytest.approx(10.8)
    assert s["detected"] == 0.75 and s["n_onsets"] == 4 and s["n_detected"] == 3
    empty = m.detection_summary([[4]], [[10]])
    assert math.isnan(empty["median"]) and empty["detected"] == 0.0 and empty["n_onsets"] == 1
    assert math.isnan(m.detection_summary([[4]], [[]])["detected"])


def test_lead_times():
    fired = [[6, 16, 52], [20], [30], [12]]
    onsets = [[10, 40], [], [5], [30]]
    ends = [60, 80, 90, 70]
    failed = [True, True, False, True]
    # 0: first trigger at or after onset 10 is 16 -> 60 - 16; 1: no onset; 2: succeeded;
    # 3: its only trigger precedes the onset
    np.testing.assert_array_equal(m.lead_times(fired, onsets, ends, failed), [44.0, np.nan, np.nan, np.nan])
    with pytest.raises(ValueError, match="after its end 50"):
        m.lead_times([[52]], [[10]], [50], [True])


def test_pre_onset_share_counts_onsetless_episodes_as_before():
    fired = [[6, 16, 52], [4, 20], [8], []]
    onsets = [[10, 40], [], [8], [12]]
    # before: 6 | 4 and 20 (no onset) | none (8 is at the onset) -> 3 of 6
    assert m.pre_onset_share(fired, onsets) == {"share": 0.5, "pre_onset": 3, "triggers": 6}
    assert math.isnan(m.pre_onset_share([[]], [[10]])["share"])


def _early_episodes():
    """Five episodes sampled at env steps 2, 4, ..., 10 (some padded)."""
    risk = np.array(
        [
            [0.1, 0.9, 0.2, 0.95, 0.9],  # failed, last sample at 10
            [0.8, 0.9, PAD, PAD, PAD],  # succeeded at 4: shorter than the prefix, dropped
            [0.2, 0.3, 0.1, 0.99, PAD],  # succeeded, last at 8; its 0.99 comes after the prefix
            [0.05, 0.1, 0.2, PAD, PAD],  # failed, last at 6
            [0.4, 0.1, 0.1, 0.1, 0.1],  # succeeded, last at 10
        ]
    )
    t = np.tile(np.arange(2, 12, 2), (5, 1))
    return risk, t, np.array([5, 2, 4, 3, 5]), np.array([True, False, False, True, False])


def test_early_prefix_auroc_reads_the_prefix_of_long_enough_episodes():
    risk, t, lengths, failed = _early_episodes()
    r = m.early_prefix_auroc(risk, t, lengths, failed, prefix_steps=6)
    # prefix maxima: failed 0.9, 0.2; successful 0.3, 0.4 -> pairs won 1 + 1 + 0 + 0
    assert r["auroc"] == 0.5 and r["episodes"] == 4 and r["failed"] == 2 and r["prefix_steps"] == 6
    # lengths: failed 10, 6; successful 8, 10 -> 1 + 0.5 (tie) + 0 + 0 of 4
    assert r["length_auroc"] == 0.375
    # the full episodes see episode 2's late 0.99: 0.95 < 0.99, 0.95 > 0.4, 0.2 < both
    assert m.episode_auroc(risk[[0, 2, 3, 4]], lengths[[0, 2, 3, 4]], failed[[0, 2, 3, 4]]) == 0.25
    assert m.early_prefix_steps(280) == 70 and m.early_prefix_steps(300, 0.1) == 30
    with pytest.raises(ValueError, match="holds no sample of episode 0"):
        m.early_prefix_auroc(risk, t, lengths, failed, prefix_steps=1)
    assert m.early_prefix_auroc(risk, t, lengths, failed, prefix_steps=12)["episodes"] == 0


def test_bootstrap_resamples_whole_clusters():
    x = np.array([0.0, 0.0, 1.0, 1.0, 1.0])
    clusters = np.array([7, 7, 3, 3, 3])  # seed 7 holds two episodes, seed 3 three
    seen = []

    def mean(idx):
        seen.append(np.sort(idx))
        return x[idx].mean()

    b = m.bootstrap(mean, clusters, n_resamples=200, seed=1)
    assert b["estimate"] == 0.6 and b["n_resamples"] == 200 and b["n_valid"] == 200
    for idx in seen[:-1]:  # the last call is the estimate on all episodes
        counts = np.bincount(clusters[idx], minlength=8)  # two whole clusters each time
        assert counts[7] % 2 == 0 and counts[3] % 3 == 0 and counts[7] // 2 + counts[3] // 3 == 2
    # two clusters drawn: both seed 7 (mean 0), both seed 3 (1) or one each (3/5); each pair of
    # same draws comes with probability 1/4, so both tails reach the extremes
    assert (b["low"], b["high"]) == (0.0, 1.0)
    assert b["low"] <= b["estimate"] <= b["high"]
    assert m.bootstrap(mean, clusters, n_resamples=200, seed=1) == b
    assert m.bootstrap_ci(lambda i: x[i].mean(), clusters, n_resamples=200, seed=1) == (0.0, 1.0)


def test_bootstrap_interval_contains_estimate_and_is_deterministic():
    rng = np.random.default_rng(0)
    x = rng.normal(size=60)
    clusters = np.repeat(np.arange(20), 3)
    stat = lambda i: float(x[i].mean())
    b = m.bootstrap(stat, clusters, n_resamples=300, seed=5)
    assert b["low"] < b["estimate"] < b["high"] and b["n_valid"] == 300
    assert m.bootstrap_ci(stat, clusters, n_resamples=300, seed=5) == (b["low"], b["high"])
    assert m.bootstrap_ci(stat, clusters, n_resamples=300, seed=6) != (b["low"], b["high"])


def test_bootstrap_ignores_nan_resamples():
    y = np.array([1, 1, 0, 0])
    score = np.array([0.9, 0.8, 0.2, 0.1])
    clusters = np.array([0, 0, 1, 1])  # a resample of one cluster has a single class: AUROC NaN
    b = m.bootstrap(lambda i: m.roc_auc(y[i], score[i]), clusters, n_resamples=400, seed=0)
    # half the resamples draw both clusters; those rank perfectly
    assert 150 < b["n_valid"] < 250 and b["low"] == b["high"] == b["estimate"] == 1.0
    none = m.bootstrap(lambda i: float("nan"), clusters, n_resamples=10)
    assert none["n_valid"] == 0 and math.isnan(none["low"]) and math.isnan(none["high"])


def test_bad_inputs_say_what_to_pass():
    with pytest.raises(ValueError, match=r"expected \(E, T_max\)"):
        m.running_max([0.1, 0.2], [2])
    with pytest.raises(ValueError, match="one per episode"):
        m.episode_scores([[0.1, 0.2]], [2, 1])
    with pytest.raises(ValueError, match=r"lengths must be in \[1, 2\]"):
        m.episode_scores([[0.1, 0.2]], [3])
    with pytest.raises(ValueError, match="whole numbers"):
        m.episode_scores([[0.1, 0.2]], [1.5])
    with pytest.raises(ValueError, match="2 entries for 3 episodes"):
        m.false_alarm_rate([[], [], [4]], [True, False])
    with pytest.raises(ValueError, match=r"fired\[0\] is 10, not a list"):
        m.false_alarm_rate([10, 20], [True, True])
    with pytest.raises(ValueError, match="fired has 1 episodes and onsets 2"):
        m.detection_delays([[4]], [[2], [6]])
    with pytest.raises(ValueError, match="increasing env-step order"):
        m.detection_delays([[4]], [[40, 10]])
    with pytest.raises(ValueError, match=r"t has shape \(1, 3\)"):
        m.early_prefix_auroc([[0.1, 0.2]], [[2, 4, 6]], [2], [True], 4)
    with pytest.raises(ValueError, match="one cluster id"):
        m.bootstrap(lambda i: 0.0, [[0, 1]])
    with pytest.raises(ValueError, match="level in"):
        m.bootstrap(lambda i: 0.0, [0, 1], level=95)
