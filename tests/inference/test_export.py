"""The portable export: config, statistics, tokenizer and safetensors parameters, read back in a fresh process."""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from anchorvla_jax.inference import export

ROOT = pathlib.Path(__file__).resolve().parents[2]

FRESH_PROCESS = """
import sys
import numpy as np
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[3])
from anchorvla_jax.inference.policy import Policy, PolicyOptions
policy = Policy.from_pretrained(sys.argv[1], PolicyOptions(execute_steps=5))
inputs = np.load(sys.argv[2])
policy.reset("pour the cup onto the plate", seed=4)
answers = {}
for call in range(2):
    images = {c: inputs[f"{call}_{c}"] for c in ("head", "left_wrist", "right_wrist")}
    out = policy.act({"images": images, "state": inputs[f"{call}_state"]})
    answers.update({f"{call}_{k}": v for k, v in out.items()})
np.savez(sys.argv[2].replace("inputs", "answers"), **answers)
"""


def test_export_loads_in_a_fresh_process_with_identical_actions(robot_policy, tmp_path):
    directory = robot_policy.export(tmp_path / "policy")
    assert sorted(p.name for p in directory.iterdir()) == sorted(export.FILES.values())
    meta = json.loads((directory / "policy.json").read_text())
    assert meta["cameras"] == ["head", "left_wrist", "right_wrist"] and meta["action_dim"] == 12
    rng = np.random.default_rng(0)
    inputs = {}
    for call in range(2):
        for camera in ("head", "left_wrist", "right_wrist"):
            inputs[f"{call}_{camera}"] = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        inputs[f"{call}_state"] = rng.normal(0, 0.1, 12).astype(np.float32)
    np.savez(tmp_path / "inputs.npz", **inputs)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_DEFAULT_MATMUL_PRECISION": "highest",
           "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    import jax

    cache = jax.config.jax_compilation_cache_dir  # the executables this process compiles are read there
    result = subprocess.run([sys.executable, "-c", FRESH_PROCESS, str(directory), str(tmp_path / "inputs.npz"), cache],
                            env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    fresh = np.load(tmp_path / "answers.npz")
    robot_policy.reset("pour the cup onto the plate", seed=4)
    for call in range(2):
        images = {c: inputs[f"{call}_{c}"] for c in ("head", "left_wrist", "right_wrist")}
        out = robot_policy.act({"images": images, "state": inputs[f"{call}_state"]})
        for key, value in out.items():
            np.testing.assert_array_equal(fresh[f"{call}_{key}"], value)
    assert np.abs(out["action_chunk"]).max() > 1e-3


def test_a_damaged_export_is_refused_with_the_reason(robot_policy, tmp_path):
    from safetensors.numpy import load_file, save_file

    directory = robot_policy.export(tmp_path / "policy")
    with pytest.raises(FileExistsError, match="not empty"):
        robot_policy.export(directory)
    tensors = load_file(str(directory / "params.safetensors"))
    name = "head/x_embedder/kernel"
    tensors[name] = np.ascontiguousarray(tensors[name][:, :4])
    del tensors["head/pos_embed"]
    save_file(tensors, str(directory / "params.safetensors"))
    with pytest.raises(export.ExportFormatError, match="1 missing, 0 unexpected, 1 mis-shaped"):
        export.load_exported(directory)
    (directory / "normalization.json").unlink()
    with pytest.raises(export.ExportFormatError, match="lacks \\['normalization.json'\\]"):
        export.load_exported(directory)


def test_a_bfloat16_export_reads_back_as_the_rounded_parameters(robot_policy, tmp_path):
    import ml_dtypes

    full = robot_policy.export(tmp_path / "float32")
    half = robot_policy.export(tmp_path / "bfloat16", dtype="bfloat16")
    assert json.loads((half / "policy.json").read_text())["param_dtype"] == "bfloat16"
    ratio = (half / "params.safetensors").stat().st_size / (full / "params.safetensors").stat().st_size
    assert 0.49 < ratio < 0.52, ratio
    trained = export.flatten_params(robot_policy.bundle.params)
    loaded = export.flatten_params(export.load_exported(half).params)
    assert loaded.keys() == trained.keys()
    changed = 0
    for name, value in trained.items():
        assert loaded[name].dtype == value.dtype, name  # read back into the model's dtype
        expected = value.astype(ml_dtypes.bfloat16).astype(value.dtype) if value.dtype.kind == "f" else value
        np.testing.assert_array_equal(loaded[name], expected, err_msg=name)
        changed += int(not np.array_equal(expected, value))
    assert changed > 0  # the rounding happened (float32 values that bfloat16 cannot hold)
    with pytest.raises(ValueError, match="export dtype 'int8'"):
        robot_policy.export(tmp_path / "int8", dtype="int8")
