"""The embedded default's demonstrations and their store are caches of the config (issue 23, case 4): a store
whose demonstrations changed is rebuilt (train.py cannot pass --overwrite), and a moved run directory reuses both.
The demonstrations are written here as the collector writes them (RLDS under <workdir>/sim_demos/rlds, with the
settings they were collected with), so nothing is simulated."""

from __future__ import annotations

import json
import logging
import os
import sys

import numpy as np

from anchorvla_jax.data import rlds, rlds_writer
from anchorvla_jax.data.store import FrameStore, store_identity
from anchorvla_jax.sim import collect
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import run

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1] / "data"))
import data_test_utils as util  # noqa: E402


def _config(workdir):
    c = config_lib.base_config()
    c.data.sim_demos.update(enabled=True, episodes_per_task=1)
    c.train.update(workdir=str(workdir), progress_bar=False)
    c.lock()
    return c


def _collected(workdir, num_episodes: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    episodes = [util.synthetic_episode(4, rng, image_size=16) for _ in range(num_episodes)]
    rlds_writer.write_rlds_dataset(episodes, workdir / "sim_demos" / "rlds", collect.DATASET_NAME, "train")
    settings = {"tasks": "all", "episodes_per_task": 1, "image_size": 0, "seed": 42}
    (workdir / "sim_demos" / "collect_settings.json").write_text(json.dumps(settings))


def test_changed_demonstrations_rebuild_the_store_and_a_moved_run_directory_reuses_it(tmp_path, caplog):
    workdir = tmp_path / "run"
    _collected(workdir, 4, seed=1)
    spec = run.prepare_sim_demos(_config(workdir))
    assert FrameStore(spec["store_dir"]).num_episodes == 4

    _collected(workdir, 2, seed=2)  # the demonstrations changed under the store
    with caplog.at_level(logging.WARNING, logger="anchorvla_jax"):
        spec = run.prepare_sim_demos(_config(workdir))
    assert FrameStore(spec["store_dir"]).num_episodes == 2
    assert any("4 -> 2 episodes" in r.getMessage() and "rebuilding" in r.getMessage() for r in caplog.records)

    identity = store_identity(spec["store_dir"])
    os.replace(workdir, tmp_path / "moved")
    moved = run.prepare_sim_demos(_config(tmp_path / "moved"))
    assert moved["store_dir"] == str(tmp_path / "moved" / "sim_demos" / "store")
    assert store_identity(moved["store_dir"]) == identity  # the same store: a checkpoint's data position fits it


def test_simulated_demonstrations_train_on_the_commanded_actions_and_a_label_change_rebuilds_the_store(tmp_path,
                                                                                                          caplog):
    """Issue 19: the simulator executes the recorded commands, so those are the labels (every step, the first and
    last included); BridgeData's relabelling from achieved states (70-90% of the commands, a step late) is opt-in,
    and switching between the two rebuilds the cached store instead of failing."""
    workdir = tmp_path / "run"
    _collected(workdir, 2, seed=3)
    episodes = [e for e in rlds.RldsDataset(next((workdir / "sim_demos" / "rlds").glob("*/*")))
                .iter_episodes("train", ["image_0"])]
    recorded = np.concatenate([np.asarray(e["steps"]["action"], np.float32) for e in episodes])
    store = FrameStore(run.prepare_sim_demos(_config(workdir))["store_dir"])
    np.testing.assert_allclose(store.arrays["action"][:, :6], recorded[:, :6], atol=1e-6)  # (the gripper: binarised)
    assert store.arrays["action_valid"].all() and store.arrays["is_sample"].all()

    c = config_lib.base_config()
    c.data.sim_demos.update(enabled=True, episodes_per_task=1, action_labels="relabelled")
    c.train.update(workdir=str(workdir), progress_bar=False)
    with caplog.at_level(logging.WARNING, logger="anchorvla_jax"):
        store = FrameStore(run.prepare_sim_demos(c)["store_dir"])
    assert any("other options" in r.getMessage() for r in caplog.records)
    first = np.asarray(episodes[0]["steps"]["observation"]["state"], np.float64)
    np.testing.assert_allclose(store.arrays["action"][0, :6], first[1, :6] - first[0, :6], atol=1e-6)
    assert not store.arrays["is_sample"][0]
