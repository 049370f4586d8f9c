"""The statistics of an `eval.run` results folder: pure functions over its records (NumPy).

    table = robustness(records)          # {scope: {"configs", "conditions", "cells"}}
    rows = gate_diagnostics(records)     # one row per (scope, configuration with a monitor, condition)
    lo, hi = wilson(successes, episodes)

A record is a store row (`eval.store.Store.records`). A scope is a suite, or ALL for the episodes of
every suite pooled.

Robustness: per scope, configuration and condition the success % with its Wilson 95% interval and
the change against No Assistance in points; AVERAGE is the mean of the condition columns, its
interval Wilson's on the pooled counts.

Gate diagnostics, per configuration and condition, each episode paired with the No Assistance
episode of the same (suite, task, condition, seed) when the store has it:

- trigger precision (`trigger_precision`, `precision_rule` "onset"): true triggers / triggers of
  paired episodes, where a trigger is *true* when it fires at or after an observable onset of its
  own episode (its step >= the first of the record's `onsets`: env steps of teacher failure events
  other than TIMEOUT, `corrector.teacher.OnsetObserver`) and its paired No Assistance episode
  failed (the episode needed help, and the help came once the failure showed). Where an episode
  of the group has no recorded onsets (`onsets` None, unknown: a store written before they were
  recorded) it is the paired precision instead, and `precision_rule` says "paired";
- paired trigger precision (`trigger_precision_paired`): the same ratio where a trigger is true
  when its paired No Assistance episode failed, whenever it fired (the earlier definition);
- triggers before onset (`triggers_before_onset`): share of all triggers (paired or not) that fire
  before their episode's first onset, a trigger of an episode without onsets counting as before
  (as `corrector.metrics.pre_onset_share`); None where onsets are unknown or there are no triggers;
- recovery success: episodes with >= 1 trigger that succeeded / episodes with >= 1 trigger;
- interventions per episode and recovery actions per episode (means over all episodes);
- median trigger step: the env step at which triggers fired (early ones, in the window where
  target shifts happen, are a verifier reacting to the time in the episode more than to the scene);
- false triggers: triggers on episodes No Assistance solved, per solved episode, and the share of
  solved episodes with any; rescued / broken: episodes No Assistance failed that succeed / solved
  that fail.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from eval.labels import CONDITION_LABELS, CONFIG_LABELS, order

Z95 = 1.959963984540054  # two-sided 95% normal quantile
ALL = "all"  # the scope that pools every suite
AVERAGE = "average"  # the column after the conditions: their mean
BASELINE = "no_assist"  # the configuration every other is measured against


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion, (lo, hi) in [0, 1]; (nan, nan) for n = 0."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # min / max: at p = 0 or 1 rounding can put the bound a hair inside p
    return max(0.0, min(p, centre - half)), min(1.0, max(p, centre + half))


# --- robustness ----------------------------------------------------------------------------------
def robustness(records: list[dict]) -> dict:
    """{scope: {"configs": [...], "conditions": [...], "cells": {(config, condition | AVERAGE): cell}}}
    for every suite and ALL, scopes in the order their first record comes. A cell: episodes,
    successes, success (%), delta (points against No Assistance, None without it or for it), lo, hi
    (Wilson 95%, %)."""
    return {scope: _scope_table(recs) for scope, recs in _by_scope(records).items()}


def _by_scope(records: list[dict]) -> dict[str, list[dict]]:
    """{suite: its records, ALL: every record}, keyed in the order the scopes first appear."""
    scopes = collections.defaultdict(list)
    for r in records:
        scopes[r["suite"]].append(r)
        scopes[ALL].append(r)
    return scopes


def _scope_table(recs: list[dict]) -> dict:
    """One scope of `robustness`: cells per (configuration, condition), the average, the deltas."""
    configs = order({r["config"] for r in recs}, CONFIG_LABELS)
    conditions = order({r["condition"] for r in recs}, CONDITION_LABELS)
    episodes = collections.Counter((r["config"], r["condition"]) for r in recs)
    successes = collections.Counter((r["config"], r["condition"]) for r in recs if r["success"])
    cells = {}
    for cfg in configs:
        for cond in conditions:
            n, k = episodes[(cfg, cond)], successes[(cfg, cond)]
            cells[(cfg, cond)] = _cell(k, n, 100 * k / n if n else math.nan)
        cells[(cfg, AVERAGE)] = _average(cfg, conditions, cells)
    for (cfg, cond), cell in cells.items():
        base = cells.get((BASELINE, cond))
        cell["delta"] = None if base is None or cfg == BASELINE else cell["success"] - base["success"]
    return {"configs": configs, "conditions": conditions, "cells": cells}


def _average(cfg: str, conditions: list[str], cells: dict) -> dict:
    """The AVERAGE cell of one configuration: mean success over conditions, Wilson on the pooled counts."""
    rates = [cells[(cfg, c)]["success"] for c in conditions]
    k = sum(cells[(cfg, c)]["successes"] for c in conditions)
    n = sum(cells[(cfg, c)]["episodes"] for c in conditions)
    return _cell(k, n, float(np.nanmean(rates)) if n else math.nan)


def _cell(k: int, n: int, success: float) -> dict:
    lo, hi = wilson(k, n)
    return {"episodes": n, "successes": k, "success": success, "lo": 100 * lo, "hi": 100 * hi}


def scopes(table: dict) -> list:
    """The suites of a `robustness` table, then ALL where there are several (one suite: it would repeat it)."""
    suites = sorted(set(table) - {ALL})
    return suites + [ALL] if len(suites) > 1 else suites


def per_task(records: list[dict]) -> dict:
    """{(suite, task, config, condition): (successes, episodes)}, sorted by key: where in a suite a
    configuration wins or loses (a suite's average can hide a task that always fails)."""
    counts: dict = collections.defaultdict(lambda: [0, 0])
    for r in records:
        c = counts[(r["suite"], r["task"], r["config"], r["condition"])]
        c[0] += int(r["success"])
        c[1] += 1
    return {k: tuple(v) for k, v in sorted(counts.items())}


# --- gate diagnostics ----------------------------------------------------------------------------
def gate_diagnostics(records: list[dict]) -> list[dict]:
    """Rows {"scope", "config", "condition", **the module doc's diagnostics} per scope (suites, then
    ALL), configuration with a monitor and condition."""
    base = {_pair(r): r["success"] for r in records if r["config"] == BASELINE}
    groups = collections.defaultdict(list)
    for r in records:
        if r["config"] != BASELINE:
            for scope in (r["suite"], ALL):
                groups[(scope, r["config"], r["condition"])].append(r)
    rows = []
    for scope in order({k[0] for k in groups}, [ALL]):
        for cfg in order({k[1] for k in groups if k[0] == scope}, CONFIG_LABELS):
            for cond in order({k[2] for k in groups if k[:2] == (scope, cfg)}, CONDITION_LABELS):
                rows.append(
                    {"scope": scope, "config": cfg, "condition": cond, **_diagnose(groups[(scope, cfg, cond)], base)}
                )
    return rows


def _pair(r: dict) -> tuple:
    """The key pairing an episode with the No Assistance episode of the same scenario."""
    return r["suite"], r["task"], r["condition"], r["seed"]


def _diagnose(recs: list[dict], base: dict) -> dict:
    """The diagnostics of one group of episodes; `base`: `_pair` key -> No Assistance success."""
    paired = [(r, base[_pair(r)]) for r in recs if _pair(r) in base]
    triggered = [r for r in recs if r["n_triggers"] > 0]
    paired_triggers = sum(r["n_triggers"] for r, _ in paired)
    true_paired = sum(r["n_triggers"] for r, solved in paired if not solved)
    known = all(r.get("onsets") is not None for r in recs)  # None: not recorded (an older store)
    if known:
        true = sum(_from_onset(r) for r, solved in paired if not solved)
        before = _ratio(sum(r["n_triggers"] - _from_onset(r) for r in recs), sum(r["n_triggers"] for r in recs))
    else:
        true, before = true_paired, None
    solved = [r for r, ok in paired if ok]
    steps = [t["step"] for r in recs for t in r["triggers"]]
    return {
        "episodes": len(recs),
        "paired": len(paired),
        "triggers": sum(r["n_triggers"] for r in recs),
        "trigger_precision": _ratio(true, paired_triggers),
        "precision_rule": "onset" if known else "paired",
        "trigger_precision_paired": _ratio(true_paired, paired_triggers),
        "triggers_before_onset": before,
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


def _from_onset(r: dict) -> int:
    """Triggers of a record that fire at or after its first observable onset (none without onsets)."""
    if not r["onsets"]:
        return 0
    first = min(r["onsets"])
    return sum(t["step"] >= first for t in r["triggers"])


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None
