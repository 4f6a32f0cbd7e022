"""Scripted-expert demonstrations as an RLDS dataset in the BridgeData V2 schema.

    python -m anchorvla_jax.sim.collect --tasks all --episodes 50 --out /tmp/sim_demos

writes `OUT/bridge_sim/1.0.0/` (TFDS ArrayRecord, readable with `tfds.builder_from_directory` /
`tfds.data_source` and the project's data pipeline) with, per step: `observation/image_0` (JPEG,
the third-person camera), `observation/state` [x, y, z, roll, pitch, yaw, gripper opening],
`action` [dx, dy, dz, droll, dpitch, dyaw, gripper 1 open / 0 closed], `language_instruction`.

The dataset is written here (TFDS FeaturesDict + array_record, JPEG bytes in, no TensorFlow), so `sim`
stays independent of `data`.
"""

from __future__ import annotations

import argparse
import io
import pathlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.sim import controller, env as env_lib, expert, tasks

DATASET_NAME = "bridge_sim"
LANGUAGE_EMBEDDING_DIM = 512
# Steps kept after the expert has let go and started its retreat (the demonstrations end there
# instead of idling until the time limit).
TAIL_STEPS_AFTER_RELEASE = 2


def bridge_action(env_action: np.ndarray) -> np.ndarray:
    """Env action (axis-angle rotation, gripper -1 closed / +1 open) -> Bridge action
    (delta rpy = rpy of the same rotation, gripper 1 open / 0 closed): the inverse of SimplerEnv's
    policy adapters (`euler2axangle`, `2 * (open > 0.5) - 1`)."""
    env_action = np.asarray(env_action, np.float32)
    rot = jax.vmap(controller.axis_angle_to_matrix)(jnp.asarray(env_action[:, 3:6]))
    rpy = np.asarray(jax.vmap(controller.matrix_to_rpy)(rot))
    gripper = (env_action[:, 6:7] > 0).astype(np.float32)
    return np.concatenate([env_action[:, :3], rpy, gripper], axis=1).astype(np.float32)


def collect_episodes(env, task_ids: np.ndarray, rng, noise_scale: float, keep_failures: bool) -> list[dict]:
    """Runs one batch of random-layout expert episodes; returns trimmed per-episode arrays."""
    k_roll, _ = jax.random.split(rng)
    episode_ids = -np.ones_like(task_ids)
    state, (records, actions, done_before) = expert.rollout(env, k_roll, episode_ids, task_ids, noise_scale,
                                                              record_fn=_record_with_phase)
    records, actions, done_before = jax.device_get((records, actions, done_before))
    final_success = np.asarray(jax.device_get(state.metrics["success"]))
    episodes = []
    for b, task in enumerate(task_ids):
        if not (final_success[b] or keep_failures):
            continue
        length = int((~done_before[:, b]).sum())
        retreat = np.where(records["phase"][:, b] == expert.RETREAT)[0]
        if final_success[b] and retreat.size:
            length = min(length, int(retreat[0]) + TAIL_STEPS_AFTER_RELEASE)
        episodes.append({
            "task": int(task),
            "image": records["image"][:length, b],
            "state": records["state"][:length, b].astype(np.float32),
            "action": bridge_action(actions[:length, b]),
            "success": bool(final_success[b]),
        })
    return episodes


def _record_with_phase(env, state, expert_state):
    return {"state": state.obs["state"], "image": state.obs["image"], "phase": expert_state.phase}


def _encode_jpeg(image: np.ndarray, quality: int = 95) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buffer, format="JPEG", quality=quality)
    return buffer.getvalue()


def _tfds():
    import tensorflow_datasets as tfds

    try:  # local files only: no metadata-server probes
        from tensorflow_datasets.core.utils import gcs_utils

        gcs_utils._is_gcs_disabled = True
    except Exception:  # noqa: BLE001 - an optimisation only
        pass
    return tfds


def bridge_features(image_size: int):
    tfds = _tfds()
    F = tfds.features
    image = lambda: F.Image(shape=(image_size, image_size, 3), dtype=np.uint8, encoding_format="jpeg")
    return F.FeaturesDict({
        "steps": F.Dataset({
            "observation": F.FeaturesDict({
                "image_0": image(), "image_1": image(), "image_2": image(), "image_3": image(),
                "state": F.Tensor(shape=(7,), dtype=np.float32),
            }),
            "action": F.Tensor(shape=(7,), dtype=np.float32),
            "discount": F.Scalar(dtype=np.float32),
            "reward": F.Scalar(dtype=np.float32),
            "is_first": F.Scalar(dtype=np.bool_),
            "is_last": F.Scalar(dtype=np.bool_),
            "is_terminal": F.Scalar(dtype=np.bool_),
            "language_instruction": F.Text(),
            "language_embedding": F.Tensor(shape=(LANGUAGE_EMBEDDING_DIM,), dtype=np.float32),
        }),
        "episode_metadata": F.FeaturesDict({
            "file_path": F.Text(),
            "episode_id": F.Scalar(dtype=np.int32),
            "has_image_0": F.Scalar(dtype=np.bool_),
            "has_image_1": F.Scalar(dtype=np.bool_),
            "has_image_2": F.Scalar(dtype=np.bool_),
            "has_image_3": F.Scalar(dtype=np.bool_),
            "has_language": F.Scalar(dtype=np.bool_),
        }),
    })


