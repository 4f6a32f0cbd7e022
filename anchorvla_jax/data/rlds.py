"""Reading RLDS datasets (TFDS layout) without TensorFlow.

An RLDS dataset on disk is a TFDS *version directory* (`.../bridge_dataset/1.0.0/`) holding
`dataset_info.json`, `features.json` and shard files named
`{name}-{split}.{tfrecord|array_record}-XXXXX-of-YYYYY`; each record is one serialized `tf.train.Example`
holding one whole episode. This module reads both shard formats with the NumPy parser bundled in
`tensorflow-datasets` (no TensorFlow import), through the record readers of `data.records`. Writing (ArrayRecord in
the BridgeData V2 schema, what the simulated-demonstration collector uses) is `data.rlds_writer`.

Episodes are returned as plain numpy dicts with the JPEG bytes left undecoded (see `read_episode`).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from anchorvla_jax.data.records import (BadRecordHandler, RldsFormatError, iter_array_record_records,
                                        iter_tfrecord_records)

# TFDS probes Google Cloud Storage for some paths; these readers are local-only.
os.environ.setdefault("NO_GCE_CHECK", "true")

BRIDGE_CAMERA_NAMES = ("image_0", "image_1", "image_2", "image_3")
STATE_DIM = 7
ACTION_DIM = 7
LANGUAGE_EMBEDDING_DIM = 512


def _tfds():
    """Imports tensorflow_datasets lazily (it is slow to import) with GCS probing disabled."""
    import tensorflow_datasets as tfds

    try:
        from tensorflow_datasets.core.utils import gcs_utils

        gcs_utils._is_gcs_disabled = True  # local files only: never wait for a metadata server
    except Exception:  # noqa: BLE001 - only an optimisation
        pass
    return tfds


# --------------------------------------------------------------------------------------------------
# Dataset / shard discovery
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RldsShard:
    """One shard file of one split, with the episode count `dataset_info.json` promises for it."""

    path: str
    split: str
    shard_index: int
    num_episodes: int
    file_format: str  # "tfrecord" or "array_record"


class RldsDataset:
    """A TFDS version directory opened without TensorFlow.

    `RldsDataset(version_dir).iter_episodes("train")` yields numpy episode dicts (see `read_episode`).
    """

    def __init__(self, version_dir: str | os.PathLike):
        self.version_dir = pathlib.Path(version_dir)
        for required in ("dataset_info.json", "features.json"):
            if not (self.version_dir / required).exists():
                raise RldsFormatError(
                    f"{self.version_dir}: no {required}. Pass a TFDS dataset *version* directory such as "
                    ".../bridge_dataset/1.0.0 (the folder holding dataset_info.json, features.json and the "
                    "shards).")
        tfds = _tfds()
        self.builder = tfds.builder_from_directory(str(self.version_dir))
        self.info = self.builder.info
        self.features = self.info.features
        self.name = self.info.name
        self.file_format = _file_format_name(self.info.file_format)
        if self.file_format not in ("tfrecord", "array_record"):
            raise RldsFormatError(
                f"{self.version_dir}: file format {self.file_format!r} is not supported; only tfrecord and "
                "array_record shards can be read.")
        self._flat_specs = _flatten(self.features.get_serialized_info())

    @property
    def split_names(self) -> list[str]:
        return list(self.info.splits.keys())

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Image features under steps/observation, in name order (image_0, image_1, ...)."""
        observation = self.features["steps"]["observation"]
        tfds = _tfds()
        return tuple(sorted(k for k in observation.keys() if isinstance(observation[k], tfds.features.Image)))

    def image_shape(self, camera: str) -> tuple[int, int, int]:
        return tuple(int(d) for d in self.features["steps"]["observation"][camera].shape)

    @property
    def state_dim(self) -> int:
        """Length of steps/observation/state as declared (7 for BridgeData V2, 12 for a dual-arm joint state)."""
        return int(self.features["steps"]["observation"]["state"].shape[-1])

    @property
    def action_dim(self) -> int:
        return int(self.features["steps"]["action"].shape[-1])

    def shards(self, split: str) -> list[RldsShard]:
        if split not in self.info.splits:
            raise RldsFormatError(
                f"{self.version_dir}: no split {split!r}; dataset_info.json lists {self.split_names}.")
        split_info = self.info.splits[split]
        paths = [str(p) for p in split_info.filepaths]
        lengths = list(split_info.shard_lengths)
        shards = []
        for index, (path, length) in enumerate(zip(paths, lengths)):
            if not os.path.exists(path):
                raise RldsFormatError(
                    f"{path}: shard {index} of split {split!r} listed in dataset_info.json is missing. "
                    "Re-download the dataset or fix dataset_info.json.")
            shards.append(RldsShard(path, split, index, int(length), self.file_format))
        return shards

    def iter_shard_records(self, shard: RldsShard, on_bad_record: BadRecordHandler | None = None
                           ) -> Iterator[bytes]:
        if shard.file_format == "tfrecord":
            return iter_tfrecord_records(shard.path, on_bad_record=on_bad_record)
        return iter_array_record_records(shard.path, on_bad_record=on_bad_record)

    def parse_episode(self, record: bytes, source: str, index_in_file: int,
                      camera_names: Sequence[str] | None = None) -> dict[str, Any]:
        return read_episode(self, record, source, index_in_file, camera_names)

    def iter_episodes(self, split: str, camera_names: Sequence[str] | None = None
                      ) -> Iterator[dict[str, Any]]:
        """All episodes of `split` in shard order; checks each shard's count against dataset_info.json."""
        for shard in self.shards(split):
            yield from iter_shard_episodes(self, shard, camera_names)


