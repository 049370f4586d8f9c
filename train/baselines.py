"""Baselines for the Learned Verifier, in its harness: same splits, same labels, same metrics.

    python -m train.baselines --data data/verifier/object --out runs/object/baselines
        [--only time_only,stage_only] [--seed 0] [--verifier runs/object/metrics.json]

Each baseline scores every sample of a part with a risk score (N,) (higher: a failure is more
likely imminent); the score need not be a probability:

    time_only         the clock: training positive rate at the sample's env step (bins of --time-bin)
    stage_only        training positive rate of the teacher's stage at the sample; every stage value
                      its own bin, SUCCESS and UNKNOWN_FAILURE included (privileged: the teacher's label)
    action_only       MLP on the executed 7-D actions of the last --window samples (ActProbe-like);
                      an episode's first samples repeat sample 0 in front, and no position is given
    state_action_mlp  MLP on the current sample's 8-D state and 7-D action
    ood_mahalanobis   Mahalanobis distance of the 108 image features (agent + wrist, normalised) to a
                      Gaussian of the training negatives (risk 0) of successful episodes; covariance
                      shrunk toward (tr S / p) I by Ledoit-Wolf's intensity (or a fixed --shrinkage)
    ood_rnd           random network distillation: error of an MLP trained on those same samples to
                      match a fixed random MLP of the image features

The protocol is train.verifier's: the 60/20/20 split of --seed (--split-by episode, seed or task),
labels 1 / 0 / excluded by --labels (horizon: --horizon / --exclusion; onset) (train.dataset), inputs normalised with the training split's
mean / std. MLPs: BCE on labelled training samples with positives weighted by negatives / positives,
AdamW, --epochs epochs, the epoch with the lowest validation loss (the same weighted BCE; MSE for
RND) kept. Threshold: best F1 on validation samples (corrector.metrics.best_f1_threshold), then
fixed; test metrics over the labelled test samples (corrector.metrics.binary_report).

Writes --out/baselines.json and --out/baselines.md (the paper's table; --verifier adds the row of
a train.verifier metrics.json). Prints one JSON line last.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from typing import Protocol

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from corrector import metrics
from corrector.gate import SAMPLE_EVERY
from corrector.verifier import FIELDS, INPUT_DIM, VISUAL_DIM
from envs_mjx import cli
from train.dataset import STD_FLOOR, Part, Splits, WindowConfig, make_splits, read_collection
from train.verifier import COLUMNS, HEADER, table_row

STATE_ACTION = slice(VISUAL_DIM, INPUT_DIM)  # columns of `Part.table`: state (8) then action (7)
ACTION = slice(INPUT_DIM - FIELDS["action"], INPUT_DIM)  # the executed action u_t (7)


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    seed: int = 0  # MLP initialisation and shuffling (the CLI's --seed also picks the split)
    # rate tables (time_only, stage_only)
    time_bin: int = SAMPLE_EVERY  # env steps per clock bin: one bin per sample
    prior_count: float = 2.0  # pseudo-samples at the overall training rate in every bin: a bin seen once is not 0 or 1
    # MLPs (action_only, state_action_mlp, ood_rnd)
    window: int = 8  # samples in action_only's window: the verifier's 8 (16 env steps)
    hidden: tuple[int, ...] = (64, 64)
    epochs: int = 30
    batch: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    # out-of-distribution scores (ood_mahalanobis, ood_rnd)
    shrinkage: float | None = None  # covariance shrinkage intensity in [0, 1]; None: Ledoit-Wolf's estimate
    ridge: float = 1e-6  # added to the shrunk covariance's diagonal: keeps it invertible whatever the data
    rnd_dim: int = 32  # output size of RND's target and predictor networks

    def __post_init__(self):
        bad = []
        if self.time_bin < 1:
            bad.append(f"time_bin={self.time_bin} (need >= 1 env step)")
        if self.prior_count < 0:
            bad.append(f"prior_count={self.prior_count} (need >= 0)")
        if self.window < 1:
            bad.append(f"window={self.window} (need >= 1 sample)")
        if not self.hidden or min(self.hidden) < 1:
            bad.append(f"hidden={self.hidden} (need one or more layer sizes >= 1)")
        if self.epochs < 1 or self.batch < 1 or self.lr <= 0 or self.weight_decay < 0:
            bad.append(f"epochs={self.epochs}, batch={self.batch}, lr={self.lr}, weight_decay={self.weight_decay}")
        if self.shrinkage is not None and not 0 <= self.shrinkage <= 1:
            bad.append(f"shrinkage={self.shrinkage} (need a fraction in [0, 1], or None for Ledoit-Wolf)")
        if self.ridge < 0 or self.rnd_dim < 1:
            bad.append(f"ridge={self.ridge}, rnd_dim={self.rnd_dim} (need ridge >= 0, rnd_dim >= 1)")
        if bad:
            raise ValueError("bad baseline configuration: " + "; ".join(bad))


class Baseline(Protocol):
    name: str

    def fit(self, train: Part, val: Part | None = None) -> Baseline: ...

    def score(self, part: Part) -> np.ndarray: ...

    def info(self) -> dict: ...


# ---- per-sample columns of a part ----------------------------------------------------------------


def episode_column(part: Part, field: str) -> np.ndarray:
    """(N,) an `Episode` array (`t`, `stage`, `failure`) in `part.table`'s row order."""
    cols = [getattr(e, field) for e in part.episodes]
    out = np.concatenate(cols) if cols else np.zeros(0, np.int64)
    if len(out) != len(part.table):
        raise ValueError(
            f"episodes hold {len(out)} samples of {field!r} but the part's table has {len(part.table)} rows; "
            "build the part with train.dataset.make_part"
        )
    return out


