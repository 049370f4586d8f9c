"""Tables, figures and videos from an `eval.run` results folder.

    python -m eval.report results/NAME                       # -> results/NAME/report/
    python -m eval.report results/A --compare results/B      # how two runs of one grid agree (prints)
    python -m eval.report results/NAME --out docs/results/NAME \\
        --video libero_object:0:rule_prompt:combined:3 [--video ...] [--policy ws://host:port] [--verifier CKPT]

Writes:

    report.md            every table below, with the figure linked
    robustness.csv       per suite and over all suites ("all"): config x condition -> episodes,
                         successes, success %, change against No Assistance (points), Wilson 95% interval
    per_task.csv         per suite, task, config and condition: episodes, successes, success %
    gate.csv             gate diagnostics per suite / all, config and condition (configs with a monitor)
    overall.png          success per configuration grouped by condition (+ average), Wilson error bars
    video_<suite>_<task>_<config>_<condition>_<seed>.gif   one per --video

Robustness table (the paper's layout): rows No Assistance / Rule + Prompt / Learned Binary + Prompt
(those in the store), columns clean, action noise, target shift, goal shift, combined, average;
cells success % with the absolute change against No Assistance in points, "(+12.0)". Average is the
mean of the condition columns; its interval is Wilson's on the pooled counts. "all" pools the
episodes of every suite.

Gate diagnostics, per configuration and condition, each episode paired with the No Assistance
episode of the same (suite, task, condition, seed) when the store has it:

- trigger precision: true triggers / triggers of paired episodes, where a trigger is *true* when its
  paired No Assistance episode failed (the episode needed help; which step fired is not judged);
- recovery success: episodes with >= 1 trigger that succeeded / episodes with >= 1 trigger;
- interventions per episode and recovery actions per episode (means over all episodes);
- median trigger step: the env step at which triggers fired (early ones, in the window where
  target shifts happen, are a verifier reacting to the time in the episode more than to the scene);
- false triggers: triggers on episodes No Assistance solved, per solved episode, and the share of
  solved episodes with any; rescued / broken: episodes No Assistance failed that succeed / solved
  that fail.

Videos re-simulate the episode from its seed under the folder's protocol (the same episode id, so
the stand-in policy draws the same), both 112 px views side by side (agent view, wrist), every
`FRAME_EVERY` env steps, and for a configuration with a monitor a strip under the frames: its risk
(learned verifier) or alarm (rule teacher) over time with the gate threshold, the stage it sees as
a colour band, and ticks at triggers. On the same backend the replay reproduces the stored record
(checked; a mismatch is reported, e.g. across GPU runs). report.md then gains a Videos section:
each GIF beside the stored record and the replay's (success, steps, triggers, device).
"""

from __future__ import annotations

import argparse
import collections
import csv
import json
import math
import os
import sys

import numpy as np

from eval import store as store_mod

Z95 = 1.959963984540054  # two-sided 95% normal quantile
CONFIG_LABELS = {"no_assist": "No Assistance", "rule_prompt": "Rule + Prompt", "learned_prompt": "Learned Binary + Prompt"}
CONDITION_LABELS = {"clean": "Clean", "action_noise": "Action noise", "target_shift": "Target shift",
                    "goal_shift": "Goal shift", "combined": "Combined"}
ALL = "all"  # the scope that pools every suite
FRAME_EVERY = 2  # env steps between video frames (the verifier's sampling stride)
FRAME_MS = 100  # GIF frame duration: 2 steps at 20 Hz, real time
VIDEO_SCALE = 2  # 112 px views are shown at 224 px
STRIP_HEIGHT = 56  # px of the risk / stage strip
STAGE_COLOURS = [(66, 133, 244), (0, 172, 193), (251, 188, 4), (52, 168, 83), (171, 71, 188), (120, 120, 120),
                 (234, 67, 53)]  # by Stage value: APPROACH .. PLACE, SUCCESS, UNKNOWN_FAILURE


# What an episode did (a store row less its key and how it ran): two records are the same episode
# when these agree (a video's replay against the store; `compare`'s same records).
OUTCOME_KEYS = ("success", "steps", "perturbation", "triggers", "recovery_actions", "policy_error")


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion, (lo, hi) in [0, 1]; (nan, nan) for n = 0."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # min / max: at p = 0 or 1 rounding can put the bound a hair inside p
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


