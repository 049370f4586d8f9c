"""Failure-detection metrics, NumPy only. Labels y are {0, 1} (1: failure imminent, the positive
class); `pred` is a boolean decision, `score` a risk probability (higher: more likely positive).

Conventions: a ratio with an empty denominator (no predicted positives for precision, no positives
for recall) is 0.0; `roc_auc` and `average_precision` are NaN when a class they need is absent.
Ties in score count half (AUROC) or move together as one threshold (AUPRC), as in scikit-learn.
"""

from __future__ import annotations

import numpy as np


def _check(y, other, what: str):
    y, other = np.asarray(y).reshape(-1), np.asarray(other).reshape(-1)
    if y.shape != other.shape:
        raise ValueError(f"labels have {y.size} entries and {what} {other.size}; pass one per sample")
    if y.size and not np.isin(y, (0, 1)).all():
        raise ValueError(f"labels must be 0 or 1; got values {np.unique(y)[:5]} (drop excluded samples first)")
    return y.astype(bool), other


def _ratio(a, b) -> float:
    return float(a) / float(b) if b else 0.0


def confusion(y, pred) -> tuple[int, int, int, int]:
    """(tp, fp, tn, fn)."""
    y, p = _check(y, pred, "predictions")
    p = p.astype(bool)
    return int((y & p).sum()), int((~y & p).sum()), int((~y & ~p).sum()), int((y & ~p).sum())


def accuracy(y, pred) -> float:
    tp, fp, tn, fn = confusion(y, pred)
    return _ratio(tp + tn, tp + fp + tn + fn)


def precision(y, pred) -> float:
    tp, fp, _, _ = confusion(y, pred)
    return _ratio(tp, tp + fp)


def recall(y, pred) -> float:
    tp, _, _, fn = confusion(y, pred)
    return _ratio(tp, tp + fn)


def f1(y, pred) -> float:
    """F1 of the positive class: 2 tp / (2 tp + fp + fn)."""
    tp, fp, _, fn = confusion(y, pred)
    return _ratio(2 * tp, 2 * tp + fp + fn)


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks, ties sharing their mean rank."""
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    ranks = np.empty(len(x))
    starts = np.r_[0, np.nonzero(np.diff(xs))[0] + 1]
    ends = np.r_[starts[1:], len(x)]
    for a, b in zip(starts, ends):
        ranks[order[a:b]] = (a + b + 1) / 2.0
    return ranks


def roc_auc(y, score) -> float:
    """Area under the ROC curve = P(score of a positive > score of a negative) + 0.5 P(tie)."""
    y, s = _check(y, score, "scores")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = _average_ranks(s.astype(np.float64))
    return float((r[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def _pr_curve(y: np.ndarray, s: np.ndarray):
    """Precision, recall and threshold at each distinct score, from the highest threshold down
    (predict positive where score >= threshold)."""
    order = np.argsort(-s, kind="mergesort")
    ys, ss = y[order], s[order]
    last = np.r_[np.nonzero(np.diff(ss))[0], len(ss) - 1]  # last index of each tie group
    tp = np.cumsum(ys)[last]
    fp = (last + 1) - tp
    n_pos = y.sum()
    return tp / (tp + fp), (tp / n_pos if n_pos else np.zeros_like(tp, float)), ss[last], tp, fp


def average_precision(y, score) -> float:
    """AUPRC as the step sum over thresholds: sum_k (R_k - R_{k-1}) P_k (scikit-learn's AP)."""
    y, s = _check(y, score, "scores")
    if not y.any():
        return float("nan")
    prec, rec, _, _, _ = _pr_curve(y, s.astype(np.float64))
    return float(np.sum(np.diff(np.r_[0.0, rec]) * prec))


def best_f1_threshold(y, score) -> tuple[float, float]:
    """-> (threshold, F1): the score threshold (predict score >= threshold) with the best positive
    F1; among equal F1 the highest threshold. Candidates are the distinct scores. With no
    positives: (inf, 0.0), i.e. never predict positive."""
    y, s = _check(y, score, "scores")
    if not y.any():
        return float("inf"), 0.0
    _, _, thr, tp, fp = _pr_curve(y, s.astype(np.float64))
    f = 2 * tp / (2 * tp + fp + (y.sum() - tp))
    best = int(np.argmax(f))  # first maximum = highest threshold
    return float(thr[best]), float(f[best])


def binary_report(y, score, threshold: float) -> dict:
    """All detection metrics at one threshold: accuracy, precision, recall, f1, auroc, auprc, and
    the counts (n, positives)."""
    y = np.asarray(y).reshape(-1)
    pred = np.asarray(score).reshape(-1) >= threshold
    return {
        "accuracy": accuracy(y, pred),
        "precision": precision(y, pred),
        "recall": recall(y, pred),
        "f1": f1(y, pred),
        "auroc": roc_auc(y, score),
        "auprc": average_precision(y, score),
        "threshold": float(threshold),
        "n": int(y.size),
        "positives": int(np.sum(y == 1)),
    }
