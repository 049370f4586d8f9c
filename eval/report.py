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

Gate diagnostics (trigger precision, recovery success, interventions and recovery actions per
episode, median trigger step, false triggers, rescued / broken), each episode paired with the No
Assistance episode of the same (suite, task, condition, seed): defined in `eval.stats`. Trigger
precision counts a trigger only at or after an observable failure onset of its episode; for a
store written before onsets were recorded it falls back to the paired rule, and the line under
each gate table says which rule it used (gate.csv: `precision_rule`, with
`trigger_precision_paired` and `triggers_before_onset` beside it).

Videos re-simulate the episode from its seed under the folder's protocol (the same episode id, so
the stand-in policy draws the same), both 112 px views side by side (agent view, wrist), every
`FRAME_EVERY` env steps, and for a configuration with a monitor a strip under the frames: its risk
(learned verifier) or alarm (rule teacher) over time against the threshold of the gate it ran (the
checkpoint's own for the learned verifier), the stage it sees as a colour band, and ticks at
triggers. On the same backend the replay reproduces the stored record (checked; a mismatch is
reported, e.g. across GPU runs). report.md then gains a Videos section: each GIF beside the stored
record and the replay's (success, steps, triggers, device).

The pieces: `eval.stats` (Wilson intervals, the robustness table, gate diagnostics), `eval.tables`
(markdown and CSV), `eval.figures` (the bar chart), `eval.video` (replays and GIFs), `eval.compare`
(`--compare`); this module composes them.
"""

from __future__ import annotations

import argparse
import os
import sys

from envs_mjx import cli
from eval import figures, stats, tables
from eval import store as store_mod
from eval.compare import compare, compare_markdown

TRIGGER_NOTE = (
    "Trigger precision: a trigger is true when it fires at or after an observable failure onset of its own "
    "episode (a teacher failure event other than TIMEOUT) and the No Assistance episode of the same suite, "
    "task, condition and seed failed; where onsets were not recorded, when that No Assistance episode failed "
    "(the rule each gate table used is named under it). "
    "Recovery success: triggered episodes that succeeded. NA-solved: episodes No Assistance solved."
)


def write_report(folder: str, out: str | None = None) -> dict:
    """All tables and the figure of a results folder into `out` (default FOLDER/report).
    -> {"out", "files" (report.md first), "episodes"}."""
    out = out or os.path.join(folder, "report")
    with store_mod.Store.open(folder) as s:
        records, proto = s.records(), s.protocol()
    if not records:
        raise ValueError(f"{folder} holds no episodes yet; run python -m eval.run --out {folder}")
    os.makedirs(out, exist_ok=True)
    table, rows, tasks = stats.robustness(records), stats.gate_diagnostics(records), stats.per_task(records)
    files = tables.write_csvs(table, rows, out)
    files.append(tables.write_per_task_csv(tasks, os.path.join(out, "per_task.csv")))
    files.append(figures.bar_chart(table, stats.ALL, os.path.join(out, "overall.png")))
    md = _header(folder, records, proto)
    for scope in stats.scopes(table):
        md += _scope_sections(scope, table, rows, tasks)
    md += [TRIGGER_NOTE, ""]
    path = os.path.join(out, "report.md")
    with open(path, "w") as f:
        f.write("\n".join(md))
    return {"out": out, "files": [path] + files, "episodes": len(records)}


def _header(folder: str, records: list[dict], proto: dict) -> list[str]:
    """report.md's title, what the folder holds (episodes, policy, devices, coverage) and the figure."""
    devices = ", ".join(sorted({r["device"] or "?" for r in records}))
    return [
        f"# Results: {folder}",
        "",
        f"{len(records)} episodes; policy `{proto.get('policy')}`; {proto.get('episodes_per_condition')} "
        f"episodes per condition; devices {devices}.",
        "",
        *tables.coverage(records, proto),
        "![overall](overall.png)",
        "",
    ]


def _scope_sections(scope: str, table: dict, rows: list[dict], tasks: dict) -> list[str]:
    """report.md's sections of one scope: robustness, Wilson, gate diagnostics (if any), per task (suites)."""
    name = "All suites" if scope == stats.ALL else scope
    md = [
        f"## {name}: success % (change against No Assistance, points)",
        "",
        tables.robustness_markdown(table, scope),
        "",
        f"### {name}: success % [Wilson 95%] (episodes)",
        "",
        tables.wilson_markdown(table, scope),
        "",
    ]
    if any(r["scope"] == scope for r in rows):
        md += [f"### {name}: gate diagnostics", "", tables.gate_markdown(rows, scope), ""]
    if scope != stats.ALL:
        md += [f"### {name}: per task", "", tables.per_task_markdown(tasks, scope), ""]
    return md


def _parser() -> argparse.ArgumentParser:
    ap = cli.parser(__doc__)
    ap.add_argument("folder", help="an eval.run results folder")
    ap.add_argument("--out", default=None, help="default: FOLDER/report")
    ap.add_argument(
        "--compare",
        default=None,
        metavar="OTHER",
        help="instead of a report: how FOLDER's episodes agree with OTHER's (text and a JSON line)",
    )
    ap.add_argument("--video", action="append", default=[], help="suite:task:config:condition:seed (repeatable)")
    cli.add_allow_module(ap)
    ap.add_argument("--policy", default=None, help="policy for the videos (default: the folder's)")
    ap.add_argument(
        "--verifier",
        default=None,
        help="the run's verifier checkpoint, for learned_prompt videos (default: where the run found it)",
    )
    return ap


@cli.command
def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    cli.import_allowed(args.allow_module)
    with cli.bad_input():
        if args.compare:
            return _compare(args.folder, args.compare)
        if args.video:
            from eval import video  # JAX and the simulation stack: imported only when there are videos

            for spec in args.video:
                video.parse_video(spec)  # a bad spec fails before anything is written
        result = write_report(args.folder, args.out)
        videos = _videos(args, result["out"]) if args.video else []
    result["files"] += [v["path"] for v in videos]
    result["videos"] = [{"path": v["path"], "matches_store": v["matches_store"]} for v in videos]
    for f in result["files"]:
        print(f)
    cli.emit(result)
    return 0


def _compare(folder: str, other: str) -> int:
    """`--compare`: the agreement as text, then as a JSON line."""
    result = compare(folder, other)
    print(compare_markdown(result, folder, other))
    cli.emit(result)
    return 0


def _videos(args, out: str) -> list[dict]:
    """Every `--video` replayed into `out` and listed in its report.md; a replay that differs from
    its stored record is warned about on stderr. -> the `video.replay` results."""
    from eval import run, video

    with store_mod.Store.open(args.folder) as s:
        policy = run.connect_policy(args.policy or s.protocol()["policy"])
    videos = [video.replay(args.folder, spec, out, policy, verifier=args.verifier) for spec in args.video]
    with open(os.path.join(out, "report.md"), "a") as f:
        f.write("\n" + video.videos_markdown(videos))
    for v in videos:
        if not v["matches_store"]:
            print(
                f"warning: the replay of {v['path']} differs from the stored record (another backend or GPU "
                "non-determinism); the video shows the replay",
                file=sys.stderr,
            )
    return videos


if __name__ == "__main__":
    sys.exit(main())
