"""benchmarks/trace_summary.py (a profile reduced to top kernels and idle gaps) and session_bundle.py."""

import gzip
import importlib.util
import json
import pathlib
import sys
import tarfile

import jax
import jax.numpy as jnp
import pytest

_DIR = pathlib.Path(__file__).resolve().parents[2] / "benchmarks"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, _DIR / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(name, module)
    spec.loader.exec_module(module)
    return module


ts = _load("trace_summary")
bundle = _load("session_bundle")


def _gpu_like_trace():
    """Two compute streams and the derived XLA Ops line of a GPU, the host's annotations around two calls."""
    meta = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
        {"ph": "M", "pid": 1, "tid": 7, "name": "thread_name", "args": {"name": "Stream #7(Compute)"}},
        {"ph": "M", "pid": 1, "tid": 8, "name": "thread_name", "args": {"name": "Stream #8(Compute)"}},
        {"ph": "M", "pid": 1, "tid": 9, "name": "thread_name", "args": {"name": "XLA Ops"}},
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}},
        {"ph": "M", "pid": 2, "tid": 1, "name": "thread_name", "args": {"name": "python"}},
    ]

    def x(pid, tid, ts_, dur, name):
        return {"ph": "X", "pid": pid, "tid": tid, "ts": ts_, "dur": dur, "name": name}

    events = [
        x(2, 1, 0, 100, "profiled_call_0"), x(2, 1, 200, 100, "profiled_call_1"),
        # call 0: gemm 10-40 on stream 7 overlapping a fusion 30-50 on stream 8, then a copy 70-80
        x(1, 7, 10, 30, "sm90_xmma_gemm_bf16"), x(1, 8, 30, 20, "loop_add_fusion"), x(1, 7, 70, 10, "copy_3"),
        # call 1: two gemms back to back, 210-260, and a 240 us long XLA-Ops entry that must not count as busy
        x(1, 7, 210, 25, "sm90_xmma_gemm_bf16"), x(1, 7, 235, 25, "sm90_xmma_gemm_bf16"),
        x(1, 9, 0, 240, "fusion.1"),
    ]
    return meta + events


def test_summary_counts_kernels_busy_time_and_gaps():
    s = ts.summarize(_gpu_like_trace())
    assert s["device_processes"] == ["/device:GPU:0"] and s["kernel_events"] == 5
    assert s["kernel_time_ms"] == pytest.approx(0.110)  # 30 + 20 + 10 + 25 + 25 us
    assert s["busy_ms"] == pytest.approx(0.100)  # the overlap 30-40 counted once
    top = s["top_kernels"][0]
    assert (top["name"], top["count"], top["total_ms"]) == ("sm90_xmma_gemm_bf16", 3, pytest.approx(0.080))
    assert top["share"] == pytest.approx(80 / 110, abs=1e-4)
    classes = {r["name"]: r["total_ms"] for r in s["kernel_classes"]}
    assert (classes["matrix product"] == pytest.approx(0.080)
            and classes["copy / transpose / slice"] == pytest.approx(0.010))
    # Windows are the annotated calls: call 0 idles 0-10, 50-70, 80-100 (50 us of 100), call 1 200-210, 260-300.
    w0, w1 = s["windows"]
    assert (w0["idle_ms"], w1["idle_ms"]) == (pytest.approx(0.050), pytest.approx(0.050))
    assert s["idle"]["idle_share"] == pytest.approx(0.5)
    gap = s["largest_gaps"][0]
    assert gap["ms"] == pytest.approx(0.040) and gap["after"] == "sm90_xmma_gemm_bf16" and gap["window"] == "call 1"
    # Between the first and last kernel: 50-70, 80-210 (and nothing inside 210-260).
    assert s["idle"]["between_kernels_idle_ms"] == pytest.approx(0.150)
    assert s["top_hlo_ops"][0]["name"] == "fusion.1"  # reported from the XLA Ops line, apart from busy time
    text = ts.to_markdown(s, "t")
    assert "sm90_xmma_gemm_bf16" in text and "50.0%" in text


def test_a_trace_without_device_kernels_says_so_and_lists_its_tracks():
    s = ts.summarize(_gpu_like_trace(), device_pattern="/device:TPU")
    assert "no device kernels" in s["error"] and "/device:GPU:0 | Stream #7(Compute)" in s["tracks"]
    assert "no device kernels" in ts.to_markdown(s, "t")


def test_profile_calls_reduces_a_real_cpu_trace(tmp_path):
    f = jax.jit(lambda a: jnp.tanh(a @ a).sum())
    a = jnp.ones((128, 128))
    f(a).block_until_ready()
    s = ts.profile_calls(lambda i: f(a + i), 2, tmp_path, "demo", "demo", **ts.backend_patterns())
    assert "error" not in s and len(s["windows"]) == 2 and s["kernel_events"] > 0
    assert 0.0 <= s["idle"]["idle_share"] < 1.0
    assert json.loads((tmp_path / "demo.json").read_text())["kernel_events"] == s["kernel_events"]
    assert (tmp_path / "demo.md").read_text().startswith("### demo")
    assert list((tmp_path / "demo_trace").rglob("*.trace.json.gz"))


def test_bundle_packs_the_work_directory_into_three_files(tmp_path, monkeypatch):
    work, out = tmp_path / "work", tmp_path / "out"
    (work / "profiles" / "x_trace" / "run").mkdir(parents=True)
    (work / "gpu.txt").write_text("NVIDIA H100 80GB HBM3, 81559 MiB\n")
    (work / "stages.tsv").write_text("profile_policy\t0\t12\t10:00:00\n")
    (work / "profile_policy.log").write_text("Warning: noise\nanchor4d: median 29.4 ms\n")
    (work / "profile_policy.json").write_text("{}")
    (work / "profiles" / "x.md").write_text("### x table\n")
    small = work / "profiles" / "x_trace" / "run" / "host.trace.json.gz"
    small.write_bytes(gzip.compress(b"{}"))
    (small.parent / "perfetto_trace.json.gz").write_bytes(gzip.compress(b"{}"))  # the duplicate jax writes
    big = work / "profiles" / "x_trace" / "run2" / "host.trace.json.gz"
    big.parent.mkdir()
    big.write_bytes(b"x" * 2048)
    monkeypatch.setattr(bundle, "TRACE_BUDGET", 1024)
    bundle.bundle(work, out)
    assert sorted(p.name for p in out.iterdir()) == ["results.tar.gz", "summary.md", "traces.tar"]
    summary = (out / "summary.md").read_text()
    assert "median 29.4 ms" in summary and "noise" not in summary and "### x table" in summary
    assert "run2/host.trace.json.gz" in summary  # left behind, and said so
    with tarfile.open(out / "results.tar.gz") as tar:
        names = tar.getnames()
    assert "profile_policy.json" in names and not any("_trace" in n for n in names)
    with tarfile.open(out / "traces.tar") as tar:
        assert tar.getnames() == ["profiles/x_trace/run/host.trace.json.gz"]