def _example(episode: dict, episode_id: int, zero_jpeg: bytes) -> dict:
    n = len(episode["state"])
    jpegs = [_encode_jpeg(frame) for frame in episode["image"]]
    last = np.arange(n) == n - 1
    return {
        "steps": {
            "observation": {"image_0": jpegs, "image_1": [zero_jpeg] * n, "image_2": [zero_jpeg] * n,
                            "image_3": [zero_jpeg] * n, "state": episode["state"]},
            "action": episode["action"],
            "discount": np.ones(n, np.float32),
            "reward": (last & episode["success"]).astype(np.float32),
            "is_first": np.arange(n) == 0,
            "is_last": last,
            "is_terminal": last,
            "language_instruction": [tasks.INSTRUCTIONS[episode["task"]]] * n,
            "language_embedding": np.zeros((n, LANGUAGE_EMBEDDING_DIM), np.float32),
        },
        "episode_metadata": {
            "file_path": f"sim/{tasks.TASK_NAMES[episode['task']]}/{episode_id}",
            "episode_id": episode_id,
            "has_image_0": True, "has_image_1": False, "has_image_2": False, "has_image_3": False,
            "has_language": True,
        },
    }


def write_dataset(episodes: Sequence[dict], out_dir, image_size: int, split: str = "train",
                  episodes_per_shard: int = 500) -> pathlib.Path:
    """Writes `episodes` (from `collect_episodes`) as a TFDS ArrayRecord dataset, TensorFlow-free.

    TFDS's `GeneratorBasedBuilder` would need `importlib_resources` (not installed here) to locate its
    code, so the few files a TFDS reader needs are written directly: the FeaturesDict serialises each
    episode, `array_record` stores one record per episode (`group_size:1`, as TFDS writes it), and
    `features.json` / `dataset_info.json` describe them.
    """
    import json

    from array_record.python import array_record_module

    features = bridge_features(image_size)
    zero_jpeg = _encode_jpeg(np.zeros((image_size, image_size, 3), np.uint8))
    version_dir = pathlib.Path(out_dir) / DATASET_NAME / "1.0.0"
    version_dir.mkdir(parents=True, exist_ok=True)
    for old in version_dir.glob(f"{DATASET_NAME}-{split}.array_record-*"):
        old.unlink()
    shard_sizes = [len(episodes[i:i + episodes_per_shard]) for i in range(0, len(episodes), episodes_per_shard)]
    if not shard_sizes:
        raise ValueError("write_dataset: no episodes to write")
    num_bytes = 0
    for shard, start in enumerate(range(0, len(episodes), episodes_per_shard)):
        path = version_dir / f"{DATASET_NAME}-{split}.array_record-{shard:05d}-of-{len(shard_sizes):05d}"
        writer = array_record_module.ArrayRecordWriter(str(path), "group_size:1")
        for i in range(start, start + shard_sizes[shard]):
            example = _example(episodes[i], i, zero_jpeg)
            writer.write(features.serialize_example(features.encode_example(example)))
        writer.close()
        num_bytes += path.stat().st_size
    features.save_config(str(version_dir))
    info = {
        "name": DATASET_NAME,
        "version": "1.0.0",
        "fileFormat": "array_record",
        "description": "Scripted-expert demonstrations of the SimplerEnv WidowX tasks (anchorvla_jax.sim.collect), "
                       "BridgeData V2 schema.",
        "splits": [{"name": split, "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
                    "numBytes": str(num_bytes), "shardLengths": [str(n) for n in shard_sizes]}],
    }
    (version_dir / "dataset_info.json").write_text(json.dumps(info, indent=2))
    return version_dir


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    parser.add_argument("--out", required=True)
    parser.add_argument("--image-size", type=int, default=256, help="BridgeData V2 images are 256 x 256")
    parser.add_argument("--noise", type=float, default=0.5, help="expert noise scale (0 = deterministic)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep-failures", action="store_true")
    parser.add_argument("--max-batches", type=int, default=1000, help="give up after this many batches")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    names = tasks.TASK_NAMES if args.tasks == "all" else tuple(t.strip() for t in args.tasks.split(","))
    task_list = [tasks.task_id(n) for n in names]
    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=True, image_width=args.image_size,
                                                    image_height=args.image_size))
    wanted = {t: args.episodes for t in task_list}
    episodes: list[dict] = []
    rng = jax.random.PRNGKey(args.seed)
    with tqdm(total=sum(wanted.values()), desc="demonstrations") as bar:
        for _ in range(args.max_batches):
            remaining = [t for t in task_list if wanted[t] > 0]
            if not remaining:
                break
            # Fill the batch round-robin with the tasks that still need episodes (fixed batch size:
            # one compile).
            task_ids = np.array([remaining[i % len(remaining)] for i in range(args.batch_size)])
            rng, key = jax.random.split(rng)
            for episode in collect_episodes(env, task_ids, key, args.noise, args.keep_failures):
                if wanted[episode["task"]] > 0:
                    wanted[episode["task"]] -= 1
                    episodes.append(episode)
                    bar.update(1)
        else:
            raise RuntimeError(f"collect: after {args.max_batches} batches still missing {wanted} episodes; "
                               "the expert fails too often with this noise (try a smaller --noise).")
    path = write_dataset(episodes, args.out, args.image_size)
    print(f"wrote {len(episodes)} episodes to {path}")


if __name__ == "__main__":
    main()
