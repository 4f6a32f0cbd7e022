"""grain input pipeline over frame stores: frame index -> (anchor, current image, instruction, state,
action chunk, mask) -> fixed-shape numpy batches.

Typical use (train.py)::

    config = PipelineConfig(datasets=(DatasetSpec("/data/bridge_store"),), global_batch_size=256)
    iterator = make_iterator(config)          # this process's rows of each global batch
    batch = next(iterator)                    # dict of numpy arrays, see `batch_spec(config)`
    state = iterator.get_state()              # JSON-able dict; save it beside the model checkpoint
    ...
    iterator = make_iterator(config); iterator.set_state(state)   # continues with the next batch

Order of operations: per dataset, the sample frames are globally shuffled (a new permutation per epoch,
seeded) and repeated; datasets are mixed by weight (deterministic interleave); each element of the mixed
stream is loaded and augmented with an RNG seeded by (seed, element index); the stream is cut into global
batches of `global_batch_size` consecutive elements, and each process takes its rows of every global
batch (`batch_rows`: the rows its devices hold), so the processes' shards are disjoint, together they
are the single-process stream, and a global batch is the same whatever the number of processes; batches
are formed before `to_iter_dataset` (threads or worker processes prefetch whole batches; a finite stream's
last, partial global batch is dropped, so every process serves the same number). Every step is a
pure function of the index, so the iterator state is just a position (the number of global batches
served, the same on every process) and a restored run sees exactly the batches an uninterrupted run would.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from anchorvla_jax import anchor_formats
from anchorvla_jax.data import stats as stats_lib
from anchorvla_jax.data import transforms
from anchorvla_jax.data.store import FrameStore, FrameStoreError, store_identity

PAD_MODES = ("zeros", "repeat_last")


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """One frame store (made by data.convert) in the mixture."""

    store_dir: str
    split: str = "train"
    weight: float = 1.0
    name: str = ""  # defaults to the store's dataset name


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Every option of the input pipeline. `from_dict`/`to_dict` round-trip through ml_collections dicts."""

    datasets: tuple[DatasetSpec, ...] = ()
    global_batch_size: int = 32  # per-process batch = len(batch_rows), global / process_count by default
    seed: int = 42
    shuffle: bool = True
    num_epochs: int | None = None  # None: repeat forever
    # The stored cameras a sample shows, in the model's camera order; the first `anchor_cameras` of them
    # (0: all) also give the anchor frames.
    cameras: tuple[str, ...] = ("image_0",)
    anchor_cameras: int = 0
    # int: square images; (height, width); None keeps the stored size (tests compare raw pixels)
    image_size: transforms.ImageSize | None = 224
    # "box" (area averaging) is antialiased and the fastest PIL filter for 256 -> 224; evaluation must use
    # the same (transforms.preprocess_image_array).
    resize_filter: str = "box"
    # "pil" (installed with the project) or "opencv" (needs opencv-python-headless; ~2x faster decode +
    # resize + jitter). The two give slightly different pixels, so it is part of the data options.
    image_backend: str = "pil"
    anchor_mode: str = anchor_formats.FIRST_FRAME  # a name of anchor_formats.PAST_FRAME_OFFSETS
    action_horizon: int = 5
    # Chunk rows past the episode end: "zeros" (the reference: zero rows, trained) or "repeat_last"
    # (Octo: the last valid action repeated). `action_chunk_mask` marks them either way.
    pad_mode: str = "zeros"
    action_normalization: str = stats_lib.BOUNDS_Q99
    action_normalization_mask: tuple[bool, ...] = (True,) * 7  # all 7 dims, gripper too (REFERENCE 1.15 #7)
    state_normalization: str = stats_lib.BOUNDS_Q99
    augment: bool = True
    augmentation: transforms.ImageAugmentConfig = transforms.ImageAugmentConfig()
    # Parallelism: `num_threads` threads prefetch batches; `worker_count` > 0 adds that many worker
    # processes (grain mp_prefetch: needs an `if __name__ == "__main__"` guard in the main script).
    num_threads: int = 2
    prefetch_batches: int = 4
    worker_count: int = 0
    worker_buffer_size: int = 2
    # None: jax.process_index() / jax.process_count(). Set both to simulate hosts.
    process_index: int | None = None
    process_count: int | None = None
    # The rows of every global batch that this process loads, ascending: the rows its devices hold
    # (training.sharding.process_batch_rows). None: the process_index-th of process_count equal blocks.
    batch_rows: tuple[int, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["datasets"] = [dataclasses.asdict(d) for d in self.datasets]
        return values

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "PipelineConfig":
        values = dict(values)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"PipelineConfig: unknown field(s) {sorted(unknown)}; known: {sorted(known)}.")
        if "datasets" in values:
            values["datasets"] = tuple(d if isinstance(d, DatasetSpec) else DatasetSpec(**dict(d))
                                       for d in values["datasets"])
        if "augmentation" in values and not isinstance(values["augmentation"], transforms.ImageAugmentConfig):
            augmentation = dict(values["augmentation"])
            for key in ("contrast", "saturation", "random_crop_scale", "random_crop_ratio", "flip_negated_dims"):
                if augmentation.get(key) is not None:
                    augmentation[key] = tuple(augmentation[key])
            values["augmentation"] = transforms.ImageAugmentConfig(**augmentation)
        for key in ("cameras", "image_size"):
            if isinstance(values.get(key), list):
                values[key] = tuple(values[key])
        if values.get("batch_rows") is not None:
            values["batch_rows"] = tuple(int(r) for r in values["batch_rows"])
        if "action_normalization_mask" in values:
            values["action_normalization_mask"] = tuple(bool(v) for v in values["action_normalization_mask"])
        return cls(**values)

    def validate(self) -> None:
        if not self.datasets:
            raise ValueError("PipelineConfig.datasets is empty: name at least one frame store.")
        anchor_formats.check(self.anchor_mode, "PipelineConfig.anchor_mode")
        if self.pad_mode not in PAD_MODES:
            raise ValueError(f"pad_mode {self.pad_mode!r}: choose one of {PAD_MODES}.")
        for mode in (self.action_normalization, self.state_normalization):
            if mode not in stats_lib.NORMALIZATION_MODES:
                raise ValueError(f"normalisation {mode!r}: choose one of {stats_lib.NORMALIZATION_MODES}.")
        if self.image_backend not in transforms.IMAGE_BACKENDS:
            raise ValueError(f"image_backend {self.image_backend!r}: choose one of {transforms.IMAGE_BACKENDS}.")
        if not self.cameras:
            raise ValueError("PipelineConfig.cameras is empty: name the stored camera(s) a sample shows.")
        if not 0 <= self.anchor_cameras <= len(self.cameras):
            raise ValueError(f"anchor_cameras {self.anchor_cameras} must be in [0, {len(self.cameras)}] "
                             "(0: every camera).")
        if self.action_horizon < 1:
            raise ValueError(f"action_horizon must be >= 1, got {self.action_horizon}.")
        if any(d.weight <= 0 for d in self.datasets):
            raise ValueError("every DatasetSpec.weight must be > 0.")