def _order(present, order) -> list:
    return [x for x in order if x in present] + sorted(x for x in present if x not in order)


def robustness(records: list[dict]) -> dict:
    """{scope: {"configs": [...], "conditions": [...], "cells": {(config, condition | "average"): cell}}}
    for every suite and ALL. A cell: episodes, successes, success (%), delta (points against
    No Assistance, None without it), lo, hi (Wilson 95%, %)."""
    scopes = collections.defaultdict(list)
    for r in records:
        scopes[r["suite"]].append(r)
        scopes[ALL].append(r)
    out = {}
    for scope, recs in scopes.items():
        configs = _order({r["config"] for r in recs}, CONFIG_LABELS)
        conditions = _order({r["condition"] for r in recs}, CONDITION_LABELS)
        counts = collections.Counter()
        for r in recs:
            counts[(r["config"], r["condition"], "n")] += 1
            counts[(r["config"], r["condition"], "k")] += int(r["success"])
        cells = {}
        for cfg in configs:
            for cond in conditions:
                n, k = counts[(cfg, cond, "n")], counts[(cfg, cond, "k")]
                cells[(cfg, cond)] = _cell(k, n, 100 * k / n if n else math.nan)
            rates = [cells[(cfg, c)]["success"] for c in conditions]
            k = sum(cells[(cfg, c)]["successes"] for c in conditions)
            n = sum(cells[(cfg, c)]["episodes"] for c in conditions)
            cells[(cfg, "average")] = _cell(k, n, float(np.nanmean(rates)) if n else math.nan)
        for (cfg, cond), cell in cells.items():
            base = cells.get(("no_assist", cond))
            cell["delta"] = None if base is None or cfg == "no_assist" else cell["success"] - base["success"]
        out[scope] = {"configs": configs, "conditions": conditions, "cells": cells}
    return out


def per_task(records: list[dict]) -> dict:
    """{(suite, task, config, condition): (successes, episodes)}: where in a suite a configuration
    wins or loses (a suite's average can hide a task that always fails)."""
    counts: dict = collections.defaultdict(lambda: [0, 0])
    for r in records:
        c = counts[(r["suite"], r["task"], r["config"], r["condition"])]
        c[0] += int(r["success"])
        c[1] += 1
    return {k: tuple(v) for k, v in sorted(counts.items())}


def per_task_markdown(cells: dict, suite: str) -> str:
    """Markdown for one suite: a row per task, a column per condition, each cell the success % of
    every configuration present, in CONFIG_LABELS order, joined by " / "."""
    keys = [k for k in cells if k[0] == suite]
    configs = _order({k[2] for k in keys}, CONFIG_LABELS)
    conditions = _order({k[3] for k in keys}, CONDITION_LABELS)
    lines = ["| task | " + " | ".join(CONDITION_LABELS.get(c, c) for c in conditions) + " |",
             "| ---: |" + " ---: |" * len(conditions)]
    for task in sorted({k[1] for k in keys}):
        row = []
        for cond in conditions:
            vals = [cells.get((suite, task, cfg, cond)) for cfg in configs]
            row.append(" / ".join("-" if v is None else f"{100 * v[0] / v[1]:.0f}" for v in vals))
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    legend = " / ".join(CONFIG_LABELS.get(c, c) for c in configs)
    return f"Success % per task: {legend}.\n\n" + "\n".join(lines)


def _cell(k: int, n: int, success: float) -> dict:
    lo, hi = wilson(k, n)
    return {"episodes": n, "successes": k, "success": success, "lo": 100 * lo, "hi": 100 * hi}


def gate_diagnostics(records: list[dict]) -> list[dict]:
    """Rows per scope (suite, ALL), configuration with a monitor, and condition; see the module doc."""
    base = {(r["suite"], r["task"], r["condition"], r["seed"]): r["success"] for r in records if r["config"] == "no_assist"}
    groups = collections.defaultdict(list)
    for r in records:
        if r["config"] != "no_assist":
            for scope in (r["suite"], ALL):
                groups[(scope, r["config"], r["condition"])].append(r)
    rows = []
    scopes = _order({k[0] for k in groups}, [ALL])
    for scope in scopes:
        for cfg in _order({k[1] for k in groups if k[0] == scope}, CONFIG_LABELS):
            for cond in _order({k[2] for k in groups if k[:2] == (scope, cfg)}, CONDITION_LABELS):
                rows.append({"scope": scope, "config": cfg, "condition": cond,
                             **_diagnose(groups[(scope, cfg, cond)], base)})
    return rows


