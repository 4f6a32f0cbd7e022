"""A tiny training setup shared by the training tests and their subprocess entry point.

`tiny_config` is `base_config()` with the tiny Qwen2.5-VL preset, a 2-layer spatial encoder, a 2-block
head, 56x56 images and a synthetic frame store; everything else (optimizer, loop, checkpoints, data
pipeline) is the real thing.
"""

from __future__ import annotations

import pathlib

import ml_collections

from anchorvla_jax.training import config as config_lib

IMAGE = 56


def make_store(directory: str | pathlib.Path, num_episodes: int = 6, episode_length: int = 10, seed: int = 0) -> str:
    """A synthetic frame store (no simulator); reused when it already exists."""
    from anchorvla_jax.data.bench import make_synthetic_store

    directory = pathlib.Path(directory)
    if not (directory / "store.json").exists():
        directory.parent.mkdir(parents=True, exist_ok=True)
        make_synthetic_store(directory, num_episodes=num_episodes, episode_length=episode_length, image_size=64,
                             seed=seed)
    return str(directory)


def tiny_config(workdir: str, store_dir: str, **overrides) -> ml_collections.ConfigDict:
    """`overrides` use dotted keys: tiny_config(w, s, **{"train.total_steps": 4})."""
    c = config_lib.base_config()
    m = c.model
    m.dtype = "float32"
    m.attention_impl = "xla"
    m.image_size = IMAGE
    m.prompt_length = 160
    m.vlm.preset = "tiny"
    m.vlm.remat = "none"
    m.spatial_encoder.update(dim=32, depth=2, num_heads=2, intermediate_layers=(0, 1), remat="none")
    m.fusion.update(hidden_dim=64, combine_out_dim=64)
    m.head.update(size="Ti", depth=2, width=32, num_heads=2)
    c.data.datasets = [dict(store_dir=store_dir, split="train", weight=1.0, name="")]
    c.data.augment = False
    c.data.num_threads = 1
    c.data.prefetch_batches = 1
    c.optimizer.learning_rate = 1e-3
    # Frozen by a path regex on top of the spatial encoder's own rule (its blocks and norm): every test
    # shares this one config, so one compiled train step serves the whole suite.
    c.optimizer.frozen = ("^vlm/visual/",)
    t = c.train
    t.workdir = workdir
    t.total_steps = 4
    t.global_batch_size = 8  # divisible by the 8-device mesh of test_multidevice
    t.log_every = 1
    t.checkpoint_every = 2
    t.async_checkpoints = False
    t.progress_bar = False
    t.tensorboard = False
    c.mesh.update(data=-1, fsdp=1, tensor=1)
    for key, value in overrides.items():
        target = c
        *parents, leaf = key.split(".")
        for p in parents:
            target = target[p]
        target[leaf] = value
    c.lock()
    config_lib.validate(c)
    return c


def checkpoint_state(workdir: str, step: int | None = None) -> dict:
    """The raw saved train state of a checkpoint (numpy leaves), read without a restore target."""
    import numpy as np
    import orbax.checkpoint as ocp

    from anchorvla_jax.training.checkpoint import Checkpointer

    ckpt = Checkpointer(pathlib.Path(workdir) / "checkpoints", async_save=False)
    try:
        step = ckpt.latest_step() if step is None else step
        restored = ckpt.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore()))
    finally:
        ckpt.close()
    import jax

    return jax.tree_util.tree_map(np.asarray, restored["state"])


def flat(tree) -> dict:
    import jax

    return {jax.tree_util.keystr(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}
