"""Failure-detection metrics, NumPy only. Labels y are {0, 1} (1: failure imminent, the positive
class); `pred` is a boolean decision, `score` a risk probability (higher: more likely positive).

Conventions: a ratio with an empty denominator (no predicted positives for precision, no positives
for recall) is 0.0; `roc_auc` and `average_precision` are NaN when a class they need is absent.
Ties in score count half (AUROC) or move together as one threshold (AUPRC), as in scikit-learn.

Episode-level detection (SAFE / FIPER / FAIL-Detect style), from "episode-level detection" down.
An evaluation is E episodes; per episode the verifier's risk is sampled every few env steps and
padded into `risk` (E, T_max) with `lengths` (E,) valid samples, `t` (E, T_max) the env step of each
sample (2, 4, 6, ...). Triggers (`fired`) and observable failure onsets (`onsets`) are one list of
env steps per episode (`[]` for none). Times are in env steps. A rate over an empty set of
episodes, onsets or triggers is NaN here, not 0.0: "no false alarms" over no successful episode
would read as a result.

    score = episode_scores(risk, lengths)                      # (E,) max risk per episode
    auroc = episode_auroc(risk, lengths, ~success)
    far = false_alarm_rate(fired, success)
    summary = detection_summary(fired, onsets)                 # median / mean / p90 delay, detected
    ci = bootstrap(lambda i: episode_auroc(risk[i], lengths[i], ~success[i]), seeds)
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


# --- episode-level detection ---------------------------------------------------------------------
PREFIX_FRACTION = 0.25  # early-prefix AUROC reads the first quarter of the step cap: meant to end
# before most failures are observable, so a score that separates there anticipates, not reacts
BOOTSTRAP_RESAMPLES = 1000  # the usual count for percentile intervals: 25 resamples in each 2.5% tail
BOOTSTRAP_LEVEL = 0.95


def _whole(x, what: str) -> np.ndarray:
    """x as int64, refusing fractional or non-finite values (env steps, sample counts)."""
    a = np.asarray(x, dtype=np.float64)
    ok = np.isfinite(a) & (a == np.round(a))
    if not ok.all():
        raise ValueError(f"{what} must be whole numbers (env steps or sample counts); got {a[~ok][:5]}")
    return a.astype(np.int64)


def _flags(x, n: int, what: str) -> np.ndarray:
    """(n,) booleans from bools or {0, 1}."""
    a = np.asarray(x).reshape(-1)
    if a.size != n:
        raise ValueError(f"{what} has {a.size} entries for {n} episodes; pass one per episode")
    if a.size and not np.isin(a, (0, 1)).all():
        raise ValueError(f"{what} must be booleans or 0 / 1; got values {np.unique(a)[:5]}")
    return a.astype(bool)


def _padded(risk, lengths) -> tuple[np.ndarray, np.ndarray]:
    """Checked (E, T_max) float risk and (E,) int lengths in [1, T_max]."""
    risk = np.asarray(risk, dtype=np.float64)
    if risk.ndim != 2:
        raise ValueError(
            f"risk has shape {risk.shape}; expected (E, T_max), one padded row per episode (risk[None] for one)"
        )
    lengths = _whole(lengths, "lengths")
    if lengths.shape != (risk.shape[0],):
        raise ValueError(
            f"lengths has shape {lengths.shape} for risk {risk.shape}; expected ({risk.shape[0]},), one per episode"
        )
    bad = (lengths < 1) | (lengths > risk.shape[1])
    if bad.any():
        raise ValueError(
            f"lengths must be in [1, {risk.shape[1]}] (valid samples per episode, at most risk's width); got {lengths[bad][:5]}"
        )
    return risk, lengths


def _steps(t, risk: np.ndarray) -> np.ndarray:
    """Checked (E, T_max) int env steps of the samples, shaped as risk."""
    t = _whole(t, "t")
    if t.shape != risk.shape:
        raise ValueError(f"t has shape {t.shape} and risk {risk.shape}; pass the env step of every (padded) sample")
    return t


def _valid(lengths: np.ndarray, width: int) -> np.ndarray:
    """(E, width) True on each episode's first lengths[e] samples."""
    return np.arange(width)[None, :] < lengths[:, None]


def _step_lists(x, what: str) -> list[np.ndarray]:
    """One list of env steps per episode -> sorted int64 arrays."""
    out = []
    for e, steps in enumerate(x):
        if steps is None or np.ndim(steps) == 0:
            raise ValueError(
                f"{what}[{e}] is {steps!r}, not a list: pass one list of env steps per episode ([] for none)"
            )
        out.append(np.sort(_whole(np.reshape(steps, -1), f"{what}[{e}]")))
    return out


