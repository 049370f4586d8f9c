"""Figures of the statistics in `eval.stats` (matplotlib, no display needed).

bar_chart(stats.robustness(records), stats.ALL, "overall.png")
"""

from __future__ import annotations

import numpy as np

from eval.labels import column_label, config_label
from eval.stats import ALL, AVERAGE

BAR_GROUP_WIDTH = 0.8  # of one condition's slot on the x axis; the rest is the gap between groups
INCHES_PER_COLUMN = 1.6  # figure width per condition column ...
MARGIN_INCHES = 2.0  # ... plus the axis labels and legend
HEIGHT_INCHES = 3.6
DPI = 120
Y_MAX = 110  # % : room above 100 for the bar labels


def bar_chart(table: dict, scope: str, path: str) -> str:
    """Success % per configuration of one scope of `stats.robustness`, grouped by condition (+
    average), Wilson 95% error bars; written to `path` (PNG). -> `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = table[scope]
    cols = t["conditions"] + [AVERAGE]
    width = BAR_GROUP_WIDTH / len(t["configs"])
    fig, ax = plt.subplots(figsize=(INCHES_PER_COLUMN * len(cols) + MARGIN_INCHES, HEIGHT_INCHES), dpi=DPI)
    x = np.arange(len(cols))
    for j, cfg in enumerate(t["configs"]):
        y, err = _bars([t["cells"][(cfg, c)] for c in cols])
        offset = (j - (len(t["configs"]) - 1) / 2) * width
        bars = ax.bar(x + offset, y, width, yerr=err, capsize=2, label=config_label(cfg))
        ax.bar_label(bars, fmt="%.0f", fontsize=7, padding=2)
    ax.set_xticks(x, [column_label(c) for c in cols])
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, Y_MAX)
    ax.set_title(f"Success by condition ({scope})" if scope != ALL else "Overall performance")
    ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _bars(cells: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """Cells -> (heights (C,) success %, error bars (2, C) below / above, >= 0; 0 where no interval)."""
    y = np.array([c["success"] for c in cells])
    err = np.array([[c["success"] - c["lo"] for c in cells], [c["hi"] - c["success"] for c in cells]])
    return y, np.clip(np.nan_to_num(err), 0.0, None)
