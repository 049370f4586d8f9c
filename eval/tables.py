"""Markdown and CSV tables of the statistics in `eval.stats`.

    robustness_markdown(table, scope)   # the paper's table: success % (change against No Assistance)
    wilson_markdown(table, scope)       # success % [Wilson 95%] (episodes)
    gate_markdown(rows, scope)          # gate diagnostics, with the trigger-precision rule it used
    per_task_markdown(cells, suite)     # success % per task
    coverage(records, proto)            # the tasks present, and a grid short of its protocol flagged
    write_csvs(table, rows, out)        # robustness.csv, gate.csv
    write_per_task_csv(cells, path)     # per_task.csv

Percentages print with one decimal, "-" for none; CSV numbers are rounded to CSV_DIGITS, empty for
none.
"""

from __future__ import annotations

import collections
import csv
import math
import os

from eval.labels import CONDITION_LABELS, CONFIG_LABELS, column_label, condition_label, config_label, order
from eval.stats import AVERAGE

CSV_DIGITS = 4  # decimals kept in the CSVs (0.01 points of a percentage)

# Gate diagnostics' columns: (row key, header, format): "%" a ratio shown as a percentage, "f" two
# decimals, "0" no decimals, "d" an integer count.
GATE_COLUMNS = [
    ("trigger_precision", "trigger precision", "%"),
    ("recovery_success", "recovery success", "%"),
    ("interventions_per_episode", "interventions / ep", "f"),
    ("median_trigger_step", "median trigger step", "0"),
    ("recovery_actions_per_episode", "recovery actions / ep", "f"),
    ("false_triggers_per_solved", "false triggers / NA-solved ep", "f"),
    ("solved_with_false_trigger", "NA-solved eps with a false trigger", "%"),
    ("rescued", "rescued", "d"),
    ("broken", "broken", "d"),
    ("episodes", "episodes", "d"),
]


def pct(x: float | None) -> str:
    """A percentage for a table: '66.7'; '-' for None or nan."""
    return "-" if x is None or math.isnan(x) else f"{x:.1f}"


# --- markdown ------------------------------------------------------------------------------------
def robustness_markdown(table: dict, scope: str) -> str:
    """The paper's table for one scope of `stats.robustness`: success % (change against No
    Assistance, points)."""

    def fmt(cell):
        delta = cell["delta"]
        return pct(cell["success"]) + ("" if delta is None or math.isnan(delta) else f" ({delta:+.1f})")

    return _config_table(table[scope], fmt)


def wilson_markdown(table: dict, scope: str) -> str:
    """Success % [Wilson 95% interval] (episodes) for one scope of `stats.robustness`."""
    return _config_table(
        table[scope], lambda x: f"{pct(x['success'])} [{pct(x['lo'])}, {pct(x['hi'])}] ({x['episodes']})"
    )


