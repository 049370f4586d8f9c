"""When the verifier's risk labels are positive, against the teacher's events and the shifts.

    python -m train.label_figure --data data/verifier/object --out docs/img/label_timing.png [--episodes 10]

Top: one row per episode (those with an observable failure onset first): the samples each label
rule of `train.dataset` marks positive (`horizon`, the paper's: the 10 env steps up to any teacher
event, TIMEOUT included; `onset`: from an observable onset until forward progress), the teacher's
events (marker per `corrector.teacher.Failure`) and the env steps at which the target and goal
shifts were applied. Bottom: over every episode of the collection, the share of samples labelled
positive at each env step under each rule, beside the distribution of shift steps: where a rule's
positives pile up at fixed steps, the time in the episode predicts the label. Prints one JSON line
(the figure's path and the positive share of each rule).
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np

from envs_mjx import cli
from train.dataset import LABEL_RULES, WindowConfig, episode_labels, read_collection

ROW_HEIGHT = 0.32  # inches per episode row
DPI = 120
RULE_COLOURS = {"horizon": "tab:orange", "onset": "tab:blue"}
SHIFT_COLOURS = {"target_shift": "tab:green", "goal_shift": "tab:purple"}


def label_timing_figure(episodes, path: str, rows: int = 10, cfg: WindowConfig = WindowConfig()) -> dict:
    """Writes the figure (PNG) for `train.dataset.Episode`s; -> {"path", "positive_share": {rule: share}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from corrector.teacher import Failure

    if not episodes:
        raise ValueError("no episodes to plot: the collection is empty")
    rules = {r: dataclasses.replace(cfg, labels=r) for r in LABEL_RULES}
    labels = {r: [episode_labels(ep, c) for ep in episodes] for r, c in rules.items()}
    order = sorted(range(len(episodes)), key=lambda i: (not len(episodes[i].onsets()), i))[:rows]
    fig, (top, bottom) = plt.subplots(
        2, 1, figsize=(9, ROW_HEIGHT * len(order) + 3.2), dpi=DPI, height_ratios=[max(len(order), 3), 4]
    )
    half = 0.38
    for row, i in enumerate(order):
        ep = episodes[i]
        for k, (rule, colour) in enumerate(RULE_COLOURS.items()):
            pos = ep.t[labels[rule][i] == 1]
            y = row + (k - 0.5) * half
            top.scatter(pos, np.full(len(pos), y), s=6, marker="s", color=colour, label=rule if row == 0 else None)
        for f in np.unique(ep.failure[ep.failure != 0]):
            at = ep.t[ep.failure == f]
            top.scatter(at, np.full(len(at), row), s=40, marker="x", color="black" if f != Failure.TIMEOUT else "grey")
            top.annotate(
                Failure(int(f)).name.lower(), (at[0], row), fontsize=6, xytext=(3, 3), textcoords="offset points"
            )
        for name, colour in SHIFT_COLOURS.items():
            shift = ep.perturbation.get(name, {})
            if shift.get("outcome") == "applied":
                top.plot([shift["step"]] * 2, [row - half, row + half], color=colour, lw=2)
    top.set_yticks(range(len(order)), [f"task {episodes[i].task} ep {episodes[i].episode}" for i in order], fontsize=7)
    t_max = max(int(ep.t.max()) for ep in episodes if len(ep.t))
    top.set_xlim(0, t_max + 2)
    top.invert_yaxis()
    top.set_xlabel("env step")
    top.set_title("positive samples per label rule (squares), teacher events (x), shifts applied (bars)", fontsize=9)
    top.legend(loc="upper right", fontsize=7)

    bins = np.arange(0, t_max + 2, 2)
    share = {}
    for rule, colour in RULE_COLOURS.items():
        t = np.concatenate([ep.t for ep in episodes])
        y = np.concatenate(labels[rule])
        total, _ = np.histogram(t, bins)
        pos, _ = np.histogram(t[y == 1], bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            bottom.plot(
                bins[:-1], np.where(total > 0, pos / total, np.nan), color=colour, label=f"{rule}: positive share"
            )
        share[rule] = float((y == 1).mean())
    twin = bottom.twinx()
    for name, colour in SHIFT_COLOURS.items():
        steps = [
            ep.perturbation[name]["step"]
            for ep in episodes
            if ep.perturbation.get(name, {}).get("outcome") == "applied"
        ]
        if steps:
            twin.hist(steps, bins, color=colour, alpha=0.35, label=f"{name.replace('_', ' ')} applied")
    twin.set_ylabel("shifts (episodes)", fontsize=8)
    bottom.set_xlabel("env step")
    bottom.set_ylabel("share of samples labelled 1", fontsize=8)
    bottom.set_title(f"all {len(episodes)} episodes", fontsize=9)
    handles = bottom.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
    bottom.legend(handles, [h.get_label() for h in handles], loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return {"path": path, "positive_share": share}


@cli.command
def main(argv=None) -> int:
    ap = cli.parser(__doc__)
    ap.add_argument("--data", required=True, help="train.collect folder")
    ap.add_argument("--out", required=True, help="PNG to write")
    ap.add_argument("--episodes", type=int, default=10, help="episode rows in the top panel")
    args = ap.parse_args(argv)
    with cli.bad_input(ValueError, FileNotFoundError):
        if args.episodes < 1:
            raise ValueError(f"--episodes {args.episodes}: pass at least 1")
        episodes = read_collection(args.data)
        cli.emit(label_timing_figure(episodes, args.out, args.episodes))
    return 0


if __name__ == "__main__":
    sys.exit(main())
