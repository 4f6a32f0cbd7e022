"""One-time conversion of an RLDS dataset (TFRecord or ArrayRecord) into a frame store (see store.py).

    python -m anchorvla_jax.data.convert --src .../bridge_dataset/1.0.0 --dst /data/bridge_store \
        [--cameras image_0] [--workers 8] [--skip-bad-episodes]

Each source shard is converted by one worker process into `<dst's partial dir>/parts/<split>-XXXXX/`,
finished by a DONE file. The store is assembled in the partial directory and renamed to `--dst` only
when complete, with `store.json` written before, so a half-written store is never opened as a finished one.

Resumable from any kill point: a re-run with the same options and source continues where the last one
stopped (finished shards are kept; a frame file already moved into place by the assembly is recognised by its
size; a store finished but not yet renamed is just renamed); with other options or a changed source it starts
clean. The source is identified by its content (shard names, sizes, episode counts, features.json), not by
its path, so a moved dataset or run directory is the same source, and a finished store whose source changed
(episodes added or removed) is refused with the difference named (`--overwrite` rebuilds it).

Every episode is validated (steps, shapes, finite values, every JPEG decodes to the declared shape).
A bad episode stops the conversion with an error that names file, episode, step and field; with
`--skip-bad-episodes` it is skipped with a warning and counted (with its reason) in store.json and
stats.json. A record that fails its checksum inside intact framing costs that one episode; a truncated shard
costs the episodes after the cut, each counted. Nothing is dropped silently.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import logging
import multiprocessing
import os
import pathlib
import shutil
import sys
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.data import rlds
from anchorvla_jax.data import stats as stats_lib
from anchorvla_jax.data.standardize import StandardizeConfig, standardize_episode
from anchorvla_jax.data.store import (LOWDIM_ARRAYS, STORE_FORMAT, STORE_FORMAT_VERSION, STORE_MANIFEST,
                                      pack_frame_record)

logger = logging.getLogger(__name__)
STATS_SPLIT = "train"


class BadEpisodeError(ValueError):
    """One episode cannot be converted; the message names file, episode, step and field."""


class BadEpisodeWarning(UserWarning):
    """An episode was skipped because of --skip-bad-episodes (it is counted in the store's statistics)."""


@dataclasses.dataclass(frozen=True)
class ConvertOptions:
    cameras: tuple[str, ...] = ("image_0",)
    splits: tuple[str, ...] | None = None  # None: every split in dataset_info.json
    skip_bad_episodes: bool = False
    verify_images: bool = True  # decode every JPEG once (catches corrupt bytes and wrong shapes)
    standardize: StandardizeConfig = StandardizeConfig()

    def fingerprint(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["cameras"] = list(self.cameras)
        values["splits"] = list(self.splits) if self.splits is not None else None
        values["store_version"] = STORE_FORMAT_VERSION
        return values


class StoreSourceChangedError(FileExistsError):
    """A finished store exists at --dst, made from a source whose content differs from today's."""

    def __init__(self, message: str, difference: str):
        super().__init__(message)
        self.difference = difference


SAMPLED_BYTES = 1 << 16  # of each end of a shard, in its content hash


def _sampled_hash(path: str) -> str:
    """sha256 of a file's first and last 64 KiB: an ArrayRecord file's end is its index of record offsets, a
    TFRecord file's start its first episode. Sizes alone miss rewrites (ArrayRecord pads to 128 KiB blocks)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as stream:
        digest.update(stream.read(SAMPLED_BYTES))
        stream.seek(max(os.path.getsize(path) - SAMPLED_BYTES, 0))
        digest.update(stream.read(SAMPLED_BYTES))
    return digest.hexdigest()[:16]


def source_fingerprint(dataset: rlds.RldsDataset, shards: dict[str, list[rlds.RldsShard]]) -> dict[str, Any]:
    """What identifies a source without reading all of it: its name, file format, features.json, and per shard
    its file name, size, promised episode count and a hash of its ends. No absolute path: a moved dataset (or
    run directory) is the same source; a shard rewritten with other episodes is not."""
    import hashlib

    features = hashlib.sha256((dataset.version_dir / "features.json").read_bytes()).hexdigest()[:16]
    return {"dataset_name": dataset.name, "file_format": dataset.file_format, "features_sha256": features,
            "shards": [[split, os.path.basename(s.path), os.path.getsize(s.path), s.num_episodes, _sampled_hash(s.path)]
                       for split, split_shards in shards.items() for s in split_shards]}


def _source_difference(old: dict[str, Any] | None, new: dict[str, Any]) -> str:
    if not old:
        return "the store records no source fingerprint (it was made by an older version)"
    if old.get("features_sha256") != new["features_sha256"] or old.get("dataset_name") != new["dataset_name"]:
        return "its features.json or dataset name changed"
    before = {(split, name): tuple(rest) for split, name, *rest in old.get("shards", [])}
    after = {(split, name): tuple(rest) for split, name, *rest in new["shards"]}

    def describe(entry):  # (size, episodes, hash of the ends)
        return "absent" if entry is None else f"{entry[1]} episodes, {entry[0]} bytes, ends {entry[2]}"

    changed = [key for key in sorted(set(before) | set(after)) if before.get(key) != after.get(key)]
    changes = [f"{split}/{name}: {describe(before.get((split, name)))} -> {describe(after.get((split, name)))}"
               for split, name in changed]
    episodes = (sum(entry[1] for entry in before.values()), sum(entry[1] for entry in after.values()))
    return f"{episodes[0]} -> {episodes[1]} episodes ({'; '.join(changes[:6])})"


# --------------------------------------------------------------------------------------------------
# Validation of one episode
# --------------------------------------------------------------------------------------------------


def _first_bad(values: np.ndarray) -> tuple[int, int, float] | None:
    bad = ~np.isfinite(values)
    if not bad.any():
        return None
    step, dim = np.argwhere(bad)[0]
    return int(step), int(dim), float(values[step, dim])


def validate_episode(episode: dict[str, Any], cameras: Sequence[str],
                     image_shapes: dict[str, tuple[int, int, int]], verify_images: bool,
                     state_dim: int = rlds.STATE_DIM, action_dim: int = rlds.ACTION_DIM) -> dict[str, int]:
    """Raises BadEpisodeError naming the problem; returns per-camera counts of all-zero (padding) frames."""
    where = f"{episode['source_file']}: episode {episode['index_in_file']}"
    steps = episode["steps"]
    state = steps["observation"]["state"]
    action = steps["action"]
    num_steps = len(action)
    if num_steps == 0:
        raise BadEpisodeError(f"{where}: empty episode (0 steps) in field steps. Drop it from the source or use "
                              "--skip-bad-episodes.")
    if state.shape != (num_steps, state_dim):
        raise BadEpisodeError(f"{where}: field steps/observation/state has shape {state.shape}, expected "
                              f"({num_steps}, {state_dim}).")
    if action.shape != (num_steps, action_dim):
        raise BadEpisodeError(f"{where}: field steps/action has shape {action.shape}, expected "
                              f"({num_steps}, {action_dim}).")
    for field, values in (("steps/observation/state", state), ("steps/action", action)):
        bad = _first_bad(values)
        if bad is not None:
            step, dim, value = bad
            raise BadEpisodeError(f"{where}, step {step}: field {field} dim {dim} is {value} (not finite). Fix the "
                                  "source episode or use --skip-bad-episodes.")
    if len(steps["language_instruction"]) != num_steps:
        raise BadEpisodeError(f"{where}: field steps/language_instruction has {len(steps['language_instruction'])} "
                              f"entries for {num_steps} steps.")
    blank = {}
    for camera in cameras:
        images = steps["observation"][camera]
        field = f"steps/observation/{camera}"
        if len(images) != num_steps:
            raise BadEpisodeError(f"{where}: field {field} has {len(images)} images for {num_steps} steps.")
        blank[camera] = 0
        if not verify_images:
            continue
        from PIL import Image

        for step, jpeg in enumerate(images):
            try:
                with Image.open(io.BytesIO(jpeg)) as image:
                    image.load()
                    pixels = np.asarray(image.convert("RGB") if image.mode != "RGB" else image)
            except Exception as error:  # noqa: BLE001 - PIL raises several types for bad bytes
                raise BadEpisodeError(f"{where}, step {step}: field {field} is not a decodable JPEG "
                                      f"({type(error).__name__}: {error}). Fix the source or use "
                                      "--skip-bad-episodes.") from error
            if pixels.shape != tuple(image_shapes[camera]):
                raise BadEpisodeError(f"{where}, step {step}: field {field} decodes to shape {pixels.shape} but "
                                      f"features.json declares {tuple(image_shapes[camera])}.")
            if not pixels.any():
                blank[camera] += 1
    return blank


# --------------------------------------------------------------------------------------------------
# One shard -> one part (runs in a worker process)
# --------------------------------------------------------------------------------------------------


def _convert_shard(task: dict[str, Any]) -> dict[str, Any]:
    from array_record.python import array_record_module

    options: ConvertOptions = task["options"]
    shard: rlds.RldsShard = task["shard"]
    part_dir = pathlib.Path(task["part_dir"])
    done_path = part_dir / "DONE"
    finished = _finished_part(part_dir, pathlib.Path(task["frames_destination"]))
    if finished is not None:
        return finished
    if part_dir.exists():
        shutil.rmtree(part_dir)
    part_dir.mkdir(parents=True)

    dataset = rlds.RldsDataset(task["src"])
    image_shapes = {camera: dataset.image_shape(camera) for camera in options.cameras}
    writer = None
    if options.cameras:
        writer = array_record_module.ArrayRecordWriter(str(part_dir / "frames.array_record"), "group_size:1")
    columns: dict[str, list[np.ndarray]] = {name: [] for name in LOWDIM_ARRAYS if name not in ("ep_start", "ep_len")}
    episodes: list[dict[str, Any]] = []
    instructions: dict[str, int] = {}
    skipped: list[dict[str, Any]] = []
    warnings_out: list[str] = []
    blank_frames = {camera: 0 for camera in options.cameras}
    num_frames = 0
    records_seen = 0
    truncated = False

    def skip(index: int | str, reason: str) -> None:
        if not options.skip_bad_episodes:
            raise BadEpisodeError(reason)
        skipped.append({"file": shard.path, "episode": index, "reason": reason})
        warnings_out.append(f"skipped: {reason}")

    def bad_record(index: int, error: rlds.RldsRecordError) -> None:
        # The framing is intact: this episode is lost, the ones after it are read.
        nonlocal records_seen
        records_seen += 1
        skip(index, str(error))

    try:
        records = dataset.iter_shard_records(shard, on_bad_record=bad_record)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except rlds.RldsFormatError as error:  # truncated / corrupt shard: the rest is unreadable
                missing = max(shard.num_episodes - records_seen, 1)
                if not options.skip_bad_episodes:
                    raise
                truncated = True
                for index in range(records_seen, records_seen + missing):
                    skipped.append({"file": shard.path, "episode": index, "reason": str(error)})
                warnings_out.append(f"skipped {missing} episode(s) from episode {records_seen} on: {error}")
                break
            index = records_seen
            records_seen += 1
            try:
                episode = dataset.parse_episode(record, shard.path, index, options.cameras)
                blank = validate_episode(episode, options.cameras, image_shapes, options.verify_images,
                                         dataset.state_dim, dataset.action_dim)
            except (rlds.RldsFormatError, BadEpisodeError) as error:
                skip(index, str(error))
                continue
            steps = episode["steps"]
            num_steps = len(steps["action"])
            standardized = standardize_episode(steps["observation"]["state"], steps["action"],
                                               steps["language_instruction"], options.standardize)
            for camera, count in blank.items():
                blank_frames[camera] += count
            if writer is not None:
                for step in range(num_steps):
                    writer.write(pack_frame_record([steps["observation"][c][step] for c in options.cameras]))
            episode_local = len(episodes)
            lang_ids = []
            for text in steps["language_instruction"]:
                lang_ids.append(instructions.setdefault(text, len(instructions)))
            columns["state"].append(steps["observation"]["state"])
            columns["action"].append(standardized["action"])
            columns["action_raw"].append(steps["action"])
            columns["action_valid"].append(standardized["action_valid"])
            columns["is_sample"].append(standardized["is_sample"])
            columns["episode_index"].append(np.full(num_steps, episode_local, np.int64))
            columns["t"].append(np.arange(num_steps, dtype=np.int32))
            columns["lang_id"].append(np.asarray(lang_ids, np.int64))
            metadata = episode["episode_metadata"]
            episodes.append({
                "source_file": shard.path, "index_in_file": index, "episode_id": metadata.get("episode_id"),
                "file_path": metadata.get("file_path", ""), "num_frames": num_steps,
                "labelled": bool(standardized["labelled"]), "num_sample_frames": int(standardized["is_sample"].sum()),
            })
            num_frames += num_steps
        if records_seen < shard.num_episodes and not truncated:
            skip(f"{records_seen}..{shard.num_episodes - 1}",
                 f"{shard.path}: holds {records_seen} episodes but dataset_info.json promises {shard.num_episodes} "
                 f"(split {shard.split!r}); the shard is truncated or the metadata is stale.")
            if options.skip_bad_episodes:  # one entry per missing episode, for the counts
                skipped[-1:] = [{"file": shard.path, "episode": i, "reason": skipped[-1]["reason"]}
                                for i in range(records_seen, shard.num_episodes)]
        elif records_seen > shard.num_episodes:
            raise rlds.RldsFormatError(
                f"{shard.path}: holds {records_seen} episodes but dataset_info.json promises {shard.num_episodes}; "
                "the metadata is stale. Regenerate dataset_info.json.")
    finally:
        if writer is not None:
            writer.close()

    if writer is not None and num_frames == 0:
        (part_dir / "frames.array_record").unlink()
    arrays = {}
    for name, parts in columns.items():
        if parts:
            arrays[name] = np.concatenate(parts)
    np.savez(part_dir / "lowdim.npz", **arrays)
    table = [text for text, _ in sorted(instructions.items(), key=lambda kv: kv[1])]
    (part_dir / "episodes.json").write_text(json.dumps({"episodes": episodes, "instructions": table}))
    has_frames_file = writer is not None and num_frames > 0
    summary = {"split": shard.split, "shard_index": shard.shard_index, "num_frames": num_frames,
               "num_episodes": len(episodes), "skipped": skipped, "warnings": warnings_out,
               "blank_image_frames": blank_frames, "has_frames_file": has_frames_file,
               "frames_bytes": (part_dir / "frames.array_record").stat().st_size if has_frames_file else 0}
    temp = part_dir / "DONE.tmp"
    temp.write_text(json.dumps(summary))
    os.replace(temp, done_path)  # the part counts as finished only from here on
    return summary


def _finished_part(part_dir: pathlib.Path, frames_destination: pathlib.Path) -> dict[str, Any] | None:
    """The DONE summary of a part that is complete, or None (to convert the shard again). Complete: its arrays and
    episode table are there, and its frame file is either in the part or already moved to its place in the
    split by an assembly that was stopped (recognised by the size recorded in DONE)."""
    done_path = part_dir / "DONE"
    if not done_path.exists():
        return None
    summary = json.loads(done_path.read_text())
    if summary["num_frames"] and not all((part_dir / name).exists() for name in ("lowdim.npz", "episodes.json")):
        return None
    if summary["has_frames_file"] and not (part_dir / "frames.array_record").exists():
        moved = frames_destination.exists() and frames_destination.stat().st_size == summary.get("frames_bytes")
        if not moved:
            return None
    return summary


# --------------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------------


def frames_file_name(shard: rlds.RldsShard) -> str:
    return f"frames-{shard.shard_index:05d}.array_record"


def _assemble_split(split: str, shards: list[rlds.RldsShard], parts_dir: pathlib.Path,
                    split_dir: pathlib.Path, summaries: dict[tuple[str, int], dict[str, Any]]) -> dict[str, Any]:
    split_dir.mkdir(parents=True, exist_ok=True)
    columns: dict[str, list[np.ndarray]] = {name: [] for name in LOWDIM_ARRAYS}
    episodes: list[dict[str, Any]] = []
    instructions: dict[str, int] = {}
    frame_files = []
    skipped = []
    blank = {}
    frame_offset = 0
    for shard in shards:
        part_dir = parts_dir / f"{split}-{shard.shard_index:05d}"
        summary = summaries[(split, shard.shard_index)]
        skipped.extend(summary["skipped"])
        for camera, count in summary["blank_image_frames"].items():
            blank[camera] = blank.get(camera, 0) + count
        if summary["num_frames"] == 0:
            continue
        with np.load(part_dir / "lowdim.npz") as lowdim:
            part = {name: lowdim[name] for name in lowdim.files}
        meta = json.loads((part_dir / "episodes.json").read_text())
        local_to_global = np.asarray([instructions.setdefault(text, len(instructions))
                                      for text in meta["instructions"]], np.int64)
        episode_offset = len(episodes)
        for name in ("state", "action", "action_raw", "action_valid", "is_sample", "t"):
            columns[name].append(part[name])
        columns["episode_index"].append(part["episode_index"] + episode_offset)
        columns["lang_id"].append(local_to_global[part["lang_id"]])
        for episode in meta["episodes"]:
            episode = dict(episode, first_frame=frame_offset)
            columns["ep_start"].append(np.full(episode["num_frames"], frame_offset, np.int64))
            columns["ep_len"].append(np.full(episode["num_frames"], episode["num_frames"], np.int32))
            frame_offset += episode["num_frames"]
            episodes.append(episode)
        if summary["has_frames_file"]:
            name = frames_file_name(shard)
            # Idempotent: a re-run after a kill here finds the file already moved (`_finished_part` checked it).
            if (part_dir / "frames.array_record").exists():
                os.replace(part_dir / "frames.array_record", split_dir / name)
            frame_files.append({"path": name, "num_records": summary["num_frames"]})
    dtypes = {"state": np.float32, "action": np.float32, "action_raw": np.float32, "action_valid": bool,
              "is_sample": bool, "episode_index": np.int32, "t": np.int32, "ep_start": np.int64,
              "ep_len": np.int32, "lang_id": np.int32}
    shapes = {"state": (0, rlds.STATE_DIM), "action": (0, rlds.ACTION_DIM), "action_raw": (0, rlds.ACTION_DIM)}
    for name in LOWDIM_ARRAYS:
        values = (np.concatenate(columns[name]) if columns[name] else np.zeros(shapes.get(name, (0,))))
        np.save(split_dir / f"{name}.npy", values.astype(dtypes[name]))
    table = [text for text, _ in sorted(instructions.items(), key=lambda kv: kv[1])]
    (split_dir / "instructions.json").write_text(json.dumps(table))
    (split_dir / "episodes.json").write_text(json.dumps(episodes))
    is_sample = np.concatenate(columns["is_sample"]) if columns["is_sample"] else np.zeros(0, bool)
    return {
        "num_episodes": len(episodes),
        "num_frames": frame_offset,
        "num_sample_frames": int(is_sample.sum()),
        "num_unlabeled_episodes": sum(1 for e in episodes if not e["labelled"]),
        "num_episodes_without_samples": sum(1 for e in episodes if e["num_sample_frames"] == 0),
        "num_skipped_episodes": len(skipped),
        "skipped_episodes": skipped,
        "blank_image_frames": blank,
        "frame_files": frame_files,
        "num_instructions": len(table),
    }


def compute_store_stats(split_dir: pathlib.Path, split_info: dict[str, Any]) -> dict[str, Any]:
    """Statistics of what is trained on: states of sample frames; action targets of sampled episodes."""
    is_sample = np.load(split_dir / "is_sample.npy")
    action_valid = np.load(split_dir / "action_valid.npy")
    episode_index = np.load(split_dir / "episode_index.npy")
    sampled_episode = np.zeros(split_info["num_episodes"], bool)
    sampled_episode[episode_index[is_sample]] = True
    action_rows = action_valid & sampled_episode[episode_index] if len(episode_index) else action_valid
    counts = {key: split_info[key] for key in ("num_episodes", "num_frames", "num_sample_frames",
                                               "num_skipped_episodes", "num_unlabeled_episodes")}
    out: dict[str, Any] = {"split": split_dir.name, **counts}
    if is_sample.any():
        out["state"] = stats_lib.compute_array_stats(np.load(split_dir / "state.npy")[is_sample])
        out["action"] = stats_lib.compute_array_stats(np.load(split_dir / "action.npy")[action_rows])
    else:
        out["state"] = out["action"] = None
    return out


def convert_dataset(src: str | os.PathLike, dst: str | os.PathLike, options: ConvertOptions = ConvertOptions(),
                    workers: int = 1, progress: bool = True, overwrite: bool = False) -> dict[str, Any]:
    """Converts the RLDS version directory `src` into a frame store at `dst`; returns store.json's content.

    A finished store at `dst` made with these options from this source (by content) is returned as it is; one
    made with other options, or from a source that has changed since, is an error naming the difference
    (StoreSourceChangedError for the latter) unless `overwrite`."""
    src = str(src)
    dst = pathlib.Path(dst)
    if dst.exists() and not dst.is_dir():
        raise FileExistsError(f"--dst {dst} is a file, not a directory: choose a directory path for the frame store.")
    dataset = rlds.RldsDataset(src)
    splits = list(options.splits) if options.splits is not None else dataset.split_names
    for camera in options.cameras:
        if camera not in dataset.camera_names:
            raise ValueError(f"--cameras: {camera!r} is not a camera of {src} (it has {list(dataset.camera_names)}).")
    shards = {split: dataset.shards(split) for split in splits}
    fingerprint = {"options": options.fingerprint(), "source": source_fingerprint(dataset, shards)}

    old = dst.parent / f".{dst.name}.old"  # the store being replaced, during the final swap
    if (dst / STORE_MANIFEST).exists() and not overwrite:
        manifest = json.loads((dst / STORE_MANIFEST).read_text())
        # Stores of older versions hold the source's absolute path among the options (and no source fingerprint).
        stored_options = {key: value for key, value in manifest.get("options", {}).items() if key != "src"}
        if stored_options != fingerprint["options"]:
            raise FileExistsError(f"{dst} already holds a frame store made with other options; pass --overwrite "
                                  "(overwrite=True) to replace it or choose another --dst.")
        if manifest.get("source_fingerprint") != fingerprint["source"] or not manifest.get("complete"):
            difference = _source_difference(manifest.get("source_fingerprint"), fingerprint["source"])
            raise StoreSourceChangedError(
                f"{dst} is a frame store of an earlier state of {src}: {difference}. Pass --overwrite "
                "(overwrite=True) to rebuild it from the source as it is now, or choose another --dst.", difference)
        if old.exists():  # a kill after the last conversion's swap, before it removed the replaced store
            shutil.rmtree(old)
        (dst / "convert_config.json").unlink(missing_ok=True)  # and before it removed this
        logger.info("%s is already a finished store of this source with these options; nothing to do.", dst)
        return manifest
    if dst.exists() and not (dst / STORE_MANIFEST).exists() and any(dst.iterdir()):
        raise FileExistsError(f"{dst} exists, is not empty and is not a frame store; choose another --dst.")

    partial = dst.parent / f".{dst.name}.partial"
    config_path = partial / "convert_config.json"
    if partial.exists():
        previous = json.loads(config_path.read_text()) if config_path.exists() else None
        if previous != fingerprint:
            logger.warning("%s holds a conversion with other options or sources; starting clean.", partial)
            shutil.rmtree(partial)
        elif (partial / STORE_MANIFEST).exists():  # killed after the store was complete, before it was renamed
            return _publish(partial, dst, old)
    partial.mkdir(parents=True, exist_ok=True)
    temp_config = partial / "convert_config.json.tmp"
    temp_config.write_text(json.dumps(fingerprint, indent=2))
    os.replace(temp_config, config_path)
    parts_dir = partial / "parts"
    parts_dir.mkdir(exist_ok=True)

    tasks = [{"src": src, "shard": shard, "options": options,
              "part_dir": str(parts_dir / f"{split}-{shard.shard_index:05d}"),
              "frames_destination": str(partial / split / frames_file_name(shard))}
             for split in splits for shard in shards[split]]
    total_episodes = sum(s.num_episodes for ss in shards.values() for s in ss)
    from tqdm import tqdm

    bar = tqdm(total=total_episodes, unit="episode", desc=f"convert {dataset.name}", disable=not progress)
    summaries = {}
    try:
        if workers > 1 and len(tasks) > 1:
            with multiprocessing.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
                for summary in pool.imap_unordered(_convert_shard, tasks):
                    summaries[(summary["split"], summary["shard_index"])] = summary
                    _report(summary, bar)
        else:
            for task in tasks:
                summary = _convert_shard(task)
                summaries[(summary["split"], summary["shard_index"])] = summary
                _report(summary, bar)
    finally:
        bar.close()

    split_infos = {}
    for split in splits:
        split_infos[split] = _assemble_split(split, shards[split], parts_dir, partial / split, summaries)
    stats_split = STATS_SPLIT if STATS_SPLIT in split_infos else splits[0]
    store_stats = compute_store_stats(partial / stats_split, split_infos[stats_split])
    store_stats["splits"] = {split: {k: v for k, v in info.items() if k.startswith("num_")}
                             for split, info in split_infos.items()}
    stats_lib.save_stats(store_stats, partial / "stats.json")
    manifest = {
        "format": STORE_FORMAT, "version": STORE_FORMAT_VERSION, "complete": True,
        "source": os.path.abspath(src), "dataset_name": dataset.name, "source_file_format": dataset.file_format,
        "cameras": list(options.cameras),
        "image_shapes": {camera: list(dataset.image_shape(camera)) for camera in options.cameras},
        "standardize": options.standardize.to_dict(), "options": fingerprint["options"],
        "source_fingerprint": fingerprint["source"],
        "stats_file": "stats.json", "stats_split": stats_split, "splits": split_infos,
    }
    temp = partial / f"{STORE_MANIFEST}.tmp"
    temp.write_text(json.dumps(manifest, indent=2))
    os.replace(temp, partial / STORE_MANIFEST)
    return _publish(partial, dst, old)


def _publish(partial: pathlib.Path, dst: pathlib.Path, old: pathlib.Path) -> dict[str, Any]:
    """The finished store in `partial` becomes `dst`. Each step can be repeated after a kill: the parts go first
    (the store is complete without them), an existing `dst` is moved to `old` before the rename and removed
    after it; a re-run finds `partial` complete and comes back here."""
    if (partial / "parts").exists():
        shutil.rmtree(partial / "parts")
    if dst.exists():
        if old.exists():
            shutil.rmtree(old)
        os.replace(dst, old)
    # The fingerprint goes with the rename, so `partial` is recognised as this conversion until it is gone.
    os.replace(partial, dst)
    (dst / "convert_config.json").unlink(missing_ok=True)
    if old.exists():
        shutil.rmtree(old)
    return json.loads((dst / STORE_MANIFEST).read_text())


def _report(summary: dict[str, Any], bar) -> None:
    for message in summary["warnings"]:
        warnings.warn(message, BadEpisodeWarning, stacklevel=3)
    bar.update(summary["num_episodes"] + len(summary["skipped"]))


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0],
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--src", required=True, help="TFDS dataset version dir, e.g. .../bridge_dataset/1.0.0")
    parser.add_argument("--dst", required=True, help="output frame store directory")
    parser.add_argument("--cameras", default="image_0",
                        help="comma-separated cameras to store (default image_0; '' stores none)")
    parser.add_argument("--splits", default=None, help="comma-separated splits (default: all)")
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    parser.add_argument("--skip-bad-episodes", action="store_true",
                        help="skip (warn and count) bad episodes instead of stopping")
    parser.add_argument("--no-verify-images", action="store_true", help="do not decode every JPEG once")
    parser.add_argument("--keep-unlabeled", action="store_true",
                        help="sample episodes with no instruction (default: OpenVLA's skip_unlabeled)")
    parser.add_argument("--keep-first-step", action="store_true", help="sample step 0 (Octo) instead of dropping it")
    parser.add_argument("--no-relabel", action="store_true", help="keep recorded deltas instead of s[t+1]-s[t]")
    parser.add_argument("--joint-actions", action="store_true",
                        help="a joint-space robot (e.g. xLerobot, 12-d): keep the recorded actions of every step, "
                             "without BridgeData's relabelling, angle wrapping, gripper binarising or step drops")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    cameras = tuple(c for c in args.cameras.split(",") if c)
    standardize = StandardizeConfig(drop_unlabeled_episodes=not args.keep_unlabeled,
                                    drop_first_step=not args.keep_first_step,
                                    relabel_actions_from_state=not args.no_relabel)
    if args.joint_actions:
        standardize = StandardizeConfig.joint_space(drop_unlabeled_episodes=not args.keep_unlabeled)
    options = ConvertOptions(cameras=cameras, splits=tuple(args.splits.split(",")) if args.splits else None,
                             skip_bad_episodes=args.skip_bad_episodes, verify_images=not args.no_verify_images,
                             standardize=standardize)
    try:
        manifest = convert_dataset(args.src, args.dst, options, workers=args.workers,
                                   progress=not args.no_progress, overwrite=args.overwrite)
    except (rlds.RldsFormatError, BadEpisodeError, FileExistsError, ValueError) as error:  # named, not traced
        print(f"error: {error}", file=sys.stderr)
        return 1
    for split, info in manifest["splits"].items():
        print(f"{split}: {info['num_episodes']} episodes, {info['num_frames']} frames, "
              f"{info['num_sample_frames']} sample frames, {info['num_skipped_episodes']} skipped, "
              f"{info['num_unlabeled_episodes']} unlabeled")
    print(f"store: {args.dst}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
