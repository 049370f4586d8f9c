"""Train the Learned Verifier on a `train.collect` folder, choose its threshold and gate on
validation, and report test metrics.

    python -m train.verifier --data data/verifier/object --out runs/object [--epochs 30] [--model gru]
        [--batch 32] [--lr 1e-3] [--weight-decay 1e-4] [--seed 0] [--mask full] [--ablations]

Episode-disjoint 60/20/20 split (seeded), windows of 8 samples (2 env steps apart), label 1 if a
teacher failure is within 10 env steps, 0 if farther than 20, excluded between (train.dataset).
Loss: BCE on the risk logit of each window's last sample over non-excluded windows, plus
cross-entropy of the stage head over windows whose stage is APPROACH .. PLACE. AdamW. The best
epoch is the one with the highest validation AUPRC (the threshold-free measure of the rare positive
class; validation loss where validation has no positive window); its weights are saved.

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

from corrector import checkpoint, gate, learned, metrics, verifiers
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
    latency_calls: int = 1000  # online steps timed for the latency figure
    ablations: bool = False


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


def window_loss(model, x: Inputs, risk, stage, stage_weight):
    """Windows x (B, W, ...), risk (B,) 1/0/-1, stage (B,) 0..4/-1 -> (loss, (risk BCE, stage CE)),
    both on each window's last sample and averaged over the windows that carry the label."""
    risk_logit, stage_logits = model(x)
    r, s = risk_logit[:, -1], stage_logits[:, -1]
    rm, sm = (risk >= 0).astype(jnp.float32), (stage >= 0).astype(jnp.float32)
    bce = optax.sigmoid_binary_cross_entropy(r, jnp.clip(risk, 0, 1).astype(jnp.float32))
    ce = optax.softmax_cross_entropy_with_integer_labels(s, jnp.clip(stage, 0))
    risk_loss = (bce * rm).sum() / jnp.maximum(rm.sum(), 1.0)
    stage_loss = (ce * sm).sum() / jnp.maximum(sm.sum(), 1.0)
    return risk_loss + stage_weight * stage_loss, (risk_loss, stage_loss)


