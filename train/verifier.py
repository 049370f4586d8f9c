"""Train the Learned Verifier on a `train.collect` folder, choose its threshold and gate on
validation, and report test metrics.

    python -m train.verifier --data data/verifier/object --out runs/object [--epochs 30] [--model gru]
        [--batch 32] [--lr 1e-3] [--weight-decay 1e-4] [--seed 0] [--mask full] [--ablations]
    python -m train.verifier --data D --out R --labels onset --split-by seed --objective sequences \
        --class-weight balanced --select loss --patience 5 --temperature      # trained as deployed

The paper's protocol by default: episode-disjoint 60/20/20 split (seeded), windows of 8 samples
(2 env steps apart), label 1 if a teacher failure is within 10 env steps, 0 if farther than 20,
excluded between (train.dataset, `--labels horizon`). Loss: BCE on the risk logit of each window's
last sample over non-excluded windows, plus cross-entropy of the stage head over windows whose
stage is APPROACH .. PLACE. AdamW. The best epoch is the one with the highest validation AUPRC
(the threshold-free measure of the rare positive class; validation loss where validation has no
positive window); its weights are saved.

Trained as deployed instead: `--labels onset` (positives from an observable failure onset until
recovery, train.dataset), `--split-by seed|task` (held-out perturbation seeds, or whole tasks:
`--test-tasks 8,9`), `--objective sequences` (batches of whole episodes from a zero carry, the loss
at every sample, as the monitor streams them online: no windows, no edge padding),
`--class-weight balanced` (positives weighted by the training split's negatives / positives),
`--select loss` (the epoch with the lowest validation loss; `--patience N` stops after N epochs
without improvement), `--temperature` (one temperature fitted on validation by NLL and folded
into the risk head's weights, so the checkpoint's probabilities are calibrated as saved).

On validation, then fixed: the offline detector threshold (best positive F1 over validation
windows) and the gate (tau, k, cooldown, interval) by a grid simulated with `corrector.gate` over
whole validation episodes, run as online (the verifier streamed from each episode's start). The grid
objective is the F1 of trigger precision (a trigger within `tolerance` = 20 env steps, before or
after, of a teacher failure event is correct) and event recall (events with a correct trigger);
ties go to higher precision, then to the defaults (tau 0.40, k 4, cooldown 10, interval 2).

Writes to --out: checkpoint/ (Orbax + verifier.json: model, config, normalisation, threshold,
gate), metrics.json, metrics.md (the paper's table), train_log.json. --ablations trains the five
input configurations (single frame, agent view only, vision only, state-action only, temporal +
fusion) into --out/<mask>/ and writes ablation.json and ablation.md. Prints one JSON line last.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm import tqdm

from corrector import calibrate, checkpoint, gate, learned, metrics, verifiers
from corrector.gate import SAMPLE_EVERY, GateConfig
from corrector.verifier import MASK_TITLES, MASKS, Inputs, mask_named, probabilities
from envs_mjx import cli
from train.dataset import DatasetError, Part, Splits, WindowConfig, make_splits, read_collection

EVAL_BATCH = 1024  # windows per evaluation call (fixed, so it compiles once)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    data: str = ""  # a train.collect folder
    out: str = ""  # run folder (created)
    model: str = "gru"  # registered verifier variant (corrector.verifiers), or package.module:name
    mask: str = "full"  # input configuration (corrector.verifier.MASKS)
    epochs: int = 30
    batch: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0  # split permutation, initialisation and shuffling
    window: int = 8  # samples
    horizon: int = 10  # env steps
    exclusion: int = 20  # env steps
    stage_weight: float = 1.0  # stage cross-entropy relative to the risk BCE
    labels: str = "horizon"  # train.dataset.LABEL_RULES
    split_by: str = "episode"  # train.dataset.SPLITS
    test_tasks: str = ""  # --split-by task: held-out tasks, comma-separated (empty: drawn with the seed)
    objective: str = "windows"  # OBJECTIVES
    class_weight: str = "none"  # CLASS_WEIGHTS
    select: str = "auprc"  # SELECT: the epoch kept
    patience: int = 0  # epochs without a better validation score before stopping (0: run all epochs)
    temperature: bool = False  # fit a temperature on validation and fold it into the risk head
    alarm: str = "grid"  # ALARMS: how the gate's threshold is set on validation
    alpha: float = calibrate.ALPHA  # --alarm conformal / band: false-alarm rate allowed on successful episodes
    bootstrap: int = metrics.BOOTSTRAP_RESAMPLES  # seed-clustered resamples for the test intervals
    latency_calls: int = 1000  # online steps timed for the latency figure
    ablations: bool = False


OBJECTIVES = ("windows", "sequences")  # the paper's last-sample window loss, or whole episodes as deployed
CLASS_WEIGHTS = ("none", "balanced")  # balanced: positives weighted by negatives / positives (training split)
SELECT = ("auprc", "loss")  # highest validation AUPRC, or lowest validation loss
SELECT_TITLES = {"auprc": "AUPRC", "loss": "loss"}
# grid: the best trigger F1 of a (tau, k, cooldown, interval) grid; paper: tau 0.40, k 4, cooldown 10;
# conformal: the paper's k / cooldown / interval with tau set so that at most alpha of successful
# validation episodes trigger; band: a time-indexed conformal band (corrector.calibrate) the gate reads.
ALARMS = ("grid", "paper", "conformal", "band")
TEMPERATURES = np.exp(np.linspace(np.log(0.05), np.log(20.0), 401))  # candidates, log-spaced


@dataclasses.dataclass(frozen=True)
class GateGrid:
    tau: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    k: tuple[int, ...] = (1, 2, 3, 4, 6)
    cooldown: tuple[int, ...] = (5, 10, 20)  # samples
    interval: tuple[int, ...] = (2, 4)  # env steps
    tolerance: int = 20  # env steps: a trigger this close to a failure event is correct

    def configs(self):
        for tau, k, c, i in itertools.product(self.tau, self.k, self.cooldown, self.interval):
            yield GateConfig(tau=tau, k=k, cooldown=c, interval=i)


# ---- model steps ---------------------------------------------------------------------------------


def label_loss(risk_logit, stage_logits, risk, stage, stage_weight, pos_weight=1.0):
    """Logits (...), (..., 5) and their labels risk (...) 1/0/-1, stage (...) 0..4/-1 ->
    (loss, (risk BCE, stage CE)), each averaged over the samples that carry its label; positives'
    BCE weighted by `pos_weight` (the risk average divides by the weighted count)."""
    rm, sm = (risk >= 0).astype(jnp.float32), (stage >= 0).astype(jnp.float32)
    y = jnp.clip(risk, 0, 1).astype(jnp.float32)
    w = rm * jnp.where(y > 0, pos_weight, 1.0)
    bce = optax.sigmoid_binary_cross_entropy(risk_logit, y)
    ce = optax.softmax_cross_entropy_with_integer_labels(stage_logits, jnp.clip(stage, 0))
    risk_loss = (bce * w).sum() / jnp.maximum(w.sum(), 1.0)
    stage_loss = (ce * sm).sum() / jnp.maximum(sm.sum(), 1.0)
    return risk_loss + stage_weight * stage_loss, (risk_loss, stage_loss)


def window_loss(model, x: Inputs, risk, stage, stage_weight, pos_weight=1.0):
    """Windows x (B, W, ...), risk (B,), stage (B,): `label_loss` on each window's last sample."""
    risk_logit, stage_logits = model(x)
    return label_loss(risk_logit[:, -1], stage_logits[:, -1], risk, stage, stage_weight, pos_weight)


