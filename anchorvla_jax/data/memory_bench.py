"""Loader memory over a long run: resident memory must stay flat (issue 4, acceptance 5).

    python -m anchorvla_jax.data.memory_bench --store /tmp/synth_store --minutes 20 [--warmup-minutes 2]

Runs the training pipeline (augmentation on, infinite shuffled epochs, the given threads / worker
processes) for `--minutes`, samples the resident set size (this process plus its grain workers) every
`--interval` seconds, and reports the growth after warm-up: (final RSS - RSS at the end of warm-up) /
RSS at the end of warm-up, and the maximum. Exits 1 if it exceeds `--max-growth` (default 10%).
The tf.data loaders of Octo and OpenVLA are known to grow without bound; this is the check that ours
does not.
"""

from __future__ import annotations

import os
import sys
import time

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.data import pipeline


def _rss_bytes(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/status") as stream:
            for line in stream:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return 0
    return 0


def _children(pid: int) -> list[int]:
    try:
        import psutil

        return [child.pid for child in psutil.Process(pid).children(recursive=True)]
    except Exception:  # noqa: BLE001 - psutil is optional
        return []


def total_rss_bytes() -> int:
    pid = os.getpid()
    return _rss_bytes(pid) + sum(_rss_bytes(child) for child in _children(pid))


def main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--store", required=True)
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--warmup-minutes", type=float, default=2.0)
    parser.add_argument("--interval", type=float, default=10.0, help="seconds between RSS samples")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--num-threads", type=int, default=2)
    parser.add_argument("--worker-count", type=int, default=0)
    parser.add_argument("--image-backend", default="pil")
    parser.add_argument("--max-growth", type=float, default=0.10)
    args = parser.parse_args(argv)


    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(args.store),), global_batch_size=args.batch_size,
                                     seed=0, process_index=0, process_count=1, num_threads=args.num_threads,
                                     worker_count=args.worker_count, image_backend=args.image_backend)
    iterator = pipeline.make_iterator(config)
    start = time.perf_counter()
    next_sample_at = start
    warmup_end = start + 60 * args.warmup_minutes
    end = start + 60 * args.minutes
    samples_seen = 0
    rss_at_warmup = None
    peak_after_warmup = 0
    rows = []
    print("| minute | samples | samples/s | RSS MiB |", flush=True)
    print("|---|---|---|---|", flush=True)
    while True:
        now = time.perf_counter()
        if now >= next_sample_at or now >= end:
            rss = total_rss_bytes()
            rate = samples_seen / max(now - start, 1e-9)
            rows.append((now - start, rss))
            print(f"| {(now - start) / 60:.1f} | {samples_seen} | {rate:.0f} | {rss / 2**20:.1f} |", flush=True)
            if now >= warmup_end:
                if rss_at_warmup is None:
                    rss_at_warmup = rss
                peak_after_warmup = max(peak_after_warmup, rss)
            next_sample_at += args.interval
            if now >= end:
                break
        batch = next(iterator)
        samples_seen += len(batch["frame_index"])
    final_rss = rows[-1][1]
    if rss_at_warmup is None:
        print("run shorter than the warm-up: no verdict")
        return 2
    growth = (final_rss - rss_at_warmup) / rss_at_warmup
    peak_growth = (peak_after_warmup - rss_at_warmup) / rss_at_warmup
    print(f"RSS after warm-up {rss_at_warmup / 2**20:.1f} MiB, final {final_rss / 2**20:.1f} MiB, "
          f"peak {peak_after_warmup / 2**20:.1f} MiB: growth {100 * growth:+.2f}% (peak {100 * peak_growth:+.2f}%), "
          f"{samples_seen} samples in {(rows[-1][0]) / 60:.1f} min")
    ok = growth <= args.max_growth and peak_growth <= args.max_growth
    print("PASS" if ok else f"FAIL: growth above {100 * args.max_growth:.0f}%")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