def _diagnose(recs: list[dict], base: dict) -> dict:
    paired = [(r, base[(r["suite"], r["task"], r["condition"], r["seed"])]) for r in recs
              if (r["suite"], r["task"], r["condition"], r["seed"]) in base]
    triggered = [r for r in recs if r["n_triggers"] > 0]
    paired_triggers = sum(r["n_triggers"] for r, _ in paired)
    true_triggers = sum(r["n_triggers"] for r, solved in paired if not solved)
    solved = [r for r, ok in paired if ok]
    steps = [t["step"] for r in recs for t in r["triggers"]]
    return {
        "episodes": len(recs), "paired": len(paired), "triggers": sum(r["n_triggers"] for r in recs),
        "trigger_precision": _ratio(true_triggers, paired_triggers),
        "triggered_episodes": len(triggered),
        "recovery_success": _ratio(sum(r["success"] for r in triggered), len(triggered)),
        "interventions_per_episode": _ratio(sum(r["n_triggers"] for r in recs), len(recs)),
        "median_trigger_step": float(np.median(steps)) if steps else None,
        "recovery_actions_per_episode": _ratio(sum(r["recovery_actions"] for r in recs), len(recs)),
        "no_assist_solved": len(solved),
        "false_triggers": sum(r["n_triggers"] for r in solved),
        "false_triggers_per_solved": _ratio(sum(r["n_triggers"] for r in solved), len(solved)),
        "solved_with_false_trigger": _ratio(sum(r["n_triggers"] > 0 for r in solved), len(solved)),
        "rescued": sum(r["success"] and not ok for r, ok in paired),
        "broken": sum(ok and not r["success"] for r, ok in paired),
    }


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None


# --- writing -------------------------------------------------------------------------------------
def robustness_markdown(table: dict, scope: str) -> str:
    """The paper's table for one scope: success % (change against No Assistance, points)."""
    def fmt(cell):
        delta = cell["delta"]
        return _pct(cell["success"]) + ("" if delta is None or math.isnan(delta) else f" ({delta:+.1f})")

    return _config_table(table[scope], fmt)


def wilson_markdown(table: dict, scope: str) -> str:
    """Success % [Wilson 95% interval] (episodes) for one scope."""
    return _config_table(table[scope], lambda x: f"{_pct(x['success'])} [{_pct(x['lo'])}, {_pct(x['hi'])}] ({x['episodes']})")


def _config_table(t: dict, fmt) -> str:
    """Markdown: a row per configuration, a column per condition + average, cells `fmt(cell)`."""
    cols = t["conditions"] + ["average"]
    lines = ["| configuration | " + " | ".join(CONDITION_LABELS.get(c, c.capitalize()) for c in cols) + " |",
             "| --- |" + " ---: |" * len(cols)]
    for cfg in t["configs"]:
        lines.append(f"| {CONFIG_LABELS.get(cfg, cfg)} | " + " | ".join(fmt(t["cells"][(cfg, c)]) for c in cols) + " |")
    return "\n".join(lines)


GATE_COLUMNS = [("trigger_precision", "trigger precision", "%"), ("recovery_success", "recovery success", "%"),
                ("interventions_per_episode", "interventions / ep", "f"),
                ("median_trigger_step", "median trigger step", "0"),
                ("recovery_actions_per_episode", "recovery actions / ep", "f"),
                ("false_triggers_per_solved", "false triggers / NA-solved ep", "f"),
                ("solved_with_false_trigger", "NA-solved eps with a false trigger", "%"),
                ("rescued", "rescued", "d"), ("broken", "broken", "d"), ("episodes", "episodes", "d")]


