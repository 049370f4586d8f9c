"""eval.report and the modules it composes (eval.stats, eval.tables, eval.compare): Wilson intervals
against known values; the robustness table and the gate diagnostics of a hand-built store; the
figure; --compare. (Videos: tests/test_video.py, and a replay of a stored episode in
tests/test_eval_run.py.)"""

import csv
import json
import os

import pytest

from eval import compare, report, stats, store, tables

# (suite, config, condition) -> per seed (success, triggers); no_assist seeds pair with the others.
HAND = {
    ("libero_object", "no_assist", "clean"): [(True, 0), (True, 0), (False, 0), (False, 0)],
    ("libero_object", "rule_prompt", "clean"): [(True, 1), (True, 0), (True, 2), (False, 1)],
    ("libero_object", "no_assist", "combined"): [(False, 0)] * 4,
    ("libero_object", "rule_prompt", "combined"): [(True, 1), (False, 0), (False, 0), (False, 0)],
    ("libero_spatial", "no_assist", "clean"): [(True, 0), (True, 0)],
    ("libero_spatial", "rule_prompt", "clean"): [(True, 0), (False, 1)],
}
RECOVERY_ACTIONS_PER_TRIGGER = 7


def hand_records():
    out = []
    for (suite, cfg, cond), eps in HAND.items():
        for seed, (ok, n) in enumerate(eps):
            rec = {
                "seed": seed,
                "condition": cond,
                "success": ok,
                "steps": 50,
                "perturbation": {},
                "triggers": [{"step": 10 * (j + 1), "stage": "GRASP"} for j in range(n)],
                "recovery_actions": RECOVERY_ACTIONS_PER_TRIGGER * n,
                "policy_error": None,
            }
            out.append(store.row(suite, 0, cfg, seed, rec, 1.0, 8, "cpu:0"))
    return out


@pytest.fixture
def hand_store(tmp_path):
    folder = str(tmp_path / "hand")
    with store.Store.open(folder, {"policy": "scripted", "episodes_per_condition": 4, "gate": {"tau": 0.4}}) as s:
        s.insert(hand_records())
    return folder


def test_wilson_interval_known_values():
    assert stats.wilson(5, 10) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    assert stats.wilson(0, 10) == pytest.approx((0.0, 0.277533), abs=1e-6)
    assert stats.wilson(10, 10) == pytest.approx((0.722467, 1.0), abs=1e-6)
    assert stats.wilson(81, 100) == pytest.approx((0.722212, 0.874852), abs=1e-6)
    lo, hi = stats.wilson(0, 0)
    assert lo != lo and hi != hi  # nan: no episodes, no interval
    for n in range(1, 200):  # the interval always holds the observed rate (bar-chart error bars >= 0)
        for k in (0, n):
            lo, hi = stats.wilson(k, n)
            assert lo <= k / n <= hi


def test_robustness_table_of_known_records(hand_store):
    with store.Store.open(hand_store) as s:
        table = stats.robustness(s.records())
    obj = table["libero_object"]["cells"]
    assert obj[("no_assist", "clean")]["success"] == 50.0 and obj[("rule_prompt", "clean")]["success"] == 75.0
    assert obj[("rule_prompt", "clean")]["delta"] == 25.0 and obj[("no_assist", "clean")]["delta"] is None
    assert obj[("rule_prompt", "average")]["success"] == 50.0 and obj[("rule_prompt", "average")]["delta"] == 25.0
    assert (obj[("rule_prompt", "clean")]["lo"], obj[("rule_prompt", "clean")]["hi"]) == pytest.approx(
        [100 * x for x in stats.wilson(3, 4)]
    )
    everything = table[stats.ALL]["cells"]
    assert everything[("no_assist", "clean")]["episodes"] == 6
    assert everything[("rule_prompt", "clean")]["success"] == pytest.approx(400 / 6)
    assert everything[("rule_prompt", "clean")]["delta"] == pytest.approx(0.0)
    md = tables.robustness_markdown(table, "libero_object")
    assert "| Rule + Prompt | 75.0 (+25.0) | 25.0 (+25.0) | 50.0 (+25.0) |" in md
    assert "| No Assistance | 50.0 | 0.0 | 25.0 |" in md
    assert md.splitlines()[0] == "| configuration | Clean | Combined | Average |"


