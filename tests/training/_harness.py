"""What the training tests and their conftest share, in one module instance: the session's temporary root
and XLA compilation cache (shared with the training subprocesses), and how to start a subprocess."""

from __future__ import annotations

import json
import os
import pathlib
import sys
import tempfile

import jax

HERE = pathlib.Path(__file__).resolve().parent

_CACHE = tempfile.mkdtemp(prefix="anchorvla_training_tests_xla_cache_")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
_STORE_ROOT = pathlib.Path(tempfile.mkdtemp(prefix="anchorvla_training_tests_"))

MULTIDEVICE_STEPS = 20
MESH_8 = {"mesh.data": 2, "mesh.fsdp": 4}  # the 8-fake-device mesh of test_multidevice


def subprocess_env(devices: int = 1, fast_compile: bool = False) -> dict:
    """The environment of a training subprocess. With the defaults its compiled train step is the one of
    this process (same flags, same cache entry), so results compare bitwise; `fast_compile` lowers XLA's
    backend optimisation (about 40% less compile time, last-bit different numerics) for runs compared
    with a tolerance."""
    env = dict(os.environ)
    env.update(
        JAX_PLATFORMS="cpu",
        JAX_COMPILATION_CACHE_DIR=_CACHE,
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
        JAX_DEFAULT_MATMUL_PRECISION="highest",
        TF_CPP_MIN_LOG_LEVEL="3",
    )
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "xla_force_host_platform_device_count" not in f]
    if devices > 1:
        flags.append(f"--xla_force_host_platform_device_count={devices}")
    if fast_compile:
        flags.append("--xla_backend_optimization_level=0")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def entry_command(workdir, store, *args, settings: dict | None = None) -> list[str]:
    command = [sys.executable, str(HERE / "_train_entry.py"), "--workdir", str(workdir), "--store", str(store)]
    for key, value in (settings or {}).items():
        command += ["--set", f"{key}={json.dumps(value)}"]
    return command + [str(a) for a in args]


REFERENCE_STEPS = 4  # 2N with N = 2