def _events(fired, onsets) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Checked per-episode triggers and onsets; onsets must be strictly increasing as given."""
    fired, onsets_in = _step_lists(fired, "fired"), list(onsets)
    if len(fired) != len(onsets_in):
        raise ValueError(
            f"fired has {len(fired)} episodes and onsets {len(onsets_in)}; pass one list per episode to each"
        )
    onsets = _step_lists(onsets_in, "onsets")
    for e, given in enumerate(onsets_in):
        if np.any(np.diff(np.reshape(given, -1)) <= 0):
            raise ValueError(
                f"onsets[{e}] is {list(given)}; pass each episode's onsets once, in increasing env-step order"
            )
    return fired, onsets


def running_max(risk, lengths) -> np.ndarray:
    """(E, T_max) risk, (E,) lengths -> (E, T_max) running maximum over each episode's samples;
    past an episode's length the last valid value repeats (padding never enters). NaN propagates."""
    risk, lengths = _padded(risk, lengths)
    acc = np.maximum.accumulate(risk, axis=1)
    last = np.minimum(np.arange(risk.shape[1])[None, :], lengths[:, None] - 1)
    return np.take_along_axis(acc, last, axis=1)


def episode_scores(risk, lengths) -> np.ndarray:
    """(E, T_max) risk, (E,) lengths -> (E,) episode score: the max risk over its valid samples."""
    return running_max(risk, lengths)[:, -1]


def episode_auroc(risk, lengths, failed) -> float:
    """AUROC of the episode score (`episode_scores`) for failed (positive) vs successful episodes;
    failed (E,) bool. NaN without both kinds."""
    score = episode_scores(risk, lengths)
    return roc_auc(_flags(failed, len(score), "failed").astype(int), score)


def false_alarm_rate(fired, success) -> float:
    """Share of successful episodes with at least one trigger; fired: per episode a list of env
    steps, success (E,) bool. NaN without a successful episode."""
    fired = _step_lists(fired, "fired")
    success = _flags(success, len(fired), "success")
    if not success.any():
        return float("nan")
    return float(np.mean([f.size > 0 for f, ok in zip(fired, success) if ok]))


def detection_delays(fired, onsets) -> np.ndarray:
    """-> (N,) float env steps from each onset to the first trigger at or after it and before the
    episode's next onset; NaN where none (missed). N: all onsets, episode by episode in order.
    fired, onsets: per episode a list of env steps; onsets strictly increasing."""
    fired, onsets = _events(fired, onsets)
    delays = []
    for f, o in zip(fired, onsets):
        for start, stop in zip(o, np.r_[o[1:], np.inf]):
            hit = f[(f >= start) & (f < stop)]
            delays.append(float(hit[0] - start) if hit.size else np.nan)
    return np.asarray(delays, dtype=np.float64)


def detection_summary(fired, onsets) -> dict:
    """Delays of `detection_delays` summarised: median, mean, p90 (env steps, detected onsets
    only, NaN if none; p90 by linear interpolation), detected (share of onsets, NaN without
    onsets), n_onsets, n_detected."""
    d = detection_delays(fired, onsets)
    hit = d[~np.isnan(d)]
    nan = float("nan")
    return {
        "median": float(np.median(hit)) if hit.size else nan,
        "mean": float(np.mean(hit)) if hit.size else nan,
        "p90": float(np.percentile(hit, 90)) if hit.size else nan,
        "detected": hit.size / d.size if d.size else float("nan"),
        "n_onsets": int(d.size),
        "n_detected": int(hit.size),
    }


def lead_times(fired, onsets, ends, failed) -> np.ndarray:
    """-> (E,) float env steps from the first trigger at or after an episode's first onset to its
    end (the terminal failure), for failed episodes; NaN for successful ones and where there is no
    onset or no trigger after it. ends (E,) the env step each episode ended, failed (E,) bool."""
    fired, onsets = _events(fired, onsets)
    ends = _whole(ends, "ends").reshape(-1)
    if ends.size != len(fired):
        raise ValueError(f"ends has {ends.size} entries for {len(fired)} episodes; pass one per episode")
    failed = _flags(failed, len(fired), "failed")
    out = np.full(len(fired), np.nan)
    for e, (f, o) in enumerate(zip(fired, onsets)):
        if f.size and f[-1] > ends[e]:
            raise ValueError(f"episode {e} has a trigger at env step {f[-1]} after its end {ends[e]}; check ends")
        hit = f[f >= o[0]] if o.size else f[:0]
        if failed[e] and hit.size:
            out[e] = float(ends[e] - hit[0])
    return out


