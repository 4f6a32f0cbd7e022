"""Training curves as a PNG next to metrics.jsonl, drawn with Pillow (matplotlib is not a dependency)."""

from __future__ import annotations

import json
import math
import pathlib

from PIL import Image, ImageDraw, ImageFont


def read_metrics(path: str | pathlib.Path) -> list[dict]:
    """The records of a metrics.jsonl (a truncated last line, from a killed run, is skipped)."""
    records = []
    for line in pathlib.Path(path).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def _nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    span = max(hi - lo, 1e-12)
    step = 10 ** math.floor(math.log10(span / count))
    for m in (1, 2, 5, 10):
        if span / (m * step) <= count:
            step *= m
            break
    first = math.ceil(lo / step) * step
    return [first + i * step for i in range(int((hi - first) / step) + 1)]


def plot_curves(metrics_path: str | pathlib.Path, out_path: str | pathlib.Path, keys: tuple[str, ...] = ("loss",),
                log_y: bool = True, title: str | None = None) -> pathlib.Path | None:
    """Line plot of `keys` against the step. Returns the PNG's path, or None when no record has them.

    A resumed run appends to the same metrics file; records of a step seen before (replayed after a
    restart) replace the earlier ones, so the curve is one line."""
    by_step: dict[str, dict[int, float]] = {k: {} for k in keys}
    for record in read_metrics(metrics_path):
        for k in keys:
            value = record.get(k)
            if isinstance(value, (int, float)) and math.isfinite(value) and (value > 0 or not log_y):
                by_step[k][int(record["step"])] = float(value)
    series = {k: sorted(v.items()) for k, v in by_step.items() if v}
    if not series:
        return None
    ys = [y for pts in series.values() for _, y in pts]
    xs = [x for pts in series.values() for x, _ in pts]
    f = math.log10 if log_y else (lambda v: v)
    y_lo, y_hi = f(min(ys)), f(max(ys))
    if y_hi - y_lo < 1e-9:
        y_lo, y_hi = y_lo - 0.5, y_hi + 0.5
    x_lo, x_hi = min(xs), max(max(xs), min(xs) + 1)
    width, height, left, right, top, bottom = 640, 360, 70, 20, 36, 40
    image = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    plot_w, plot_h = width - left - right, height - top - bottom

    def px(x, y):
        return (left + plot_w * (x - x_lo) / (x_hi - x_lo), top + plot_h * (1 - (f(y) - y_lo) / (y_hi - y_lo)))

    if log_y:
        ticks = [m * 10.0**e for e in range(math.floor(y_lo), math.ceil(y_hi) + 1) for m in (1, 2, 5)]
        ticks = [t for t in ticks if y_lo - 1e-9 <= math.log10(t) <= y_hi + 1e-9] or [10 ** y_lo, 10 ** y_hi]
    else:
        ticks = _nice_ticks(y_lo, y_hi)
    for t in ticks:
        _, y = px(x_lo, t)
        draw.line([left, y, width - right, y], fill=(225, 225, 225))
        draw.text((6, y - 6), f"{t:.3g}", fill=(0, 0, 0), font=font)
    for t in _nice_ticks(x_lo, x_hi):
        x, _ = px(t, 10 ** y_lo if log_y else y_lo)
        draw.line([x, top + plot_h, x, top + plot_h + 4], fill=(0, 0, 0))
        draw.text((x - 10, top + plot_h + 8), f"{int(t)}", fill=(0, 0, 0), font=font)
    draw.rectangle([left, top, width - right, top + plot_h], outline=(0, 0, 0))
    palette = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)]
    for i, (k, pts) in enumerate(series.items()):
        colour = palette[i % len(palette)]
        coords = [px(x, y) for x, y in pts]
        if len(coords) == 1:
            x, y = coords[0]
            draw.ellipse([x - 2, y - 2, x + 2, y + 2], fill=colour)
        else:
            draw.line(coords, fill=colour, width=2)
        draw.text((left + 8 + 120 * i, top - 16), f"{k} (last {pts[-1][1]:.4g})", fill=colour, font=font)
    draw.text((left, height - 14), "step" + (", log scale" if log_y else ""), fill=(0, 0, 0), font=font)
    if title:
        draw.text((width // 2 - 3 * len(title), 4), title, fill=(0, 0, 0), font=font)
    out_path = pathlib.Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    image.save(out_path)
    return out_path
