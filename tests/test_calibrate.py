"""corrector.calibrate: conformal thresholds and bands on hand-built scores, and the alpha bound on
synthetic successful episodes (fixed seeds)."""

import math

import numpy as np
import pytest

from corrector import calibrate as c
from corrector import metrics as m

PAD = 9.0  # a padding value no valid sample reaches: it must never raise an alarm


def test_conformal_threshold_takes_the_n_plus_1_rank():
    scores = np.arange(1, 11) / 10  # 0.1 .. 1.0
    # ceil(11 * 0.8) = 9 -> the 9th smallest
    assert c.conformal_threshold(scores, alpha=0.2) == 0.9
    assert c.conformal_threshold(scores[::-1], alpha=0.2) == 0.9
    # ceil(11 * 0.95) = 11 > 10: no calibration score is high enough
    assert c.conformal_threshold(scores, alpha=0.05) == math.inf
    # 19 scores are the fewest for alpha 0.05: ceil(20 * 0.95) = 19, which must not round up to 20
    assert c.conformal_threshold(np.arange(1, 20) / 20, alpha=0.05) == 0.95
    assert c.conformal_threshold(np.arange(1, 19) / 20, alpha=0.05) == math.inf
    assert c.conformal_threshold([0.5] * 10, alpha=0.2) == 0.5  # ties
    assert c.conformal_threshold([], alpha=0.2) == math.inf


def test_alarm_is_strict_exceedance():
    thr = c.conformal_threshold(np.arange(1, 11) / 10, alpha=0.2)  # 0.9
    risk = [[0.1, 0.9, 0.9], [0.2, 0.9000001, 0.1], [0.3, 0.4, PAD], [0.95, 0.1, 0.1]]
    t = np.tile([2, 4, 6], (4, 1))
    # a calibration-like episode whose max equals the threshold does not fire
    assert c.alarm_times(risk, t, [3, 3, 2, 3], thr) == [None, 4, None, 2]
    assert c.alarm_times(risk, t, [3, 3, 2, 3], math.inf) == [None] * 4
    assert c.fired_lists([None, 4]) == [[], [4]]


def test_conformal_threshold_false_alarm_rate_in_expectation():
    # uniform scores: a threshold s has false-alarm rate 1 - s exactly; E[1 - s_(k)] = 1 - k / (n + 1)
    rng = np.random.default_rng(0)
    far = [1.0 - c.conformal_threshold(rng.uniform(size=50), alpha=0.05) for _ in range(2000)]
    assert np.mean(far) == pytest.approx(1 - 49 / 51, abs=0.003)  # k = ceil(51 * 0.95) = 49
    assert np.mean(far) <= 0.05


def test_band_threshold_at_and_exceeds():
    band = c.Band(edges=[0, 10, 20], mean=[0.2, 0.5], std=[0.1, 0.1], multiplier=2.0)
    np.testing.assert_allclose(band.threshold, [0.4, 0.7])
    # bin 0 is [0, 10), bin 1 [10, 20), and the last bin holds beyond 20
    np.testing.assert_allclose(band.threshold_at([0, 9, 10, 19, 20, 500]), [0.4, 0.4, 0.7, 0.7, 0.7, 0.7])
    np.testing.assert_allclose(band.threshold_at([[2, 12]]), [[0.4, 0.7]])
    np.testing.assert_array_equal(band.exceeds([0.45, 0.45, 0.75], [4, 14, 400]), [True, False, True])
    risk = [[0.3, 0.45, 0.9], [0.3, 0.6, 0.69]]
    t = [[2, 12, 14], [2, 12, 22]]
    assert c.alarm_times(risk, t, [3, 3], band) == [14, None]  # 0.45 at step 12 is under 0.7
    never = c.Band(edges=[0, 10], mean=[0.2], std=[0.1], multiplier=math.inf)
    assert not never.exceeds([1.0], [2]).any() and never.threshold[0] == math.inf


def test_conformal_band_by_hand():
    # samples at 2, 4, 6 with 4-step bins: step 2 in bin 0, steps 4 and 6 in bin 1
    risk = [[0.1, 0.2, 0.2], [0.3, 0.4, 0.4], [0.1, 0.2, 0.2], [0.3, 0.4, 0.4]]
    t = np.tile([2, 4, 6], (4, 1))
    cfg = c.BandConfig(alpha=0.2, bin_steps=4, track_fraction=0.0)
    band = c.conformal_band(risk, t, [3, 3, 3, 3], cfg)
    # bin 0: 0.1, 0.3, 0.1, 0.3 -> mean 0.2, std 0.1; bin 1: 0.2 x4, 0.4 x4 -> 0.3, 0.1
    np.testing.assert_allclose(band.edges, [0, 4, 8])
    np.testing.assert_allclose(band.mean, [0.2, 0.3])
    np.testing.assert_allclose(band.std, [0.1, 0.1])
    # excesses -1, 1, -1, 1; rank ceil(5 * 0.8) = 4 of 4 -> 1
    assert band.multiplier == pytest.approx(1.0)
    np.testing.assert_allclose(band.threshold, [0.3, 0.4])
    # the calibration episodes on the band's edge do not fire; just above it does
    assert c.alarm_times(risk, t, [3, 3, 3, 3], band) == [None] * 4
    assert c.alarm_times([[0.1, 0.2, 0.41]], [[2, 4, 100]], [3], band) == [100]


