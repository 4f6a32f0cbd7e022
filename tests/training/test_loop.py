"""The loop copies step results to the host only at log steps, checkpoint steps and the end (issue 22), and acts on a
non-finite step found in such a window as it did when it fetched every step: the same step named, the same last
good checkpoint, the same counts and records."""

from __future__ import annotations

import json

import numpy as np
import pytest

import _tiny
from _toy_setup import SeededBatches, learning_rate_jump, toy_loop_config, toy_setup
from anchorvla_jax.training import loop


class _NaNAt(SeededBatches):
    """The toy stream with NaN inputs in batch number `at` (counted from 1)."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def __next__(self) -> dict:
        batch = super().__next__()
        if self.position == self.at:
            batch["x"] = np.full_like(batch["x"], np.nan)
        return batch


def _counting_fetch(monkeypatch) -> list:
    calls = []
    real = loop._fetch

    def fetch(tree):
        calls.append(len(tree[0]))
        return real(tree)

    monkeypatch.setattr(loop, "_fetch", fetch)
    return calls


def test_step_results_reach_the_host_only_at_log_and_checkpoint_steps(tmp_path, monkeypatch):
    calls = _counting_fetch(monkeypatch)
    summary = loop.run(toy_setup(), toy_loop_config(tmp_path, total_steps=12, checkpoint_every=6, log_every=4))
    # Flushes at steps 4, 6, 8 and 12, carrying the 4, 2, 2 and 4 steps since the one before.
    assert calls == [4, 2, 2, 4]
    steps = [r["step"] for r in map(json.loads, (tmp_path / "metrics.jsonl").read_text().splitlines())]
    assert steps == [4, 8, 12]
    assert summary["end_step"] == 12 and np.isfinite([summary["first_loss"], summary["last_loss"]]).all()
    assert int(_tiny.checkpoint_state(tmp_path)["step"]) == 12


def test_a_refused_step_between_log_steps_is_named_and_the_last_good_checkpoint_kept(tmp_path):
    # Steps 1 and 2 at a sane rate (checkpoint at 2), then every update overflows: found at the flush of step 5.
    setup = toy_setup(tx=learning_rate_jump(2, 0.05, 1e39))
    with pytest.raises(loop.NonFiniteLossError) as error:
        loop.run(setup, toy_loop_config(tmp_path, total_steps=10, checkpoint_every=2, log_every=5))
    assert "at step 3" in str(error.value) and str(tmp_path / "checkpoints" / "2") in str(error.value)
    assert int(_tiny.checkpoint_state(tmp_path)["step"]) == 2


def test_a_skipped_step_between_log_steps_is_counted_and_the_count_of_steps_corrected(tmp_path):
    setup = toy_setup()
    setup.batches = _NaNAt(3)
    summary = loop.run(setup, toy_loop_config(tmp_path, total_steps=8, checkpoint_every=4, log_every=4,
                                              nan_policy="skip"))
    assert summary["end_step"] == 8 and summary["skipped_steps"] == 1
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["skipped_steps"]) for r in records if "skipped_steps" in r] == [(3, 1)]
    # The flush at the 4th dispatched step finds only 3 taken: the record is written at the device's count (3),
    # and the next step is the 4th, logged and checkpointed as such.
    assert [r["step"] for r in records if "loss" in r] == [3, 4, 8]
    state = _tiny.checkpoint_state(tmp_path)
    assert int(state["step"]) == 8 and int(state["skipped_steps"]) == 1
    assert np.isfinite(np.asarray(state["params"]["w"])).all()