def window_rows(offsets: np.ndarray, window: int) -> np.ndarray:
    """(E + 1,) episode offsets -> (N, window) rows i - window + 1 .. i of each sample's episode,
    the episode's first row repeated in front (edge padding: no zeros that would mark the start)."""
    back = np.arange(window) - (window - 1)
    blocks = [o + np.maximum(np.arange(n)[:, None] + back[None], 0) for o, n in zip(offsets[:-1], np.diff(offsets))]
    return np.concatenate(blocks).astype(np.int64) if blocks else np.zeros((0, window), np.int64)


def safe_samples(part: Part) -> np.ndarray:
    """(N,) bool: negatives (risk 0) of successful episodes, the in-distribution reference."""
    success = np.array([e.success for e in part.episodes], bool)
    return (part.risk == 0) & success[part.episode] if len(success) else np.zeros(len(part.risk), bool)


def _normalizer(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Training mean / std (floored, as train.dataset.make_splits) of (N, D) inputs."""
    return x.mean(axis=0), np.maximum(x.std(axis=0), STD_FLOOR)


# ---- rate tables: time_only, stage_only ----------------------------------------------------------


class RateTable:
    """Training positive rate per key of a sample; keys never seen in training get the overall rate.
    Every rate is smoothed toward the overall rate by `prior_count` pseudo-samples."""

    name = "rate_table"

    def __init__(self, cfg: BaselineConfig = BaselineConfig()):
        self.cfg = cfg
        self.rates: dict[int, float] = {}
        self.base = math.nan

    def keys(self, part: Part) -> np.ndarray:
        raise NotImplementedError

    def fit(self, train: Part, val: Part | None = None) -> RateTable:
        del val  # nothing to select
        lab = train.risk >= 0
        y, k = train.risk[lab].astype(np.float64), self.keys(train)[lab]
        self.base = float(y.mean())
        m = self.cfg.prior_count
        self.rates = {}
        for key in np.unique(k):
            sel = y[k == key]
            self.rates[int(key)] = float((sel.sum() + m * self.base) / (len(sel) + m))
        return self

    def score(self, part: Part) -> np.ndarray:
        return np.array([self.rates.get(int(k), self.base) for k in self.keys(part)], np.float64)

    def info(self) -> dict:
        return {"base_rate": self.base, "bins": len(self.rates)}


class TimeOnly(RateTable):
    """The clock: the sample's env step in bins of `time_bin`; steps past the last training bin
    take that bin's rate. Absolute steps, not a fraction of the episode: its length is unknown online."""

    name = "time_only"

    def __init__(self, cfg: BaselineConfig = BaselineConfig()):
        super().__init__(cfg)
        self.last: int | None = None  # the last training bin; None while fitting

    def fit(self, train: Part, val: Part | None = None) -> TimeOnly:
        self.last = None
        super().fit(train, val)
        self.last = max(self.rates, default=0)
        return self

    def keys(self, part: Part) -> np.ndarray:
        b = episode_column(part, "t").astype(np.int64) // self.cfg.time_bin
        return b if self.last is None else np.minimum(b, self.last)

    def info(self) -> dict:
        return {**super().info(), "time_bin": self.cfg.time_bin}


class StageOnly(RateTable):
    """The teacher's stage at the sample (`Episode.stage`, not `Part.stage`, which folds SUCCESS and
    UNKNOWN_FAILURE into -1): each value its own bin."""

    name = "stage_only"

    def keys(self, part: Part) -> np.ndarray:
        return episode_column(part, "stage").astype(np.int64)

    def info(self) -> dict:
        return {**super().info(), "rates": {str(k): v for k, v in sorted(self.rates.items())}}


# ---- MLPs: action_only, state_action_mlp ---------------------------------------------------------


class MLP(nnx.Module):
    """(B, D) -> (B, out): ReLU hidden layers, linear output; (B,) when out is 1 (a risk logit)."""

    def __init__(self, din: int, hidden: tuple[int, ...], out: int = 1, *, rngs: nnx.Rngs):
        sizes = (din, *hidden)
        self.hidden = nnx.List([nnx.Linear(a, b, rngs=rngs) for a, b in zip(sizes[:-1], sizes[1:])])
        self.head = nnx.Linear(sizes[-1], out, rngs=rngs)
        self.out = out

    def __call__(self, x: jax.Array) -> jax.Array:
        for layer in self.hidden:
            x = jax.nn.relu(layer(x))
        y = self.head(x)
        return y[..., 0] if self.out == 1 else y


def fit_model(model: nnx.Module, loss, x, y, val, cfg: BaselineConfig) -> tuple[nnx.Module, list[dict]]:
    """Trains `model` on inputs x (N, D), targets y (N, ...) with `loss(model_output, y) -> scalar`,
    AdamW, `cfg.epochs` epochs of shuffled batches of `cfg.batch` (the last wrapped around, so every
    batch has one shape); keeps the weights of the epoch with the lowest loss on `val` = (x, y), or
    the last epoch's where `val` is None or empty. -> the model, one log row per epoch."""
    graphdef, params = nnx.split(model)
    tx = optax.adamw(cfg.lr, weight_decay=cfg.weight_decay)
    objective = lambda p, xb, yb: loss(nnx.merge(graphdef, p)(xb), yb)

    @jax.jit
    def epoch(params, opt_state, xb, yb):  # xb (n_batches, batch, D): one compiled call per epoch
        def step(carry, batch):
            p, s = carry
            value, grads = jax.value_and_grad(objective)(p, *batch)
            updates, s = tx.update(grads, s, p)
            return (optax.apply_updates(p, updates), s), value

        (params, opt_state), values = jax.lax.scan(step, (params, opt_state), (xb, yb))
        return params, opt_state, values.mean()

    evaluate_loss = jax.jit(objective)
    rng = np.random.default_rng(cfg.seed)
    x, y = np.asarray(x, np.float32), np.asarray(y, np.float32)
    n_batches = max(1, math.ceil(len(x) / cfg.batch))
    use_val = val is not None and len(val[0]) > 0
    opt_state, best, best_loss, log = tx.init(params), params, math.inf, []
    for e in range(1, cfg.epochs + 1):
        order = np.resize(rng.permutation(len(x)), n_batches * cfg.batch).reshape(n_batches, cfg.batch)
        params, opt_state, train_loss = epoch(params, opt_state, jnp.asarray(x[order]), jnp.asarray(y[order]))
        row = {"epoch": e, "train_loss": float(train_loss)}
        if use_val:
            row["val_loss"] = float(evaluate_loss(params, jnp.asarray(val[0], jnp.float32), jnp.asarray(val[1])))
            if row["val_loss"] < best_loss:
                best, best_loss = params, row["val_loss"]
        else:
            best = params
        log.append(row)
    return nnx.merge(graphdef, best), log


def best_epoch(log: list[dict]) -> int | None:
    """The epoch `fit_model` kept: the first with the lowest validation loss, else the last."""
    if not log:
        return None
    if "val_loss" not in log[0]:
        return log[-1]["epoch"]
    return min(log, key=lambda r: r["val_loss"])["epoch"]


def weighted_bce(pos_weight: float):
    """-> loss(logit (B,), y (B,) in {0, 1}): mean BCE with positives weighted by `pos_weight`."""

    def loss(logit, y):
        w = jnp.where(y > 0, pos_weight, 1.0)
        return (w * optax.sigmoid_binary_cross_entropy(logit, y)).mean()

    return loss


@functools.partial(jax.jit, static_argnums=0)
def _apply(graphdef, params, x):
    return nnx.merge(graphdef, params)(x)


def _predict(model: nnx.Module, x: np.ndarray) -> np.ndarray:
    """(N, D) -> the model's outputs, as NumPy."""
    return np.asarray(_apply(*nnx.split(model), jnp.asarray(x, jnp.float32)))


class MLPProbe:
    """An MLP classifier on per-sample inputs `inputs(part)` (N, D), normalised with the training
    part's mean / std; score: the risk probability (float64, so that few scores saturate into ties)."""

    name = "mlp_probe"

    def __init__(self, cfg: BaselineConfig = BaselineConfig()):
        self.cfg = cfg
        self.model: MLP | None = None
        self.log: list[dict] = []

    def inputs(self, part: Part) -> np.ndarray:
        raise NotImplementedError

    def fit(self, train: Part, val: Part | None = None) -> MLPProbe:
        x = self.inputs(train)
        self.mean, self.std = _normalizer(x)
        z = ((x - self.mean) / self.std).astype(np.float32)
        lab = train.risk >= 0
        y = train.risk[lab].astype(np.float32)
        pos = float(y.sum())
        self.pos_weight = (len(y) - pos) / pos if pos else 1.0  # negatives / positives
        vdata = None
        if val is not None:
            vl = val.risk >= 0
            vdata = (self._normalized(val)[vl], val.risk[vl].astype(np.float32))
        model = MLP(x.shape[1], self.cfg.hidden, rngs=nnx.Rngs(self.cfg.seed))
        self.model, self.log = fit_model(model, weighted_bce(self.pos_weight), z[lab], y, vdata, self.cfg)
        return self

    def _normalized(self, part: Part) -> np.ndarray:
        return ((self.inputs(part) - self.mean) / self.std).astype(np.float32)

    def score(self, part: Part) -> np.ndarray:
        if self.model is None:
            raise RuntimeError(f"{self.name}: call fit(train) before score(part)")
        logit = _predict(self.model, self._normalized(part)).astype(np.float64)
        return 1.0 / (1.0 + np.exp(-logit))

    def info(self) -> dict:
        return {"pos_weight": self.pos_weight, "best_epoch": best_epoch(self.log), "log": self.log}


class ActionOnly(MLPProbe):
    """ActProbe-like: the executed actions of the last `window` samples (N, window * 7), oldest first."""

    name = "action_only"

    def inputs(self, part: Part) -> np.ndarray:
        rows = window_rows(part.offsets, self.cfg.window)
        return part.table[rows][..., ACTION].reshape(len(rows), -1)


class StateActionMLP(MLPProbe):
    """The current sample's state and action (N, 15)."""

    name = "state_action_mlp"

    def inputs(self, part: Part) -> np.ndarray:
        return part.table[:, STATE_ACTION]


# ---- out-of-distribution scores: ood_mahalanobis, ood_rnd ----------------------------------------


def ledoit_wolf(x: np.ndarray) -> tuple[np.ndarray, float]:
    """Centred samples (n, p) -> (shrunk covariance (p, p), intensity s):
    (1 - s) S + s (tr S / p) I with S = x^T x / n and Ledoit & Wolf's (2004) estimate of the
    intensity that minimises the expected Frobenius error, s = min(b2, d2) / d2, where
    d2 = ||S - (tr S / p) I||^2 and b2 = sum_k ||x_k x_k^T - S||^2 / n^2 (scikit-learn's estimator)."""
    x = np.asarray(x, np.float64)
    n, p = x.shape
    s = x.T @ x / n
    mu = np.trace(s) / p
    d2 = float(((s - mu * np.eye(p)) ** 2).sum())
    b2 = float(((x**2).sum(1) ** 2).sum() / n - (s**2).sum()) / n  # sum_k ||x_k||^4 / n - ||S||^2, over n
    shrink = 1.0 if d2 == 0 else min(b2, d2) / d2
    return (1 - shrink) * s + shrink * mu * np.eye(p), float(shrink)


class _ImageOOD:
    """Shared by the OOD scores: the 108 image features, normalised with the training part's mean /
    std, and the reference samples (negatives of successful training episodes; all training
    negatives if no training episode succeeded, as `info()["fit_on"]` records)."""

    def __init__(self, cfg: BaselineConfig = BaselineConfig()):
        self.cfg = cfg
        self.fit_on = ""
        self.n_fit = 0

    def _normalized(self, part: Part) -> np.ndarray:
        return (part.table[:, :VISUAL_DIM] - self.mean) / self.std

    def _reference(self, train: Part) -> np.ndarray:
        self.mean, self.std = _normalizer(train.table[:, :VISUAL_DIM])
        ref = safe_samples(train)
        self.fit_on = "negatives of successful episodes"
        if not ref.any():
            ref = train.risk == 0
            self.fit_on = "all negatives (no successful training episode has a negative sample)"
        if not ref.any():
            raise ValueError(
                f"{self.name}: the training split has no negative (risk 0) sample to fit the in-distribution "
                "reference on; collect longer or more successful episodes"
            )
        self.n_fit = int(ref.sum())
        return self._normalized(train)[ref]


class OODMahalanobis(_ImageOOD):
    """Distance sqrt((z - m)^T C^-1 (z - m)) of normalised image features z to the reference Gaussian
    (m, C), C shrunk (`ledoit_wolf` or the fixed `cfg.shrinkage`) plus `cfg.ridge` I."""

    name = "ood_mahalanobis"

    def fit(self, train: Part, val: Part | None = None) -> OODMahalanobis:
        del val  # nothing to select
        z = self._reference(train).astype(np.float64)
        self.center = z.mean(axis=0)
        d = z - self.center
        if self.cfg.shrinkage is None:
            cov, self.shrinkage = ledoit_wolf(d)
        else:
            s, self.shrinkage = d.T @ d / len(d), self.cfg.shrinkage
            cov = (1 - self.shrinkage) * s + self.shrinkage * np.trace(s) / len(s) * np.eye(len(s))
        self.precision = np.linalg.inv(cov + self.cfg.ridge * np.eye(len(cov)))
        return self

    def score(self, part: Part) -> np.ndarray:
        d = self._normalized(part).astype(np.float64) - self.center
        return np.sqrt(np.maximum(np.einsum("ni,ij,nj->n", d, self.precision, d), 0.0))

    def info(self) -> dict:
        return {"fit_on": self.fit_on, "n_fit": self.n_fit, "shrinkage": self.shrinkage, "ridge": self.cfg.ridge}


class OODRND(_ImageOOD):
    """Random network distillation: a predictor MLP trained (MSE) to match a fixed, randomly
    initialised target MLP on the reference samples; score: the squared error, mean over outputs.
    The epoch kept is the one with the lowest error on validation's reference samples."""

    name = "ood_rnd"

    def fit(self, train: Part, val: Part | None = None) -> OODRND:
        z = self._reference(train).astype(np.float32)
        cfg = self.cfg
        self.target = MLP(
            VISUAL_DIM, cfg.hidden, cfg.rnd_dim, rngs=nnx.Rngs(cfg.seed + 1)
        )  # another seed than the predictor's
        vdata = None
        if val is not None:
            zv = self._normalized(val)[safe_samples(val)].astype(np.float32)
            vdata = (zv, _predict(self.target, zv))
        mse = lambda out, y: ((out - y) ** 2).mean()
        predictor = MLP(VISUAL_DIM, cfg.hidden, cfg.rnd_dim, rngs=nnx.Rngs(cfg.seed))
        self.predictor, self.log = fit_model(predictor, mse, z, _predict(self.target, z), vdata, cfg)
        return self

    def score(self, part: Part) -> np.ndarray:
        z = self._normalized(part).astype(np.float32)
        err = (_predict(self.predictor, z) - _predict(self.target, z)).astype(np.float64)
        return (err**2).mean(axis=1)

    def info(self) -> dict:
        return {"fit_on": self.fit_on, "n_fit": self.n_fit, "best_epoch": best_epoch(self.log), "log": self.log}


# ---- registry and evaluation ---------------------------------------------------------------------

BASELINES: dict[str, type] = {
    "time_only": TimeOnly,
    "stage_only": StageOnly,
    "action_only": ActionOnly,
    "state_action_mlp": StateActionMLP,
    "ood_mahalanobis": OODMahalanobis,
    "ood_rnd": OODRND,
}
TITLES = {
    "time_only": "Time only (clock)",
    "stage_only": "Stage only (teacher stage)",
    "action_only": "Action window MLP (ActProbe-like)",
    "state_action_mlp": "State-action MLP",
    "ood_mahalanobis": "OOD: Mahalanobis (image features)",
    "ood_rnd": "OOD: RND (image features)",
}


def make(name: str, cfg: BaselineConfig = BaselineConfig()) -> Baseline:
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}")
    return BASELINES[name](cfg)