def sequence_loss(model, x: Inputs, risk, stage, stage_weight, pos_weight=1.0):
    """Whole episodes x (B, T, ...) from the model's zero carry, risk (B, T), stage (B, T) (-1 past
    an episode's end): `label_loss` at every sample, as the verifier runs online."""
    return label_loss(*model(x), risk, stage, stage_weight, pos_weight)


@nnx.jit
def train_step(model, optimizer, table, index, risk, stage, stage_weight, pos_weight=1.0):
    """One AdamW step on the windows `index` (B, W) (rows of `table` (N, 123))."""
    grad_fn = nnx.value_and_grad(
        lambda m: window_loss(m, Inputs.split(table[index]), risk, stage, stage_weight, pos_weight), has_aux=True
    )
    (loss, parts), grads = grad_fn(model)
    optimizer.update(model, grads)
    return loss, parts


@nnx.jit
def sequence_step(model, optimizer, seq, risk, stage, stage_weight, pos_weight):
    """One AdamW step on whole episodes seq (B, T, 123), risk / stage (B, T)."""
    grad_fn = nnx.value_and_grad(
        lambda m: sequence_loss(m, Inputs.split(seq), risk, stage, stage_weight, pos_weight), has_aux=True
    )
    (loss, parts), grads = grad_fn(model)
    optimizer.update(model, grads)
    return loss, parts


@nnx.jit
def eval_windows(model, table, index):
    """-> risk probability (B,), stage probabilities (B, 5) at each window's last sample."""
    r, s = model(Inputs.split(table[index]))
    return probabilities(r[:, -1], s[:, -1])


@nnx.jit
def eval_sequences(model, seq):
    """(E, T, 123) whole episodes -> risk (E, T), stage probabilities (E, T, 5), as streamed online."""
    return probabilities(*model(Inputs.split(seq)))


@nnx.jit
def sequence_logits(model, seq):
    """(E, T, 123) whole episodes -> risk logits (E, T), as streamed online."""
    return model(Inputs.split(seq))[0]


def fit_temperature(logits: np.ndarray, y: np.ndarray) -> float:
    """The temperature T (risk probability sigmoid(logit / T)) of least BCE on labelled samples
    logits (M,), y (M,) in {0, 1}, over `TEMPERATURES`; 1.0 without both classes."""
    logits, y = np.asarray(logits, np.float64), np.asarray(y, np.float64)
    if y.min(initial=1) == y.max(initial=0):
        return 1.0
    z = logits[None] / TEMPERATURES[:, None]
    nll = (np.logaddexp(0.0, z) - y[None] * z).mean(axis=1)  # BCE of sigmoid(z), stable
    return float(TEMPERATURES[int(np.argmin(nll))])


def fold_temperature(model, temperature: float) -> None:
    """Divides the risk head's weights and bias by `temperature`: the logit becomes logit / T, so
    the saved model (and the online monitor) gives calibrated probabilities."""
    head = model.heads.risk
    head.kernel[...] = head.kernel[...] / temperature
    head.bias[...] = head.bias[...] / temperature


