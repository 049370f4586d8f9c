"""Alarm calibration on successful episodes, apart from any model (SAFE / FIPER / FAIL-Detect): pick
where an alarm fires so that a new successful episode raises one with probability <= alpha. NumPy.

    ok = success                                                        # calibration: successes only
    thr = conformal_threshold(metrics.episode_scores(risk[ok], lengths[ok]), alpha=0.05)
    band = conformal_band(risk[ok], t[ok], lengths[ok], BandConfig())   # time-indexed threshold
    alarms = alarm_times(risk_test, t_test, len_test, band)             # first env step over, or None
    metrics.false_alarm_rate(fired_lists(alarms), success_test)

Split conformal: n calibration scores and a new one, exchangeable (the same policy, tasks and
perturbations, drawn independently). The k-th smallest calibration score, k = ceil((n + 1)(1 - alpha)),
is >= the new score with probability >= k / (n + 1) >= 1 - alpha, ties included. So an alarm is
strict exceedance, score > threshold, everywhere here (unlike the gate's risk >= tau): at a tie the
episode does not fire, which is what the bound counts. With n < (1 - alpha) / alpha (19 at alpha
0.05) no calibration score is high enough and the threshold is +inf: the alarm never fires.

The band (FIPER / FAIL-Detect's time-varying threshold): risk drifts with the episode's phase, so
one number is either loose early or alarming late. Per time bin of `bin_steps` env steps a track
(mean, std of successful risk) and one multiplier lam: threshold = mean + lam std. lam is the
split-conformal threshold of each calibration episode's largest standardised excess
max_t (risk - mean) / std, so "an episode ever crosses the band" has the bound above. The track is
fit on a `track_fraction` of the episodes and lam on the others: fit on the same episodes, their
excesses would come out smaller than a new episode's and the bound would not hold.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from corrector import metrics

ALPHA = 0.05  # false-alarm rate allowed on successful episodes: the conventional 1 in 20
_RANK_SLACK = 1e-9  # (n + 1)(1 - alpha) can land a rounding error above a whole number; ceil would add 1


def _check_alpha(alpha: float) -> None:
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha={alpha} is not a rate in (0, 1)")


@dataclasses.dataclass(frozen=True)
class BandConfig:
    alpha: float = ALPHA  # false-alarm rate allowed on successful episodes
    bin_steps: int = 20  # env steps per bin: 10 samples of each episode at the 2-step stride, so a
    # bin's mean and std rest on ~200 samples from 20 track episodes, yet follow the task's phases
    track_fraction: float = 0.5  # episodes fitting the mean / std track; the rest set the multiplier
    min_std: float = 0.01  # floor on a bin's std (risk units): where all successes sat at one value,
    # a zero std would make any deviation infinitely far
    seed: int = 0  # which episodes fit the track

    def __post_init__(self):
        _check_alpha(self.alpha)
        if self.bin_steps < 1 or not 0.0 <= self.track_fraction < 1.0 or self.min_std <= 0.0:
            raise ValueError(
                f"need bin_steps >= 1, track_fraction in [0, 1), min_std > 0; got bin_steps={self.bin_steps}, "
                f"track_fraction={self.track_fraction}, min_std={self.min_std}"
            )


def conformal_threshold(scores, alpha: float = ALPHA) -> float:
    """Split-conformal alarm threshold from (n,) scores of successful calibration episodes (their
    max risk, `metrics.episode_scores`): the ceil((n + 1)(1 - alpha))-th smallest. An alarm fires
    where a score is > the threshold (strict); then a new successful episode fires with probability
    <= alpha. +inf where that rank exceeds n (fewer than (1 - alpha) / alpha episodes): no finite
    threshold can guarantee alpha, and the alarm never fires."""
    _check_alpha(alpha)
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"scores has shape {s.shape}; expected (n,), one score per calibration episode")
    if np.isnan(s).any():
        raise ValueError(f"scores hold {int(np.isnan(s).sum())} NaN; drop the episodes the verifier did not score")
    k = math.ceil((s.size + 1) * (1.0 - alpha) - _RANK_SLACK)
    return float(np.sort(s)[k - 1]) if k <= s.size else float("inf")


@dataclasses.dataclass(frozen=True, eq=False)
class Band:
    """A time-indexed alarm threshold: bin k holds env steps edges[k] <= t < edges[k + 1]; past the
    last bin the last bin holds (and before the first, the first)."""

    edges: np.ndarray  # (K + 1,) env steps, increasing
    mean: np.ndarray  # (K,) risk track of successful episodes
    std: np.ndarray  # (K,) its spread, > 0
    multiplier: float  # lam: threshold = mean + lam std; +inf: never fires

    def __post_init__(self):
        edges, mean, std = (np.asarray(a, dtype=np.float64) for a in (self.edges, self.mean, self.std))
        k = edges.size - 1
        if k < 1 or mean.shape != (k,) or std.shape != (k,) or np.any(np.diff(edges) <= 0) or np.any(std <= 0):
            raise ValueError(
                f"band needs increasing edges (K + 1,) and mean, std (K,) with std > 0; got edges {edges.shape}, "
                f"mean {mean.shape}, std {std.shape}"
            )
        if math.isnan(self.multiplier):
            raise ValueError("band multiplier is NaN; pass a number (+inf: never fires)")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def threshold(self) -> np.ndarray:
        """(K,) risk threshold per bin."""
        return self.mean + self.multiplier * self.std

    def as_dict(self) -> dict:
        """JSON-ready fields (a checkpoint's metadata); `Band.from_dict` inverts it."""
        return {
            "edges": self.edges.tolist(),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "multiplier": float(self.multiplier),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Band:
        try:
            return cls(edges=d["edges"], mean=d["mean"], std=d["std"], multiplier=float(d["multiplier"]))
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a band ({type(e).__name__}: {e}); expected edges, mean, std, multiplier") from e

    def _bin(self, t) -> np.ndarray:
        k = np.searchsorted(self.edges, np.asarray(t, dtype=np.float64), side="right") - 1
        return np.clip(k, 0, self.mean.size - 1)

    def threshold_at(self, t) -> np.ndarray:
        """Env steps t (any shape) -> the threshold there, same shape."""
        return self.threshold[self._bin(t)]

    def exceeds(self, risk, t) -> np.ndarray:
        """risk and env steps t of one shape -> bool, same shape: risk > threshold_at(t). Computed
        as the standardised excess against the multiplier, as calibration did, so a calibration
        episode at the band's edge compares exactly as it did there."""
        risk = np.asarray(risk, dtype=np.float64)
        if risk.shape != np.shape(t):
            raise ValueError(f"risk has shape {risk.shape} and t {np.shape(t)}; pass one env step per risk sample")
        k = self._bin(t)
        return (risk - self.mean[k]) / self.std[k] > self.multiplier


def _fill(x: np.ndarray) -> np.ndarray:
    """Replace NaN by the nearest earlier value (the first value for leading NaN)."""
    ok = ~np.isnan(x)
    idx = np.maximum.accumulate(np.where(ok, np.arange(x.size), 0))
    out = x[idx]
    return np.where(np.isnan(out), x[np.flatnonzero(ok)[0]], out)


def _track(risk, bins, valid, rows, n_bins, min_std) -> tuple[np.ndarray, np.ndarray]:
    """Per-bin mean and (population) std of the valid samples of episodes `rows`; empty bins take
    the previous bin's values."""
    m = valid[rows]
    b, r = bins[rows][m], risk[rows][m]
    count = np.bincount(b, minlength=n_bins).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.bincount(b, r, minlength=n_bins) / count
        std = np.sqrt(np.bincount(b, (r - mean[b]) ** 2, minlength=n_bins) / count)
    return _fill(mean), np.maximum(_fill(std), min_std)


def conformal_band(risk, t, lengths, cfg: BandConfig = BandConfig()) -> Band:
    """Time-indexed conformal band from successful calibration episodes only.

    risk (E, T_max), t (E, T_max) env steps, lengths (E,) -> `Band` with bins of cfg.bin_steps env
    steps from 0 to past the last calibration sample. A random cfg.track_fraction of the episodes
    (cfg.seed) fits the track, the others the multiplier (see the module docstring); with
    track_fraction 0 both use every episode, and the alpha bound is only approximate. The
    multiplier is +inf when its episodes are too few for alpha (`conformal_threshold`).
    """
    risk, lengths = metrics._padded(risk, lengths)
    t = metrics._steps(t, risk)
    valid = metrics._valid(lengths, risk.shape[1])
    if np.any(t[valid] < 0):
        raise ValueError("t holds negative env steps; pass the env step of each sample (2, 4, 6, ...)")
    n = len(lengths)
    if cfg.track_fraction > 0:
        if n < 2:
            raise ValueError(f"{n} calibration episode(s) cannot be split into track and multiplier; pass more")
        order = np.random.default_rng(cfg.seed).permutation(n)
        n_track = min(max(round(cfg.track_fraction * n), 1), n - 1)
        track, cal = order[:n_track], order[n_track:]
    else:
        track = cal = np.arange(n)
    bins = t // cfg.bin_steps
    n_bins = int(bins[valid].max()) + 1
    mean, std = _track(risk, bins, valid, track, n_bins, cfg.min_std)
    b = np.clip(bins, 0, n_bins - 1)  # padding may hold any step
    excess = np.where(valid, (risk - mean[b]) / std[b], -np.inf).max(axis=1)
    return Band(
        edges=np.arange(n_bins + 1) * float(cfg.bin_steps),
        mean=mean,
        std=std,
        multiplier=conformal_threshold(excess[cal], cfg.alpha),
    )


def alarm_times(risk, t, lengths, threshold_or_band: float | Band) -> list[int | None]:
    """risk (E, T_max), t (E, T_max) env steps, lengths (E,), a scalar threshold or a `Band` ->
    per episode the env step of its first valid sample with risk > threshold, or None."""
    risk, lengths = metrics._padded(risk, lengths)
    t = metrics._steps(t, risk)
    if isinstance(threshold_or_band, Band):
        over = threshold_or_band.exceeds(risk, t)
    else:
        thr = float(threshold_or_band)
        if math.isnan(thr):
            raise ValueError("threshold is NaN; pass a number (+inf: never fire) or a Band")
        over = risk > thr
    over &= metrics._valid(lengths, risk.shape[1])
    first = np.argmax(over, axis=1)
    return [int(t[e, first[e]]) if over[e].any() else None for e in range(len(lengths))]


def fired_lists(alarms: list[int | None]) -> list[list[int]]:
    """Alarm times (`alarm_times`) as the metrics' `fired`: one list of env steps per episode."""
    return [[] if a is None else [int(a)] for a in alarms]