def parse_only(text: str) -> list[str]:
    """'a,b' -> ['a', 'b'] (order kept, repeats dropped); ValueError naming the known baselines."""
    names = list(dict.fromkeys(s.strip() for s in text.split(",") if s.strip()))
    unknown = [n for n in names if n not in BASELINES]
    if unknown or not names:
        raise ValueError(
            f"--only {text!r}: unknown baseline(s) {unknown or '(none given)'}; choose from {', '.join(BASELINES)}"
        )
    return names


def evaluate(baseline: Baseline, splits: Splits) -> dict:
    """Fits `baseline` on train (validation for model selection), picks the best-F1 threshold on the
    labelled validation samples, and reports the labelled test samples at it."""
    t0 = time.time()
    baseline.fit(splits.train, splits.val)
    fit_s = time.time() - t0
    va, te = splits.val, splits.test
    lv, lt = va.risk >= 0, te.risk >= 0
    sv = baseline.score(va)[lv]
    threshold, val_f1 = metrics.best_f1_threshold(va.risk[lv], sv)
    return {
        "name": baseline.name,
        "threshold": threshold,
        "val_f1_at_threshold": val_f1,
        "val_auroc": metrics.roc_auc(va.risk[lv], sv) if lv.any() else math.nan,
        "val_auprc": metrics.average_precision(va.risk[lv], sv) if lv.any() else math.nan,
        "test": metrics.binary_report(te.risk[lt], baseline.score(te)[lt], threshold),
        "fit_seconds": round(fit_s, 2),
        "details": baseline.info(),
    }


