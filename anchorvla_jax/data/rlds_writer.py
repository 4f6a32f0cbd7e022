"""Writing RLDS datasets without TensorFlow: a TFDS ArrayRecord dataset in the BridgeData V2 schema
(`write_rlds_dataset`), which the simulated-demonstration collector (`sim.collect`) and the tests use; `data.rlds`
reads it back like any released dataset."""

from __future__ import annotations

import io
import json
import os
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from anchorvla_jax.data.rlds import (ACTION_DIM, BRIDGE_CAMERA_NAMES, LANGUAGE_EMBEDDING_DIM, STATE_DIM,
                                     _tfds, _to_str)

# --------------------------------------------------------------------------------------------------
# Writing (TF-free): RLDS as a TFDS ArrayRecord dataset in the BridgeData V2 schema.
# --------------------------------------------------------------------------------------------------


def bridge_features(image_shape: tuple[int, int, int] | None, camera_names: Sequence[str] = BRIDGE_CAMERA_NAMES,
                    state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM):
    """The `bridge_dataset` 1.0.0 FeaturesDict (REFERENCE 2.2) for images of `image_shape` (H, W, 3); other
    state and action lengths (a joint-space robot's) keep the schema and change the two vectors."""
    tfds = _tfds()
    F = tfds.features
    observation = {
        "state": F.Tensor(shape=(state_dim,), dtype=np.float32,
                          doc="Robot state [x, y, z, roll, pitch, yaw, gripper]."),
    }
    for camera in camera_names:
        observation[camera] = F.Image(shape=tuple(image_shape), dtype=np.uint8, encoding_format="jpeg",
                                      doc=f"Camera {camera} RGB observation (zeros where the camera is absent).")
    steps = F.Dataset({
        "observation": F.FeaturesDict(observation),
        "action": F.Tensor(shape=(action_dim,), dtype=np.float32,
                           doc="[dx, dy, dz, droll, dpitch, dyaw, gripper (1 open, 0 closed)]."),
        "discount": F.Scalar(dtype=np.float32),
        "reward": F.Scalar(dtype=np.float32),
        "is_first": F.Scalar(dtype=np.bool_),
        "is_last": F.Scalar(dtype=np.bool_),
        "is_terminal": F.Scalar(dtype=np.bool_),
        "language_instruction": F.Text(),
        "language_embedding": F.Tensor(shape=(LANGUAGE_EMBEDDING_DIM,), dtype=np.float32,
                                       doc="Zeros: no sentence encoder is run by this writer."),
    })
    metadata = {"file_path": F.Text(), "episode_id": F.Scalar(dtype=np.int32)}
    for camera in [c for c in BRIDGE_CAMERA_NAMES if c in camera_names] + [c for c in camera_names
                                                                           if c not in BRIDGE_CAMERA_NAMES]:
        metadata[f"has_{camera}"] = F.Scalar(dtype=np.bool_)
    metadata["has_language"] = F.Scalar(dtype=np.bool_)
    return F.FeaturesDict({"steps": steps, "episode_metadata": F.FeaturesDict(metadata)})


def encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    """uint8 (H, W, 3) -> JPEG bytes (PIL; q95 like the BridgeData V2 release)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def _jpeg_shape(jpeg: bytes) -> tuple[int, int, int]:
    from PIL import Image

    with Image.open(io.BytesIO(jpeg)) as image:
        return (image.height, image.width, len(image.getbands()))


def _episode_images(episode_number: int, camera: str, images: Any, num_steps: int, quality: int
                    ) -> tuple[list[bytes], tuple[int, int, int]]:
    where = f"episode {episode_number}, steps/observation/{camera}"
    if isinstance(images, np.ndarray) and images.dtype == np.uint8:
        if images.ndim != 4 or images.shape[-1] != 3 or images.shape[0] != num_steps:
            raise ValueError(f"{where}: expected uint8 ({num_steps}, H, W, 3), got {images.shape}.")
        return [encode_jpeg(frame, quality) for frame in images], tuple(images.shape[1:])
    images = list(images)
    if len(images) != num_steps:
        raise ValueError(f"{where}: expected {num_steps} images, got {len(images)}.")
    if not images:
        return [], None
    if all(isinstance(item, (bytes, bytearray)) for item in images):
        return [bytes(item) for item in images], _jpeg_shape(images[0])
    arrays = [np.asarray(item) for item in images]
    if any(a.dtype != np.uint8 or a.ndim != 3 or a.shape[-1] != 3 for a in arrays):
        raise ValueError(f"{where}: images must be JPEG bytes or uint8 (H, W, 3) arrays.")
    return [encode_jpeg(a, quality) for a in arrays], arrays[0].shape


def write_rlds_dataset(
    episodes: Iterable[Mapping[str, Any]],
    out_dir: str | os.PathLike,
    name: str,
    split: str,
    *,
    version: str = "1.0.0",
    camera_names: Sequence[str] = BRIDGE_CAMERA_NAMES,
    episodes_per_shard: int = 1000,
    jpeg_quality: int = 95,
    description: str = "",
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
) -> pathlib.Path:
    """Writes `episodes` as split `split` of an RLDS TFDS ArrayRecord dataset in the BridgeData V2 schema.

    TensorFlow is not needed. The result is `out_dir/name/version/` with `dataset_info.json`,
    `features.json` and `{name}-{split}.array_record-XXXXX-of-YYYYY` shards (`group_size:1`); it opens with
    `tfds.builder_from_directory(...)`, `tfds.data_source(...)` and `RldsDataset` / `data.convert`.
    Call once per split; a second call for the same split replaces it, other splits are kept (they
    must have the same image shape).

    Each episode is a mapping (numpy arrays or lists; T >= 1 steps)::

        {
          "steps": {
            "observation": {
              "image_0": uint8 (T, H, W, 3) array, or a list of T uint8 (H, W, 3) arrays or JPEG bytes,
              "image_1" .. "image_3": optional, same form; absent cameras are written as zero images
                                      and `has_image_k` = False (as the BridgeData V2 builder does),
              "state": float32 (T, 7)   [x, y, z, roll, pitch, yaw, gripper],
            },
            "action": float32 (T, 7)    [dx, dy, dz, droll, dpitch, dyaw, gripper 1 open / 0 closed],
            "language_instruction": str (the same for every step) or a list of T str,
            "reward": optional float32 (T,); default 1 on the last step, 0 elsewhere,
          },
          "episode_metadata": {"file_path": str, "episode_id": int},   # optional; defaults: "", index
        }

    `is_first`, `is_last`, `is_terminal` (= last step), `reward` (unless given), `discount` (1) and
    `language_embedding` (zeros) are filled in. Images of one camera must share one (H, W, 3) shape,
    the same in all episodes. `state_dim` / `action_dim` other than 7 write another robot's vectors in the
    same schema. Returns the version directory.
    """
    from array_record.python import array_record_module

    tfds = _tfds()
    if episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard must be >= 1, got {episodes_per_shard}.")
    version_dir = pathlib.Path(out_dir) / name / version
    version_dir.mkdir(parents=True, exist_ok=True)
    camera_names = tuple(camera_names)

    info_path = version_dir / "dataset_info.json"
    existing_info = json.loads(info_path.read_text()) if info_path.exists() else None
    image_shape = None
    if existing_info is not None and (version_dir / "features.json").exists() and camera_names:
        existing_features = tfds.features.FeatureConnector.from_config(str(version_dir))
        image_shape = tuple(existing_features["steps"]["observation"][camera_names[0]].shape)

    temp_prefix = f".{name}-{split}.writing-{os.getpid()}"
    for stale in version_dir.glob(f".{name}-{split}.writing-*"):
        stale.unlink()
    features = None
    shard_lengths: list[int] = []
    temp_paths: list[pathlib.Path] = []
    writer = None
    num_written = 0
    zero_jpeg = None
    try:
        for episode_number, episode in enumerate(episodes):
            steps = episode["steps"]
            observation = steps["observation"]
            state = np.asarray(observation["state"], dtype=np.float32)
            action = np.asarray(steps["action"], dtype=np.float32)
            num_steps = int(state.shape[0]) if state.ndim == 2 else -1
            if num_steps < 1 or state.shape != (num_steps, state_dim):
                raise ValueError(f"episode {episode_number}: steps/observation/state must be float32 (T>=1, "
                                 f"{state_dim}), got {state.shape}.")
            if action.shape != (num_steps, action_dim):
                raise ValueError(f"episode {episode_number}: steps/action must be ({num_steps}, {action_dim}), "
                                 f"got {action.shape}.")
            language = steps.get("language_instruction", "")
            if isinstance(language, (str, bytes)):
                language = [language] * num_steps
            language = [_to_str(text) for text in language]
            if len(language) != num_steps:
                raise ValueError(f"episode {episode_number}: language_instruction has {len(language)} entries, "
                                 f"expected {num_steps}.")

            encoded_cameras: dict[str, list[bytes]] = {}
            for camera in camera_names:
                if camera in observation:
                    jpegs, shape = _episode_images(episode_number, camera, observation[camera], num_steps, jpeg_quality)
                    if image_shape is None:
                        image_shape = tuple(shape)
                    elif tuple(shape) != image_shape:
                        raise ValueError(f"episode {episode_number}, steps/observation/{camera}: image shape {shape} "
                                         f"differs from the dataset's {image_shape}.")
                    encoded_cameras[camera] = jpegs
            if camera_names and not encoded_cameras:
                raise ValueError(f"episode {episode_number}: none of the cameras {camera_names} is present in "
                                 "steps/observation.")
            if features is None:
                features = bridge_features(image_shape, camera_names, state_dim, action_dim)
            has_camera = {camera: camera in encoded_cameras for camera in camera_names}
            for camera in camera_names:
                if camera not in encoded_cameras:
                    if zero_jpeg is None:
                        zero_jpeg = encode_jpeg(np.zeros(image_shape, np.uint8), jpeg_quality)
                    encoded_cameras[camera] = [zero_jpeg] * num_steps

            reward = steps.get("reward")
            if reward is None:
                reward = (np.arange(num_steps) == num_steps - 1).astype(np.float32)
            reward = np.asarray(reward, np.float32)
            if reward.shape != (num_steps,):
                raise ValueError(f"episode {episode_number}: steps/reward must be ({num_steps},), got {reward.shape}.")
            metadata = dict(episode.get("episode_metadata", {}))
            example = {
                "steps": {
                    "observation": {"state": state, **encoded_cameras},
                    "action": action,
                    "discount": np.ones(num_steps, np.float32),
                    "reward": reward,
                    "is_first": np.arange(num_steps) == 0,
                    "is_last": np.arange(num_steps) == num_steps - 1,
                    "is_terminal": np.arange(num_steps) == num_steps - 1,
                    "language_instruction": language,
                    "language_embedding": np.zeros((num_steps, LANGUAGE_EMBEDDING_DIM), np.float32),
                },
                "episode_metadata": {
                    "file_path": str(metadata.get("file_path", "")),
                    "episode_id": int(metadata.get("episode_id", episode_number)),
                    **{f"has_{camera}": has_camera[camera] for camera in camera_names},
                    "has_language": any(language),
                },
            }
            serialized = features.serialize_example(features.encode_example(example))
            if writer is None or shard_lengths[-1] >= episodes_per_shard:
                if writer is not None:
                    writer.close()
                temp_paths.append(version_dir / f"{temp_prefix}-{len(temp_paths):05d}")
                writer = array_record_module.ArrayRecordWriter(str(temp_paths[-1]), "group_size:1")
                shard_lengths.append(0)
            writer.write(serialized)
            shard_lengths[-1] += 1
            num_written += 1
    except BaseException:
        if writer is not None:
            writer.close()
        for path in temp_paths:
            path.unlink(missing_ok=True)
        raise
    if writer is not None:
        writer.close()
    if num_written == 0:
        raise ValueError(f"write_rlds_dataset({name!r}, split={split!r}): no episodes given.")

    # Replace this split's old shards, then publish the new ones under their final names.
    for old in version_dir.glob(f"{name}-{split}.array_record-*"):
        old.unlink()
    num_shards = len(temp_paths)
    num_bytes = 0
    for index, temp in enumerate(temp_paths):
        final = version_dir / f"{name}-{split}.array_record-{index:05d}-of-{num_shards:05d}"
        num_bytes += temp.stat().st_size
        os.replace(temp, final)
    features.save_config(str(version_dir))

    splits = [s for s in (existing_info or {}).get("splits", []) if s["name"] != split]
    splits.append({"name": split, "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                   "numBytes": str(num_bytes), "shardLengths": [str(n) for n in shard_lengths]})
    info = {
        "name": name,
        "version": version,
        "fileFormat": "array_record",
        "moduleName": "anchorvla_jax.data.rlds",
        "description": description or "RLDS episodes in the BridgeData V2 (bridge_dataset 1.0.0) schema, "
                                      "written by anchorvla_jax.data.rlds.write_rlds_dataset.",
        "releaseNotes": {version: "Written by anchorvla_jax."},
        "splits": sorted(splits, key=lambda s: s["name"]),
    }
    temp_info = version_dir / f".dataset_info.json.{os.getpid()}"
    temp_info.write_text(json.dumps(info, indent=2))
    os.replace(temp_info, info_path)  # the info file is the last thing written: readers see all shards
    return version_dir