def _process_layout(config: PipelineConfig) -> tuple[int, int]:
    if config.process_index is not None or config.process_count is not None:
        if config.process_index is None or config.process_count is None:
            raise ValueError("set both process_index and process_count, or neither.")
        index, count = int(config.process_index), int(config.process_count)
    else:
        import jax

        index, count = jax.process_index(), jax.process_count()
    if not 0 <= index < count:
        raise ValueError(f"process_index {index} is not in [0, {count}).")
    return index, count


def batch_rows(config: PipelineConfig) -> tuple[int, ...]:
    """The rows of each global batch that this process loads (ascending)."""
    size = config.global_batch_size
    if config.batch_rows is not None:
        rows = tuple(int(r) for r in config.batch_rows)
        if not rows or list(rows) != sorted(set(rows)) or rows[0] < 0 or rows[-1] >= size:
            raise ValueError(f"batch_rows {rows} must be distinct ascending rows of the global batch "
                             f"[0, {size}) (global_batch_size {size}).")
        return rows
    index, count = _process_layout(config)
    if size % count:
        raise ValueError(f"global_batch_size {size} is not divisible by the {count} processes.")
    local = size // count
    return tuple(range(index * local, (index + 1) * local))


def local_batch_size(config: PipelineConfig) -> int:
    return len(batch_rows(config))


class _GlobalBatchRow:
    """Picklable: local element index -> its index in the single-process stream (row of a global batch)."""

    def __init__(self, global_batch_size: int, rows: Sequence[int]):
        self.global_batch_size = global_batch_size
        self.rows = tuple(rows)

    def __call__(self, local_index) -> int:
        batch, position = divmod(int(local_index), len(self.rows))
        return batch * self.global_batch_size + self.rows[position]


