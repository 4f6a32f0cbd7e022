"""`python -m anchorvla_jax.training.summary`: per-component parameter counts of the full model, without allocation."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_full_anchor4d_counts_match_the_paper_within_1_percent():
    result = subprocess.run(
        [sys.executable, "-m", "anchorvla_jax.training.summary", "--config", "configs/bridge_anchor4d.py", "--json"],
        capture_output=True, text=True, cwd=ROOT, timeout=600, env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert result.returncode == 0, result.stderr[-3000:]
    rows = json.loads(result.stdout)
    expected = {"vlm": 3.755e9, "spatial_encoder": 172.6e6, "head_with_adapter": 479e6, "total": 4.41e9}
    for name, value in expected.items():
        assert abs(rows[name]["total"] - value) <= 0.01 * value, (name, rows[name])
    # The reference trains only the SE's scale token and two new projections: 2,480,024 parameters.
    assert abs(rows["spatial_encoder"]["trainable"] - 2_480_024) <= 0.01 * 2_480_024
    assert rows["vlm"]["total"] == rows["vlm.visual"]["total"] + rows["vlm.language_model"]["total"]
    parts = sum(rows[n]["total"] for n in ("vlm.visual", "vlm.language_model", "spatial_encoder", "adapter", "head"))
    assert parts + rows.get("other", {"total": 0})["total"] == rows["total"]["total"]


def test_table_output_and_overrides():
    result = subprocess.run(
        [sys.executable, "-m", "anchorvla_jax.training.summary", "--config", "configs/bridge_vanilla.py",
         "--config.model.head.size=B"],
        capture_output=True, text=True, cwd=ROOT, timeout=600, env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
    assert result.returncode == 0, result.stderr[-3000:]
    assert "spatial_encoder" not in result.stdout  # the vanilla variant has none
    assert "vlm.language_model" in result.stdout and "total" in result.stdout
