"""A device profile in a few numbers: `jax.profiler` traces reduced to the kernels that take the time and the
gaps where the device waits.

    PYTHONPATH=. python benchmarks/trace_summary.py TRACE_DIR_OR_FILE [--out NAME] [--top 25]

`profile_calls` (used by policy_latency.py and train_step_gpu.py with `--profile DIR`) runs a function a few
times under `jax.profiler.trace(..., create_perfetto_trace=True)`, each call inside a `TraceAnnotation`
window, and writes `<name>.json` and `<name>.md` next to the trace: the top kernels by total device time
(name, count, total ms, share of device-busy time), device time by kernel class (matrix products, attention,
copies, reductions, elementwise fusions), and the device's idle time, per call and in total, with the
largest gaps and the kernels on either side of them. Only the standard library reads the trace, so the
reduction runs on the GPU machine, which has no TensorBoard plugin, and only the tables come back.

What counts as device work: complete events ("ph": "X") on the threads of processes named like `/device:GPU:0`
(or whatever `device_pattern` says) whose thread names look like streams (`Stream #..`); the derived
"XLA Ops" / "XLA Modules" lines of such a process are reported apart (time per HLO op and per jitted
module), never added into busy time. Where a device process has no stream-named threads, all its threads
except the derived ones count. On a CPU backend (the smoke tests) the device is the host process and the XLA
work runs on its worker threads; `device_pattern="/host:CPU"` with `thread_pattern="."` summarises those.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import gzip
import json
import pathlib
import re
import time
from typing import Any, Callable, Iterable

from anchorvla_jax.arguments import ArgumentParser

DERIVED_LINES = re.compile(r"XLA Ops|XLA Modules|Steps|TensorFlow|Framework|Source code|Launch Stats|python", re.I)
ANNOTATION_PREFIX = "profiled_call_"

# Kernel classes by name (XLA's fusion names, cuBLAS / CUTLASS / cuDNN kernel names): the first pattern that
# matches wins, so the specific ones come first.
KERNEL_CLASSES = (
    ("attention (cuDNN flash)", re.compile(r"fmha|flash|cudnn|sdpa|attention", re.I)),
    ("matrix product", re.compile(r"gemm|xmma|cutlass|cublas|nvjet|matmul|sm\d\d_|wgmma|dot|triton_gemm", re.I)),
    ("copy / transpose / slice", re.compile(r"copy|memcpy|memset|transpose|dynamic[-_]?slice|dynamic[-_]?update|"
                                            r"concatenate|pad|gather|scatter|slice", re.I)),
    ("reduction / softmax / norm", re.compile(r"reduce|reduction|softmax|norm|argmax|sort", re.I)),
    ("elementwise / loop fusion", re.compile(r"loop_|fusion|convert|multiply|add|select|broadcast|exp|tanh", re.I)),
)


def kernel_class(name: str) -> str:
    for label, pattern in KERNEL_CLASSES:
        if pattern.search(name):
            return label
    return "other"


def find_trace_file(path: str | pathlib.Path) -> pathlib.Path:
    """The trace JSON of a `jax.profiler` log directory (the newest run), or `path` itself if it is a file."""
    path = pathlib.Path(path)
    if path.is_file():
        return path
    candidates = sorted(path.rglob("*.trace.json.gz"), key=lambda p: p.stat().st_mtime)
    candidates += sorted(path.rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        raise FileNotFoundError(f"no *.trace.json.gz or perfetto_trace.json.gz under {path}: was the trace written "
                                "(jax.profiler.stop_trace) and is this the log directory given to start_trace?")
    return candidates[-1]


def load_events(path: str | pathlib.Path) -> list[dict]:
    path = find_trace_file(path)
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    if not isinstance(events, list):
        raise ValueError(f"{path}: no traceEvents list in the trace")
    return events


def _names(events: list[dict]) -> tuple[dict, dict]:
    processes, threads = {}, {}
    for e in events:
        if e.get("ph") != "M":
            continue
        if e.get("name") == "process_name":
            processes[e.get("pid")] = str(e.get("args", {}).get("name", ""))
        elif e.get("name") == "thread_name":
            threads[(e.get("pid"), e.get("tid"))] = str(e.get("args", {}).get("name", ""))
    return processes, threads


def _merge(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    merged: list[list[float]] = []
    for start, end in sorted(intervals):
        if merged and start <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], end)
        else:
            merged.append([start, end])
    return [(a, b) for a, b in merged]


def _gaps(busy: list[tuple[float, float]], window: tuple[float, float]) -> list[tuple[float, float]]:
    """Idle stretches of `window` not covered by the merged `busy` intervals."""
    gaps, cursor = [], window[0]
    for start, end in busy:
        if end <= window[0] or start >= window[1]:
            continue
        if start > cursor:
            gaps.append((cursor, min(start, window[1])))
        cursor = max(cursor, end)
    if cursor < window[1]:
        gaps.append((cursor, window[1]))
    return gaps


def summarize(events: list[dict], device_pattern: str = r"/device:(GPU|TPU)", thread_pattern: str | None = None,
              top: int = 25, largest_gaps: int = 10, annotation_prefix: str = ANNOTATION_PREFIX) -> dict:
    """The tables of one trace (see the module docstring); times in milliseconds."""
    processes, threads = _names(events)
    device_pids = {pid for pid, name in processes.items() if re.search(device_pattern, name)}
    inventory = collections.defaultdict(lambda: [0, 0.0])
    complete = [e for e in events if e.get("ph") == "X" and "dur" in e and "ts" in e]
    for e in complete:
        key = f"{processes.get(e.get('pid'), e.get('pid'))} | {threads.get((e.get('pid'), e.get('tid')), e.get('tid'))}"
        inventory[key][0] += 1
        inventory[key][1] += float(e["dur"]) / 1e3

    def thread_name(e):
        return threads.get((e.get("pid"), e.get("tid")), "")

    device_events = [e for e in complete if e.get("pid") in device_pids]
    if thread_pattern is not None:
        kernels = [e for e in device_events if re.search(thread_pattern, thread_name(e))
                   and not DERIVED_LINES.search(thread_name(e))]
    else:
        kernels = [e for e in device_events if re.search(r"stream", thread_name(e), re.I)]
        if not kernels:
            kernels = [e for e in device_events if not DERIVED_LINES.search(thread_name(e))]
    ops = [e for e in device_events if re.search(r"XLA Ops", thread_name(e))]
    modules = [e for e in device_events if re.search(r"XLA Modules", thread_name(e))]
    annotations = sorted((e for e in complete if str(e.get("name", "")).startswith(annotation_prefix)),
                         key=lambda e: e["ts"])
    result: dict[str, Any] = {
        "device_processes": sorted(processes[p] for p in device_pids),
        "tracks": {k: {"events": v[0], "total_ms": round(v[1], 3)} for k, v in sorted(inventory.items())},
        "kernel_events": len(kernels),
    }
    if not kernels:
        result["error"] = (f"no device kernels found (device pattern {device_pattern!r}); the tracks in this trace "
                           "are listed under 'tracks'")
        return result

    intervals = [(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in kernels]
    busy = _merge(intervals)
    first, last = busy[0][0], busy[-1][1]
    busy_ms = sum(b - a for a, b in busy) / 1e3
    kernel_sum_ms = sum(float(e["dur"]) for e in kernels) / 1e3
    by_name = collections.defaultdict(lambda: [0, 0.0])
    by_class = collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        name = str(e.get("name", "?"))
        by_name[name][0] += 1
        by_name[name][1] += float(e["dur"]) / 1e3
        cls = by_class[kernel_class(name)]
        cls[0] += 1
        cls[1] += float(e["dur"]) / 1e3

    def table(groups, limit=None):
        rows = sorted(groups.items(), key=lambda kv: -kv[1][1])
        rows = rows if limit is None else rows[:limit]
        return [{"name": name, "count": n, "total_ms": round(ms, 4), "share": round(ms / kernel_sum_ms, 4),
                 "mean_us": round(1e3 * ms / n, 2)} for name, (n, ms) in rows]

    result.update({
        "kernel_time_ms": round(kernel_sum_ms, 3),
        "busy_ms": round(busy_ms, 3),  # union over streams: overlapping kernels counted once
        "top_kernels": table(by_name, top),
        "distinct_kernels": len(by_name),
        "kernel_classes": table(by_class),
    })
    for label, group in (("top_hlo_ops", ops), ("modules", modules)):
        if group:
            agg = collections.defaultdict(lambda: [0, 0.0])
            for e in group:
                agg[str(e.get("name", "?"))][0] += 1
                agg[str(e.get("name", "?"))][1] += float(e["dur"]) / 1e3
            rows = sorted(agg.items(), key=lambda kv: -kv[1][1])[:top]
            result[label] = [{"name": n, "count": c, "total_ms": round(ms, 4)} for n, (c, ms) in rows]

    # Windows: each annotated call (host wall time, launch and dispatch included), else the span of the kernels.
    windows = [(f"call {i}", float(e["ts"]), float(e["ts"]) + float(e["dur"])) for i, e in enumerate(annotations)]
    span = ("first to last kernel", first, last)
    ordered = sorted(kernels, key=lambda e: float(e["ts"]))

    def neighbours(t0, t1):
        before = [e for e in ordered if float(e["ts"]) + float(e["dur"]) <= t0 + 1e-6]
        after = [e for e in ordered if float(e["ts"]) >= t1 - 1e-6]
        return (str(before[-1]["name"]) if before else None, str(after[0]["name"]) if after else None)

    per_window = []
    all_gaps = []
    for label, t0, t1 in windows or [span]:
        gaps = _gaps(busy, (t0, t1))
        idle = sum(b - a for a, b in gaps)
        length = t1 - t0
        in_window = [e for e in kernels if t0 <= float(e["ts"]) < t1]
        per_window.append({"window": label, "wall_ms": round(length / 1e3, 3),
                           "busy_ms": round((length - idle) / 1e3, 3), "idle_ms": round(idle / 1e3, 3),
                           "idle_share": round(idle / length, 4) if length > 0 else 0.0, "kernels": len(in_window)})
        all_gaps += [(b - a, a, b, label) for a, b in gaps]
    total_wall = sum(w["wall_ms"] for w in per_window)
    total_idle = sum(w["idle_ms"] for w in per_window)
    inner = _gaps(busy, (first, last))
    result["windows"] = per_window
    result["idle"] = {
        "wall_ms": round(total_wall, 3), "idle_ms": round(total_idle, 3),
        "idle_share": round(total_idle / total_wall, 4) if total_wall else 0.0,
        # Between the first and the last kernel only: launch gaps, host round trips inside the work.
        "between_kernels_idle_ms": round(sum(b - a for a, b in inner) / 1e3, 3),
        "gaps_over_10us": sum(1 for a, b in inner if b - a > 10),
        "gaps_over_100us": sum(1 for a, b in inner if b - a > 100),
    }
    result["largest_gaps"] = [
        {"ms": round(length / 1e3, 4), "window": label, "after": neighbours(a, b)[0], "before": neighbours(a, b)[1]}
        for length, a, b, label in sorted(all_gaps, reverse=True)[:largest_gaps]
    ]
    return result


def to_markdown(summary: dict, title: str) -> str:
    lines = [f"### {title}", ""]
    if "error" in summary:
        lines += [f"**{summary['error']}**", "", "| track | events | total ms |", "|---|---|---|"]
        lines += [f"| {k} | {v['events']} | {v['total_ms']} |" for k, v in summary["tracks"].items()]
        return "\n".join(lines) + "\n"
    idle = summary["idle"]
    lines.append(f"Device: {', '.join(summary['device_processes']) or '?'}; {summary['kernel_events']} kernels "
                 f"({summary['distinct_kernels']} distinct), {summary['kernel_time_ms']:.2f} ms of kernel time, "
                 f"{summary['busy_ms']:.2f} ms busy. Idle: **{idle['idle_ms']:.2f} of {idle['wall_ms']:.2f} ms "
                 f"({idle['idle_share']:.1%})**; between the first and last kernel "
                 f"{idle['between_kernels_idle_ms']:.2f} ms "
                 f"in {idle['gaps_over_10us']} gaps over 10 us ({idle['gaps_over_100us']} over 100 us).")
    lines += ["", "| window | wall ms | busy ms | idle ms | idle | kernels |", "|---|---|---|---|---|---|"]
    lines += [f"| {w['window']} | {w['wall_ms']:.3f} | {w['busy_ms']:.3f} | {w['idle_ms']:.3f} | "
              f"{w['idle_share']:.1%} | {w['kernels']} |" for w in summary["windows"]]
    lines += ["", "| kernel class | count | total ms | share |", "|---|---|---|---|"]
    lines += [f"| {r['name']} | {r['count']} | {r['total_ms']:.3f} | {r['share']:.1%} |"
              for r in summary["kernel_classes"]]
    lines += ["", "| top kernels | count | total ms | share | mean us |", "|---|---|---|---|---|"]
    lines += [f"| `{_short(r['name'])}` | {r['count']} | {r['total_ms']:.3f} | {r['share']:.1%} | {r['mean_us']:.1f} |"
              for r in summary["top_kernels"]]
    if summary.get("top_hlo_ops"):
        lines += ["", "| top HLO ops (XLA Ops line) | count | total ms |", "|---|---|---|"]
        lines += [f"| `{_short(r['name'])}` | {r['count']} | {r['total_ms']:.3f} |"
                  for r in summary["top_hlo_ops"][:15]]
    lines += ["", "| largest idle gaps (ms) | window | after kernel | before kernel |", "|---|---|---|---|"]
    lines += [f"| {g['ms']:.3f} | {g['window']} | `{_short(g['after'] or '-')}` | `{_short(g['before'] or '-')}` |"
              for g in summary["largest_gaps"]]
    return "\n".join(lines) + "\n"


def _short(name: str, width: int = 90) -> str:
    name = name.replace("|", "/")
    return name if len(name) <= width else name[: width - 3] + "..."


def write_summary(trace: str | pathlib.Path, out_stem: str | pathlib.Path, title: str, **kwargs) -> dict:
    """Reduces the trace under `trace` and writes `<out_stem>.json` and `<out_stem>.md`; returns the summary."""
    t0 = time.perf_counter()
    summary = summarize(load_events(trace), **kwargs)
    summary["trace_file"] = str(find_trace_file(trace))
    summary["reduce_s"] = round(time.perf_counter() - t0, 2)
    out_stem = pathlib.Path(out_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    out_stem.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    out_stem.with_suffix(".md").write_text(to_markdown(summary, title))
    return summary


def profile_calls(fn: Callable[[int], Any], calls: int, log_dir: str | pathlib.Path, name: str, title: str,
                  block: Callable[[Any], Any] | None = None, **kwargs) -> dict:
    """Runs `fn(i)` for i < `calls` under the profiler, each call in its own annotated window (blocked on with
    `block`, default `jax.block_until_ready`), then reduces the trace into `<log_dir>/<name>.{json,md}`.
    The raw trace stays under `<log_dir>/<name>_trace/`. Returns the summary (also when the reduction found no
    device kernels: its 'error' and 'tracks' say what the trace held)."""
    import jax

    block = block or jax.block_until_ready
    trace_dir = pathlib.Path(log_dir) / f"{name}_trace"
    trace_dir.mkdir(parents=True, exist_ok=True)
    with _profiler(trace_dir):
        for i in range(calls):
            with jax.profiler.TraceAnnotation(f"{ANNOTATION_PREFIX}{i}"):
                block(fn(i))
    summary = write_summary(trace_dir, pathlib.Path(log_dir) / name, title, **kwargs)
    print(f"profile {name}: " + (summary.get("error") or
          f"idle {summary['idle']['idle_share']:.1%} of {summary['idle']['wall_ms']:.1f} ms, "
          f"top kernel {_short(summary['top_kernels'][0]['name'], 60)} {summary['top_kernels'][0]['share']:.1%}"),
          flush=True)
    return summary


@contextlib.contextmanager
def _profiler(trace_dir: pathlib.Path):
    import jax

    jax.profiler.start_trace(str(trace_dir), create_perfetto_trace=True)
    try:
        yield
    finally:
        jax.profiler.stop_trace()


def backend_patterns() -> dict:
    """`summarize` keyword arguments for the current JAX backend: the GPU's streams, or on a CPU the host's XLA
    worker threads (for smoke tests: a CPU trace has host events only)."""
    import jax

    if jax.default_backend() == "cpu":
        return {"device_pattern": "/host:CPU", "thread_pattern": "."}
    return {}


def main(argv: Iterable[str] | None = None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("trace", help="a jax.profiler log directory or a *.trace.json.gz file")
    parser.add_argument("--out", default=None, help="output stem (default: next to the trace, 'profile')")
    parser.add_argument("--title", default="profile")
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--device-pattern", default=r"/device:(GPU|TPU)")
    parser.add_argument("--thread-pattern", default=None)
    args = parser.parse_args(argv)
    out = args.out or str(find_trace_file(args.trace).parent / "profile")
    summary = write_summary(args.trace, out, args.title, top=args.top, device_pattern=args.device_pattern,
                            thread_pattern=args.thread_pattern)
    print(to_markdown(summary, args.title))
    return 1 if "error" in summary else 0


if __name__ == "__main__":
    raise SystemExit(main())