def test_conformal_band_fills_bins_the_track_did_not_reach():
    # two short and two long constant episodes: whichever pair fits the track, no bin is NaN
    risk = np.full((4, 6), 0.1)
    t = np.tile(np.arange(2, 14, 2), (4, 1))
    band = c.conformal_band(risk, t, [2, 2, 6, 6], c.BandConfig(alpha=0.4, bin_steps=2))
    np.testing.assert_allclose(band.mean, 0.1)
    np.testing.assert_allclose(band.std, 0.01)  # the floor: every success sat at 0.1
    assert band.multiplier == 0.0  # excess 0 for both multiplier episodes; rank ceil(3 * 0.6) = 2 of 2


def _successes(rng, n, shift=0.0):
    """n episodes of up to 140 samples (env steps 2 .. 280) whose risk rises with the phase and
    spreads more late, with a per-episode offset; `shift` is added after env step 100."""
    t = np.tile(np.arange(1, 141) * 2, (n, 1))
    phase = t / 280.0
    noise = rng.normal(0.0, 0.05, t.shape) * (0.5 + phase) + rng.normal(0.0, 0.03, (n, 1))
    risk = np.clip(0.15 + 0.4 * phase + noise + shift * (t > 100), 0.0, 1.0)
    return risk, t, rng.integers(60, 141, n)


def test_band_false_alarm_rate_on_fresh_successes():
    alpha = 0.05
    rng = np.random.default_rng(0)
    fresh, t_fresh, len_fresh = _successes(rng, 4000)
    failing, t_fail, len_fail = _successes(rng, 1000, shift=0.25)
    far, caught = [], []
    for seed in range(10):  # the bound holds on average over calibration sets
        risk, t, lengths = _successes(rng, 200)
        band = c.conformal_band(risk, t, lengths, c.BandConfig(alpha=alpha, seed=seed))
        assert math.isfinite(band.multiplier)  # 100 multiplier episodes: rank 96
        far.append(np.mean([a is not None for a in c.alarm_times(fresh, t_fresh, len_fresh, band)]))
        caught.append(np.mean([a is not None and a > 100 for a in c.alarm_times(failing, t_fail, len_fail, band)]))
    # expected 1 - 96 / 101 = 0.0495; the mean of 10 draws has a spread of about 0.008
    assert 0.025 < np.mean(far) <= alpha + 0.015
    assert np.mean(caught) > 0.9  # not trivially loose: a 0.25 rise after step 100 is caught after it


def test_band_and_threshold_agree_with_episode_metrics():
    rng = np.random.default_rng(1)
    risk, t, lengths = _successes(rng, 60)
    thr = c.conformal_threshold(m.episode_scores(risk[:40], lengths[:40]), alpha=0.1)
    alarms = c.alarm_times(risk[40:], t[40:], lengths[40:], thr)
    fired = c.fired_lists(alarms)
    over = m.episode_scores(risk[40:], lengths[40:]) > thr
    np.testing.assert_array_equal([a is not None for a in alarms], over)
    assert m.false_alarm_rate(fired, np.ones(20, bool)) == over.mean()


def test_bad_inputs_say_what_to_pass():
    with pytest.raises(ValueError, match=r"alpha=0 is not a rate"):
        c.conformal_threshold([0.1, 0.2], alpha=0)
    with pytest.raises(ValueError, match="NaN"):
        c.conformal_threshold([0.1, float("nan")])
    with pytest.raises(ValueError, match=r"expected \(n,\)"):
        c.conformal_threshold([[0.1, 0.2]])
    with pytest.raises(ValueError, match="alpha=1.5"):
        c.BandConfig(alpha=1.5)
    with pytest.raises(ValueError, match="track_fraction in"):
        c.BandConfig(track_fraction=1.0)
    with pytest.raises(ValueError, match="cannot be split"):
        c.conformal_band([[0.1, 0.2]], [[2, 4]], [2])
    with pytest.raises(ValueError, match=r"t has shape \(1, 3\)"):
        c.conformal_band([[0.1, 0.2]], [[2, 4, 6]], [2], c.BandConfig(track_fraction=0.0))
    with pytest.raises(ValueError, match="std > 0"):
        c.Band(edges=[0, 10], mean=[0.2], std=[0.0], multiplier=1.0)
    with pytest.raises(ValueError, match="multiplier is NaN"):
        c.Band(edges=[0, 10], mean=[0.2], std=[0.1], multiplier=float("nan"))
    with pytest.raises(ValueError, match="threshold is NaN"):
        c.alarm_times([[0.1]], [[2]], [1], float("nan"))
    with pytest.raises(ValueError, match="one env step per risk sample"):
        c.Band(edges=[0, 10], mean=[0.2], std=[0.1], multiplier=1.0).exceeds([0.1, 0.2], [2])