def gate_markdown(rows: list[dict], scope: str) -> str:
    lines = ["| configuration | condition | " + " | ".join(h for _, h, _ in GATE_COLUMNS) + " |",
             "| --- | --- |" + " ---: |" * len(GATE_COLUMNS)]
    for r in rows:
        if r["scope"] != scope:
            continue
        vals = []
        for key, _, kind in GATE_COLUMNS:
            v = r[key]
            vals.append("-" if v is None else _pct(100 * v) if kind == "%" else f"{v:.2f}" if kind == "f"
                        else f"{v:.0f}" if kind == "0" else str(v))
        lines.append(f"| {CONFIG_LABELS.get(r['config'], r['config'])} | "
                     f"{CONDITION_LABELS.get(r['condition'], r['condition'])} | " + " | ".join(vals) + " |")
    return "\n".join(lines)


def _pct(x: float) -> str:
    return "-" if x is None or math.isnan(x) else f"{x:.1f}"


def write_csvs(table: dict, rows: list[dict], out: str) -> list[str]:
    paths = [os.path.join(out, "robustness.csv"), os.path.join(out, "gate.csv")]
    with open(paths[0], "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scope", "config", "condition", "episodes", "successes", "success_pct", "delta_vs_no_assist_pts",
                    "wilson95_lo_pct", "wilson95_hi_pct"])
        for scope, t in table.items():
            for cfg in t["configs"]:
                for cond in t["conditions"] + ["average"]:
                    c = t["cells"][(cfg, cond)]
                    w.writerow([scope, cfg, cond, c["episodes"], c["successes"], _num(c["success"]), _num(c["delta"]),
                                _num(c["lo"]), _num(c["hi"])])
    with open(paths[1], "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows({k: _num(v) if isinstance(v, float) else v for k, v in r.items()} for r in rows)
    return paths


def write_per_task_csv(cells: dict, path: str) -> str:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["suite", "task", "config", "condition", "episodes", "successes", "success_pct"])
        for (suite, task, cfg, cond), (k, n) in cells.items():
            w.writerow([suite, task, cfg, cond, n, k, round(100 * k / n, 4)])
    return path


def _num(x):
    return "" if x is None or (isinstance(x, float) and math.isnan(x)) else round(x, 4) if isinstance(x, float) else x