def iter_shard_episodes(dataset: RldsDataset, shard: RldsShard,
                        camera_names: Sequence[str] | None = None) -> Iterator[dict[str, Any]]:
    """Episodes of one shard; raises RldsFormatError if the shard holds fewer/more than promised."""
    count = 0
    for index, record in enumerate(dataset.iter_shard_records(shard)):
        yield dataset.parse_episode(record, shard.path, index, camera_names)
        count = index + 1
    if count != shard.num_episodes:
        raise RldsFormatError(
            f"{shard.path}: holds {count} episodes but dataset_info.json promises {shard.num_episodes} "
            f"(split {shard.split!r}, shard {shard.shard_index}). The shard is truncated or the metadata is "
            "stale; re-download or regenerate it.")


def _file_format_name(file_format: Any) -> str:
    value = getattr(file_format, "value", file_format)
    return str(value).lower()


def _flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(_flatten(value, name + "/"))
        else:
            flat[name] = value
    return flat


def _to_str(value: Any) -> str:
    if isinstance(value, bytes):
        return value.decode("utf-8", errors="replace")
    if isinstance(value, np.ndarray) and value.shape == ():
        return _to_str(value.item())
    return str(value)


def _parse_example(dataset: RldsDataset, record: bytes) -> tuple[dict[str, Any], set[str]]:
    """Parses the tf.train.Example once; returns flat numpy features and the keys present in the proto."""
    from tensorflow_datasets.proto import tf_example_pb2

    example = tf_example_pb2.Example.FromString(record)
    present_keys = set(example.features.feature.keys())
    try:  # TFDS's NumPy feature parser, fed the proto we already parsed (private, hence the fallback)
        from tensorflow_datasets.core import example_parser

        flat = dict(example_parser._features_to_numpy(example.features, dataset._flat_specs))
    except (ImportError, AttributeError, TypeError):
        flat = _flatten(dataset.features._example_parser_np.parse_example(record))
    return flat, present_keys


