"""Loader throughput: samples/s at 1, 2, 4 ... workers, as a table.

    python -m anchorvla_jax.data.bench --make-synthetic /tmp/synth_store      # 256x256 JPEG frames
    python -m anchorvla_jax.data.bench --store /tmp/synth_store [--workers 1,2,4] [--seconds 10]

A sample is what training consumes: anchor (episode's first frame) + current image decoded, resized
to 224x224 and colour-jittered, normalised state, 5-action chunk and mask. "threads" rows use grain read
threads in one process; "processes" rows add grain worker processes (mp_prefetch).
"""

from __future__ import annotations

import os
import pathlib
import platform
import sys
import tempfile
import time

import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.data import convert, pipeline, rlds_writer


def synthetic_frames(num_frames: int, rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Smooth scene-like uint8 frames whose q95 JPEGs are about the size of BridgeData V2 (~24 KB vs 23.5 KB).

    A low-resolution random layout upsampled (large smooth regions, like a table scene) plus sensor noise,
    drifting a little from frame to frame as a moving arm would.
    """
    from PIL import Image

    coarse = rng.uniform(0, 255, (size // 16, size // 16, 3)).astype(np.uint8)
    base = np.asarray(Image.fromarray(coarse).resize((size, size), Image.BICUBIC), dtype=np.float32)
    frames = np.empty((num_frames, size, size, 3), np.uint8)
    for index in range(num_frames):
        shift = index % size
        frame = np.roll(base, shift, axis=1) + rng.normal(0, 3, base.shape)
        frames[index] = np.clip(frame, 0, 255).astype(np.uint8)
    return frames


def make_synthetic_store(store_dir: str | os.PathLike, num_episodes: int = 64, episode_length: int = 30,
                         image_size: int = 256, workers: int = 1, seed: int = 0) -> pathlib.Path:
    """Writes a synthetic RLDS ArrayRecord dataset (BridgeData V2 schema) and converts it to a frame store."""

    rng = np.random.default_rng(seed)
    store_dir = pathlib.Path(store_dir)

    def episodes():
        for episode in range(num_episodes):
            state = np.cumsum(rng.normal(0, 0.01, (episode_length, 7)), axis=0).astype(np.float32)
            state[:, 6] = (np.arange(episode_length) < episode_length // 2).astype(np.float32)
            action = np.zeros((episode_length, 7), np.float32)
            action[1:, :6] = np.diff(state[:, :6], axis=0)
            action[:, 6] = state[:, 6]
            yield {"steps": {"observation": {"image_0": synthetic_frames(episode_length, rng, image_size),
                                             "state": state},
                             "action": action,
                             "language_instruction": f"synthetic task {episode % 7}"},
                   "episode_metadata": {"file_path": f"synthetic/{episode}", "episode_id": episode}}

    with tempfile.TemporaryDirectory(dir=store_dir.parent if store_dir.parent.exists() else None) as tmp:
        version_dir = rlds_writer.write_rlds_dataset(episodes(), tmp, "synthetic_bridge", "train",
                                              camera_names=("image_0",), episodes_per_shard=16)
        convert.convert_dataset(version_dir, store_dir, convert.ConvertOptions(cameras=("image_0",)),
                                workers=workers, progress=False, overwrite=True)
    return store_dir


def measure(store: str, mode: str, workers: int, seconds: float, batch_size: int, anchor_mode: str,
            image_backend: str = "pil") -> tuple[float, float]:
    """Returns (samples per wall second, samples per CPU second of this process and its workers)."""

    config = pipeline.PipelineConfig(
        datasets=(pipeline.DatasetSpec(store),), global_batch_size=batch_size, seed=0,
        anchor_mode=anchor_mode, image_backend=image_backend, process_index=0, process_count=1,
        num_threads=workers if mode == "threads" else 1,
        worker_count=workers if mode == "processes" else 0,
        prefetch_batches=max(2, 2 * workers))
    iterator = iter(pipeline.make_dataset(config))
    for _ in range(2 + (workers if mode == "processes" else 0)):  # warm-up: workers start, caches fill
        next(iterator)
    count = 0
    cpu_start = _cpu_seconds()
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        batch = next(iterator)
        count += len(batch["frame_index"])
    elapsed = time.perf_counter() - start
    cpu = _cpu_seconds() - cpu_start
    del iterator
    return count / elapsed, count / max(cpu, 1e-9)


def _cpu_seconds() -> float:
    """CPU time of this process and its live children (grain workers): a per-core figure that holds when
    other jobs share the machine."""
    try:
        import psutil
    except ImportError:
        return time.process_time()
    process = psutil.Process()
    total = sum(process.cpu_times()[:2])
    for child in process.children(recursive=True):
        try:
            total += sum(child.cpu_times()[:2])
        except psutil.Error:
            pass
    return total


def main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", help="frame store to read")
    parser.add_argument("--make-synthetic", metavar="DIR", help="write a synthetic 256x256 store to DIR and exit")
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--workers", default=None, help="comma-separated worker counts (default 1,2,4..ncpu*2)")
    parser.add_argument("--modes", default="threads,processes")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--anchor-mode", default="first_frame")
    parser.add_argument("--image-backend", default="pil", help="pil or opencv")
    args = parser.parse_args(argv)
    if args.make_synthetic:
        start = time.perf_counter()
        make_synthetic_store(args.make_synthetic, num_episodes=args.episodes)
        print(f"synthetic store: {args.make_synthetic} ({time.perf_counter() - start:.1f} s)")
        return 0
    if not args.store:
        parser.error("--store or --make-synthetic is required")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if args.workers:
        counts = [int(v) for v in args.workers.split(",")]
    else:
        counts, value = [], 1
        while value <= max(2 * cores, 4):
            counts.append(value)
            value *= 2
    print(f"# {platform.processor() or platform.machine()}, {cores} cores, python {platform.python_version()}, "
          f"store {args.store}, batch {args.batch_size}, anchor {args.anchor_mode}, {args.seconds:.0f} s per row")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"# image backend {args.image_backend}; load average at start {load:.2f}")
    print("| mode | workers | samples/s (wall) | wall samples/s per busy core | samples per CPU-second |")
    print("|---|---|---|---|---|")
    for mode in args.modes.split(","):
        for workers in counts:
            rate, per_cpu_second = measure(args.store, mode, workers, args.seconds, args.batch_size,
                                           args.anchor_mode, args.image_backend)
            print(f"| {mode} | {workers} | {rate:.0f} | {rate / min(workers, cores):.0f} | {per_cpu_second:.0f} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
