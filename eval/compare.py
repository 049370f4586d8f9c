"""How two results folders of one grid agree (one command run twice, or on two cards).

    result = compare("results/A", "results/B")
    print(compare_markdown(result, "results/A", "results/B"))

(`python -m eval.report A --compare B` prints both and the result as a JSON line.)
"""

from __future__ import annotations

import collections

from eval import store as store_mod
from eval.labels import CONDITION_LABELS, condition_label, config_label, order
from eval.stats import ALL, AVERAGE, robustness, scopes
from eval.tables import pct

# What an episode did (a store row less its key and how it ran): two records are the same episode
# when these agree (a video's replay against the store; `compare`'s same records).
OUTCOME_KEYS = ("success", "steps", "perturbation", "triggers", "recovery_actions", "policy_error")


def same_record(a: dict, b: dict) -> bool:
    """Whether two records (store rows or `EpisodeRecord.as_dict()`) agree on every OUTCOME_KEYS field."""
    return all(a[k] == b[k] for k in OUTCOME_KEYS)


def compare(folder_a: str, folder_b: str) -> dict:
    """How two results folders of the same grid agree.

    -> {"episodes": [in A, in B], "shared", "only_a", "only_b", "same_success", "same_record" (every
    OUTCOME_KEYS field), "by_condition": {condition: {"shared", "same_success", "same_record"}},
    "cells": [{"scope", "config", "condition", "episodes", "a", "b" (success %), "a_ci", "b_ci"
    (Wilson 95%), "difference" (points, A - B), "overlap"}], "largest"}: the cells are over the
    shared episodes, per suite (and "all" for several suites), averages included; "largest" is the
    per-condition cell of a suite with the largest |difference|."""
    a, b = _keyed(folder_a), _keyed(folder_b)
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError(
            f"{folder_a} and {folder_b} share no episode (suite, task, config, condition, seed); "
            "compare folders of the same grid"
        )
    by_condition = _agreement(a, b, shared)
    cells = _cells(robustness([a[k] for k in shared]), robustness([b[k] for k in shared]))
    total = sum(by_condition.values(), collections.Counter())
    return {
        "episodes": [len(a), len(b)],
        "shared": len(shared),
        "only_a": len(set(a) - set(b)),
        "only_b": len(set(b) - set(a)),
        "same_success": total["same_success"],
        "same_record": total["same_record"],
        "by_condition": {c: dict(by_condition[c]) for c in order(set(by_condition), CONDITION_LABELS)},
        "cells": cells,
        "largest": max(
            (c for c in cells if c["scope"] != ALL and c["condition"] != AVERAGE), key=lambda c: abs(c["difference"])
        ),
    }


def _keyed(folder: str) -> dict:
    """A folder's records by their store key (suite, task, config, condition, seed, episode)."""
    with store_mod.Store.open(folder) as s:
        return {tuple(r[k] for k in store_mod.KEY): r for r in s.records()}


def _agreement(a: dict, b: dict, shared: list) -> dict:
    """{condition: Counter(shared, same_success, same_record)} over the `shared` keys."""
    by_condition: dict = collections.defaultdict(collections.Counter)
    for key in shared:
        c = by_condition[a[key]["condition"]]
        c["shared"] += 1
        c["same_success"] += a[key]["success"] == b[key]["success"]
        c["same_record"] += same_record(a[key], b[key])
    return by_condition


def _cells(table_a: dict, table_b: dict) -> list[dict]:
    """Each non-empty cell of A's `robustness` table beside B's: success, interval, difference, overlap."""
    cells = []
    for scope in scopes(table_a):
        for (cfg, cond), ca in table_a[scope]["cells"].items():
            cb = table_b[scope]["cells"][(cfg, cond)]
            if not ca["episodes"]:
                continue
            cells.append(
                {
                    "scope": scope,
                    "config": cfg,
                    "condition": cond,
                    "episodes": ca["episodes"],
                    "a": ca["success"],
                    "b": cb["success"],
                    "a_ci": [ca["lo"], ca["hi"]],
                    "b_ci": [cb["lo"], cb["hi"]],
                    "difference": ca["success"] - cb["success"],
                    "overlap": ca["lo"] <= cb["hi"] and cb["lo"] <= ca["hi"],
                }
            )
    return cells


def compare_markdown(result: dict, folder_a: str, folder_b: str) -> str:
    """The comparison as text: the agreement per condition, then each cell A against B."""
    lines = [
        f"A: {folder_a} ({result['episodes'][0]} episodes), B: {folder_b} ({result['episodes'][1]}); "
        f"{result['shared']} shared: the same success on {result['same_success']}, "
        f"the same record on {result['same_record']}",
        "",
        "| condition | shared | same success | same record |",
        "| --- | ---: | ---: | ---: |",
    ]
    lines += [
        f"| {condition_label(c)} | {v['shared']} | {v['same_success']} | {v['same_record']} |"
        for c, v in result["by_condition"].items()
    ]
    lines += [
        "",
        "| scope | configuration | condition | A [Wilson 95%] | B [Wilson 95%] | A - B | overlap |",
        "| --- | --- | --- | ---: | ---: | ---: | --- |",
    ]
    for c in result["cells"]:
        lines.append(
            f"| {c['scope']} | {config_label(c['config'])} | {condition_label(c['condition'])} | "
            f"{pct(c['a'])} [{pct(c['a_ci'][0])}, {pct(c['a_ci'][1])}] | "
            f"{pct(c['b'])} [{pct(c['b_ci'][0])}, {pct(c['b_ci'][1])}] | {c['difference']:+.1f} | "
            f"{'yes' if c['overlap'] else 'no'} |"
        )
    return "\n".join(lines)
