"""Shared objects of the evaluation tests: every test that steps the simulator uses one rendering env on MuJoCo's C
engine (32 x 32 camera, 40-step episodes) with batches of exactly `BATCH` envs (one compile of its jitted parts and of
the renderer), and the model tests share one tiny checkpoint.

XLA executables are cached on disk (`ANCHORVLA_TEST_JAX_CACHE`, default /tmp/anchorvla_eval_jax_cache):
a second run of this suite skips the compiles."""

from __future__ import annotations

import os
import pathlib

import jax
import pytest

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("ANCHORVLA_TEST_JAX_CACHE", "/tmp/anchorvla_eval_jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

BATCH = 4  # one episode of each task
IMAGE = 32
MAX_STEPS = 40  # the scripted expert succeeds by step ~34 on every task


@pytest.fixture(scope="session")
def eval_env():
    from anchorvla_jax.evaluation import rollout

    return rollout.make_env(IMAGE, MAX_STEPS, backend="mujoco")


def _tiny_experiment(workdir: str, store_dir: str):
    from anchorvla_jax.training import config as config_lib

    c = config_lib.base_config()
    m = c.model
    m.dtype = "float32"
    m.attention_impl = "xla"
    m.image_size = 56
    m.prompt_length = 160
    m.vlm.update(preset="tiny", scan=False, remat="none")
    m.spatial_encoder.update(dim=32, depth=2, num_heads=2, intermediate_layers=(0, 1), scan=False, remat="none")
    m.fusion.update(hidden_dim=64, combine_out_dim=64)
    m.head.update(size="Ti", depth=2, width=32, num_heads=2)
    m.diffusion.num_inference_steps = 3
    c.data.datasets = [dict(store_dir=store_dir, split="train", weight=1.0, name="")]
    c.data.augment = False
    c.data.num_threads = 1
    c.data.prefetch_batches = 1
    t = c.train
    t.workdir = workdir
    t.total_steps = 2
    t.global_batch_size = 2
    t.log_every = 1
    t.checkpoint_every = 2
    t.async_checkpoints = False
    t.progress_bar = False
    t.tensorboard = False
    c.lock()
    return c


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> pathlib.Path:
    """A real 2-step training run (setup.build + loop.run) of a tiny AnchorVLA4D on a synthetic frame store."""
    from anchorvla_jax.data.bench import make_synthetic_store
    from anchorvla_jax.training import loop, setup

    root = tmp_path_factory.mktemp("tiny_run")
    store = make_synthetic_store(root / "store", num_episodes=2, episode_length=8, image_size=64, seed=0)
    config = _tiny_experiment(str(root / "workdir"), str(store))
    train_setup, loop_cfg = setup.build(config)
    summary = loop.run(train_setup, loop_cfg)
    assert summary["end_step"] == 2
    return root / "workdir"