class SampleLoader:
    """(dataset_id, frame_index), rng -> one training sample. Picklable (stores reopen in workers)."""

    def __init__(self, config: PipelineConfig, stores: Sequence[FrameStore]):
        self.config = config
        self.stores = list(stores)
        self.past_offsets = anchor_formats.past_frame_offsets(config.anchor_mode)
        self.action_mask_dims = np.asarray(config.action_normalization_mask, dtype=bool)
        self.augmentation = config.augmentation if config.augment else None
        self.anchor_camera_names = config.cameras[: config.anchor_cameras or len(config.cameras)]
        for store in self.stores:
            missing = [camera for camera in config.cameras if camera not in store.cameras]
            if missing:
                raise ValueError(f"{store.store_dir}: camera(s) {missing} are not stored (it holds "
                                 f"{list(store.cameras)}); convert with --cameras {','.join(config.cameras)}.")
            for key in ("action", "state"):
                if store.stats.get(key) is None:
                    raise ValueError(f"{store.store_dir}: no {key} statistics (its train split has no sample "
                                     "frames); it cannot be normalised.")
        self.action_stats = [stats_lib.as_array_stats(store.stats["action"]) for store in self.stores]
        self.state_stats = [stats_lib.as_array_stats(store.stats["state"]) for store in self.stores]

    def anchor_frames(self, store: FrameStore, frame_index: int) -> list[int]:
        ep_start = int(store.arrays["ep_start"][frame_index])
        if self.past_offsets is None:
            return [ep_start]
        return [max(frame_index - offset, ep_start) for offset in self.past_offsets]

    def action_chunk(self, dataset_id: int, frame_index: int, flip: bool) -> tuple[np.ndarray, np.ndarray]:
        store = self.stores[dataset_id]
        arrays = store.arrays
        horizon = self.config.action_horizon
        t = int(arrays["t"][frame_index])
        ep_len = int(arrays["ep_len"][frame_index])
        available = min(horizon, ep_len - t)
        rows = np.asarray(arrays["action"][frame_index:frame_index + available], dtype=np.float32)
        valid = np.zeros(horizon, dtype=bool)
        valid[:available] = np.asarray(arrays["action_valid"][frame_index:frame_index + available])
        # a chunk stops at the first invalid step (the episode's last step has no relabelled action)
        valid = np.cumprod(valid).astype(bool)
        if flip:
            rows = transforms.mirror(rows, self.config.augmentation.flip_negated_dims)
        normalized = stats_lib.normalize(rows, self.action_stats[dataset_id], self.config.action_normalization,
                                         self.action_mask_dims)
        chunk = np.zeros((horizon, normalized.shape[-1]), dtype=np.float32)
        num_valid = int(valid.sum())
        chunk[:num_valid] = normalized[:num_valid]
        if self.config.pad_mode == "repeat_last" and num_valid:
            chunk[num_valid:] = normalized[num_valid - 1]
        return chunk, valid

    def __call__(self, element: tuple[int, int], rng: np.random.Generator) -> dict[str, Any]:
        dataset_id, frame_index = int(element[0]), int(element[1])
        store = self.stores[dataset_id]
        arrays = store.arrays
        config = self.config
        augmentation = self.augmentation
        flips = augmentation is not None and augmentation.hflip_probability > 0
        per_image = flips and augmentation.flip_each_image
        # A whole-sample flip mirrors state and actions with the images; per-image flips mirror nothing.
        flip = bool(flips and not per_image and rng.uniform() < augmentation.hflip_probability)

        def image_at(index: int, camera: str) -> tuple[np.ndarray, bool]:
            try:
                pixels = transforms.process_frame(store.frame_jpegs(index)[camera], config.image_size,
                                                  augmentation, rng, config.resize_filter, config.image_backend)
            except Exception as error:  # noqa: BLE001 - PIL and OpenCV raise several types for bad bytes
                verified = store.manifest.get("options", {}).get("verify_images", True)
                why = ("its frame file changed after the conversion, which decoded every JPEG" if verified else
                       "the store was converted with --no-verify-images")
                raise FrameStoreError(
                    f"{store.describe_frame(index)}, camera {camera}: the stored JPEG does not decode "
                    f"({type(error).__name__}: {error}); {why}. Convert it again with verification (the default), "
                    "which names such an episode or skips it (--skip-bad-episodes).") from error
            flipped = bool(rng.uniform() < augmentation.hflip_probability) if per_image else flip
            return (pixels[:, ::-1] if flipped else pixels), flipped

        anchor_indices = self.anchor_frames(store, frame_index)
        # Each image is augmented independently (AV draws jitter per image), even a repeated frame. Anchors
        # are ordered per anchor camera, each camera's frames oldest first (the model's view order).
        anchors = [image_at(index, camera)[0] for camera in self.anchor_camera_names for index in anchor_indices]
        views = [image_at(frame_index, camera) for camera in config.cameras]
        current_flipped = views[0][1]
        current = [pixels for pixels, _ in views]
        # One camera keeps the (H, W, 3) sample layout; several give (cameras, H, W, 3).
        current = current[0] if len(current) == 1 else np.stack(current)
        state = np.asarray(arrays["state"][frame_index], dtype=np.float32)
        if flip:
            state = transforms.mirror(state, augmentation.flip_negated_dims)
        chunk, chunk_mask = self.action_chunk(dataset_id, frame_index, flip)
        lang_id = int(arrays["lang_id"][frame_index])
        sample = {
            "current_image": np.ascontiguousarray(current),
            "state": stats_lib.normalize(state, self.state_stats[dataset_id], config.state_normalization),
            "action_chunk": chunk,
            "action_chunk_mask": chunk_mask,
            "instruction": np.asarray(store.instructions[lang_id], dtype=object),
            "instruction_id": np.int32(lang_id),
            "dataset_id": np.int32(dataset_id),
            "frame_index": np.int64(frame_index),
            "episode_index": np.int32(arrays["episode_index"][frame_index]),
            "frame_t": np.int32(arrays["t"][frame_index]),
            "anchor_frame_t": np.asarray([arrays["t"][i] for i in anchor_indices], dtype=np.int32),
            "flipped": np.bool_(current_flipped),
        }
        if self.past_offsets is None:
            sample["anchor_image"] = np.ascontiguousarray(anchors[0] if len(anchors) == 1 else np.stack(anchors))
        else:
            sample["past_images"] = np.ascontiguousarray(np.stack(anchors))
        return sample


