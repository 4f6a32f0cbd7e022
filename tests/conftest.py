"""Test-wide settings: CPU only, float32 matmuls at full precision, a compile cache shared across tests."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")

import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

import pathlib  # noqa: E402

import pytest  # noqa: E402

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture(scope="session")
def bridge_debug_dir():
    """The real BridgeData V2 slice (`../shared/data/bridge_debug/bridge_dataset/1.0.0`), or None."""
    path = SHARED / "data" / "bridge_debug" / "bridge_dataset" / "1.0.0"
    return path if path.exists() else None


def pytest_collection_modifyitems(config, items):
    """One xdist group per top-level test directory (sim, training, evaluation, ...): with
    `-n 2 --dist loadgroup` each directory runs in one worker, so its session fixtures (compiled envs, the
    expert rollout, the training store and background run) are built once, and the two workers split the
    directories. Harmless without xdist."""
    root = pathlib.Path(__file__).resolve().parent
    for item in items:
        relative = pathlib.Path(str(item.fspath)).resolve().relative_to(root)
        item.add_marker(pytest.mark.xdist_group(relative.parts[0] if len(relative.parts) > 1 else "root"))