def pre_onset_share(fired, onsets) -> dict:
    """Share of all triggers that fire before their episode's first onset (a trigger in an episode
    with no onset counts as before): {"share" (NaN without triggers), "pre_onset", "triggers"}.
    A trigger at the onset's env step is not before it (it detects it, as in `detection_delays`)."""
    fired, onsets = _events(fired, onsets)
    before = sum(int(np.sum(f < o[0])) if o.size else f.size for f, o in zip(fired, onsets))
    total = sum(f.size for f in fired)
    return {"share": before / total if total else float("nan"), "pre_onset": before, "triggers": total}


def early_prefix_steps(step_cap: int, fraction: float = PREFIX_FRACTION) -> int:
    """The env-step prefix for `early_prefix_auroc`: `fraction` of the suite's step cap, floored."""
    if step_cap < 1 or not 0.0 < fraction <= 1.0:
        raise ValueError(f"need step_cap >= 1 and fraction in (0, 1]; got step_cap={step_cap}, fraction={fraction}")
    return int(step_cap * fraction)


def early_prefix_auroc(risk, t, lengths, failed, prefix_steps: int) -> dict:
    """Episode AUROC of the max risk over the samples at env steps <= prefix_steps, among the
    episodes whose last sample is at env step >= prefix_steps (a short successful episode would
    otherwise leak its length into the score).

    risk (E, T_max), t (E, T_max) env steps, lengths (E,), failed (E,) bool ->
    {"auroc", "length_auroc" (AUROC of the episode length, its last sample's env step, among the
    episodes used: the leakage reference), "episodes" (used), "failed" (of those), "prefix_steps"}.
    """
    risk, lengths = _padded(risk, lengths)
    t = _steps(t, risk)
    failed = _flags(failed, len(lengths), "failed")
    rows = np.arange(len(lengths))
    last = t[rows, lengths - 1]
    used = last >= prefix_steps
    inside = _valid(lengths, risk.shape[1]) & (t <= prefix_steps)
    empty = used & ~inside.any(axis=1)
    if empty.any():
        e = int(np.flatnonzero(empty)[0])
        raise ValueError(
            f"prefix_steps={prefix_steps} holds no sample of episode {e} (first at env step {t[e, 0]}); pass a longer prefix"
        )
    score = np.where(inside, risk, -np.inf).max(axis=1)
    y = failed[used].astype(int)
    return {
        "auroc": roc_auc(y, score[used]),
        "length_auroc": roc_auc(y, last[used]),
        "episodes": int(used.sum()),
        "failed": int(y.sum()),
        "prefix_steps": int(prefix_steps),
    }


def bootstrap(
    statistic, clusters, n_resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0, level: float = BOOTSTRAP_LEVEL
) -> dict:
    """Cluster bootstrap of an episode statistic, clusters being perturbation seeds: episodes of
    one seed share its scene and move together.

    statistic(indices) -> float over an int array of episode indices; clusters (E,) a cluster id per
    episode. Each resample draws as many clusters as there are, with replacement, and takes all
    their episodes. -> {"estimate" (statistic on all episodes), "low", "high" (percentile interval
    at `level`, NaN if no resample is valid), "n_resamples", "n_valid" (resamples whose statistic
    was not NaN; the others are ignored)}. Deterministic given seed.
    """
    clusters = np.asarray(clusters)
    if clusters.ndim != 1 or clusters.size == 0:
        raise ValueError(f"clusters has shape {clusters.shape}; expected (E,), one cluster id (seed) per episode")
    if n_resamples < 1 or not 0.0 < level < 1.0:
        raise ValueError(f"need n_resamples >= 1 and level in (0, 1); got n_resamples={n_resamples}, level={level}")
    _, inverse = np.unique(clusters, return_inverse=True)
    members = [np.flatnonzero(inverse == c) for c in range(inverse.max() + 1)]
    rng = np.random.default_rng(seed)
    values = np.empty(n_resamples)
    for b in range(n_resamples):
        draw = rng.integers(len(members), size=len(members))
        values[b] = float(statistic(np.concatenate([members[c] for c in draw])))
    valid = values[~np.isnan(values)]
    tail = 50.0 * (1.0 - level)  # percent in each tail
    low, high = np.percentile(valid, [tail, 100.0 - tail]) if valid.size else (np.nan, np.nan)
    return {
        "estimate": float(statistic(np.arange(clusters.size))),
        "low": float(low),
        "high": float(high),
        "n_resamples": int(n_resamples),
        "n_valid": int(valid.size),
    }


def bootstrap_ci(
    statistic, clusters, n_resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0, level: float = BOOTSTRAP_LEVEL
) -> tuple[float, float]:
    """(low, high) of `bootstrap`: the seed-clustered percentile interval."""
    b = bootstrap(statistic, clusters, n_resamples, seed, level)
    return b["low"], b["high"]