def predict_windows(model, part: Part) -> tuple[np.ndarray, np.ndarray]:
    """-> risk probability (N,), stage probabilities (N, 5) for every window of `part`."""
    table = jnp.asarray(part.table)
    n = len(part.index)
    risk, stage = np.zeros(n, np.float32), np.zeros((n, 5), np.float32)
    for a in range(0, n, EVAL_BATCH):
        idx = part.index[a : a + EVAL_BATCH]
        pad = EVAL_BATCH - len(idx)
        r, s = eval_windows(model, table, jnp.asarray(np.pad(idx, ((0, pad), (0, 0)))))
        risk[a : a + len(idx)], stage[a : a + len(idx)] = np.asarray(r)[: len(idx)], np.asarray(s)[: len(idx)]
    return risk, stage


def predict_streaming(model, part: Part):
    """Per-sample outputs of the verifier run online over whole episodes, in `part`'s row order:
    risk (N,), stage probabilities (N, 5); and per episode the padded (E, T) risk / (E, T, 5) stage."""
    seq, lengths = part.sequences()
    r, s = eval_sequences(model, jnp.asarray(seq))
    r, s = np.asarray(r), np.asarray(s)
    valid = np.arange(seq.shape[1])[None] < lengths[:, None]
    return r[valid], s[valid], r, s


# ---- the gate, offline ---------------------------------------------------------------------------


def simulate_gate(
    cfg: GateConfig, risk: np.ndarray, stage_probs: np.ndarray, t: np.ndarray, lengths: np.ndarray
) -> list[list[int]]:
    """`corrector.gate` over E episodes at once, as the loop drives it: risk (E, T), stage_probs
    (E, T, 5), t (T,) env step of each sample (one clock for all, as train.collect records them),
    lengths (E,). The gate sees sample j where t[j] % interval == 0; triggers past an episode's end
    are dropped. -> per episode the env steps at which it triggered."""
    state = gate.init(risk.shape[0])
    fired: list[list[int]] = [[] for _ in range(risk.shape[0])]
    for j in np.nonzero(t % cfg.interval == 0)[0]:
        state, trig, _ = gate.update(cfg, state, risk[:, j], stage_probs[:, j])
        for i in np.nonzero(np.asarray(trig) & (j < lengths))[0]:
            fired[i].append(int(t[j]))
    return fired


def trigger_scores(fired: list[list[int]], events: list[np.ndarray], tolerance: int) -> dict:
    """Trigger precision (triggers within `tolerance` env steps of an event), event recall (events
    with such a trigger), their F1, and the counts."""
    n_trig = sum(len(f) for f in fired)
    good = sum(sum(bool(len(ev)) and np.abs(ev - x).min() <= tolerance for x in f) for f, ev in zip(fired, events))
    n_ev = sum(len(ev) for ev in events)
    caught = sum(
        sum(bool(len(f)) and np.abs(np.asarray(f) - x).min() <= tolerance for x in ev) for f, ev in zip(fired, events)
    )
    p = good / n_trig if n_trig else 0.0
    r = caught / n_ev if n_ev else 0.0
    return {
        "trigger_precision": p,
        "event_recall": r,
        "f1": 2 * p * r / (p + r) if p + r else 0.0,
        "triggers": n_trig,
        "events": n_ev,
        "episodes": len(fired),
        "episodes_triggered": sum(bool(f) for f in fired),
    }


def _episode_arrays(part: Part):
    """-> the common sample clock (T_max,), lengths (E,), failure event env steps per episode."""
    lengths = np.diff(part.offsets)
    t = SAMPLE_EVERY * np.arange(1, int(lengths.max()) + 1)
    for ep in part.episodes:
        if not np.array_equal(ep.t, t[: len(ep.t)]):
            raise DatasetError(
                f"{ep.key}: samples at env steps {ep.t[:4]}...; the gate simulation expects "
                f"{t[:4]}... (every {SAMPLE_EVERY} steps from step {SAMPLE_EVERY})"
            )
    events = [ep.t[ep.failure != 0].astype(np.int64) for ep in part.episodes]
    return t, lengths, events


def choose_gate(risk, stage_probs, part: Part, grid: GateGrid = GateGrid()) -> dict:
    """Best grid point on `part` (validation): {"gate": GateConfig fields, "validation": its scores,
    "default": the default gate's scores}."""
    t, lengths, events = _episode_arrays(part)
    default = GateConfig()
    best, best_key, default_scores = None, None, None
    for cfg in grid.configs():
        s = trigger_scores(simulate_gate(cfg, risk, stage_probs, t, lengths), events, grid.tolerance)
        is_default = cfg == default
        if is_default:
            default_scores = s
        key = (round(s["f1"], 9), round(s["trigger_precision"], 9), is_default)
        if best_key is None or key > best_key:
            best, best_key = (cfg, s), key
    cfg, s = best
    return {
        "gate": {f: getattr(cfg, f) for f in ("tau", "k", "cooldown", "interval")},
        "validation": s,
        "default": default_scores,
        "tolerance": grid.tolerance,
    }


def gate_scores(gate_fields: dict, risk, stage_probs, part: Part, tolerance: int) -> dict:
    t, lengths, events = _episode_arrays(part)
    return trigger_scores(simulate_gate(GateConfig(**gate_fields), risk, stage_probs, t, lengths), events, tolerance)


