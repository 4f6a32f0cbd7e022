"""Training tests: one tiny config (`_tiny.py`), one synthetic frame store per session, a persistent XLA
compilation cache shared by this process and the training subprocesses (the same train step is compiled
once per session), and the 8-device run of test_multidevice started early in the background (XLA compiles
mostly on one core; the machine has two)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _harness import _CACHE, _STORE_ROOT, MESH_8, MULTIDEVICE_STEPS, REFERENCE_STEPS, entry_command, subprocess_env  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _remove_session_directories():
    yield
    import shutil

    shutil.rmtree(_STORE_ROOT, ignore_errors=True)
    shutil.rmtree(_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def store_dir(_remove_session_directories) -> str:
    import _tiny

    return _tiny.make_store(_STORE_ROOT / "store")


@pytest.fixture(scope="session")
def reference_run(store_dir):
    """2N straight steps of the tiny config in this process, checkpointing every N: the frame indices of every
    served batch and the initial parameters (before any step) are recorded."""
    import _train_entry

    workdir = _STORE_ROOT / "reference"
    record = _STORE_ROOT / "reference_frames.jsonl"
    initial: dict = {}
    summary, config = _train_entry.build_and_run(
        str(workdir), store_dir, {"train.total_steps": REFERENCE_STEPS, "train.checkpoint_every": REFERENCE_STEPS // 2},
        record=str(record), initial_params=initial)
    frames = [json.loads(line) for line in record.read_text().splitlines()]
    return {"workdir": workdir, "summary": summary, "config": config, "frames": frames, "initial": initial}


@pytest.fixture(scope="session")
def tmp_root() -> pathlib.Path:
    return _STORE_ROOT


@pytest.fixture(scope="session", autouse=True)
def multidevice_run(request, store_dir):
    """The 8-fake-device run (mesh data=2, fsdp=4), started at the beginning of the training tests when
    test_multidevice is among the selected tests; the test waits for it."""
    selected = any(item.fspath.basename == "test_multidevice.py" for item in request.session.items)
    if not selected:
        yield None
        return
    workdir = _STORE_ROOT / "multidevice_8"
    log = open(_STORE_ROOT / "multidevice_8.log", "w")
    command = entry_command(
        workdir, store_dir, "--shardings", _STORE_ROOT / "multidevice_8_shardings.json",
        settings={"train.total_steps": MULTIDEVICE_STEPS, "train.checkpoint_every": 1000, **MESH_8},
    )
    process = subprocess.Popen(command, env=subprocess_env(8, fast_compile=True), stdout=log, stderr=subprocess.STDOUT)
    yield {"process": process, "workdir": workdir, "log": _STORE_ROOT / "multidevice_8.log",
           "shardings": _STORE_ROOT / "multidevice_8_shardings.json"}
    if process.poll() is None:
        process.kill()
        process.wait()
    log.close()
