"""Training curves as a PNG next to metrics.jsonl, drawn with matplotlib (its Agg backend: no screen needed)."""

from __future__ import annotations

import json
import math
import pathlib

# A Figure made directly (not through pyplot) draws with Agg into files and leaves the caller's backend alone.
from matplotlib.figure import Figure


def read_metrics(path: str | pathlib.Path) -> list[dict]:
    """The records of a metrics.jsonl (a truncated last line, from a killed run, is skipped)."""
    records = []
    for line in pathlib.Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def curve_series(metrics_path: str | pathlib.Path, keys: tuple[str, ...] = ("loss",),
                 log_y: bool = True) -> dict[str, list[tuple[int, float]]]:
    """{key: [(step, value)] sorted by step} for the keys some record has. A resumed run appends to the same
    metrics file; a record of a step seen before (replayed after a restart) replaces the earlier one, so each
    curve is one line. Non-finite values, and values <= 0 on a log scale, are left out."""
    by_step: dict[str, dict[int, float]] = {k: {} for k in keys}
    for record in read_metrics(metrics_path):
        for k in keys:
            value = record.get(k)
            if isinstance(value, (int, float)) and math.isfinite(value) and (value > 0 or not log_y):
                by_step[k][int(record["step"])] = float(value)
    return {k: sorted(v.items()) for k, v in by_step.items() if v}


def plot_curves(metrics_path: str | pathlib.Path, out_path: str | pathlib.Path, keys: tuple[str, ...] = ("loss",),
                log_y: bool = True, title: str | None = None) -> pathlib.Path | None:
    """Line plot of `keys` against the step (`curve_series`). Returns the PNG's path, or None when no record has
    them."""
    series = curve_series(metrics_path, keys, log_y)
    if not series:
        return None
    figure = Figure(figsize=(6.4, 3.6), dpi=100)
    axes = figure.add_subplot()
    for key, points in series.items():
        steps, values = zip(*points)
        axes.plot(steps, values, marker="o" if len(points) == 1 else None, linewidth=1.5,
                  label=f"{key} (last {values[-1]:.4g})")
    if log_y:
        axes.set_yscale("log")
    axes.set_xlabel("step")
    axes.grid(True, which="both", color="0.9")
    axes.legend(loc="upper right", frameon=False)
    if title:
        axes.set_title(title)
    figure.tight_layout()
    out_path = pathlib.Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_path)
    return out_path