def test_gate_diagnostics_of_known_records(hand_store):
    with store.Store.open(hand_store) as s:
        rows = stats.gate_diagnostics(s.records())
    by = {(r["scope"], r["config"], r["condition"]): r for r in rows}
    clean = by[("libero_object", "rule_prompt", "clean")]
    # triggers 1, 0, 2, 1 on seeds whose No Assistance episode succeeded, succeeded, failed, failed;
    # the hand store has no onsets (as one written before they were recorded): the paired rule
    assert clean["trigger_precision"] == clean["trigger_precision_paired"] == 0.75
    assert clean["precision_rule"] == "paired" and clean["triggers_before_onset"] is None
    assert clean["recovery_success"] == pytest.approx(2 / 3)  # seeds 0, 2, 3 triggered; 0 and 2 succeeded
    assert clean["interventions_per_episode"] == 1.0
    assert clean["median_trigger_step"] == 10.0  # triggers at steps 10 | - | 10, 20 | 10
    assert clean["recovery_actions_per_episode"] == RECOVERY_ACTIONS_PER_TRIGGER
    assert clean["false_triggers"] == 1 and clean["false_triggers_per_solved"] == 0.5
    assert clean["solved_with_false_trigger"] == 0.5
    assert (clean["rescued"], clean["broken"]) == (1, 0)
    spatial = by[("libero_spatial", "rule_prompt", "clean")]
    assert spatial["trigger_precision"] == 0.0 and (spatial["rescued"], spatial["broken"]) == (0, 1)
    pooled = by[(stats.ALL, "rule_prompt", "clean")]
    assert pooled["episodes"] == 6 and pooled["trigger_precision"] == 0.6 and pooled["false_triggers"] == 2
    assert not any(r["config"] == "no_assist" for r in rows)


