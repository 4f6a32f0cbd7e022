"""data.convert under faults (issue 23, cases 1, 4, 5 and 7): killed at any point of the assembly it resumes to the
store an uninterrupted run makes; a changed source is refused with the difference named; a moved directory is the
same source; one bad record in skip mode costs one episode; a --dst that is a file, and a JPEG stored unverified
that does not decode, get errors naming them."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import struct

import numpy as np
import pytest

import data_test_utils as util
from anchorvla_jax.data import convert, pipeline, rlds, rlds_writer
from anchorvla_jax.data.store import FrameStoreError

STRICT = convert.ConvertOptions(cameras=("image_0",))
SKIP = convert.ConvertOptions(cameras=("image_0",), skip_bad_episodes=True)


def _dataset(root: pathlib.Path, num_episodes: int = 4, seed: int = 5) -> pathlib.Path:
    rng = np.random.default_rng(seed)
    episodes = [util.synthetic_episode(4, rng, image_size=16) for _ in range(num_episodes)]
    return rlds_writer.write_rlds_dataset(episodes, root, "synthetic", "train", episodes_per_shard=2)


def _files(store: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(store)): p.read_bytes() for p in sorted(store.rglob("*")) if p.is_file()}


class _Killed(BaseException):
    """What a kill looks like to the code under test: nothing after this point runs."""


def _kill_at(monkeypatch, point: str) -> None:
    real_replace, real_rmtree = os.replace, shutil.rmtree
    moved_frames = []

    def replace(source, target):
        name, source_name = pathlib.Path(target).name, pathlib.Path(source).name
        if point == "after_first_frames_moved" and name.startswith("frames-"):
            real_replace(source, target)
            moved_frames.append(name)
            raise _Killed(name)
        if point == "at_final_rename" and source_name.endswith(".partial"):
            raise _Killed(source_name)
        return real_replace(source, target)

    def rmtree(path, *args, **kwargs):
        if point == "at_parts_removal" and pathlib.Path(path).name == "parts":
            raise _Killed(str(path))
        return real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(convert.os, "replace", replace)
    monkeypatch.setattr(convert.shutil, "rmtree", rmtree)


@pytest.mark.parametrize("point", ["after_first_frames_moved", "at_parts_removal", "at_final_rename"])
def test_killed_at_assembly_then_rerun_gives_the_uninterrupted_store(tmp_path, monkeypatch, point):
    version_dir = _dataset(tmp_path / "src")
    uninterrupted = tmp_path / "uninterrupted"
    convert.convert_dataset(version_dir, uninterrupted, STRICT, progress=False)
    dst = tmp_path / "store"
    with monkeypatch.context() as patch:
        _kill_at(patch, point)
        with pytest.raises(_Killed):
            convert.convert_dataset(version_dir, dst, STRICT, progress=False)
    assert not (dst / "store.json").exists()
    convert.convert_dataset(version_dir, dst, STRICT, progress=False)
    assert _files(dst) == _files(uninterrupted)
    assert not (tmp_path / ".store.partial").exists()


def test_a_changed_source_is_refused_naming_the_difference_and_rebuilt_on_overwrite(tmp_path):
    version_dir = _dataset(tmp_path / "src", num_episodes=4)
    dst = tmp_path / "store"
    convert.convert_dataset(version_dir, dst, STRICT, progress=False)
    _dataset(tmp_path / "src", num_episodes=2, seed=6)  # the same split written again, shorter
    with pytest.raises(convert.StoreSourceChangedError, match="4 -> 2 episodes") as error:
        convert.convert_dataset(version_dir, dst, STRICT, progress=False)
    assert "--overwrite" in str(error.value) and "synthetic-train.array_record-00001-of-00002" in str(error.value)
    manifest = convert.convert_dataset(version_dir, dst, STRICT, progress=False, overwrite=True)
    assert manifest["splits"]["train"]["num_episodes"] == 2


def test_a_moved_directory_is_the_same_source_and_a_moved_partial_conversion_resumes(tmp_path, monkeypatch):
    version_dir = _dataset(tmp_path / "a" / "src")
    convert.convert_dataset(version_dir, tmp_path / "a" / "store", STRICT, progress=False)
    real_convert_shard = convert._convert_shard

    def crash_on_second_shard(task):
        if task["shard"].shard_index == 1:
            raise _Killed("second shard")
        return real_convert_shard(task)

    with monkeypatch.context() as patch:
        patch.setattr(convert, "_convert_shard", crash_on_second_shard)
        with pytest.raises(_Killed):
            convert.convert_dataset(version_dir, tmp_path / "a" / "store2", STRICT, progress=False)
    first_part = tmp_path / "a" / ".store2.partial" / "parts" / "train-00000" / "frames.array_record"
    first_written_at = first_part.stat().st_mtime_ns
    written_at = (tmp_path / "a" / "store" / "store.json").stat().st_mtime_ns

    os.replace(tmp_path / "a", tmp_path / "b")  # the whole run directory moves
    moved_src = tmp_path / "b" / "src" / "synthetic" / "1.0.0"
    manifest = convert.convert_dataset(moved_src, tmp_path / "b" / "store", STRICT, progress=False)
    assert manifest["splits"]["train"]["num_episodes"] == 4
    assert (tmp_path / "b" / "store" / "store.json").stat().st_mtime_ns == written_at  # reused, not rebuilt
    convert.convert_dataset(moved_src, tmp_path / "b" / "store2", STRICT, progress=False)
    assert (tmp_path / "b" / "store2" / "train" / "frames-00000.array_record").stat().st_mtime_ns == first_written_at


def _flip_data_byte_of_record(shard: pathlib.Path, record: int) -> None:
    data = bytearray(shard.read_bytes())
    offset = 0
    for _ in range(record):
        (length,) = struct.unpack_from("<Q", data, offset)
        offset += 12 + length + 4
    (length,) = struct.unpack_from("<Q", data, offset)
    data[offset + 12 + length // 2] ^= 0x01  # inside the record's data: the framing stays intact
    shard.write_bytes(bytes(data))


def test_one_bad_record_in_skip_mode_costs_one_episode(tmp_path, rlds_source_dir):
    version_dir = tmp_path / "src"
    shutil.copytree(rlds_source_dir, version_dir)
    shard = next(version_dir.glob("*-train.tfrecord-*"))
    _flip_data_byte_of_record(shard, 7)
    options = dict(cameras=("image_0",), splits=("train",), verify_images=False)
    with pytest.raises((rlds.RldsFormatError, convert.BadEpisodeError), match="record 7 .* data checksum"):
        convert.convert_dataset(version_dir, tmp_path / "strict", convert.ConvertOptions(**options), progress=False)
    with pytest.warns(convert.BadEpisodeWarning, match="record 7"):
        manifest = convert.convert_dataset(version_dir, tmp_path / "skip",
                                           convert.ConvertOptions(**options, skip_bad_episodes=True), progress=False)
    info = manifest["splits"]["train"]
    assert (info["num_episodes"], info["num_skipped_episodes"]) == (24, 1)
    assert [e["episode"] for e in info["skipped_episodes"]] == [7]
    episodes = json.loads((tmp_path / "skip" / "train" / "episodes.json").read_text())
    assert [e["index_in_file"] for e in episodes] == [i for i in range(25) if i != 7]


def test_dst_that_is_a_file_is_named(tmp_path):
    version_dir = _dataset(tmp_path / "src")
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(FileExistsError, match="a_file is a file, not a directory"):
        convert.convert_dataset(version_dir, tmp_path / "a_file", STRICT, progress=False)


def test_an_unverified_jpeg_that_does_not_decode_is_named_by_frame(tmp_path):
    version_dir = _dataset(tmp_path / "src")
    shard = next(version_dir.glob("synthetic-train.array_record-00000-*"))

    def corrupt(index, example):
        if index == 1:
            example.features.feature["steps/observation/image_0"].bytes_list.value[2] = b"\xff\xd8\xff\xe0 not a jpeg"

    util.rewrite_array_record_shard(shard, corrupt)
    store = tmp_path / "store"
    convert.convert_dataset(version_dir, store, convert.ConvertOptions(cameras=("image_0",), verify_images=False),
                            progress=False)
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(store)),), image_size=None, augment=False,
                                     num_epochs=1, process_index=0, process_count=1)
    with pytest.raises(FrameStoreError) as error:
        list(pipeline.make_sample_dataset(config))
    message = str(error.value)
    for words in ("frame 6 (episode 1, step 2", f"from {shard}, episode 1", "camera image_0", "--no-verify-images"):
        assert words in message, (words, message)


def test_a_moved_store_resumes_the_data_position_and_another_store_does_not(tmp_path):
    """The data position saved in a checkpoint names its stores by content, so a moved run directory resumes."""
    convert.convert_dataset(_dataset(tmp_path / "src"), tmp_path / "a" / "store", STRICT, progress=False)

    def config(store):
        return pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(store)),), global_batch_size=2, seed=3,
                                       image_size=16, augment=False, process_index=0, process_count=1, num_threads=1)

    straight = pipeline.make_iterator(config(tmp_path / "a" / "store"))
    batches = [next(straight)["frame_index"].tolist() for _ in range(3)]
    interrupted = pipeline.make_iterator(config(tmp_path / "a" / "store"))
    next(interrupted), next(interrupted)
    state = json.loads(json.dumps(interrupted.get_state()))
    os.replace(tmp_path / "a", tmp_path / "b")
    resumed = pipeline.make_iterator(config(tmp_path / "b" / "store"))
    resumed.set_state(state)
    assert next(resumed)["frame_index"].tolist() == batches[2]
    convert.convert_dataset(_dataset(tmp_path / "src2", seed=9), tmp_path / "other", STRICT, progress=False)
    with pytest.raises(ValueError, match="other data options"):
        pipeline.make_iterator(config(tmp_path / "other")).set_state(state)


def test_a_store_of_an_older_version_is_named_as_such(tmp_path):
    """Its options hold the source's path and it has no source fingerprint: refused as not verifiable (train.py's
    own demonstrations' store is then rebuilt), not as made with other options."""
    version_dir = _dataset(tmp_path / "src")
    convert.convert_dataset(version_dir, tmp_path / "store", STRICT, progress=False)
    manifest_path = tmp_path / "store" / "store.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["options"]["src"] = str(version_dir)
    del manifest["source_fingerprint"]
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(convert.StoreSourceChangedError, match="made by an older version"):
        convert.convert_dataset(version_dir, tmp_path / "store", STRICT, progress=False)
