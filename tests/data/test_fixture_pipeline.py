"""Acceptance 1: the BridgeData V2 debug fixture -> frame store -> samples, checked against the raw records."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

import data_test_utils as util
from anchorvla_jax.data import pipeline
from anchorvla_jax.data.store import FrameStore


def test_fixture_converts_to_25_episodes_250_frames_per_split(fixture_store):
    manifest = json.loads((fixture_store / "store.json").read_text())
    for split in ("train", "val"):
        info = manifest["splits"][split]
        assert info["num_episodes"] == 25
        assert info["num_frames"] == 250
        assert info["num_skipped_episodes"] == 0
        # OpenVLA defaults: step 0 (null action) and the last step (no relabelled action) are not samples
        assert info["num_sample_frames"] == 25 * 8
        assert len(FrameStore(fixture_store, split)) == 250
    stats = json.loads((fixture_store / "stats.json").read_text())
    assert (stats["num_episodes"], stats["num_frames"], stats["num_skipped_episodes"]) == (25, 250, 0)


def test_store_frames_are_the_raw_jpeg_bytes(fixture_store, raw_train_episodes):
    store = FrameStore(fixture_store, "train")
    index = 0
    for episode in raw_train_episodes:
        for step, jpeg in enumerate(episode["image_0"]):
            assert store.frame_jpegs(index)["image_0"] == jpeg
            assert int(store.arrays["t"][index]) == step
            index += 1
    assert index == 250


def test_train_statistics_equal_independent_computation(fixture_store, raw_train_episodes):
    actions = np.concatenate([util.expected_standardized_actions(e["state"], e["action"])[1:]
                              for e in raw_train_episodes])
    states = np.concatenate([e["state"][1:-1] for e in raw_train_episodes])
    stats = json.loads((fixture_store / "stats.json").read_text())
    for key, values in (("action", actions), ("state", states)):
        np.testing.assert_allclose(stats[key]["q01"], np.quantile(values.astype(np.float64), 0.01, axis=0), atol=1e-6)
        np.testing.assert_allclose(stats[key]["q99"], np.quantile(values.astype(np.float64), 0.99, axis=0), atol=1e-6)
        np.testing.assert_allclose(stats[key]["mean"], values.mean(0), atol=1e-6)
        np.testing.assert_allclose(stats[key]["std"], values.astype(np.float64).std(0), atol=1e-6)
        np.testing.assert_allclose(stats[key]["min"], values.min(0), atol=1e-7)
        np.testing.assert_allclose(stats[key]["max"], values.max(0), atol=1e-7)


def _config(store, **overrides):
    values = dict(datasets=(pipeline.DatasetSpec(str(store)),), global_batch_size=10, seed=3, image_size=None,
                  augment=False, num_epochs=1, process_index=0, process_count=1, num_threads=1)
    values.update(overrides)
    return pipeline.PipelineConfig(**values)


def _all_samples(config):
    return list(pipeline.make_sample_dataset(config))


def _check_samples_against_raw_records(store, raw_episodes, sample_frames_per_episode: int):
    """Every sample of the store equals the values computed independently from the raw records."""
    stats = json.loads((store / "stats.json").read_text())
    q01a, q99a = (np.asarray(stats["action"][k], np.float64) for k in ("q01", "q99"))
    q01s, q99s = (np.asarray(stats["state"][k], np.float64) for k in ("q01", "q99"))
    samples = _all_samples(_config(store))
    assert len(samples) == len(raw_episodes) * sample_frames_per_episode
    seen = set()
    for sample in samples:
        episode = raw_episodes[int(sample["episode_index"])]
        t = int(sample["frame_t"])
        seen.add((int(sample["episode_index"]), t))
        # images: bit for bit the decoded raw JPEGs (no resize, no augmentation)
        np.testing.assert_array_equal(sample["anchor_image"], util.decode(episode["image_0"][0]))
        np.testing.assert_array_equal(sample["current_image"], util.decode(episode["image_0"][t]))
        assert sample["instruction"] == episode["instructions"][t]
        np.testing.assert_allclose(sample["state"], util.bounds_q99(episode["state"][t], q01s, q99s), atol=1e-5)
        # chunk: actions t..t+4 of the standardised episode, valid up to step T-2
        targets = util.expected_standardized_actions(episode["state"], episode["action"])
        num_valid = min(5, len(targets) - t)
        expected_mask = np.arange(5) < num_valid
        np.testing.assert_array_equal(sample["action_chunk_mask"], expected_mask)
        expected = np.zeros((5, 7), np.float32)
        expected[:num_valid] = util.bounds_q99(targets[t:t + num_valid], q01a, q99a)
        np.testing.assert_allclose(sample["action_chunk"], expected, atol=1e-5)
    assert seen == {(e, t) for e in range(len(raw_episodes)) for t in range(1, 1 + sample_frames_per_episode)}
    return stats, samples


def test_every_sample_equals_values_from_raw_records(fixture_store, raw_train_episodes):
    _check_samples_against_raw_records(fixture_store, raw_train_episodes, sample_frames_per_episode=8)


def test_a_dimension_constant_up_to_float32_rounding_normalises_to_zero(tmp_path):
    """Constant-speed yaw (half the episodes crossing +-pi): its relabelled deltas are one value up to float32
    rounding, so q99 - q01 is a few float32 steps. Normalising that spread would turn rounding noise into
    values all over [-1, 1] (and float32 and float64 evaluations of the formula disagree completely: this
    failed on a fresh clone). The statistics must call the dimension constant, the samples hold 0 for it,
    and every other dimension still equals the independent float64 computation."""
    from anchorvla_jax.data import convert, rlds_writer

    rng = np.random.default_rng(0)
    episodes = [util.synthetic_episode(8, rng, image_size=16, instruction=f"task {i % 2}",
                                       yaw_start=np.pi - 0.12 if i % 2 else 0.0, yaw_step=0.05) for i in range(6)]
    version_dir = rlds_writer.write_rlds_dataset(episodes, tmp_path / "rlds", "bridge_dataset", "train")
    store = tmp_path / "store"
    convert.convert_dataset(version_dir, store, convert.ConvertOptions(cameras=("image_0",), splits=("train",)),
                            progress=False)
    raw = util.raw_split_episodes(version_dir, "train")
    deltas = np.concatenate([util.expected_standardized_actions(e["state"], e["action"])[1:, 5] for e in raw])
    assert np.ptp(deltas) < 1e-6 and np.ptp(deltas) > 0  # the case: equal up to rounding, not exactly equal
    stats, samples = _check_samples_against_raw_records(store, raw, sample_frames_per_episode=6)
    assert stats["action"]["q01"][5] == stats["action"]["q99"][5]
    assert stats["action"]["q01"][0] < stats["action"]["q99"][0]  # real spreads are untouched
    for sample in samples:
        assert not sample["action_chunk"][:, 5].any()


def test_anchor_is_first_frame_bit_for_bit_after_resize(fixture_store, raw_train_episodes):
    samples = _all_samples(_config(fixture_store, image_size=224))
    for sample in samples[:40]:
        episode = raw_train_episodes[int(sample["episode_index"])]
        first = Image.open(__import__("io").BytesIO(episode["image_0"][0])).convert("RGB")
        expected = np.asarray(first.resize((224, 224), Image.BOX))
        np.testing.assert_array_equal(sample["anchor_image"], expected)
        assert sample["anchor_image"].shape == (224, 224, 3) and sample["anchor_image"].dtype == np.uint8


@pytest.mark.parametrize("anchor_mode,offsets", [("previous_3", (3, 2, 1)), ("stride_20", (60, 40, 20))])
def test_past_frame_anchor_modes_clamp_to_episode_start(fixture_store, raw_train_episodes, anchor_mode, offsets):
    samples = _all_samples(_config(fixture_store, anchor_mode=anchor_mode))
    for sample in samples[:30]:
        t = int(sample["frame_t"])
        expected_t = [max(t - o, 0) for o in offsets]
        np.testing.assert_array_equal(sample["anchor_frame_t"], expected_t)
        episode = raw_train_episodes[int(sample["episode_index"])]
        assert sample["past_images"].shape == (3, 64, 64, 3)
        for k, past_t in enumerate(expected_t):
            np.testing.assert_array_equal(sample["past_images"][k], util.decode(episode["image_0"][past_t]))


def test_repeat_last_padding_repeats_the_last_valid_row(fixture_store):
    zeros = {int(s["frame_index"]): s for s in _all_samples(_config(fixture_store))}
    repeat = {int(s["frame_index"]): s for s in _all_samples(_config(fixture_store, pad_mode="repeat_last"))}
    padded = 0
    for index, sample in zeros.items():
        mask = sample["action_chunk_mask"]
        num_valid = int(mask.sum())
        other = repeat[index]["action_chunk"]
        np.testing.assert_array_equal(other[:num_valid], sample["action_chunk"][:num_valid])
        if num_valid < 5:
            padded += 1
            assert not sample["action_chunk"][num_valid:].any()
            np.testing.assert_array_equal(
                other[num_valid:], np.repeat(other[num_valid - 1:num_valid], 5 - num_valid, 0)
            )
    assert padded == 25 * 4  # t = 5..8 of each 10-step episode run past the last action (t = 8)


def test_batches_have_fixed_shapes_and_dtypes(fixture_store):
    config = _config(fixture_store, image_size=224, augment=True, global_batch_size=8, num_epochs=None)
    batch = next(pipeline.make_iterator(config))
    spec = pipeline.batch_spec(config)
    assert set(batch) == set(spec)
    for key, (shape, dtype) in spec.items():
        assert batch[key].shape == shape, key
        assert str(batch[key].dtype) == dtype or dtype.startswith("object"), key


def test_xlerobot_layout_three_cameras_one_anchored_non_square_12d_joint_actions(tmp_path):
    """The xLerobot layout at small size: an RLDS dataset of three cameras of 40 x 64 pixels and 12-d joint
    states and actions, converted without BridgeData's standardisation (`--joint-actions`); samples of 28 x 56
    images, the first camera alone giving the anchor; every image is the stored JPEG decoded and resized
    (training's filter), every chunk the recorded actions of its steps, normalised; the batch has the shapes
    `batch_spec` promises."""
    from anchorvla_jax.data import convert, rlds_writer, transforms
    from anchorvla_jax.data import stats as stats_lib
    from anchorvla_jax.data.standardize import StandardizeConfig

    rng = np.random.default_rng(0)
    cameras = ("head", "left_wrist", "right_wrist")
    episodes = []
    for i in range(2):
        observation = {camera: rng.integers(0, 256, (6, 40, 64, 3), dtype=np.uint8) for camera in cameras}
        observation["state"] = rng.uniform(-1, 1, (6, 12)).astype(np.float32)
        episodes.append({"steps": {"observation": observation, "action": rng.uniform(-1, 1, (6, 12)).astype(np.float32),
                                   "language_instruction": f"task {i}"}})
    version_dir = rlds_writer.write_rlds_dataset(episodes, tmp_path / "rlds", "xlerobot", "train", camera_names=cameras,
                                          state_dim=12, action_dim=12)
    store_dir = tmp_path / "store"
    options = convert.ConvertOptions(cameras=cameras, standardize=StandardizeConfig.joint_space())
    convert.convert_dataset(version_dir, store_dir, options, progress=False)
    config = _config(store_dir, cameras=cameras, anchor_cameras=1, image_size=(28, 56), global_batch_size=2,
                     action_normalization_mask=(True,) * 12)
    store = FrameStore(store_dir, "train")
    samples = _all_samples(config)
    assert len(samples) == 12  # every step of both episodes is a sample
    action_stats = json.loads((store_dir / "stats.json").read_text())["action"]
    for sample in samples:
        episode, t = episodes[int(sample["episode_index"])], int(sample["frame_t"])
        valid = min(5, 6 - t)
        expected = stats_lib.normalize(episode["steps"]["action"][t:t + valid], action_stats)
        np.testing.assert_allclose(sample["action_chunk"][:valid], expected, atol=1e-6)
        assert sample["action_chunk"].shape == (5, 12) and sample["state"].shape == (12,)
        assert sample["current_image"].shape == (3, 28, 56, 3) and sample["anchor_image"].shape == (28, 56, 3)
        index = int(sample["frame_index"])
        first = index - int(sample["frame_t"])
        for k, camera in enumerate(cameras):
            pixels = transforms.process_frame(store.frame_jpegs(index)[camera], (28, 56), None, None)
            np.testing.assert_array_equal(sample["current_image"][k], pixels)
        anchor = transforms.process_frame(store.frame_jpegs(first)["head"], (28, 56), None, None)
        np.testing.assert_array_equal(sample["anchor_image"], anchor)
    # Independently of `transforms`: PIL's box filter resizes the whole 40 x 64 view to 28 x 56 (no crop).
    sample = samples[0]
    first = int(sample["frame_index"]) - int(sample["frame_t"])
    whole = np.asarray(Image.fromarray(util.decode(store.frame_jpegs(first)["head"])).resize((56, 28), Image.BOX))
    np.testing.assert_array_equal(sample["anchor_image"], whole)
    batch = next(pipeline.make_iterator(config))
    for key, (shape, _) in pipeline.batch_spec(config, state_dim=12).items():
        assert batch[key].shape == shape, key