def bar_chart(table: dict, scope: str, path: str) -> str:
    """Success % per configuration, grouped by condition (+ average), Wilson 95% error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = table[scope]
    cols = t["conditions"] + ["average"]
    width = 0.8 / len(t["configs"])
    fig, ax = plt.subplots(figsize=(1.6 * len(cols) + 2, 3.6), dpi=120)
    x = np.arange(len(cols))
    for j, cfg in enumerate(t["configs"]):
        cells = [t["cells"][(cfg, c)] for c in cols]
        y = np.array([c["success"] for c in cells])
        err = np.array([[c["success"] - c["lo"] for c in cells], [c["hi"] - c["success"] for c in cells]])
        bars = ax.bar(x + (j - (len(t["configs"]) - 1) / 2) * width, y, width, yerr=np.clip(np.nan_to_num(err), 0.0, None), capsize=2,
                      label=CONFIG_LABELS.get(cfg, cfg))
        ax.bar_label(bars, fmt="%.0f", fontsize=7, padding=2)
    ax.set_xticks(x, [CONDITION_LABELS.get(c, c.capitalize()) for c in cols])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 110)
    ax.set_title(f"Success by condition ({scope})" if scope != ALL else "Overall performance")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


# --- videos --------------------------------------------------------------------------------------
class Filmstrip:
    """Loop observer: world 0's views every FRAME_EVERY env steps, and its monitor's risk / stage
    after every step (RuleMonitor: `out.risk` / `out.stage`; LearnedMonitor: `risk` / `stage_probs`)."""

    def __init__(self, monitor=None):
        self.monitor = monitor

    def reset(self, env, state) -> None:
        self.frames, self.risk, self.stage, self.t = [], [], [], 0

    def on_step(self, env, state, executed, success, active) -> None:
        if not bool(np.asarray(active)[0]):
            return
        self.t += 1
        risk, stage = monitor_reading(self.monitor)
        self.risk.append(risk)
        self.stage.append(stage)
        if self.t % FRAME_EVERY == 0:
            obs = env.observe(state, images="verifier")
            self.frames.append((self.t, np.asarray(obs["agentview"][0]), np.asarray(obs["wrist"][0])))


def monitor_reading(monitor) -> tuple[float, int]:
    """(risk or alarm, stage) of world 0 as the monitor last saw it; (nan, -1) when it shows none."""
    from corrector.stages import PREDICTED

    if monitor is None:
        return math.nan, -1
    probs = getattr(monitor, "stage_probs", None)
    if probs is not None and getattr(monitor, "risk", None) is not None:
        return float(np.asarray(monitor.risk)[0]), int(PREDICTED[int(np.argmax(np.asarray(probs)[0]))])
    out = getattr(monitor, "out", None)
    if out is not None:
        return float(np.asarray(out.risk)[0]), int(np.asarray(out.stage)[0])
    return math.nan, -1


def render_gif(strip: Filmstrip, record: dict, title: str, tau: float, recovery_budget: int, path: str) -> str:
    """Frames side by side (agent view | wrist) with, when there is a monitor, the risk / stage strip;
    the caption names the directive's stage while a recovery prompt is in force."""
    from PIL import Image, ImageDraw

    from corrector.stages import Stage

    side = 112 * VIDEO_SCALE
    has_strip = strip.monitor is not None
    height = side + 14 + (STRIP_HEIGHT if has_strip else 0)
    total = max(len(strip.risk), 1)
    triggers = record["triggers"]
    trig_steps = [t["step"] for t in triggers]
    images = []
    for t, agent, wrist in strip.frames:
        im = Image.new("RGB", (2 * side, height), (255, 255, 255))
        im.paste(Image.fromarray(agent).resize((side, side), Image.NEAREST), (0, 0))
        im.paste(Image.fromarray(wrist).resize((side, side), Image.NEAREST), (side, 0))
        d = ImageDraw.Draw(im)
        live = [g["stage"] for g in triggers if g["step"] <= t < g["step"] + recovery_budget]
        d.text((4, side + 1), f"{title}  step {t}" + (f"  recovery: {live[-1]}" if live else ""), fill=(0, 0, 0))
        if has_strip:
            top, w = side + 14, 2 * side
            band = STRIP_HEIGHT // 4
            plot = STRIP_HEIGHT - band - 2
            sx = lambda s: int((s - 1) / total * (w - 1))  # noqa: E731  (step -> x)
            sy = lambda p: top + int((1 - p) * (plot - 1))  # noqa: E731  (risk -> y)
            d.line([(0, sy(tau)), (w, sy(tau))], fill=(190, 190, 190))
            pts = [(sx(s + 1), sy(p)) for s, p in enumerate(strip.risk[:t]) if not math.isnan(p)]
            if len(pts) > 1:
                d.line(pts, fill=(220, 30, 30), width=2)
            for s, st in enumerate(strip.stage[:t]):
                if st >= 0:
                    d.rectangle([sx(s + 1), top + plot + 2, max(sx(s + 2), sx(s + 1)), top + STRIP_HEIGHT],
                                fill=STAGE_COLOURS[st])
            for s in trig_steps:
                if s <= t:
                    d.line([(sx(s), top), (sx(s), top + plot)], fill=(0, 0, 0), width=2)
            stage = strip.stage[t - 1] if t - 1 < len(strip.stage) else -1
            d.text((w - 120, top), f"risk {strip.risk[t - 1]:.2f}  {Stage(stage).name if stage >= 0 else ''}",
                   fill=(0, 0, 0))
        images.append(im)
    if not images:
        raise ValueError(f"{title}: the episode ended before its first frame (step {FRAME_EVERY})")
    images[0].save(path, save_all=True, append_images=images[1:], duration=FRAME_MS, loop=0, optimize=True)
    return path


def parse_video(spec: str) -> tuple[str, int, str, str, int]:
    """'libero_object:0:rule_prompt:combined:3' -> (suite, task, config, condition, seed)."""
    parts = spec.split(":")
    try:
        suite, task, config, condition, seed = parts
        return suite, int(task), config, condition, int(seed)
    except ValueError:
        raise ValueError(f"--video takes suite:task:config:condition:seed like libero_object:0:rule_prompt:combined:3; "
                         f"got {spec!r}") from None