# ---- tables --------------------------------------------------------------------------------------


def baselines_markdown(report: dict) -> str:
    rows = {TITLES[k]: r["test"] for k, r in report["baselines"].items()}
    if report.get("verifier"):
        rows[f"Learned verifier ({report['verifier']['model']})"] = report["verifier"]["test"]
    best = max((m["f1"] for m in rows.values()), default=math.nan)
    ep = report["episodes"]
    return (
        "# Baselines (test samples; best F1 in bold)\n\n"
        f"Data `{report['data']}`: {ep['train']} / {ep['val']} / {ep['test']} episodes (train / val / test), "
        f"split seed {report['seed']}; labels: failure within {report['horizon']} env steps positive, farther "
        f"than {report['exclusion']} negative, between excluded. Thresholds: best F1 on validation samples.\n\n"
        + HEADER.format("Detector")
        + "".join(table_row(t, m, bold_f1=m["f1"] == best) for t, m in rows.items())
    )


# ---- command line --------------------------------------------------------------------------------


def parse_args(argv):
    d, w = BaselineConfig(), WindowConfig()
    ap = cli.parser(__doc__)
    ap.add_argument("--data", required=True, help="train.collect folder")
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--only", default=",".join(BASELINES), help=f"comma-separated subset of {', '.join(BASELINES)}")
    for f in dataclasses.fields(BaselineConfig):
        if isinstance(getattr(d, f.name), (int, float)):
            ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name))
    ap.add_argument("--hidden", default=",".join(map(str, d.hidden)), help="MLP hidden layer sizes, e.g. 64,64")
    ap.add_argument("--shrinkage", type=float, default=None, help="fixed covariance shrinkage; default Ledoit-Wolf")
    ap.add_argument("--labels", default=w.labels, help="risk label rule (as train.verifier)")
    ap.add_argument("--horizon", type=int, default=w.horizon, help="env steps (as train.verifier)")
    ap.add_argument("--exclusion", type=int, default=w.exclusion, help="env steps (as train.verifier)")
    ap.add_argument("--split-by", default=w.split_by, help="episode, seed or task (as train.verifier)")
    ap.add_argument("--test-tasks", default="", help="--split-by task: held-out tasks (as train.verifier)")
    ap.add_argument("--verifier", default=None, help="a train.verifier metrics.json: its test row joins the table")
    return ap.parse_args(argv)


