"""Faults: SIGTERM saves the current step and exits with status 143; a non-finite loss stops (naming the step and the
last good checkpoint) or is skipped and counted; a checkpoint of another model configuration is refused; a run
initialised from a checkpoint gets exactly its parameters."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

import _tiny
import _train_entry
from anchorvla_jax.training import checkpoint as ckpt_lib
from anchorvla_jax.training import distributed, loop, run, setup
from _harness import HERE, subprocess_env


def test_sigterm_saves_the_current_step_and_exits_143(store_dir, tmp_root):
    """Through train.py itself: the status a scheduler reads tells a preempted run (resume it) from a finished one."""
    workdir = tmp_root / "sigterm"
    config_file = tmp_root / "sigterm_config.py"
    config_file.write_text(
        f"import sys\nsys.path.insert(0, {str(HERE)!r})\nimport _tiny\n\n\ndef get_config():\n"
        f"    return _tiny.tiny_config({str(workdir)!r}, {store_dir!r}, "
        "**{'train.total_steps': 10_000, 'train.checkpoint_every': 10_000})\n")
    process = subprocess.Popen([sys.executable, str(HERE.parents[1] / "train.py"), "--config", str(config_file)],
                               env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    metrics = workdir / "metrics.jsonl"
    deadline = time.monotonic() + 300
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3):
        assert process.poll() is None, process.stdout.read().decode()[-4000:]
        assert time.monotonic() < deadline, "training did not start in time"
        time.sleep(0.1)
    process.send_signal(signal.SIGTERM)
    output = process.communicate(timeout=120)[0].decode()
    assert process.returncode == 128 + signal.SIGTERM == 143, output[-4000:]

    summary = json.loads((workdir / "summary.json").read_text())
    assert summary["stop_reason"] == "signal SIGTERM" and summary["stop_signal"] == signal.SIGTERM
    step = summary["end_step"]
    assert 3 <= step < 10_000
    assert summary["last_checkpoint"].endswith(f"checkpoints/{step}")
    state = _tiny.checkpoint_state(workdir)  # the latest checkpoint is readable and is the current step
    assert int(state["step"]) == step
    assert ckpt_lib.verify(workdir / "checkpoints" / str(step)).status == "sealed"
    last_logged = json.loads(metrics.read_text().splitlines()[-1])["step"]
    assert last_logged == step


def test_exit_status_follows_the_stop_signal():
    assert run.exit_status({"stop_reason": "finished"}) == 0
    assert run.exit_status({"stop_signal": int(signal.SIGINT)}) == 130
    assert run.exit_status({"stop_signal": int(signal.SIGTERM)}) == 143


def test_system_exit_passes_through_the_distributed_error_guard():
    """An exit status (train.py's 143) leaves a distributed run as raised; only errors end it at once (os._exit)."""
    with pytest.raises(SystemExit) as raised:
        with distributed.exit_at_once_on_error(True):
            raise SystemExit(143)
    assert raised.value.code == 143


def _run_with_nan(workdir, store_dir, policy: str, nan_at: int, total_steps: int):
    return _train_entry.build_and_run(
        str(workdir), store_dir,
        {"train.total_steps": total_steps, "train.checkpoint_every": 2, "train.nan_policy": policy},
        nan_at=nan_at)


def test_nan_loss_stops_naming_the_step_and_the_last_good_checkpoint(store_dir, tmp_root):
    workdir = tmp_root / "nan_stop"
    with pytest.raises(loop.NonFiniteLossError) as error:
        _run_with_nan(workdir, store_dir, "stop", nan_at=3, total_steps=4)
    message = str(error.value)
    assert "at step 3" in message, message
    assert str((workdir / "checkpoints" / "2").absolute()) in message, message
    state = _tiny.checkpoint_state(workdir)
    assert int(state["step"]) == 2  # the last good checkpoint is intact and is the latest


def test_nan_loss_is_skipped_and_counted(store_dir, tmp_root):
    workdir = tmp_root / "nan_skip"
    summary, _ = _run_with_nan(workdir, store_dir, "skip", nan_at=2, total_steps=4)
    assert summary["end_step"] == 4 and summary["skipped_steps"] == 1
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["skipped_steps"] for r in records if "skipped_steps" in r] == [1]
    assert all(np.isfinite(r["loss"]) for r in records if "loss" in r)
    state = _tiny.checkpoint_state(workdir)
    assert int(state["step"]) == 4 and int(state["skipped_steps"]) == 1
    assert all(np.all(np.isfinite(v)) for v in _tiny.flat(state["params"]).values())


def test_checkpoint_of_another_model_configuration_is_refused(reference_run, store_dir, tmp_root):
    workdir = tmp_root / "mismatch"
    shutil.copytree(reference_run["workdir"] / "checkpoints", workdir / "checkpoints")
    # The same workdir with a deeper head: refused before anything is restored or compiled.
    config = _tiny.tiny_config(str(workdir), store_dir, **{"train.total_steps": 8, "model.head.depth": 3})
    train_setup, loop_cfg = setup.build(config)
    with pytest.raises(ckpt_lib.CheckpointConfigError, match="different model configuration") as error:
        loop.run(train_setup, loop_cfg)
    assert str(workdir / "checkpoints" / "4") in str(error.value)
    assert not (workdir / "metrics.jsonl").exists()


def test_init_from_a_checkpoint_restores_exactly_its_parameters(reference_run, store_dir, tmp_root):
    source = reference_run["workdir"]
    saved = _tiny.checkpoint_state(source)["params"]
    config = _tiny.tiny_config(str(tmp_root / "finetune"), store_dir,
                               **{"init.checkpoint_path": str(source / "checkpoints")})
    train_setup, _ = setup.build(config)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), saved)
    restored = train_setup.post_init(target)
    flat_saved, flat_restored = _tiny.flat(saved), _tiny.flat(restored)
    assert flat_saved.keys() == flat_restored.keys()
    assert all(np.array_equal(flat_saved[k], np.asarray(flat_restored[k])) for k in flat_saved)

    # A model whose head is deeper does not fit: the error names the missing parameters.
    deeper = _tiny.tiny_config(str(tmp_root / "finetune2"), store_dir,
                               **{"init.checkpoint_path": str(source / "checkpoints"), "model.head.depth": 3})
    deeper_setup, _ = setup.build(deeper)
    import flax.linen as nn

    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device),
                                      nn.meta.unbox(deeper_setup.boxed_abstract_params))
    with pytest.raises(ckpt_lib.CheckpointConfigError, match="do not fit this model"):
        deeper_setup.post_init(abstract)