def video(folder: str, spec: str, out: str, policy=None, env=None, verifier: str | None = None) -> dict:
    """Re-simulate one stored episode and write its GIF.
    -> {"path", "matches_store", "record" (the replay's), "stored", "replay_device"}.
    `verifier`: the checkpoint where it lies now (default: where the run found it); its hash must
    be the run's."""
    import jax

    from eval import run

    suite, task, config, condition, seed = parse_video(spec)
    with store_mod.Store.open(folder) as s:
        proto = s.protocol()
        stored = s.records(suite=suite, task=task, config=config, condition=condition, seed=seed)
    if not stored:
        raise ValueError(f"{folder} has no episode {spec}; pick one its store holds (see gate.csv / robustness.csv)")
    if config == "learned_prompt":
        verifier = verifier or proto.get("verifier_path")
        if verifier is None or not os.path.exists(verifier):
            raise ValueError(f"the verifier checkpoint of {folder} is not at {verifier}; pass --verifier PATH")
        if run.checkpoint_hash(verifier) != proto["verifier"]["sha256"]:
            raise ValueError(f"{verifier} is not the checkpoint {folder} was run with (sha256 differs); "
                             "pass --verifier with that checkpoint")
    else:
        verifier = None
    policy = policy or run.connect_policy(proto["policy"])
    env = env or run.get_env(suite, task, 1)
    monitor = run.task_monitor(env, config, verifier)
    strip = Filmstrip(monitor)
    cfg = run.loop_config(proto, suite)
    rec = run.run_batch(env, policy, task, [(config, condition, seed)], cfg, run.perturb_config(proto), verifier,
                        observers=[strip], monitors_by_config={config: monitor})[0]
    matches = all(rec[k] == stored[0][k] for k in OUTCOME_KEYS)
    path = os.path.join(out, f"video_{suite}_{task}_{config}_{condition}_{seed}.gif")
    title = f"{CONFIG_LABELS.get(config, config)} | {condition} | seed {seed}"
    render_gif(strip, rec, title, proto["gate"]["tau"], cfg.recovery_budget, path)
    return {"path": path, "matches_store": matches, "record": rec, "stored": stored[0],
            "replay_device": run.device_label(jax.devices()[:1])}


def _outcome(rec: dict, device: str) -> str:
    """'success at step 81, 1 trigger (step 40, GRASP), on cuda:0' for report.md's Videos section."""
    head = f"success at step {rec['steps']}" if rec["success"] else f"failure after {rec['steps']} steps"
    trig = rec["triggers"] or []
    fired = ", ".join(f"step {t['step']}, {t['stage']}" for t in trig)
    n = f"{len(trig)} trigger{'s' if len(trig) != 1 else ''}" + (f" ({fired})" if trig else "")
    return f"{head}, {n}, on {device}"


def videos_markdown(videos: list[dict]) -> str:
    """The Videos section of report.md: each GIF, its stored record and its replay's."""
    md = ["## Videos", "",
          "Each episode re-simulated from its seed under this folder's protocol. A replay on another "
          "backend than the run's (a GPU record on a CPU) can take another course: README, Determinism.", ""]
    for v in videos:
        name = os.path.basename(v["path"])
        same = "the replay matches the stored record" if v["matches_store"] else "the replay differs from the stored record"
        md += [f"### {name}", "", f"![{name}]({name})", "",
               f"- stored: {_outcome(v['stored'], v['stored'].get('device') or '?')}",
               f"- replay: {_outcome(v['record'], v['replay_device'])}; {same}", ""]
    return "\n".join(md)


def coverage(records: list[dict], proto: dict) -> list[str]:
    """Markdown lines naming, per suite, the tasks present and the episodes per (configuration,
    condition) cell, with a warning when that falls short of the protocol's episodes per condition
    (a run still in progress or stopped: rerunning its eval.run command completes it)."""
    want = proto.get("episodes_per_condition")
    lines = []
    for suite in sorted({r["suite"] for r in records}):
        rs = [r for r in records if r["suite"] == suite]
        tasks = sorted({r["task"] for r in rs})
        cells = collections.Counter((r["config"], r["condition"]) for r in rs)
        lo, hi = min(cells.values()), max(cells.values())
        size = f"{lo}" if lo == hi else f"{lo}-{hi}"
        line = f"- {suite}: tasks {_ranges(tasks)}; {size} episodes per configuration and condition"
        if want is not None and lo < want:
            line += (f" (**incomplete**: the protocol asks for {want}; rerun the same `eval.run` command to "
                     f"finish it)")
        lines.append(line)
    return lines + [""]


