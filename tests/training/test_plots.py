import json

import numpy as np
from PIL import Image

from anchorvla_jax.training.plots import curve_series, plot_curves, read_metrics


def _write(path, records, truncated_tail=False):
    text = "".join(json.dumps(r) + "\n" for r in records)
    if truncated_tail:
        text += '{"step": 99, "lo'
    path.write_text(text)


def test_loss_curve_is_drawn_and_a_replayed_step_replaces_the_earlier_record(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    records = [{"step": s, "loss": 2.0 * 0.9**s} for s in range(1, 41)]
    records += [{"step": 30, "loss": 5.0}]  # a resumed run replays step 30
    records += [{"step": 41, "loss": float("nan")}, {"step": 42, "loss": 0.0}]  # left out of a log plot
    _write(metrics, records, truncated_tail=True)
    assert len(read_metrics(metrics)) == 43  # the torn last line is skipped
    series = curve_series(metrics)
    steps = [s for s, _ in series["loss"]]
    assert steps == list(range(1, 41)) and dict(series["loss"])[30] == 5.0
    png = plot_curves(metrics, tmp_path / "loss.png", title="run")
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert image.shape == (360, 640, 3)
    blue = (np.abs(image - np.array([31, 119, 180])).sum(axis=2) < 40)  # matplotlib's first colour
    assert blue.sum() > 200  # the curve is there


def test_no_plot_without_the_key(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    _write(metrics, [{"step": 1, "skipped_steps": 1}])
    assert plot_curves(metrics, tmp_path / "loss.png") is None
    assert not (tmp_path / "loss.png").exists()