def _read_verifier(path: str) -> dict:
    try:
        with open(path) as f:
            r = json.load(f)
        test = {c: float(r["test"][c]) for c in COLUMNS}
    except FileNotFoundError:
        raise
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(
            f"--verifier {path}: not a train.verifier metrics.json with test {list(COLUMNS)} ({type(e).__name__}: {e})"
        ) from e
    return {"path": path, "model": str(r.get("model", "?")), "mask": r.get("mask"), "test": test}


@cli.command
def main(argv=None) -> int:
    args = parse_args(argv)
    t0 = time.time()
    with cli.bad_input():
        names = parse_only(args.only)
        try:
            hidden = tuple(int(h) for h in args.hidden.split(","))
        except ValueError as e:
            raise ValueError(f"--hidden {args.hidden!r}: pass layer sizes like 64,64") from e
        fields = {f.name for f in dataclasses.fields(BaselineConfig)}
        cfg = BaselineConfig(**{**{k: v for k, v in vars(args).items() if k in fields}, "hidden": hidden})
        from train import verifier as tv

        wcfg = tv.window_config(
            tv.TrainConfig(
                labels=args.labels,
                horizon=args.horizon,
                exclusion=args.exclusion,
                split_by=args.split_by,
                test_tasks=args.test_tasks,
                seed=args.seed,
            )
        )
        verifier = _read_verifier(args.verifier) if args.verifier else None
        data = make_splits(read_collection(args.data), wcfg)
    os.makedirs(args.out, exist_ok=True)
    results = {n: evaluate(make(n, cfg), data) for n in names}
    report = {
        "data": args.data,
        "seed": args.seed,
        "labels": wcfg.labels,
        "horizon": wcfg.horizon,
        "exclusion": wcfg.exclusion,
        "split_by": wcfg.split_by,
        "episodes": {k: len(getattr(data, k).episodes) for k in ("train", "val", "test")},
        "config": dataclasses.asdict(cfg),
        "baselines": results,
        "verifier": verifier,
    }
    with open(os.path.join(args.out, "baselines.json"), "w") as f:
        json.dump(report, f, indent=1)
    with open(os.path.join(args.out, "baselines.md"), "w") as f:
        f.write(baselines_markdown(report))
    cli.emit(
        {
            "out": args.out,
            "test": {n: {c: r["test"][c] for c in COLUMNS} for n, r in results.items()},
            "seconds": round(time.time() - t0, 1),
        }
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
