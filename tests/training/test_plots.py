import json

import numpy as np
from PIL import Image

from anchorvla_jax.training.plots import plot_curves, read_metrics


def _write(path, records, truncated_tail=False):
    text = "".join(json.dumps(r) + "\n" for r in records)
    if truncated_tail:
        text += '{"step": 99, "lo'
    path.write_text(text)


def test_loss_curve_is_drawn_and_a_replayed_step_replaces_the_earlier_record(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    records = [{"step": s, "loss": 2.0 * 0.9**s} for s in range(1, 41)]
    records += [{"step": 30, "loss": 5.0}]  # a resumed run replays step 30
    _write(metrics, records, truncated_tail=True)
    assert len(read_metrics(metrics)) == 41  # the torn last line is skipped
    png = plot_curves(metrics, tmp_path / "loss.png")
    image = np.asarray(Image.open(png).convert("RGB")).astype(int)
    assert image.shape == (360, 640, 3)
    blue = (np.abs(image - np.array([31, 119, 180])).sum(axis=2) < 30)
    assert blue.sum() > 200  # the curve is there
    x30 = 70 + 550 * (30 - 1) / (40 - 1)  # plot area: x from 70 to 620 for steps 1..40
    rows = np.nonzero(blue[:, int(x30) - 3:int(x30) + 4].any(axis=1))[0]
    # the replayed step's 5.0 (above every original value) is on the curve: the line reaches the top area
    assert rows.min() < 60


def test_no_plot_without_the_key(tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    _write(metrics, [{"step": 1, "skipped_steps": 1}])
    assert plot_curves(metrics, tmp_path / "loss.png") is None
    assert not (tmp_path / "loss.png").exists()