def k_run_scores(risk: np.ndarray, t: np.ndarray, lengths: np.ndarray, k: int, interval: int) -> np.ndarray:
    """(E, T) risk, (T,) env steps, (E,) lengths -> (E,) the highest tau at which a gate with `k`
    consecutive samples (read every `interval` env steps) would trigger in each episode: the max
    over its gate samples of the min of the last k. -inf for an episode shorter than k gate samples."""
    cols = np.nonzero(t % interval == 0)[0]
    r = np.where(cols[None] < lengths[:, None], risk[:, cols], -np.inf)
    if r.shape[1] < k:
        return np.full(len(risk), -np.inf)
    runs = np.lib.stride_tricks.sliding_window_view(r, k, axis=1).min(axis=-1)
    return runs.max(axis=1)


def choose_alarm(cfg: TrainConfig, risk, stage_probs, part: Part, grid: GateGrid = GateGrid()) -> dict:
    """The gate (and band) of `cfg.alarm` set on `part` (validation) from its streamed risk (E, T):
    {"gate", "band" (dict or None), "validation", "default", "tolerance", "alarm", ...}."""
    if cfg.alarm == "grid":
        return {**choose_gate(risk, stage_probs, part, grid), "band": None, "alarm": "grid"}
    t, lengths, events = _episode_arrays(part)
    ok = np.array([ep.success for ep in part.episodes])
    paper = GateConfig()
    out = {"alarm": cfg.alarm, "band": None, "alpha": cfg.alpha, "calibration_episodes": int(ok.sum())}
    fields = ("tau", "k", "cooldown", "interval")
    if cfg.alarm == "paper":
        gcfg = paper
    elif cfg.alarm == "conformal":
        scores = k_run_scores(risk[ok], t, lengths[ok], paper.k, paper.interval)
        thr = calibrate.conformal_threshold(scores, cfg.alpha)
        out["conformal_threshold"] = thr
        # the gate fires at risk >= tau; the conformal alarm is score > threshold: the next float up
        tau = min(1.0, float(np.nextafter(thr, np.inf))) if np.isfinite(thr) else 1.0
        gcfg = dataclasses.replace(paper, tau=tau)
    else:
        band = calibrate.conformal_band(
            risk[ok],
            np.broadcast_to(t, risk[ok].shape),
            lengths[ok],
            calibrate.BandConfig(alpha=cfg.alpha, seed=cfg.seed),
        )
        out["band"] = band.as_dict()
        gcfg = dataclasses.replace(paper, tau=0.5)  # the gate reads the band's exceedance, 0 or 1
    out["gate"] = {f: getattr(gcfg, f) for f in fields}
    signal = gate_signal(risk, t, out["band"])
    out["validation"] = trigger_scores(simulate_gate(gcfg, signal, stage_probs, t, lengths), events, grid.tolerance)
    out["default"] = trigger_scores(simulate_gate(paper, risk, stage_probs, t, lengths), events, grid.tolerance)
    out["tolerance"] = grid.tolerance
    return out


def gate_signal(risk: np.ndarray, t: np.ndarray, band: dict | None) -> np.ndarray:
    """What the gate reads: the risk (E, T), or with a band its exceedance at env steps t (T,) as 0 / 1."""
    if band is None:
        return risk
    return calibrate.Band.from_dict(band).exceeds(risk, np.broadcast_to(t, risk.shape)).astype(np.float32)


def episode_report(part: Part, risk, samples, threshold: float, alarm: dict, n_boot: int, seed: int = 0) -> dict:
    """Episode-level figures of the streamed verifier on `part` (test): risk (E, T) streamed, samples
    (N,) the same in row order, the chosen alarm. Each with its seed-clustered bootstrap 95% interval
    (`corrector.metrics.bootstrap`, clusters = perturbation seeds): step AUROC and F1 (at
    `threshold`), episode AUROC (running max), false alarms (share of successful episodes with a
    trigger), triggers before the first observable onset, median detection delay after an onset;
    and, without intervals, the early-prefix AUROC (first quarter of the longest episode's steps,
    episodes at least that long) with its episode-length AUROC, and lead times before the end of
    failed episodes."""
    t, lengths, _ = _episode_arrays(part)
    eps = part.episodes
    success = np.array([ep.success for ep in eps])
    onsets = [ep.onsets() for ep in eps]
    gcfg = GateConfig(**alarm["gate"])
    fired = simulate_gate(gcfg, gate_signal(risk, t, alarm.get("band")), np.zeros((*risk.shape, 5)), t, lengths)
    clusters = np.array([ep.seed if ep.seed >= 0 else i for i, ep in enumerate(eps)])
    rows = [np.arange(a, b) for a, b in zip(part.offsets[:-1], part.offsets[1:])]

    def step_rows(idx):
        r = np.concatenate([rows[i] for i in idx])
        return r[part.risk[r] >= 0]

    def safe(fn):
        def wrapped(idx):
            try:
                return fn(np.asarray(idx))
            except ValueError:
                return float("nan")

        return wrapped

    stats = {
        "step_auroc": safe(lambda i: metrics.roc_auc(part.risk[step_rows(i)], samples[step_rows(i)])),
        "step_f1": safe(lambda i: metrics.f1(part.risk[step_rows(i)], samples[step_rows(i)] >= threshold)),
        "episode_auroc": safe(lambda i: metrics.episode_auroc(risk[i], lengths[i], ~success[i])),
        "false_alarm_rate": safe(lambda i: metrics.false_alarm_rate([fired[j] for j in i], success[i])),
        "pre_onset_share": safe(
            lambda i: metrics.pre_onset_share([fired[j] for j in i], [onsets[j] for j in i])["share"]
        ),
        "median_delay_steps": safe(
            lambda i: metrics.detection_summary([fired[j] for j in i], [onsets[j] for j in i])["median"]
        ),
    }
    out = {k: metrics.bootstrap(fn, clusters, n_resamples=n_boot, seed=seed) for k, fn in stats.items()}
    prefix = metrics.early_prefix_steps(int(t[lengths.max() - 1]))
    out["early_prefix"] = metrics.early_prefix_auroc(risk, np.broadcast_to(t, risk.shape), lengths, ~success, prefix)
    out["detection"] = metrics.detection_summary(fired, onsets)
    lead = metrics.lead_times(fired, onsets, t[lengths - 1], ~success)
    out["lead_time_median_steps"] = float(np.nanmedian(lead)) if np.isfinite(lead).any() else float("nan")
    out["episodes"] = {"all": len(eps), "successful": int(success.sum()), "clusters": int(len(np.unique(clusters)))}
    return out