def read_episode(dataset: RldsDataset, record: bytes, source: str, index_in_file: int,
                 camera_names: Sequence[str] | None = None) -> dict[str, Any]:
    """Parses one serialized RLDS episode into numpy, leaving images as JPEG bytes.

    Returns::

        {"source_file": str, "index_in_file": int,
         "episode_metadata": {name: python scalar or str, ...},
         "steps": {"observation": {"state": float32 (T, 7), camera: object (T,) of JPEG bytes, ...},
                   "action": float32 (T, 7), "language_instruction": list of T str,
                   "is_first"/"is_last"/"is_terminal": bool (T,), "reward"/"discount": float32 (T,)}}

    `camera_names=None` keeps every camera; otherwise only those named (each must exist).
    """
    where = f"{source}: episode {index_in_file}"
    try:
        flat, present_keys = _parse_example(dataset, record)
    except Exception as error:  # noqa: BLE001 - protobuf / reshape errors name no location
        raise RldsFormatError(
            f"{where}: cannot parse the serialized episode ({type(error).__name__}: {error}). The record is "
            "corrupt or does not match features.json.") from error
    # TFDS's parser fills absent keys with empty arrays, so presence is checked on the proto's keys.
    missing = sorted(set(dataset._flat_specs) - present_keys)
    if missing:
        raise RldsFormatError(
            f"{where}: missing feature(s) {missing} that features.json declares. The episode was written "
            "with a different schema; regenerate it or drop it with --skip-bad-episodes.")

    available_cameras = dataset.camera_names
    if camera_names is None:
        camera_names = available_cameras
    for camera in camera_names:
        if camera not in available_cameras:
            raise RldsFormatError(
                f"{dataset.version_dir}: camera {camera!r} is not a feature of this dataset (it has "
                f"{list(available_cameras)}).")

    steps = {}
    observation: dict[str, Any] = {}
    state = np.asarray(flat["steps/observation/state"], dtype=np.float32)
    num_steps = state.shape[0] if state.ndim else 0
    observation["state"] = state.reshape(num_steps, -1) if num_steps else np.zeros((0, STATE_DIM), np.float32)
    for camera in camera_names:
        images = np.asarray(flat[f"steps/observation/{camera}"], dtype=object).reshape(-1)
        observation[camera] = images
    steps["observation"] = observation
    action = np.asarray(flat["steps/action"], dtype=np.float32)
    steps["action"] = action.reshape(len(action), -1) if len(action) else np.zeros((0, ACTION_DIM), np.float32)
    language = flat.get("steps/language_instruction", np.zeros((0,), object))
    steps["language_instruction"] = [_to_str(text) for text in np.asarray(language, dtype=object).reshape(-1)]
    for name in ("is_first", "is_last", "is_terminal"):
        if f"steps/{name}" in flat:
            steps[name] = np.asarray(flat[f"steps/{name}"], dtype=bool).reshape(-1)
    for name in ("reward", "discount"):
        if f"steps/{name}" in flat:
            steps[name] = np.asarray(flat[f"steps/{name}"], dtype=np.float32).reshape(-1)

    metadata = {}
    for key, value in flat.items():
        if key.startswith("episode_metadata/"):
            name = key[len("episode_metadata/"):]
            array = np.asarray(value)
            metadata[name] = _to_str(value) if array.dtype.kind in "SUO" else array.item()
    return {"source_file": str(source), "index_in_file": int(index_in_file),
            "episode_metadata": metadata, "steps": steps}


def read_rlds_episodes(version_dir: str | os.PathLike, split: str,
                       camera_names: Sequence[str] | None = None) -> Iterator[dict[str, Any]]:
    """Episodes of `split` of the RLDS dataset in `version_dir` (TFRecord or ArrayRecord), as numpy dicts
    with JPEG bytes undecoded (see `read_episode`). Shorthand for `RldsDataset(version_dir).iter_episodes`."""
    return RldsDataset(version_dir).iter_episodes(split, camera_names)