def open_stores(config: PipelineConfig) -> list[FrameStore]:
    return [FrameStore(spec.store_dir, spec.split) for spec in config.datasets]


def dataset_statistics(config: PipelineConfig) -> dict[str, dict[str, Any]]:
    """Normalisation statistics per dataset name (store them in the checkpoint to un-normalise actions)."""
    out = {}
    for spec, store in zip(config.datasets, open_stores(config)):
        name = spec.name or store.manifest["dataset_name"]
        out[name] = {"action": store.stats["action"], "state": store.stats["state"],
                     "action_normalization": config.action_normalization,
                     "action_normalization_mask": list(config.action_normalization_mask),
                     "state_normalization": config.state_normalization}
    return out


class _Tag:
    """Picklable (dataset_id, frame_index) tagger."""

    def __init__(self, dataset_id: int):
        self.dataset_id = dataset_id

    def __call__(self, frame_index) -> tuple[int, int]:
        return (self.dataset_id, int(frame_index))


def make_sample_dataset(config: PipelineConfig, stores: Sequence[FrameStore] | None = None):
    """This process's `grain.MapDataset` of samples (before batching): its rows of every global batch of the
    shuffled, mixed stream (with one process, the whole stream)."""
    return _process_samples(config, stores)[0]


def _process_samples(config: PipelineConfig, stores: Sequence[FrameStore] | None = None):
    """(this process's samples, the length of the whole one-process stream)."""
    import grain

    config.validate()
    stores = open_stores(config) if stores is None else stores
    rows = batch_rows(config)
    per_dataset = []
    for dataset_id, store in enumerate(stores):
        frames = store.sample_frame_indices()
        if len(frames) == 0:
            raise ValueError(f"{store.store_dir} split {store.split!r} has no sample frames (all episodes are "
                             "too short, unlabelled or skipped).")
        ds = grain.MapDataset.source(frames).map(_Tag(dataset_id))
        if config.shuffle:
            ds = ds.shuffle(seed=(config.seed + 7919 * dataset_id) % 2**32)
        ds = ds.repeat(config.num_epochs)
        per_dataset.append(ds)
    if len(per_dataset) == 1:
        mixed = per_dataset[0]
    else:
        mixed = grain.MapDataset.mix(per_dataset, [spec.weight for spec in config.datasets])
    # Loaded (lazily) before the split, so an element's augmentation RNG is seeded by its index in the
    # one-process stream: every process layout gives the same samples.
    loaded = mixed.random_map(SampleLoader(config, stores), seed=config.seed)
    whole, remainder = divmod(len(loaded), config.global_batch_size)
    # A finite stream's last, partial global batch: this process's rows of it that exist.
    in_partial = sum(1 for row in rows if row < remainder)
    local_indices = grain.MapDataset.range(whole * len(rows) + in_partial)
    return loaded.slice(local_indices.map(_GlobalBatchRow(config.global_batch_size, rows))), len(loaded)