# ---- training ------------------------------------------------------------------------------------


def train_one(cfg: TrainConfig, data: Splits, out: str, mask: str, progress: bool = True) -> dict:
    """Trains one configuration into `out`; returns its metrics dict (also written there)."""
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    model = verifiers.make(cfg.model, seed=cfg.seed, mask=mask, window=cfg.window)
    model.encoder.set_normalization(data.mean, data.std)
    optimizer = nnx.Optimizer(model, optax.adamw(cfg.lr, weight_decay=cfg.weight_decay), wrt=nnx.Param)
    tr = data.train
    pos_weight = positive_weight(tr.risk, cfg.class_weight)
    batches = SequenceBatches(tr) if cfg.objective == "sequences" else WindowBatches(tr)
    evaluate = _evaluate_streaming if cfg.objective == "sequences" else _evaluate_windows
    rng = np.random.default_rng(cfg.seed)
    log, best, best_key, best_epoch, stale = [], None, None, -1, 0
    for epoch in range(1, cfg.epochs + 1):
        bar = tqdm(
            batches.epoch(rng, cfg.batch),
            total=batches.count(cfg.batch),
            desc=f"{mask} epoch {epoch}/{cfg.epochs}",
            unit="batch",
            leave=False,
            disable=not progress,
        )
        losses = []
        for b, batch in enumerate(bar):
            loss, _ = batches.step(model, optimizer, batch, cfg.stage_weight, pos_weight)
            losses.append(loss)
            if b % 50 == 0:
                bar.set_postfix(loss=f"{float(loss):.3f}")
        val = evaluate(model, data.val, pos_weight)
        row = {"epoch": epoch, "train_loss": float(np.mean(jax.device_get(losses))), **val}
        log.append(row)
        if cfg.select == "loss" or math.isnan(val["val_auprc"]):
            key = (-val["val_loss"],)
        else:
            key = (val["val_auprc"], -val["val_loss"])
        if best_key is None or key > best_key:
            best, best_key, best_epoch, stale = jax.tree.map(np.array, nnx.state(model)), key, epoch, 0
        else:
            stale += 1
        if progress:
            tqdm.write(
                f"{mask} epoch {epoch}: train loss {row['train_loss']:.4f}, val loss {val['val_loss']:.4f}, "
                f"val AUPRC {val['val_auprc']:.3f}"
            )
        if cfg.patience and stale >= cfg.patience:
            break
    nnx.update(model, best)
    temperature = 1.0
    if cfg.temperature:
        temperature = calibrate_temperature(model, data.val)
    train_s = time.time() - t0

    # Validation: threshold (windows) and gate (streamed episodes), then fixed.
    val_risk, _ = predict_windows(model, data.val)
    lab = data.val.risk >= 0
    threshold, val_f1 = metrics.best_f1_threshold(data.val.risk[lab], val_risk[lab])
    _, _, v_r, v_s = predict_streaming(model, data.val)
    chosen = choose_alarm(cfg, v_r, v_s, data.val)

    # Test.
    te = data.test
    test = _report(te, *predict_windows(model, te), threshold)
    s_risk, s_stage, e_r, e_s = predict_streaming(model, te)
    streaming = _report(te, s_risk, s_stage, threshold)
    t_te, len_te, ev_te = _episode_arrays(te)
    test_gate = trigger_scores(
        simulate_gate(GateConfig(**chosen["gate"]), gate_signal(e_r, t_te, chosen["band"]), e_s, t_te, len_te),
        ev_te,
        chosen["tolerance"],
    )
    episodes = episode_report(te, e_r, s_risk, threshold, chosen, cfg.bootstrap, cfg.seed)
    latency = learned.step_latency(model, batch=1, calls=cfg.latency_calls)

    meta = {
        "sample_every": SAMPLE_EVERY,
        "threshold": threshold,
        "gate": chosen["gate"],
        "band": chosen["band"],
        "window": cfg.window,
        "horizon": cfg.horizon,
        "exclusion": cfg.exclusion,
        "data": cfg.data,
        "best_epoch": best_epoch,
        "temperature": temperature,
        "labels": cfg.labels,
        "objective": cfg.objective,
    }
    ckpt = checkpoint.save(os.path.join(out, "checkpoint"), model, cfg.model, meta)
    result = {
        "model": cfg.model,
        "mask": mask,
        "data": cfg.data,
        "checkpoint": ckpt,
        "episodes": {"train": len(tr.episodes), "val": len(data.val.episodes), "test": len(te.episodes)},
        "windows": {k: _window_counts(p) for k, p in (("train", tr), ("val", data.val), ("test", te))},
        "best_epoch": best_epoch,
        "epochs_run": len(log),
        "best_val": log[best_epoch - 1],
        "temperature": temperature,
        "pos_weight": pos_weight,
        "threshold": threshold,
        "val_f1_at_threshold": val_f1,
        "gate": chosen,
        "test": test,
        "test_streaming": streaming,
        "test_gate": test_gate,
        "test_episodes": episodes,
        "latency": latency,
        "train_seconds": round(train_s, 1),
        "config": dataclasses.asdict(cfg),
    }
    with open(os.path.join(out, "train_log.json"), "w") as f:
        json.dump(log, f, indent=1)
    with open(os.path.join(out, "metrics.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(out, "metrics.md"), "w") as f:
        f.write(metrics_markdown(result))
    return result


def positive_weight(risk: np.ndarray, rule: str) -> float:
    """The positives' BCE weight: 1, or negatives / positives among labelled samples ("balanced")."""
    if rule == "none":
        return 1.0
    pos, neg = int((risk == 1).sum()), int((risk == 0).sum())
    if not pos:
        raise DatasetError("--class-weight balanced: the training split has no positive sample")
    return neg / pos


class WindowBatches:
    """The paper's objective: shuffled windows of every sample with a label."""

    def __init__(self, part: Part):
        self.part, self.table = part, jnp.asarray(part.table)
        self.use = np.nonzero((part.risk >= 0) | (part.stage >= 0))[0]

    def count(self, batch: int) -> int:
        return max(1, math.ceil(len(self.use) / batch))

    def epoch(self, rng, batch: int):
        n = self.count(batch)
        order = np.resize(rng.permutation(self.use), n * batch)  # wraps around: full batches, one compiled shape
        for b in range(n):
            yield order[b * batch : (b + 1) * batch]

    def step(self, model, optimizer, sel, stage_weight, pos_weight):
        p = self.part
        return train_step(
            model,
            optimizer,
            self.table,
            jnp.asarray(p.index[sel]),
            jnp.asarray(p.risk[sel]),
            jnp.asarray(p.stage[sel]),
            stage_weight,
            pos_weight,
        )


class SequenceBatches:
    """As deployed: shuffled whole episodes, padded to the split's longest (labels -1 past the end)."""

    def __init__(self, part: Part):
        self.seq, _ = part.sequences()
        self.risk = part.padded(part.risk, -1)
        self.stage = part.padded(part.stage, -1)

    def count(self, batch: int) -> int:
        return max(1, math.ceil(len(self.seq) / batch))

    def epoch(self, rng, batch: int):
        n = self.count(batch)
        order = np.resize(rng.permutation(len(self.seq)), n * batch)
        for b in range(n):
            yield order[b * batch : (b + 1) * batch]

    def step(self, model, optimizer, sel, stage_weight, pos_weight):
        return sequence_step(
            model,
            optimizer,
            jnp.asarray(self.seq[sel]),
            jnp.asarray(self.risk[sel]),
            jnp.asarray(self.stage[sel]),
            stage_weight,
            pos_weight,
        )


def calibrate_temperature(model, part: Part) -> float:
    """Fits the risk temperature on `part`'s labelled samples streamed online (`fit_temperature`)
    and folds it into the model; returns it."""
    seq, lengths = part.sequences()
    logits = np.asarray(sequence_logits(model, jnp.asarray(seq)))
    valid = np.arange(seq.shape[1])[None] < lengths[:, None]
    z, lab = logits[valid], part.risk >= 0
    temperature = fit_temperature(z[lab], part.risk[lab])
    if not hasattr(getattr(model, "heads", None), "risk"):
        raise ValueError(
            f"--temperature needs a model with heads.risk (corrector.verifier.Heads); {type(model)} has none"
        )
    fold_temperature(model, temperature)
    return temperature


def _report(part: Part, risk, stage_probs, threshold: float) -> dict:
    """Detection metrics over the labelled windows at `threshold`, plus stage accuracy."""
    lab, slab = part.risk >= 0, part.stage >= 0
    out = metrics.binary_report(part.risk[lab], risk[lab], threshold)
    out["stage_accuracy"] = float((stage_probs[slab].argmax(-1) == part.stage[slab]).mean()) if slab.any() else math.nan
    return out


def _window_counts(p: Part) -> dict:
    return {
        "positive": int((p.risk == 1).sum()),
        "negative": int((p.risk == 0).sum()),
        "excluded": int((p.risk < 0).sum()),
        "with_stage": int((p.stage >= 0).sum()),
    }


def _evaluate_windows(model, part: Part, pos_weight: float = 1.0) -> dict:
    """Validation loss (risk BCE + stage CE, stage weight 1) and AUPRC over its windows."""
    risk, stage = predict_windows(model, part)
    return _evaluate(part, risk, stage, pos_weight)


def _evaluate_streaming(model, part: Part, pos_weight: float = 1.0) -> dict:
    """`_evaluate_windows` over every sample of whole episodes streamed online."""
    risk, stage, _, _ = predict_streaming(model, part)
    return _evaluate(part, risk, stage, pos_weight)


def _evaluate(part: Part, risk, stage, pos_weight: float) -> dict:
    """The loss as trained (positives weighted by `pos_weight`, stage weight 1), AUPRC and AUROC."""
    lab, slab = part.risk >= 0, part.stage >= 0
    eps = 1e-7  # keeps log() finite for saturated probabilities
    y = part.risk[lab].astype(np.float64)
    p = np.clip(risk[lab].astype(np.float64), eps, 1 - eps)
    w = np.where(y > 0, pos_weight, 1.0)
    bce = float(-(w * (y * np.log(p) + (1 - y) * np.log(1 - p))).sum() / w.sum()) if lab.any() else 0.0
    ce = float(-np.log(np.clip(stage[slab, part.stage[slab]], eps, 1)).mean()) if slab.any() else 0.0
    return {
        "val_loss": bce + ce,
        "val_risk_bce": bce,
        "val_stage_ce": ce,
        "val_auprc": metrics.average_precision(part.risk[lab], risk[lab]) if lab.any() else float("nan"),
        "val_auroc": metrics.roc_auc(part.risk[lab], risk[lab]) if lab.any() else float("nan"),
    }


# ---- tables --------------------------------------------------------------------------------------

COLUMNS = ("accuracy", "precision", "recall", "f1", "auroc", "auprc")
HEADER = "| {} | Accuracy | Precision | Recall | F1 | AUROC | AUPRC |\n| --- | --- | --- | --- | --- | --- | --- |\n"


def table_row(title: str, m: dict, bold_f1: bool = False) -> str:
    """Percentages for the thresholded metrics, fractions for AUROC / AUPRC (the paper's layout)."""
    cells = [f"{100 * m[c]:.1f}" for c in COLUMNS[:4]] + [f"{m[c]:.3f}" for c in COLUMNS[4:]]
    if bold_f1:
        cells[3] = f"**{cells[3]}**"
    return f"| {title} | " + " | ".join(cells) + " |\n"


def metrics_markdown(r: dict) -> str:
    g, lat, t = r["gate"], r["latency"], r["test"]
    ep = r["episodes"]
    gv, gt = g["validation"], r["test_gate"]
    return (
        f"# Learned verifier `{r['model']}` ({MASK_TITLES.get(r['mask'], r['mask'])})\n\n"
        f"Data `{r['data']}`: {ep['train']} / {ep['val']} / {ep['test']} episodes (train / val / test); "
        f"best epoch {r['best_epoch']} by validation {SELECT_TITLES[r['config']['select']]}. Threshold {r['threshold']:.3f} (best F1 on "
        f"validation windows).\n\n"
        + HEADER.format("Test")
        + table_row("Windows (paper protocol)", t)
        + table_row("Streamed online", r["test_streaming"])
        + f"\nStage accuracy {100 * t['stage_accuracy']:.1f}% (streamed {100 * r['test_streaming']['stage_accuracy']:.1f}%). "
        f"Latency of one online step, one environment on {lat['device']}: p50 {lat['p50_ms']:.3f} ms, "
        f"p95 {lat['p95_ms']:.3f} ms ({lat['calls']} calls).\n\n"
        f"Gate chosen on validation: tau {g['gate']['tau']}, k {g['gate']['k']}, cooldown {g['gate']['cooldown']}, "
        f"interval {g['gate']['interval']}.\n\n"
        "| Episodes | Trigger precision | Event recall | F1 | Triggers | Failure events |\n"
        "| --- | --- | --- | --- | --- | --- |\n"
        f"| Validation | {100 * gv['trigger_precision']:.1f} | {100 * gv['event_recall']:.1f} | {100 * gv['f1']:.1f} | "
        f"{gv['triggers']} | {gv['events']} |\n"
        f"| Test | {100 * gt['trigger_precision']:.1f} | {100 * gt['event_recall']:.1f} | {100 * gt['f1']:.1f} | "
        f"{gt['triggers']} | {gt['events']} |\n\n"
        f"A trigger within {g['tolerance']} env steps of a teacher failure event counts as correct.\n"
        + episodes_markdown(r["test_episodes"], g)
    )


EPISODE_ROWS = (
    ("step_auroc", "Step AUROC", "{:.3f}"),
    ("step_f1", "Step F1 (%)", "{:.1f}", 100),
    ("episode_auroc", "Episode AUROC (running max)", "{:.3f}"),
    ("false_alarm_rate", "False alarms on successful episodes (%)", "{:.1f}", 100),
    ("pre_onset_share", "Triggers before the first onset (%)", "{:.1f}", 100),
    ("median_delay_steps", "Median detection delay (env steps)", "{:.1f}"),
)


def episodes_markdown(e: dict, g: dict) -> str:
    """The test's episode-level table (estimate and seed-clustered 95% interval)."""
    alarm = g.get("alarm", "grid")
    head = (
        f"\n## Episodes (test, alarm `{alarm}`"
        + (f", alpha {g['alpha']}" if alarm in ("conformal", "band") else "")
        + f"; {e['episodes']['all']} episodes, {e['episodes']['successful']} successful, "
        f"{e['episodes']['clusters']} seeds)\n\n| Figure | Estimate | 95% interval |\n| --- | --- | --- |\n"
    )
    lines = []
    for key, title, fmt, *scale in EPISODE_ROWS:
        k = scale[0] if scale else 1
        b = e[key]
        lines.append(
            f"| {title} | {fmt.format(k * b['estimate'])} | {fmt.format(k * b['low'])} - {fmt.format(k * b['high'])} |"
        )
    p = e["early_prefix"]
    return (
        head
        + "\n".join(lines)
        + f"\n\nEarly-prefix AUROC (first {p['prefix_steps']} env steps, {p['episodes']} episodes at least that "
        f"long): {p['auroc']:.3f}; the episode length alone scores {p['length_auroc']:.3f} on them. Detected onsets "
        f"{e['detection']['n_detected']} of {e['detection']['n_onsets']}; median lead time before a failed episode's "
        f"end {e['lead_time_median_steps']:.0f} env steps.\n"
    )


def ablation_markdown(rows: dict) -> str:
    best = max(r["test"]["f1"] for r in rows.values())
    model = next(iter(rows.values()))["model"]
    return (
        f"# Ablation: verifier `{model}` inputs (test windows; best F1 in bold)\n\n"
        + HEADER.format("Configuration")
        + "".join(table_row(MASK_TITLES[k], r["test"], bold_f1=r["test"]["f1"] == best) for k, r in rows.items())
    )


# ---- command line --------------------------------------------------------------------------------


def parse_args(argv) -> TrainConfig:
    d = TrainConfig()
    ap = cli.parser(__doc__)
    ap.add_argument("--data", required=True, help="train.collect folder")
    ap.add_argument("--out", required=True, help="run folder (created)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("data", "out", "ablations", "temperature"):
            continue
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name))
    ap.add_argument("--ablations", action="store_true", help="train all five input configurations")
    ap.add_argument("--temperature", action="store_true", help="fit a risk temperature on validation")
    cli.add_allow_module(ap)
    args = vars(ap.parse_args(argv))
    cli.import_allowed(args.pop("allow_module"))  # a --model pkg.mod:name variant needs its module allowed
    return TrainConfig(**args)


def check(cfg: TrainConfig) -> None:
    """Raises ValueError for arguments that cannot work, before any data is read."""
    verifiers.get(cfg.model)
    mask_named(cfg.mask)
    if cfg.epochs < 1 or cfg.batch < 1 or cfg.lr <= 0 or cfg.weight_decay < 0 or cfg.latency_calls < 1:
        raise ValueError(
            f"need --epochs >= 1, --batch >= 1, --lr > 0, --weight-decay >= 0, --latency-calls >= 1; got "
            f"{cfg.epochs}, {cfg.batch}, {cfg.lr}, {cfg.weight_decay}, {cfg.latency_calls}"
        )
    for name, value, known in (
        ("--objective", cfg.objective, OBJECTIVES),
        ("--class-weight", cfg.class_weight, CLASS_WEIGHTS),
        ("--select", cfg.select, SELECT),
        ("--alarm", cfg.alarm, ALARMS),
    ):
        if value not in known:
            raise ValueError(f"{name} {value!r} is not one of {', '.join(known)}")
    if not 0.0 < cfg.alpha < 1.0 or cfg.bootstrap < 1:
        raise ValueError(f"need 0 < --alpha < 1 and --bootstrap >= 1; got {cfg.alpha}, {cfg.bootstrap}")
    if cfg.patience < 0:
        raise ValueError(f"--patience {cfg.patience}: pass 0 (run every epoch) or a positive count")
    window_config(cfg)


def window_config(cfg: TrainConfig) -> WindowConfig:
    """The dataset's labels and split for `cfg` (ValueError for bad values)."""
    try:
        held = tuple(int(x) for x in cfg.test_tasks.split(",") if x.strip())
    except ValueError:
        raise ValueError(f"--test-tasks {cfg.test_tasks!r}: pass task indices separated by commas, e.g. 8,9") from None
    return WindowConfig(
        window=cfg.window,
        labels=cfg.labels,
        horizon=cfg.horizon,
        exclusion=cfg.exclusion,
        split_by=cfg.split_by,
        test_tasks=held,
        seed=cfg.seed,
    )


@cli.command
def main(argv=None, progress: bool = True) -> int:
    """`python -m train.verifier`; `progress` False hides the bars (tests)."""
    cfg = parse_args(argv)
    t0 = time.time()
    with cli.bad_input():
        check(cfg)
        episodes = read_collection(cfg.data, progress=progress)
        data = make_splits(episodes, window_config(cfg))
    os.makedirs(cfg.out, exist_ok=True)
    if cfg.ablations:
        rows = {m: train_one(cfg, data, os.path.join(cfg.out, m), m, progress) for m in MASKS}
        table = {m: {c: r["test"][c] for c in (*COLUMNS, "stage_accuracy")} for m, r in rows.items()}
        with open(os.path.join(cfg.out, "ablation.json"), "w") as f:
            json.dump({"model": cfg.model, "data": cfg.data, "rows": table}, f, indent=1)
        with open(os.path.join(cfg.out, "ablation.md"), "w") as f:
            f.write(ablation_markdown(rows))
        summary = {"out": cfg.out, "ablation": table}
    else:
        r = train_one(cfg, data, cfg.out, cfg.mask, progress)
        summary = {
            "out": cfg.out,
            "checkpoint": r["checkpoint"],
            "best_epoch": r["best_epoch"],
            "threshold": r["threshold"],
            "gate": r["gate"]["gate"],
            "test": r["test"],
            "latency_p50_ms": r["latency"]["p50_ms"],
        }
    summary["seconds"] = round(time.time() - t0, 1)
    cli.emit(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
