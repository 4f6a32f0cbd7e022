"""Packs a gpu_session.sh work directory into the few files a device call brings back.

    python3 benchmarks/session_bundle.py WORK_DIR OUT_DIR

A device call returns at most 8 files from $OUT (16 MiB each), so gpu_session.sh keeps its logs, JSON and
profiles in a work directory and, after every stage, rewrites three files in $OUT (each written under a
temporary name, then renamed, so a call cut off mid-stage still returns the last complete set):

* `summary.md`: the card, each stage's exit code and time, the last lines of its log, and every profile table;
* `results.tar.gz`: the whole work directory without the raw traces (unpack into docs/gpu_runs/<date>/);
* `traces.tar`: the raw `*.trace.json.gz` / `perfetto_trace.json.gz` files, smallest first, as many as fit in
  `TRACE_BUDGET` bytes (the rest are listed in summary.md as left behind).
"""

from __future__ import annotations

import os
import pathlib
import sys
import tarfile

TRACE_BUDGET = 15 * 2**20
LOG_TAIL_LINES = 30
NOISE = ("Warning", "warn(", "  ")  # library noise and JSON bodies, as gpu_session.sh filters the console


def _is_trace(path: pathlib.Path) -> bool:
    return any(part.endswith("_trace") for part in path.parts) or path.name.endswith(".xplane.pb")


def _atomic(path: pathlib.Path, write) -> None:
    tmp = path.with_name(path.name + ".part")
    write(tmp)
    os.replace(tmp, path)


def log_tail(path: pathlib.Path, lines: int = LOG_TAIL_LINES) -> list[str]:
    text = path.read_text(errors="replace").splitlines()
    kept = [line for line in text if line.strip() and not line.startswith(NOISE) and line[:1] not in "{}"]
    return kept[-lines:]


def bundle(work: pathlib.Path, out: pathlib.Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    files = sorted(p for p in work.rglob("*") if p.is_file())
    traces = [p for p in files if _is_trace(p) and p.name.endswith(".json.gz")]
    # jax writes the trace twice (perfetto_trace.json.gz is the other one without its metadata): keep one.
    traces = [p for p in traces if not (p.name == "perfetto_trace.json.gz"
                                        and any(q.parent == p.parent and q is not p for q in traces))]
    traces.sort(key=lambda p: p.stat().st_size)
    kept, left, used = [], [], 0
    for t in traces:
        size = t.stat().st_size
        if used + size <= TRACE_BUDGET:
            kept.append(t)
            used += size
        else:
            left.append(t)

    lines = ["# GPU session summary", ""]
    gpu = work / "gpu.txt"
    if gpu.exists():
        lines += ["```", gpu.read_text().strip(), "```", ""]
    stages = work / "stages.tsv"
    if stages.exists():
        lines += ["| stage | exit code | seconds | started (UTC) |", "|---|---|---|---|"]
        for row in stages.read_text().splitlines():
            lines.append("| " + " | ".join(row.split("\t")) + " |")
        lines.append("")
    for log in sorted(work.glob("*.log")):
        lines += [f"## {log.stem} (last lines of {log.name})", "", "```", *log_tail(log), "```", ""]
    for table in sorted(p for p in files if p.suffix == ".md" and not _is_trace(p)):
        lines += [f"<!-- {table.relative_to(work)} -->", table.read_text(), ""]
    if left:
        lines += ["Raw traces left behind (over the return budget): "
                  + ", ".join(str(p.relative_to(work)) for p in left), ""]
    _atomic(out / "summary.md", lambda p: p.write_text("\n".join(lines)))

    def write_results(p):
        with tarfile.open(p, "w:gz") as tar:
            for f in files:
                if not _is_trace(f):
                    tar.add(f, arcname=str(f.relative_to(work)))

    _atomic(out / "results.tar.gz", write_results)
    if kept:
        def write_traces(p):
            with tarfile.open(p, "w") as tar:
                for f in kept:
                    tar.add(f, arcname=str(f.relative_to(work)))

        _atomic(out / "traces.tar", write_traces)
    return {"files": len(files), "traces_kept": len(kept), "traces_left": len(left)}


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    work, out = pathlib.Path(argv[0]), pathlib.Path(argv[1])
    if not work.is_dir():
        print(f"session_bundle: {work} is not a directory (the work directory of gpu_session.sh)", file=sys.stderr)
        return 2
    bundle(work, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