@nnx.jit
def train_step(model, optimizer, table, index, risk, stage, stage_weight):
    """One AdamW step on the windows `index` (B, W) (rows of `table` (N, 123))."""
    grad_fn = nnx.value_and_grad(
        lambda m: window_loss(m, Inputs.split(table[index]), risk, stage, stage_weight), has_aux=True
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


# ---- training ------------------------------------------------------------------------------------


def train_one(cfg: TrainConfig, data: Splits, out: str, mask: str, progress: bool = True) -> dict:
    """Trains one configuration into `out`; returns its metrics dict (also written there)."""
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    model = verifiers.make(cfg.model, seed=cfg.seed, mask=mask, window=cfg.window)
    model.encoder.set_normalization(data.mean, data.std)
    optimizer = nnx.Optimizer(model, optax.adamw(cfg.lr, weight_decay=cfg.weight_decay), wrt=nnx.Param)
    tr = data.train
    use = np.nonzero((tr.risk >= 0) | (tr.stage >= 0))[0]
    table = jnp.asarray(tr.table)
    rng = np.random.default_rng(cfg.seed)
    n_batches = max(1, math.ceil(len(use) / cfg.batch))
    log, best, best_key, best_epoch = [], None, None, -1
    for epoch in range(1, cfg.epochs + 1):
        order = rng.permutation(use)
        order = np.resize(order, n_batches * cfg.batch)  # wraps around: every batch full, one compiled shape
        bar = tqdm(
            range(n_batches), desc=f"{mask} epoch {epoch}/{cfg.epochs}", unit="batch", leave=False, disable=not progress
        )
        losses = []
        for b in bar:
            sel = order[b * cfg.batch : (b + 1) * cfg.batch]
            loss, _ = train_step(
                model,
                optimizer,
                table,
                jnp.asarray(tr.index[sel]),
                jnp.asarray(tr.risk[sel]),
                jnp.asarray(tr.stage[sel]),
                cfg.stage_weight,
            )
            losses.append(loss)
            if b % 50 == 0:
                bar.set_postfix(loss=f"{float(loss):.3f}")
        val = _evaluate_windows(model, data.val)
        row = {"epoch": epoch, "train_loss": float(np.mean(jax.device_get(losses))), **val}
        log.append(row)
        key = (-val["val_loss"],) if math.isnan(val["val_auprc"]) else (val["val_auprc"], -val["val_loss"])
        if best_key is None or key > best_key:
            best, best_key, best_epoch = jax.tree.map(np.array, nnx.state(model)), key, epoch
        if progress:
            tqdm.write(
                f"{mask} epoch {epoch}: train loss {row['train_loss']:.4f}, val loss {val['val_loss']:.4f}, "
                f"val AUPRC {val['val_auprc']:.3f}"
            )
    nnx.update(model, best)
    train_s = time.time() - t0

    # Validation: threshold (windows) and gate (streamed episodes), then fixed.
    val_risk, _ = predict_windows(model, data.val)
    lab = data.val.risk >= 0
    threshold, val_f1 = metrics.best_f1_threshold(data.val.risk[lab], val_risk[lab])
    _, _, v_r, v_s = predict_streaming(model, data.val)
    chosen = choose_gate(v_r, v_s, data.val)

    # Test.
    te = data.test
    test = _report(te, *predict_windows(model, te), threshold)
    s_risk, s_stage, e_r, e_s = predict_streaming(model, te)
    streaming = _report(te, s_risk, s_stage, threshold)
    test_gate = gate_scores(chosen["gate"], e_r, e_s, te, chosen["tolerance"])
    latency = learned.step_latency(model, batch=1, calls=cfg.latency_calls)

    meta = {
        "sample_every": SAMPLE_EVERY,
        "threshold": threshold,
        "gate": chosen["gate"],
        "window": cfg.window,
        "horizon": cfg.horizon,
        "exclusion": cfg.exclusion,
        "data": cfg.data,
        "best_epoch": best_epoch,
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
        "best_val": log[best_epoch - 1],
        "threshold": threshold,
        "val_f1_at_threshold": val_f1,
        "gate": chosen,
        "test": test,
        "test_streaming": streaming,
        "test_gate": test_gate,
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


def _evaluate_windows(model, part: Part) -> dict:
    """Validation loss (risk BCE + stage CE, as trained, stage weight 1) and AUPRC over its windows."""
    risk, stage = predict_windows(model, part)
    lab, slab = part.risk >= 0, part.stage >= 0
    eps = 1e-7  # keeps log() finite for saturated probabilities
    y = part.risk[lab].astype(np.float64)
    p = np.clip(risk[lab].astype(np.float64), eps, 1 - eps)
    bce = float(-(y * np.log(p) + (1 - y) * np.log(1 - p)).mean()) if lab.any() else 0.0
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


def _row(title: str, m: dict, bold_f1: bool = False) -> str:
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
        f"best epoch {r['best_epoch']} by validation AUPRC. Threshold {r['threshold']:.3f} (best F1 on "
        f"validation windows).\n\n"
        + HEADER.format("Test")
        + _row("Windows (paper protocol)", t)
        + _row("Streamed online", r["test_streaming"])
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
    )


def ablation_markdown(rows: dict) -> str:
    best = max(r["test"]["f1"] for r in rows.values())
    model = next(iter(rows.values()))["model"]
    return (
        f"# Ablation: verifier `{model}` inputs (test windows; best F1 in bold)\n\n"
        + HEADER.format("Configuration")
        + "".join(_row(MASK_TITLES[k], r["test"], bold_f1=r["test"]["f1"] == best) for k, r in rows.items())
    )


# ---- command line --------------------------------------------------------------------------------


def parse_args(argv) -> TrainConfig:
    d = TrainConfig()
    ap = cli.parser(__doc__)
    ap.add_argument("--data", required=True, help="train.collect folder")
    ap.add_argument("--out", required=True, help="run folder (created)")
    for f in dataclasses.fields(TrainConfig):
        if f.name in ("data", "out", "ablations"):
            continue
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=getattr(d, f.name))
    ap.add_argument("--ablations", action="store_true", help="train all five input configurations")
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
    WindowConfig(window=cfg.window, horizon=cfg.horizon, exclusion=cfg.exclusion)


@cli.command
def main(argv=None, progress: bool = True) -> int:
    """`python -m train.verifier`; `progress` False hides the bars (tests)."""
    cfg = parse_args(argv)
    t0 = time.time()
    with cli.bad_input():
        check(cfg)
        episodes = read_collection(cfg.data, progress=progress)
        data = make_splits(
            episodes, WindowConfig(window=cfg.window, horizon=cfg.horizon, exclusion=cfg.exclusion, seed=cfg.seed)
        )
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
