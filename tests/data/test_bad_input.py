"""Acceptance 3: bad input gives an error naming file, episode and field, or (skip_bad_episodes) a warning
and a count in the statistics; nothing is dropped silently. Also the conversion's atomicity and resume."""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import numpy as np
import pytest

import data_test_utils as util
from anchorvla_jax.data import convert, rlds, rlds_writer
from anchorvla_jax.data.store import FrameStore, FrameStoreError

STRICT = convert.ConvertOptions(cameras=("image_0",))
SKIP = convert.ConvertOptions(cameras=("image_0",), skip_bad_episodes=True)


def _three_episode_dataset(root: pathlib.Path) -> pathlib.Path:
    rng = np.random.default_rng(1)
    episodes = [util.synthetic_episode(6, rng, image_size=32) for _ in range(3)]
    return rlds_writer.write_rlds_dataset(episodes, root, "synthetic", "train")


def _corrupt_jpeg(example):
    example.features.feature["steps/observation/image_0"].bytes_list.value[3] = b"\xff\xd8\xff\xe0 not a jpeg"


def _missing_state(example):
    del example.features.feature["steps/observation/state"]


def _wrong_image_shape(example):
    small = util.jpeg_bytes(np.zeros((16, 16, 3), np.uint8))
    example.features.feature["steps/observation/image_0"].bytes_list.value[2] = small


def _nan_state(example):
    example.features.feature["steps/observation/state"].float_list.value[7 * 2 + 1] = math.nan


def _inf_action(example):
    example.features.feature["steps/action"].float_list.value[7 * 4 + 5] = math.inf


def _empty_episode(example):
    for key in list(example.features.feature):
        if key.startswith("steps/"):
            feature = example.features.feature[key]
            kind = feature.WhichOneof("kind")
            del getattr(feature, kind).value[:]


BAD_EPISODES = {
    "corrupt_jpeg": (_corrupt_jpeg, ["step 3", "steps/observation/image_0", "JPEG"]),
    "missing_feature": (_missing_state, ["steps/observation/state", "missing"]),
    "wrong_image_shape": (_wrong_image_shape, ["step 2", "steps/observation/image_0", "(16, 16, 3)", "(32, 32, 3)"]),
    "nan_state": (_nan_state, ["step 2", "steps/observation/state", "nan"]),
    "inf_action": (_inf_action, ["step 4", "steps/action", "inf"]),
    "empty_episode": (_empty_episode, ["empty episode", "steps"]),
}


@pytest.mark.parametrize("case", sorted(BAD_EPISODES))
def test_bad_episode_is_named_or_skipped_and_counted(tmp_path, case):
    edit, expected_words = BAD_EPISODES[case]
    version_dir = _three_episode_dataset(tmp_path / "src")
    shard = next(version_dir.glob("synthetic-train.array_record-*"))
    util.rewrite_array_record_shard(shard, lambda index, example: edit(example) if index == 1 else None)

    with pytest.raises((convert.BadEpisodeError, rlds.RldsFormatError)) as error:
        convert.convert_dataset(version_dir, tmp_path / "strict", STRICT, progress=False)
    message = str(error.value)
    for word in [str(shard), "episode 1", *expected_words]:
        assert word in message, (word, message)
    with pytest.raises(FrameStoreError):  # the failed run left no store behind
        FrameStore(tmp_path / "strict")

    with pytest.warns(convert.BadEpisodeWarning, match="episode 1"):
        manifest = convert.convert_dataset(version_dir, tmp_path / "skip", SKIP, progress=False)
    info = manifest["splits"]["train"]
    assert (info["num_episodes"], info["num_frames"], info["num_skipped_episodes"]) == (2, 12, 1)
    assert info["skipped_episodes"][0]["episode"] == 1 and expected_words[0] in info["skipped_episodes"][0]["reason"]
    stats = json.loads((tmp_path / "skip" / "stats.json").read_text())
    assert stats["num_skipped_episodes"] == 1
    episodes = json.loads((tmp_path / "skip" / "train" / "episodes.json").read_text())
    assert [e["index_in_file"] for e in episodes] == [0, 2]