def _config_table(t: dict, fmt) -> str:
    """Markdown: a row per configuration, a column per condition + average, cells `fmt(cell)`."""
    cols = t["conditions"] + [AVERAGE]
    lines = ["| configuration | " + " | ".join(column_label(c) for c in cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for cfg in t["configs"]:
        lines.append(f"| {config_label(cfg)} | " + " | ".join(fmt(t["cells"][(cfg, c)]) for c in cols) + " |")
    return "\n".join(lines)


def gate_markdown(rows: list[dict], scope: str) -> str:
    """The `stats.gate_diagnostics` rows of one scope: a row per (configuration, condition), then
    `precision_note`'s line."""
    lines = [
        "| configuration | condition | " + " | ".join(h for _, h, _ in GATE_COLUMNS) + " |",
        "| --- | --- |" + " ---: |" * len(GATE_COLUMNS),
    ]
    for r in rows:
        if r["scope"] == scope:
            vals = [_gate_value(r[key], kind) for key, _, kind in GATE_COLUMNS]
            lines.append(
                f"| {config_label(r['config'])} | {condition_label(r['condition'])} | " + " | ".join(vals) + " |"
            )
    note = precision_note(rows, scope)
    return "\n".join(lines + (["", note] if note else []))


# What `stats.gate_diagnostics`'s `precision_rule` values mean, for the line under a gate table.
PRECISION_RULES = {
    "onset": "onset (a trigger is true when it fires at or after an observable failure onset of its own "
    "episode and the paired No Assistance episode failed)",
    "paired": "paired (a trigger is true when the paired No Assistance episode failed, whenever it fired: "
    "these episodes' onsets were not recorded)",
}


def precision_note(rows: list[dict], scope: str) -> str:
    """The line under a gate table naming the trigger-precision rule of its rows (both, by
    configuration and condition, where a scope mixes them); "" without rows."""
    rules = collections.defaultdict(list)
    for r in rows:
        if r["scope"] == scope:
            rules[r["precision_rule"]].append(f"{config_label(r['config'])} / {condition_label(r['condition'])}")
    if not rules:
        return ""
    if len(rules) == 1:
        return f"Trigger precision rule: {PRECISION_RULES[next(iter(rules))]}."
    return (
        "Trigger precision rules: "
        + "; ".join(f"{PRECISION_RULES[rule]} for {', '.join(cells)}" for rule, cells in sorted(rules.items()))
        + "."
    )


def _gate_value(v, kind: str) -> str:
    """One gate-diagnostics cell in its GATE_COLUMNS format; '-' for None."""
    if v is None:
        return "-"
    if kind == "%":
        return pct(100 * v)
    if kind == "f":
        return f"{v:.2f}"
    if kind == "0":
        return f"{v:.0f}"
    return str(v)


def per_task_markdown(cells: dict, suite: str) -> str:
    """Markdown for one suite of `stats.per_task`: a row per task, a column per condition, each cell
    the success % of every configuration present, in CONFIG_LABELS order, joined by " / "."""
    keys = [k for k in cells if k[0] == suite]
    configs = order({k[2] for k in keys}, CONFIG_LABELS)
    conditions = order({k[3] for k in keys}, CONDITION_LABELS)
    lines = [
        "| task | " + " | ".join(condition_label(c) for c in conditions) + " |",
        "| ---: |" + " ---: |" * len(conditions),
    ]
    for task in sorted({k[1] for k in keys}):
        row = []
        for cond in conditions:
            vals = [cells.get((suite, task, cfg, cond)) for cfg in configs]
            row.append(" / ".join("-" if v is None else f"{100 * v[0] / v[1]:.0f}" for v in vals))
        lines.append(f"| {task} | " + " | ".join(row) + " |")
    legend = " / ".join(config_label(c) for c in configs)
    return f"Success % per task: {legend}.\n\n" + "\n".join(lines)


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
            line += f" (**incomplete**: the protocol asks for {want}; rerun the same `eval.run` command to finish it)"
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


# --- CSV -----------------------------------------------------------------------------------------
def write_csvs(table: dict, rows: list[dict], out: str) -> list[str]:
    """robustness.csv and gate.csv in folder `out`. -> their paths."""
    return [
        write_robustness_csv(table, os.path.join(out, "robustness.csv")),
        write_gate_csv(rows, os.path.join(out, "gate.csv")),
    ]


def write_robustness_csv(table: dict, path: str) -> str:
    """A row per (scope, configuration, condition or average) of `stats.robustness`. -> `path`."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "scope",
                "config",
                "condition",
                "episodes",
                "successes",
                "success_pct",
                "delta_vs_no_assist_pts",
                "wilson95_lo_pct",
                "wilson95_hi_pct",
            ]
        )
        for scope, t in table.items():
            for cfg in t["configs"]:
                for cond in t["conditions"] + [AVERAGE]:
                    c = t["cells"][(cfg, cond)]
                    w.writerow(
                        [
                            scope,
                            cfg,
                            cond,
                            c["episodes"],
                            c["successes"],
                            _num(c["success"]),
                            _num(c["delta"]),
                            _num(c["lo"]),
                            _num(c["hi"]),
                        ]
                    )
    return path


def write_gate_csv(rows: list[dict], path: str) -> str:
    """The `stats.gate_diagnostics` rows, every field a column (an empty file without rows). -> `path`."""
    with open(path, "w", newline="") as f:
        if rows:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows({k: _num(v) if isinstance(v, float) else v for k, v in r.items()} for r in rows)
    return path


def write_per_task_csv(cells: dict, path: str) -> str:
    """A row per (suite, task, configuration, condition) of `stats.per_task`. -> `path`."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["suite", "task", "config", "condition", "episodes", "successes", "success_pct"])
        for (suite, task, cfg, cond), (k, n) in cells.items():
            w.writerow([suite, task, cfg, cond, n, k, round(100 * k / n, CSV_DIGITS)])
    return path


def _num(x):
    """A CSV value: floats rounded to CSV_DIGITS, '' for None or nan, anything else as it is."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return ""
    return round(x, CSV_DIGITS) if isinstance(x, float) else x
