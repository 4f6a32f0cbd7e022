"""Eight fake CPU devices with mesh data=2, fsdp=4 train like one device, and the parameters are sharded."""

from __future__ import annotations

import json
import subprocess

import numpy as np

import _train_entry
from _harness import MESH_8, MULTIDEVICE_STEPS, entry_command, subprocess_env


def _losses(workdir) -> list[float]:
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if "loss" in r]


def test_eight_devices_data2_fsdp4_match_one_device(multidevice_run, store_dir, tmp_root):
    # One device, in this process (the conftest's 8-device subprocess runs meanwhile).
    single = tmp_root / "multidevice_1"
    summary, _ = _train_entry.build_and_run(
        str(single), store_dir, {"train.total_steps": MULTIDEVICE_STEPS, "train.checkpoint_every": 1000})
    assert summary["end_step"] == MULTIDEVICE_STEPS
    # The reverse direction, started now so that it overlaps the 8-device run: an 8-device process restores
    # the one-device checkpoint onto its data=2, fsdp=4 shardings and reports the loss on the same batch.
    report_path = tmp_root / "multidevice_reverse.json"
    reverse_log = tmp_root / "multidevice_reverse.log"
    with open(reverse_log, "w") as log:
        reverse = subprocess.Popen(
            entry_command(tmp_root / "multidevice_reverse", store_dir, "--restore-from", single,
                          "--restore-report", report_path, settings=MESH_8),
            env=subprocess_env(8, fast_compile=True), stdout=log, stderr=subprocess.STDOUT)

    process = multidevice_run["process"]
    rc = process.wait(timeout=600)
    assert rc == 0, multidevice_run["log"].read_text()[-4000:]

    one, eight = np.array(_losses(single)), np.array(_losses(multidevice_run["workdir"]))
    assert len(one) == len(eight) == MULTIDEVICE_STEPS
    assert one[-1] < one[0], "the loss should fall over 20 steps"
    np.testing.assert_allclose(eight, one, rtol=0, atol=1e-5)

    shardings = json.loads(multidevice_run["shardings"].read_text())
    assert shardings["device_count"] == 8
    params = shardings["params"]
    # A decoder MLP kernel: its embed axis is split over fsdp (4 distinct shards), replicated over data.
    kernel = next(k for k in params if k.startswith("vlm/language_model/") and "mlp" in k and k.endswith("kernel"))
    assert "fsdp" in params[kernel]["spec"], params[kernel]
    assert params[kernel]["distinct_shards"] == 4, params[kernel]
    sharded = [k for k, v in params.items() if "fsdp" in v["spec"]]
    assert len(sharded) > len(params) // 2, f"only {len(sharded)} of {len(params)} parameters are sharded"

    # Issue 8 on CPU: the checkpoint the 8-device run wrote (parameters sharded over fsdp=4) restores in this
    # one-device process onto one-device shardings, holds the one-device run's parameters, and gives the same
    # loss on the same batch.
    import jax

    import _tiny
    from anchorvla_jax.training import setup

    ts, _ = setup.build(_tiny.tiny_config(str(tmp_root / "multidevice_restore"), store_dir))
    states = {}
    for name, workdir in (("eight", multidevice_run["workdir"]), ("one", single)):
        states[name] = _train_entry.restore_latest(ts, workdir)
        assert int(states[name].step) == MULTIDEVICE_STEPS
        assert all(len(x.sharding.device_set) == 1 for x in jax.tree_util.tree_leaves(states[name].params))
    flat8, flat1 = _tiny.flat(states["eight"].params), _tiny.flat(states["one"].params)
    assert flat8.keys() == flat1.keys()
    worst = max(float(np.max(np.abs(np.asarray(flat8[k]) - np.asarray(flat1[k])))) for k in flat1)
    # Adam normalises each gradient, so where a gradient is near zero the two runs' last-bit differences can
    # move a parameter by a fraction of the learning rate (1e-3) per step: bounded by half a step's size.
    assert worst < 5e-4, worst
    loss = _train_entry.first_batch_loss(ts)
    loss8, loss1 = loss(states["eight"].params), loss(states["one"].params)
    assert np.isfinite(loss1) and abs(loss8 - loss1) <= 1e-5 * max(1.0, abs(loss1)), (loss8, loss1)

    # And the one-device checkpoint on eight devices: sharded over fsdp, the same values, the same loss.
    assert reverse.wait(timeout=600) == 0, reverse_log.read_text()[-4000:]
    report = json.loads(report_path.read_text())
    assert report["device_count"] == 8 and report["step"] == MULTIDEVICE_STEPS
    restored = report["params"]
    assert "fsdp" in restored[kernel]["spec"] and restored[kernel]["distinct_shards"] == 4, restored[kernel]
    sums = {key: float(np.asarray(leaf, np.float64).sum())
            for key, leaf, _, _ in _train_entry.param_layouts(states["one"].params)}
    assert restored.keys() == sums.keys()
    for key, expected in sums.items():
        assert restored[key]["sum"] == expected, (key, restored[key]["sum"], expected)
    assert abs(report["loss"] - loss1) <= 1e-5 * max(1.0, abs(loss1)), (report["loss"], loss1)