def make_dataset(config: PipelineConfig):
    """The batched `grain.IterDataset`; iterate it or use `make_iterator` for a checkpointable iterator."""
    import grain

    samples, stream_length = _process_samples(config)
    # Whole global batches only: every process serves the same number of batches (with one process this is
    # what drop_remainder does; with several, one process could otherwise fill a batch from the partial one).
    batches = samples.batch(local_batch_size(config), drop_remainder=True)[:stream_length // config.global_batch_size]
    iter_ds = batches.to_iter_dataset(grain.ReadOptions(num_threads=max(config.num_threads, 1),
                                                        prefetch_buffer_size=max(config.prefetch_batches, 1)))
    if config.worker_count > 0:
        iter_ds = iter_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=config.worker_count,
                                                                   per_worker_buffer_size=config.worker_buffer_size))
    return iter_ds


class BatchIterator:
    """Iterator of numpy batch dicts with a JSON-able state.

    `get_state()` after k batches, then `set_state(state)` on a fresh iterator of the same config,
    continues with batch k + 1 exactly. The state records the config's data-relevant fields and
    refuses to restore into a different pipeline.
    """

    def __init__(self, config: PipelineConfig):
        self.config = config
        self._iterator = iter(make_dataset(config))
        self._batches_served = 0
        self._store_identities = [store_identity(spec.store_dir) for spec in config.datasets]

    def __iter__(self):
        return self

    @property
    def grain_iterator(self):
        """The underlying grain DatasetIterator (e.g. for `grain.checkpoint.CheckpointSave` with Orbax)."""
        return self._iterator

    def __next__(self) -> dict[str, np.ndarray]:
        batch = next(self._iterator)
        self._batches_served += 1
        return batch

    def _fingerprint(self, by_path: bool = False) -> dict[str, Any]:
        values = self.config.to_dict()
        # These do not change the data; nor does the process layout: the state is a position in the global
        # stream, the same on every process, so a run can resume on another number of processes.
        for key in ("num_threads", "prefetch_batches", "worker_buffer_size", "process_index", "process_count",
                    "batch_rows"):
            values.pop(key)
        if not by_path:  # a store is what it holds, not where it lies: a moved run directory resumes
            for dataset, identity in zip(values["datasets"], self._store_identities):
                dataset["store_dir"] = identity
        return json.loads(json.dumps(values))

    def get_state(self) -> dict[str, Any]:
        state = {"grain": self._iterator.get_state(), "batches_served": self._batches_served,
                 "config": self._fingerprint()}
        return json.loads(json.dumps(state))  # proves it is JSON-able, and detaches it

    def set_state(self, state: Mapping[str, Any]) -> None:
        # by_path: the states that checkpoints written before store identities hold.
        if state.get("config") not in (self._fingerprint(), self._fingerprint(by_path=True)):
            raise ValueError("BatchIterator.set_state: the saved state comes from a pipeline with other data "
                             "options (datasets, seed, batch size, process layout, ...); restore with the same "
                             "PipelineConfig.")
        self._iterator.set_state(state["grain"])
        self._batches_served = int(state["batches_served"])


def make_iterator(config: PipelineConfig) -> BatchIterator:
    return BatchIterator(config)


def batch_spec(config: PipelineConfig, state_dim: int = 7) -> dict[str, tuple[tuple[int, ...], str]]:
    """Shape and dtype of every key of a batch (per process); the action dimension is the length of
    `action_normalization_mask`, the state's is the stores' (7 for BridgeData)."""
    b = local_batch_size(config)
    image = transforms.image_hw(config.image_size)
    h = config.action_horizon
    cameras = len(config.cameras)
    anchor_cameras = config.anchor_cameras or cameras
    spec = {
        "current_image": ((b, *image, 3) if cameras == 1 else (b, cameras, *image, 3), "uint8"),
        "state": ((b, state_dim), "float32"),
        "action_chunk": ((b, h, len(config.action_normalization_mask)), "float32"),
        "action_chunk_mask": ((b, h), "bool"),
        "instruction": ((b,), "object (str)"),
        "instruction_id": ((b,), "int32"),
        "dataset_id": ((b,), "int32"),
        "frame_index": ((b,), "int64"),
        "episode_index": ((b,), "int32"),
        "frame_t": ((b,), "int32"),
        "flipped": ((b,), "bool"),
    }
    offsets = anchor_formats.past_frame_offsets(config.anchor_mode)
    if offsets is None:
        spec["anchor_image"] = ((b, *image, 3) if anchor_cameras == 1 else (b, anchor_cameras, *image, 3), "uint8")
        spec["anchor_frame_t"] = ((b, 1), "int32")
    else:
        spec["past_images"] = ((b, anchor_cameras * len(offsets), *image, 3), "uint8")
        spec["anchor_frame_t"] = ((b, len(offsets)), "int32")
    return spec