def _ranges(xs: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8'."""
    out, start = [], None
    for i, x in enumerate(xs):
        if start is None:
            start = x
        if i + 1 == len(xs) or xs[i + 1] != x + 1:
            out.append(f"{start}" if start == x else f"{start}-{x}")
            start = None
    return ", ".join(out)


def write_report(folder: str, out: str | None = None) -> dict:
    """All tables and the figure of a results folder. -> {"out", "files", "episodes"}."""
    out = out or os.path.join(folder, "report")
    with store_mod.Store.open(folder) as s:
        records, proto = s.records(), s.protocol()
    if not records:
        raise ValueError(f"{folder} holds no episodes yet; run python -m eval.run --out {folder}")
    os.makedirs(out, exist_ok=True)
    table, rows = robustness(records), gate_diagnostics(records)
    files = write_csvs(table, rows, out)
    tasks = per_task(records)
    files.append(write_per_task_csv(tasks, os.path.join(out, "per_task.csv")))
    files.append(bar_chart(table, ALL, os.path.join(out, "overall.png")))
    scopes = _scopes(table)
    md = [f"# Results: {folder}", "",
          f"{len(records)} episodes; policy `{proto.get('policy')}`; {proto.get('episodes_per_condition')} "
          f"episodes per condition; devices {', '.join(sorted({r['device'] or '?' for r in records}))}.", "",
          *coverage(records, proto), "![overall](overall.png)", ""]
    for scope in scopes:
        name = "All suites" if scope == ALL else scope
        md += [f"## {name}: success % (change against No Assistance, points)", "", robustness_markdown(table, scope), "",
               f"### {name}: success % [Wilson 95%] (episodes)", "", wilson_markdown(table, scope), ""]
        if any(r["scope"] == scope for r in rows):
            md += [f"### {name}: gate diagnostics", "", gate_markdown(rows, scope), ""]
        if scope != ALL:
            md += [f"### {name}: per task", "", per_task_markdown(tasks, scope), ""]
    md += ["A trigger is true when the No Assistance episode of the same suite, task, condition and seed failed. "
           "Recovery success: triggered episodes that succeeded. NA-solved: episodes No Assistance solved.", ""]
    path = os.path.join(out, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(md))
    files.insert(0, path)
    return {"out": out, "files": files, "episodes": len(records)}


def _scopes(table: dict) -> list:
    """The suites of a `robustness` table, then "all" where there are several (one suite: it would repeat it)."""
    suites = sorted(set(table) - {ALL})
    return suites + [ALL] if len(suites) > 1 else suites


def compare(folder_a: str, folder_b: str) -> dict:
    """How two results folders of the same grid agree (e.g. one command run twice, or on two cards).

    -> {"episodes": [in A, in B], "shared", "only_a", "only_b", "same_success", "same_record" (every
    OUTCOME_KEYS field), "by_condition": {condition: {"shared", "same_success", "same_record"}},
    "cells": [{"scope", "config", "condition", "a", "b" (success %), "a_ci", "b_ci" (Wilson 95%),
    "difference" (points, A - B), "overlap"}], "largest"}: the cells are over the shared episodes,
    per suite (and "all" for several suites), averages included; "largest" is the per-condition cell
    of a suite with the largest |difference|."""
    recs = []
    for folder in (folder_a, folder_b):
        with store_mod.Store.open(folder) as s:
            recs.append({tuple(r[k] for k in store_mod.KEY): r for r in s.records()})
    a, b = recs
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError(f"{folder_a} and {folder_b} share no episode (suite, task, config, condition, seed); "
                         "compare folders of the same grid")
    by_condition: dict = collections.defaultdict(collections.Counter)
    for key in shared:
        c = by_condition[a[key]["condition"]]
        c["shared"] += 1
        c["same_success"] += a[key]["success"] == b[key]["success"]
        c["same_record"] += all(a[key][k] == b[key][k] for k in OUTCOME_KEYS)
    tables = [robustness([side[k] for k in shared]) for side in (a, b)]
    cells = []
    for scope in _scopes(tables[0]):
        for (cfg, cond), ca in tables[0][scope]["cells"].items():
            cb = tables[1][scope]["cells"][(cfg, cond)]
            if not ca["episodes"]:
                continue
            cells.append({"scope": scope, "config": cfg, "condition": cond, "episodes": ca["episodes"],
                          "a": ca["success"], "b": cb["success"], "a_ci": [ca["lo"], ca["hi"]], "b_ci": [cb["lo"], cb["hi"]],
                          "difference": ca["success"] - cb["success"],
                          "overlap": ca["lo"] <= cb["hi"] and cb["lo"] <= ca["hi"]})
    total = sum(by_condition.values(), collections.Counter())
    return {"episodes": [len(a), len(b)], "shared": len(shared), "only_a": len(set(a) - set(b)),
            "only_b": len(set(b) - set(a)), "same_success": total["same_success"], "same_record": total["same_record"],
            "by_condition": {c: dict(by_condition[c]) for c in _order(set(by_condition), CONDITION_LABELS)},
            "cells": cells,
            "largest": max((c for c in cells if c["scope"] != ALL and c["condition"] != "average"),
                           key=lambda c: abs(c["difference"]))}


def compare_markdown(result: dict, folder_a: str, folder_b: str) -> str:
    """The comparison as text: the agreement per condition, then each cell A against B."""
    lines = [f"A: {folder_a} ({result['episodes'][0]} episodes), B: {folder_b} ({result['episodes'][1]}); "
             f"{result['shared']} shared: the same success on {result['same_success']}, "
             f"the same record on {result['same_record']}", "",
             "| condition | shared | same success | same record |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| {CONDITION_LABELS.get(c, c)} | {v['shared']} | {v['same_success']} | {v['same_record']} |"
              for c, v in result["by_condition"].items()]
    lines += ["", "| scope | configuration | condition | A [Wilson 95%] | B [Wilson 95%] | A - B | overlap |",
              "| --- | --- | --- | ---: | ---: | ---: | --- |"]
    for c in result["cells"]:
        lines.append(f"| {c['scope']} | {CONFIG_LABELS.get(c['config'], c['config'])} | "
                     f"{CONDITION_LABELS.get(c['condition'], c['condition'])} | "
                     f"{_pct(c['a'])} [{_pct(c['a_ci'][0])}, {_pct(c['a_ci'][1])}] | "
                     f"{_pct(c['b'])} [{_pct(c['b_ci'][0])}, {_pct(c['b_ci'][1])}] | {c['difference']:+.1f} | "
                     f"{'yes' if c['overlap'] else 'no'} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", help="an eval.run results folder")
    ap.add_argument("--out", default=None, help="default: FOLDER/report")
    ap.add_argument("--compare", default=None, metavar="OTHER",
                    help="instead of a report: how FOLDER's episodes agree with OTHER's (text and a JSON line)")
    ap.add_argument("--video", action="append", default=[], help="suite:task:config:condition:seed (repeatable)")
    ap.add_argument("--policy", default=None, help="policy for the videos (default: the folder's)")
    ap.add_argument("--verifier", default=None,
                    help="the run's verifier checkpoint, for learned_prompt videos (default: where the run found it)")
    args = ap.parse_args(argv)
    if args.compare:
        try:
            result = compare(args.folder, args.compare)
        except (ValueError, FileNotFoundError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(compare_markdown(result, args.folder, args.compare))
        print(json.dumps(result))
        return 0
    try:
        for spec in args.video:
            parse_video(spec)
        result = write_report(args.folder, args.out)
        policy = None
        if args.video:
            from eval import run

            with store_mod.Store.open(args.folder) as s:
                policy = run.connect_policy(args.policy or s.protocol()["policy"])
        videos = [video(args.folder, spec, result["out"], policy, verifier=args.verifier) for spec in args.video]
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if videos:
        with open(os.path.join(result["out"], "report.md"), "a") as f:
            f.write("\n" + videos_markdown(videos))
    for v in videos:
        if not v["matches_store"]:
            print(f"warning: the replay of {v['path']} differs from the stored record (another backend or GPU "
                  "non-determinism); the video shows the replay", file=sys.stderr)
    result["files"] += [v["path"] for v in videos]
    result["videos"] = [{"path": v["path"], "matches_store": v["matches_store"]} for v in videos]
    for f in result["files"]:
        print(f)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