def test_report_writes_tables_and_the_figure(hand_store, capsys):
    assert report.main([hand_store]) == 0
    out = os.path.join(hand_store, "report")
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 20 and summary["out"] == out
    with open(os.path.join(out, "overall.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with open(os.path.join(out, "robustness.csv")) as f:
        rows = list(csv.DictReader(f))
    combined = [
        r for r in rows if (r["scope"], r["config"], r["condition"]) == ("libero_object", "rule_prompt", "combined")
    ]
    assert combined[0]["success_pct"] == "25.0" and combined[0]["delta_vs_no_assist_pts"] == "25.0"
    md = open(os.path.join(out, "report.md")).read()
    assert (
        "## All suites" in md
        and "| Rule + Prompt | Clean | 75.0 | 66.7 | 1.00 | 10 | 7.00 | 0.50 | 50.0 | 1 | 0 | 4 |" in md
    )
    assert md.count(f"Trigger precision rule: {tables.PRECISION_RULES['paired']}.") == 3  # two suites and all


# Onsets: (seed, No Assistance success, rule_prompt trigger steps, rule_prompt onsets); seed 4 has
# no No Assistance episode (unpaired).
ONSET_CASES = [
    (0, False, [10, 30], [20]),  # one trigger before the onset, one after: 1 true
    (1, False, [20], [20, 40]),  # at the onset's own step: true
    (2, True, [50], [5]),  # after an onset, but No Assistance solved it: not true
    (3, False, [15], []),  # no observable onset: not true, and before
    (4, None, [10], []),  # unpaired: counts in triggers before onset only
]


def onset_records(with_onsets=True):
    out = []
    for seed, na_ok, steps, onsets in ONSET_CASES:
        base = {"seed": seed, "condition": "combined", "steps": 60, "perturbation": {}, "policy_error": None}
        rp = {**base, "success": True, "triggers": [{"step": t, "stage": "GRASP"} for t in steps]}
        rp["recovery_actions"] = 5 * len(steps)
        if with_onsets:
            rp["onsets"] = onsets
        out.append(store.row("libero_object", 0, "rule_prompt", seed, rp))
        if na_ok is not None:
            na = {**base, "success": na_ok, "triggers": [], "recovery_actions": 0}
            if with_onsets:
                na["onsets"] = onsets
            out.append(store.row("libero_object", 0, "no_assist", 100 + seed, na))
    return out


def stored(folder, rows) -> list[dict]:
    with store.Store.open(folder, {"policy": "scripted"}) as s:
        s.insert(rows)
        return s.records()


def test_trigger_precision_counts_triggers_at_or_after_their_episodes_onset(tmp_path):
    recs = stored(str(tmp_path / "onsets"), onset_records())
    (row,) = [r for r in stats.gate_diagnostics(recs) if r["scope"] == "libero_object"]
    assert row["precision_rule"] == "onset"
    assert row["trigger_precision"] == 2 / 5  # paired triggers 2 + 1 + 1 + 1; true: seed 0's second, seed 1's
    assert row["trigger_precision_paired"] == 4 / 5  # No Assistance failed on seeds 0, 1, 3
    assert row["triggers_before_onset"] == 3 / 6  # seed 0's first, seed 3's, seed 4's of 6
    md = tables.gate_markdown(stats.gate_diagnostics(recs), "libero_object")
    assert "| Rule + Prompt | Combined | 40.0 |" in md
    assert md.endswith(f"Trigger precision rule: {tables.PRECISION_RULES['onset']}.")

    # Records without onsets (an older store): the paired rule, and no share before onset.
    old_recs = stored(str(tmp_path / "old"), onset_records(with_onsets=False))
    (old,) = [r for r in stats.gate_diagnostics(old_recs) if r["scope"] == "libero_object"]
    assert old["precision_rule"] == "paired" and old["trigger_precision"] == old["trigger_precision_paired"] == 4 / 5
    assert old["triggers_before_onset"] is None
    # One episode of the group without onsets (a resumed older store) is enough to fall back.
    mixed = [{**r, "onsets": None} if (r["config"], r["seed"]) == ("rule_prompt", 4) else r for r in recs]
    (row,) = [r for r in stats.gate_diagnostics(mixed) if r["scope"] == "libero_object"]
    assert (row["precision_rule"], row["trigger_precision"]) == ("paired", 4 / 5)
    both = stats.gate_diagnostics(recs + [{**r, "condition": "clean", "onsets": None} for r in recs])
    note = tables.precision_note(both, "libero_object")
    assert note.startswith("Trigger precision rules: onset (") and "for Rule + Prompt / Combined; paired (" in note
    assert note.endswith("for Rule + Prompt / Clean.")


def test_report_of_a_missing_folder_is_a_clear_error(tmp_path, capsys):
    assert report.main([str(tmp_path / "nothing")]) == 2
    assert "python -m eval.run --out" in capsys.readouterr().err


def test_coverage_names_tasks_and_flags_an_incomplete_grid(hand_store):
    with store.Store.open(hand_store) as s:
        records, proto = s.records(), s.protocol()
    lines = tables.coverage(records, proto)
    obj, spatial = [ln for ln in lines if ln]
    assert obj.startswith("- libero_object: tasks 0; 4 episodes") and "incomplete" not in obj
    assert (
        spatial.startswith("- libero_spatial: tasks 0; 2 episodes")
        and "**incomplete**: the protocol asks for 4" in spatial
    )
    assert tables._ranges([0, 1, 2, 5, 7, 8]) == "0-2, 5, 7-8"


def test_per_task_table_splits_a_suite_by_task(hand_store):
    with store.Store.open(hand_store) as s:
        records = s.records()
    # Move seeds 2 and 3 of LIBERO-Object to task 4: the suite's cells split into two tasks.
    for r in records:
        if r["suite"] == "libero_object" and r["seed"] >= 2:
            r["task"] = 4
    cells = stats.per_task(records)
    assert cells[("libero_object", 0, "no_assist", "clean")] == (2, 2)
    assert cells[("libero_object", 4, "no_assist", "clean")] == (0, 2)
    assert cells[("libero_object", 4, "rule_prompt", "clean")] == (1, 2)
    assert cells[("libero_spatial", 0, "rule_prompt", "clean")] == (1, 2)
    md = tables.per_task_markdown(cells, "libero_object").splitlines()
    assert md[0] == "Success % per task: No Assistance / Rule + Prompt."
    assert md[2] == "| task | Clean | Combined |"
    assert md[4:] == ["| 0 | 100 / 100 | 0 / 50 |", "| 4 | 0 / 50 | 0 / 0 |"]


def test_report_writes_the_per_task_csv(hand_store, capsys):
    assert report.main([hand_store]) == 0
    with open(os.path.join(hand_store, "report", "per_task.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(HAND)  # one task per (suite, config, condition) in the hand store
    row = next(
        r for r in rows if (r["suite"], r["config"], r["condition"]) == ("libero_object", "rule_prompt", "clean")
    )
    assert (row["task"], row["episodes"], row["successes"], row["success_pct"]) == ("0", "4", "3", "75.0")
    assert "### libero_object: per task" in open(os.path.join(hand_store, "report", "report.md")).read()


def test_compare_counts_agreement_and_cell_differences(hand_store, tmp_path, capsys):
    """One store against a copy with one success flipped, one length changed and one episode left out."""
    rows = hand_records()
    other = []
    for r in rows:
        key = (r["suite"], r["config"], r["condition"], r["seed"])
        if key == ("libero_object", "no_assist", "clean", 0):
            r = {**r, "success": 0}  # 2 of 4 -> 1 of 4: 50.0 against 25.0
        elif key == ("libero_object", "rule_prompt", "clean", 1):
            r = {**r, "steps": 51}  # same success, another record
        elif key == ("libero_spatial", "rule_prompt", "clean", 1):
            continue  # only in A
        other.append(r)
    folder_b = str(tmp_path / "other")
    with store.Store.open(folder_b, {"policy": "scripted"}) as s:
        s.insert(other)
    result = compare.compare(hand_store, folder_b)
    n = len(rows)
    assert result["episodes"] == [n, n - 1] and result["shared"] == n - 1
    assert (result["only_a"], result["only_b"]) == (1, 0)
    assert result["same_success"] == n - 2 and result["same_record"] == n - 3
    assert result["by_condition"]["clean"] == {"shared": 11, "same_success": 10, "same_record": 9}
    largest = result["largest"]
    assert (largest["scope"], largest["config"], largest["condition"]) == ("libero_object", "no_assist", "clean")
    assert largest["difference"] == pytest.approx(25.0) and largest["overlap"]
    assert {c["scope"] for c in result["cells"]} == {"libero_object", "libero_spatial", "all"}
    assert report.main([hand_store, "--compare", folder_b]) == 0
    out = capsys.readouterr().out
    assert "the same success on 18" in out and json.loads(out.strip().splitlines()[-1])["shared"] == n - 1


def test_compare_of_folders_without_shared_episodes_is_a_clear_error(hand_store, tmp_path, capsys):
    folder_b = str(tmp_path / "other")
    with store.Store.open(folder_b, {"policy": "scripted"}) as s:
        s.insert([{**r, "seed": r["seed"] + 100} for r in hand_records()])
    assert report.main([hand_store, "--compare", folder_b]) == 2
    assert "share no episode" in capsys.readouterr().err


def test_a_bad_video_spec_fails_before_anything_is_written(hand_store, capsys):
    assert report.main([hand_store, "--video", "libero_object:0:rule_prompt"]) == 2
    assert "suite:task:config:condition:seed" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(hand_store, "report"))
