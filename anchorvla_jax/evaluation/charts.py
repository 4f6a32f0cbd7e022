"""Charts of evaluation results (matplotlib, Agg backend): success per task for several result files side by side."""

from __future__ import annotations

import pathlib
from typing import Sequence

import numpy as np
# A Figure made directly (not through pyplot) draws with Agg into files and leaves the caller's backend alone.
from matplotlib.figure import Figure

from anchorvla_jax.evaluation.metrics import TASK_TITLES


def comparison_plot(results: Sequence[dict], labels: Sequence[str], path) -> pathlib.Path:
    """Grouped bars: success per task (and the average) for several result JSONs (`eval.py`'s output), each bar
    with its 95% Wilson interval and its rate in percent."""
    tasks = []
    for r in results:
        for t in r["summary"]["tasks"]:
            if t not in tasks:
                tasks.append(t)
    groups = tasks + ["average"]
    width = 0.8 / max(len(results), 1)
    figure = Figure(figsize=(max(6.4, 1.6 * len(groups)), 4.0), dpi=100)
    axes = figure.add_subplot()
    for i, (r, label) in enumerate(zip(results, labels)):
        xs, rates, lows, highs = [], [], [], []
        for g, name in enumerate(groups):
            block = r["summary"]["average"] if name == "average" else r["summary"]["tasks"].get(name)
            if block is None:
                continue
            lo, hi = block["ci95"]
            xs.append(g + (i - (len(results) - 1) / 2) * width)
            rates.append(100 * block["success_rate"])
            lows.append(100 * (block["success_rate"] - lo))
            highs.append(100 * (hi - block["success_rate"]))
        axes.bar(xs, rates, width * 0.92, yerr=np.array([lows, highs]), capsize=3, label=label)
        for x, rate in zip(xs, rates):  # the rate at the bar's foot, clear of its interval
            axes.text(x, 1.0, f"{rate:.0f}", ha="center", va="bottom", fontsize=8,
                      color="white" if rate >= 6 else "black")
    axes.set_xticks(range(len(groups)))
    axes.set_xticklabels(["Average" if g == "average" else TASK_TITLES.get(g, g) for g in groups])
    axes.set_ylim(0, 105)
    axes.set_ylabel("success (%)")
    axes.set_title("Success per task (95% Wilson interval)")
    axes.grid(True, axis="y", color="0.9")
    axes.set_axisbelow(True)
    axes.legend(frameon=False, fontsize=8)
    figure.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path