@pytest.mark.parametrize("file_format", ["tfrecord", "array_record"])
def test_truncated_shard_is_named_or_its_unreadable_episodes_counted(tmp_path, rlds_source_dir, file_format):
    if file_format == "tfrecord":
        version_dir = tmp_path / "src"
        shutil.copytree(rlds_source_dir, version_dir)
        shard = next(version_dir.glob("*-train.tfrecord-*"))
    else:
        version_dir = _three_episode_dataset(tmp_path / "src")
        shard = next(version_dir.glob("*-train.array_record-*"))
    size = shard.stat().st_size
    with open(shard, "r+b") as stream:
        stream.truncate(int(size * 0.6))
    options = convert.ConvertOptions(cameras=("image_0",), splits=("train",))
    with pytest.raises((rlds.RldsFormatError, convert.BadEpisodeError)) as error:
        convert.convert_dataset(version_dir, tmp_path / "strict", options, progress=False)
    assert str(shard) in str(error.value) and "truncated" in str(error.value)

    skip = convert.ConvertOptions(cameras=("image_0",), splits=("train",), skip_bad_episodes=True)
    with pytest.warns(convert.BadEpisodeWarning):
        manifest = convert.convert_dataset(version_dir, tmp_path / "skip", skip, progress=False)
    info = manifest["splits"]["train"]
    promised = json.loads((version_dir / "dataset_info.json").read_text())
    promised = sum(int(n) for s in promised["splits"] if s["name"] == "train" for n in s["shardLengths"])
    assert info["num_episodes"] + info["num_skipped_episodes"] == promised
    assert info["num_skipped_episodes"] >= 1


def test_interrupted_conversion_is_never_a_store_and_resumes(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    episodes = [util.synthetic_episode(4, rng, image_size=16) for _ in range(4)]
    version_dir = rlds_writer.write_rlds_dataset(episodes, tmp_path / "src", "synthetic", "train", episodes_per_shard=2)
    dst = tmp_path / "store"
    partial = tmp_path / ".store.partial"
    real_convert_shard = convert._convert_shard

    def crash_on_second_shard(task):
        if task["shard"].shard_index == 1:
            raise KeyboardInterrupt("simulated kill")
        return real_convert_shard(task)

    monkeypatch.setattr(convert, "_convert_shard", crash_on_second_shard)
    with pytest.raises(KeyboardInterrupt):
        convert.convert_dataset(version_dir, dst, STRICT, progress=False)
    assert not dst.exists() and partial.exists()
    with pytest.raises(FrameStoreError, match="resume"):
        FrameStore(dst)
    with pytest.raises(FrameStoreError):
        FrameStore(partial)
    first_part_frames = partial / "parts" / "train-00000" / "frames.array_record"
    first_written_at = first_part_frames.stat().st_mtime_ns

    monkeypatch.setattr(convert, "_convert_shard", real_convert_shard)
    manifest = convert.convert_dataset(version_dir, dst, STRICT, progress=False)
    assert manifest["splits"]["train"]["num_frames"] == 16 and not partial.exists()
    assert len(FrameStore(dst)) == 16
    # the finished shard was reused, not converted again (os.replace keeps the file's mtime)
    assert (dst / "train" / "frames-00000.array_record").stat().st_mtime_ns == first_written_at

    # A re-run with the same options is a no-op; other options need overwrite.
    assert convert.convert_dataset(version_dir, dst, STRICT, progress=False)["splits"] == manifest["splits"]
    with pytest.raises(FileExistsError):
        convert.convert_dataset(version_dir, dst, SKIP, progress=False)


def test_partial_conversion_with_other_options_starts_clean(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    episodes = [util.synthetic_episode(4, rng, image_size=16) for _ in range(4)]
    version_dir = rlds_writer.write_rlds_dataset(episodes, tmp_path / "src", "synthetic", "train", episodes_per_shard=2)
    real_convert_shard = convert._convert_shard

    def crash_on_second_shard(task):
        if task["shard"].shard_index == 1:
            raise KeyboardInterrupt("simulated kill")
        return real_convert_shard(task)

    monkeypatch.setattr(convert, "_convert_shard", crash_on_second_shard)
    with pytest.raises(KeyboardInterrupt):
        convert.convert_dataset(version_dir, tmp_path / "store", STRICT, progress=False)
    (tmp_path / ".store.partial" / "left_by_the_first_run").write_text("x")
    monkeypatch.setattr(convert, "_convert_shard", real_convert_shard)
    convert.convert_dataset(version_dir, tmp_path / "store", SKIP, progress=False)
    assert not (tmp_path / "store" / "left_by_the_first_run").exists()
    assert FrameStore(tmp_path / "store").num_episodes == 4
