"""Exact resume: 2N steps straight == N steps, SIGKILL during a later step, resume to 2N (bitwise), and the data
iterator serves every sample exactly once across the interruption."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np

import _tiny
import _train_entry
from _harness import REFERENCE_STEPS, entry_command, subprocess_env

N = REFERENCE_STEPS // 2


def test_sigkill_after_checkpoint_then_resume_is_bitwise_exact(reference_run, store_dir, tmp_root):
    workdir = tmp_root / "killed"
    record = tmp_root / "killed_frames.jsonl"
    marker = tmp_root / "killed_stalled"
    settings = {"train.total_steps": 2 * N, "train.checkpoint_every": N}
    # The subprocess trains steps 1..N+1 (checkpoint at N), then its loader stalls before batch N+2: it is
    # killed with SIGKILL in the middle of the run, one step past the checkpoint.
    command = entry_command(workdir, store_dir, "--record", record, "--stall-after", N + 1, "--stall-marker", marker,
                            settings=settings)
    process = subprocess.Popen(command, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 300
    while not marker.exists():
        assert process.poll() is None, process.stdout.read().decode()[-4000:]
        assert time.monotonic() < deadline, "the training subprocess did not reach step N + 1 in time"
        time.sleep(0.2)
    process.kill()
    process.wait()
    assert process.returncode == -9

    checkpoints = workdir / "checkpoints"
    assert sorted(p.name for p in checkpoints.iterdir() if p.name.isdigit()) == [str(N)], \
        "checkpoint N must be the only one"
    killed_frames = [json.loads(line) for line in record.read_text().splitlines()]
    assert len(killed_frames) == N + 1  # batch N + 1 was served and trained, but never checkpointed

    # Resume in this process (the same compiled step as the straight run): from checkpoint N to 2N.
    resumed_record = tmp_root / "resumed_frames.jsonl"
    summary, _ = _train_entry.build_and_run(str(workdir), store_dir, settings, record=str(resumed_record))
    assert summary["start_step"] == N and summary["end_step"] == 2 * N
    resumed_frames = [json.loads(line) for line in resumed_record.read_text().splitlines()]

    straight = reference_run["frames"]
    assert len(straight) == 2 * N
    assert killed_frames[:N] == straight[:N]
    assert resumed_frames == straight[N:], "the resumed iterator must continue with batch N + 1"
    trained = [i for batch in killed_frames[:N] + resumed_frames for i in batch]
    assert len(trained) == len(set(trained)) == 2 * N * 8, "a sample was served twice or skipped"

    expected = _tiny.flat(_tiny.checkpoint_state(reference_run["workdir"], 2 * N))
    actual = _tiny.flat(_tiny.checkpoint_state(workdir, 2 * N))
    assert expected.keys() == actual.keys()
    different = [k for k in expected if not np.array_equal(expected[k], actual[k])]
    assert not different, f"{len(different)} leaves differ after resume, e.g. {different[:3]}"
    # The run really trained: parameters moved between the checkpoints at N and 2N.
    at_n = _tiny.flat(_tiny.checkpoint_state(reference_run["workdir"], N))
    assert any(not np.array_equal(at_n[k], expected[k]) for k in expected if "params" in k)
