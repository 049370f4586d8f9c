"""corrector.metrics on small cases worked out by hand (ties included)."""

import math

import numpy as np
import pytest

from corrector import metrics as m


def test_threshold_metrics():
    y = [1, 1, 1, 0, 0, 0, 0, 1]
    p = [1, 1, 0, 1, 0, 0, 0, 0]  # tp 2, fp 1, tn 3, fn 2
    assert m.confusion(y, p) == (2, 1, 3, 2)
    assert m.accuracy(y, p) == 5 / 8
    assert m.precision(y, p) == 2 / 3
    assert m.recall(y, p) == 2 / 4
    assert m.f1(y, p) == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    # empty denominators are 0, not NaN
    assert m.precision([1, 0], [0, 0]) == 0.0 and m.recall([0, 0], [1, 0]) == 0.0 and m.f1([0, 0], [0, 0]) == 0.0


def test_roc_auc_counts_ties_half():
    # positives 0.35, 0.8; negatives 0.1, 0.4: pairs won 1 + 0 + 1 + 1 = 3 of 4
    assert m.roc_auc([0, 0, 1, 1], [0.1, 0.4, 0.35, 0.8]) == 0.75
    # positives 0.5, 0.9, 0.5; negatives 0.5, 0.1: 0.5 + 1 + 1 + 1 + 0.5 + 1 = 5 of 6
    assert m.roc_auc([1, 0, 1, 0, 1], [0.5, 0.5, 0.9, 0.1, 0.5]) == pytest.approx(5 / 6)
    assert m.roc_auc([0, 1], [0.3, 0.3]) == 0.5
    assert math.isnan(m.roc_auc([1, 1], [0.2, 0.3]))


def test_average_precision_steps_over_tied_thresholds():
    # thresholds 0.8: P 1, R 1/2; 0.4: P 1/2, R 1/2; 0.35: P 2/3, R 1 -> 1/2 * 1 + 1/2 * 2/3
    assert m.average_precision([0, 0, 1, 1], [0.1, 0.4, 0.35, 0.8]) == pytest.approx(5 / 6)
    # 0.9: P 1, R 1/3; the tie at 0.5 moves together: P 3/4, R 1 -> 1/3 + 2/3 * 3/4
    assert m.average_precision([1, 0, 1, 0, 1], [0.5, 0.5, 0.9, 0.1, 0.5]) == pytest.approx(1 / 3 + 0.5)
    assert m.average_precision([1, 0], [0.9, 0.1]) == 1.0
    assert math.isnan(m.average_precision([0, 0], [0.9, 0.1]))


def test_best_f1_threshold():
    # >= 0.9: F1 2/4; >= 0.5: tp 3 fp 1 -> 6/7; >= 0.1: tp 3 fp 2 -> 6/8
    thr, f = m.best_f1_threshold([1, 0, 1, 0, 1], [0.5, 0.5, 0.9, 0.1, 0.5])
    assert thr == 0.5 and f == pytest.approx(6 / 7)
    # equal F1 at 0.7 (tp1 fp0 fn1: 2/3) and 0.2 (tp2 fp2: 4/6): the higher threshold wins
    thr, f = m.best_f1_threshold([1, 0, 0, 1], [0.7, 0.6, 0.3, 0.2])
    assert thr == 0.7 and f == pytest.approx(2 / 3)
    assert m.best_f1_threshold([0, 0], [0.3, 0.4]) == (float("inf"), 0.0)


def test_report_and_label_checks():
    r = m.binary_report(np.array([1, 0, 1, 0, 1]), np.array([0.5, 0.5, 0.9, 0.1, 0.5]), 0.5)
    assert r["precision"] == 0.75 and r["recall"] == 1.0 and r["positives"] == 3 and r["n"] == 5
    assert r["auroc"] == pytest.approx(5 / 6)
    with pytest.raises(ValueError, match="excluded"):
        m.f1([1, -1], [1, 1])
    with pytest.raises(ValueError, match="one per sample"):
        m.roc_auc([1, 0, 1], [0.2, 0.3])
