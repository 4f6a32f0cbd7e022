"""TF-free synthetic RLDS: the writer, both shard formats in the reader, and the edge cases of REFERENCE 2.8
(1-3-step episodes, empty language, rpy crossing +-pi, zero cameras, 256x256 images)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import data_test_utils as util
from anchorvla_jax.data import convert, pipeline, rlds, rlds_writer
from anchorvla_jax.data.standardize import StandardizeConfig
from anchorvla_jax.data.store import FrameStore


def test_reader_matches_independent_parse_of_the_tfrecord_fixture(rlds_source_dir, raw_train_episodes):
    dataset = rlds.RldsDataset(rlds_source_dir)
    episodes = list(dataset.iter_episodes("train"))
    assert len(episodes) == len(raw_train_episodes) == 25
    for ours, raw in zip(episodes, raw_train_episodes):
        steps = ours["steps"]
        np.testing.assert_array_equal(steps["observation"]["state"], raw["state"])
        np.testing.assert_array_equal(steps["action"], raw["action"])
        assert steps["language_instruction"] == raw["instructions"]
        for camera in dataset.camera_names:
            assert list(steps["observation"][camera]) == raw[camera]


def test_writer_round_trips_through_reader_and_tfds_data_source(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [util.synthetic_episode(n, rng, image_size=24, instruction=f"task {n}") for n in (1, 2, 3, 5)]
    episodes[1]["episode_metadata"] = {"file_path": "sim/ep1", "episode_id": 41}
    version_dir = rlds_writer.write_rlds_dataset(episodes, tmp_path, "sim_demos", "train", episodes_per_shard=3)
    rlds_writer.write_rlds_dataset(episodes[:1], tmp_path, "sim_demos", "val")
    dataset = rlds.RldsDataset(version_dir)
    assert dataset.file_format == "array_record" and sorted(dataset.split_names) == ["train", "val"]
    assert [s.num_episodes for s in dataset.shards("train")] == [3, 1]
    read = list(dataset.iter_episodes("train"))
    raw = util.raw_split_episodes(version_dir, "train")
    for written, ours, independent in zip(episodes, read, raw):
        steps = written["steps"]
        num_steps = len(steps["action"])
        np.testing.assert_array_equal(ours["steps"]["action"], steps["action"])
        np.testing.assert_array_equal(independent["state"], steps["observation"]["state"])
        assert ours["steps"]["language_instruction"] == [steps["language_instruction"]] * num_steps
        assert ours["steps"]["is_last"].tolist() == [False] * (num_steps - 1) + [True]
        decoded = np.stack([util.decode(j) for j in independent["image_0"]])
        assert np.abs(decoded.astype(int) - steps["observation"]["image_0"]).mean() < 3  # JPEG q95
        assert not util.decode(independent["image_1"][0]).any()  # absent cameras are zero images
        assert ours["episode_metadata"]["has_image_0"] and not ours["episode_metadata"]["has_image_1"]
    assert read[1]["episode_metadata"]["episode_id"] == 41 and read[1]["episode_metadata"]["file_path"] == "sim/ep1"

    import tensorflow_datasets as tfds

    source = tfds.data_source("sim_demos:1.0.0", data_dir=str(tmp_path), split="train")
    assert len(source) == 4 and source[3]["steps"][4]["observation"]["image_0"].shape == (24, 24, 3)


def test_writer_rejects_inconsistent_image_shapes(tmp_path):
    rng = np.random.default_rng(0)
    episodes = [util.synthetic_episode(2, rng, image_size=16), util.synthetic_episode(2, rng, image_size=20)]
    with pytest.raises(ValueError, match="episode 1.*image shape"):
        rlds_writer.write_rlds_dataset(episodes, tmp_path, "bad", "train")


def _convert(tmp_path, episodes, standardize=StandardizeConfig(), cameras=("image_0",), name="synthetic"):
    version_dir = rlds_writer.write_rlds_dataset(episodes, tmp_path / "src", name, "train")
    dst = tmp_path / "store"
    convert.convert_dataset(version_dir, dst, convert.ConvertOptions(cameras=cameras, standardize=standardize),
                            progress=False)
    return dst


def test_one_two_three_step_episodes(tmp_path):
    rng = np.random.default_rng(4)
    episodes = [util.synthetic_episode(n, rng, image_size=16) for n in (1, 2, 3)]
    store_dir = _convert(tmp_path, episodes)
    store = FrameStore(store_dir)
    assert (len(store), store.num_episodes) == (6, 3)
    # OpenVLA defaults: only t=1 of the 3-step episode has both a non-null action and a successor state
    np.testing.assert_array_equal(store.sample_frame_indices(), [4])
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(store_dir)),), image_size=None,
                                     augment=False, num_epochs=1, process_index=0, process_count=1)
    (sample,) = list(pipeline.make_sample_dataset(config))
    np.testing.assert_array_equal(sample["action_chunk_mask"], [True, False, False, False, False])
    assert not sample["action_chunk"][1:].any()
    np.testing.assert_array_equal(sample["anchor_image"], util.decode(FrameStore(store_dir).frame_jpegs(3)["image_0"]))

    octo_like = StandardizeConfig(drop_first_step=False)
    store = FrameStore(_convert(tmp_path / "octo", episodes, octo_like))
    np.testing.assert_array_equal(store.sample_frame_indices(), [1, 3, 4])


def test_empty_language_is_dropped_by_default_and_kept_on_request(tmp_path):
    rng = np.random.default_rng(5)
    episodes = [util.synthetic_episode(5, rng, image_size=16, instruction=""),
                util.synthetic_episode(5, rng, image_size=16, instruction="wipe")]
    dropped = _convert(tmp_path / "a", episodes)
    info = json.loads((dropped / "store.json").read_text())["splits"]["train"]
    assert (info["num_episodes"], info["num_unlabeled_episodes"], info["num_sample_frames"]) == (2, 1, 3)
    assert set(FrameStore(dropped).arrays["episode_index"][FrameStore(dropped).sample_frame_indices()]) == {1}

    kept = _convert(tmp_path / "b", episodes, StandardizeConfig(drop_unlabeled_episodes=False))
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(kept)),), image_size=None, augment=False,
                                     num_epochs=1, process_index=0, process_count=1)
    instructions = sorted({str(s["instruction"]) for s in pipeline.make_sample_dataset(config)})
    assert instructions == ["", "wipe"]


def test_rotation_deltas_crossing_pi_are_wrapped(tmp_path):
    rng = np.random.default_rng(6)
    episode = util.synthetic_episode(8, rng, image_size=16, yaw_start=np.pi - 0.12, yaw_step=0.05)
    episode["steps"]["observation"]["state"][:, 3] = np.linspace(-np.pi + 0.1, -np.pi - 0.1, 8)  # roll too
    episode["steps"]["observation"]["state"][:, 3] = np.arctan2(np.sin(episode["steps"]["observation"]["state"][:, 3]),
                                                                np.cos(episode["steps"]["observation"]["state"][:, 3]))
    state = episode["steps"]["observation"]["state"]
    assert np.abs(np.diff(state[:, 5])).max() > 6  # the stored yaw jumps from +pi to -pi
    store = FrameStore(_convert(tmp_path, [episode]))
    actions = store.arrays["action"][:7]
    np.testing.assert_allclose(actions[:, 5], 0.05, atol=1e-5)
    np.testing.assert_allclose(actions[:, 3], -0.2 / 7, atol=1e-5)
    expected = util.expected_standardized_actions(state, episode["steps"]["action"])
    np.testing.assert_allclose(actions, expected, atol=1e-6)
    assert np.abs(actions[:, 3:6]).max() < np.pi


def test_zero_cameras_and_blank_camera_frames(tmp_path):
    rng = np.random.default_rng(7)
    episodes = [util.synthetic_episode(4, rng, image_size=16) for _ in range(2)]
    for episode in episodes:
        episode["steps"]["observation"]["image_0"][:] = 0  # a camera that recorded nothing
    store_dir = _convert(tmp_path / "blank", episodes)
    info = json.loads((store_dir / "store.json").read_text())["splits"]["train"]
    assert info["blank_image_frames"] == {"image_0": 8}

    no_cameras = _convert(tmp_path / "none", episodes, cameras=())
    store = FrameStore(no_cameras)
    assert store.cameras == () and len(store) == 8 and store.frame_jpegs(0) == {}
    assert not list((no_cameras / "train").glob("*.array_record"))
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(no_cameras)),), process_index=0,
                                     process_count=1)
    with pytest.raises(ValueError, match=r"camera\(s\) \['image_0'\] are not stored"):
        pipeline.make_sample_dataset(config)


def test_256_images_become_224_batches(tmp_path):
    rng = np.random.default_rng(8)
    episodes = [util.synthetic_episode(6, rng, image_size=256) for _ in range(2)]
    store_dir = _convert(tmp_path, episodes)
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(store_dir)),), global_batch_size=4,
                                     process_index=0, process_count=1)
    batch = next(pipeline.make_iterator(config))
    assert batch["anchor_image"].shape == (4, 224, 224, 3) and batch["current_image"].dtype == np.uint8
    assert json.loads((store_dir / "store.json").read_text())["image_shapes"] == {"image_0": [256, 256, 3]}


def test_cli_converts_and_reports(tmp_path, rlds_source_dir, capsys):
    code = convert.main(["--src", str(rlds_source_dir), "--dst", str(tmp_path / "cli"), "--workers", "1",
                         "--splits", "val", "--no-progress"])
    assert code == 0
    assert "val: 25 episodes, 250 frames" in capsys.readouterr().out
    assert convert.main(["--src", str(tmp_path / "nowhere"), "--dst", str(tmp_path / "x")]) == 1
