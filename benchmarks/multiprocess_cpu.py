"""Issue 24: the tiny training config as 2 JAX processes x 4 CPU devices against 1 process x 8 devices (mesh
data=2 x fsdp=4 both), on this machine. Too slow for the test suite (every run compiles the train step for
its own process layout: minutes on two shared cores); tests/training/test_distributed.py checks the same
machinery on a small jitted function.

    python benchmarks/multiprocess_cpu.py [--steps 8] [--out /tmp/multiprocess] [--keep]

Runs, all with the real setup.build + loop.run (tests/training/_train_entry.py) on a synthetic frame store
(48 sample frames, global batch 8: one epoch is 6 steps):

  A  1 process x 8 devices, `--steps` steps, checkpoint every steps/2
  B  the same as 2 processes x 4 devices (python -m anchorvla_jax.training.launch)
  C  B's final checkpoint restored in this process (1 device)
  D  B again in a fresh workdir; process 1 stalls after steps/2 + 1 batches and is SIGKILLed there, so the
     launcher stops process 0 (one step past the checkpoint at steps/2)
  E  D resumed by the launcher (2 processes) to `--steps`
  F  A's checkpoint at steps/2 resumed as 2 processes (the data position is the same global position)

and checks: B's losses equal A's within 1e-6 on the same global batches; C's parameters are bit-identical to
B's final in-memory parameters (gathered); E's final parameters are bit-identical to B's; the processes'
rows of each global batch are disjoint, together the one-process batch, and over the first epoch every
sample frame is read exactly once. Prints a JSON report (with each run's wall time) and exits 1 if a check
fails.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "training"))

import numpy as np  # noqa: E402

import _harness  # noqa: E402  (sets this process's XLA compile cache: shared with every run below)
import _tiny  # noqa: E402
from _harness import MESH_8, entry_command, subprocess_env  # noqa: E402
from anchorvla_jax.arguments import ArgumentParser  # noqa: E402

LOSS_TOLERANCE = 1e-6


def launcher(processes: int, devices: int) -> list[str]:
    return [sys.executable, "-m", "anchorvla_jax.training.launch", "--processes", str(processes), "--cpu-devices",
            str(devices), "--grace-s", "5", "--"]


def run_logged(command, env, log: pathlib.Path, timeout: float = 1800) -> tuple[int, float]:
    start = time.perf_counter()
    with open(log, "w") as out:
        rc = subprocess.call(command, env=env, stdout=out, stderr=subprocess.STDOUT, timeout=timeout)
    return rc, time.perf_counter() - start


def losses(workdir: pathlib.Path) -> dict[int, float]:
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["loss"] for r in records if "loss" in r}


def frames(path_pattern: pathlib.Path, processes: int) -> list[list[list[int]]]:
    """Per process, the frame indices of every batch it served."""
    return [[json.loads(line) for line in pathlib.Path(str(path_pattern).replace("{process}", str(p))).read_text()
             .splitlines()] for p in range(processes)]


def main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=8, help="even; at least one epoch (6 steps)")
    parser.add_argument("--out", help="work directory (default: a temporary one, removed unless --keep)")
    parser.add_argument("--keep", action="store_true")
    args = parser.parse_args(argv)
    if args.steps % 2 or args.steps < 6:
        parser.error("--steps must be even and >= 6 (one epoch of the synthetic store is 6 steps)")
    out = pathlib.Path(args.out) if args.out else _harness._STORE_ROOT
    out.mkdir(parents=True, exist_ok=True)
    store = _tiny.make_store(out / "store")
    half = args.steps // 2
    settings = {"train.total_steps": args.steps, "train.checkpoint_every": half, **MESH_8}
    env = subprocess_env(fast_compile=True)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    report: dict = {"steps": args.steps, "checkpoint_every": half, "runs": {}, "checks": {}}
    wall = report["runs"]

    def entry(name, *extra):
        return entry_command(out / name, store, "--record", out / f"{name}_frames_{{process}}.jsonl",
                             "--final-params", out / f"{name}_final.npz", *extra, settings=settings)

    def check(name: str, ok: bool, detail) -> None:
        report["checks"][name] = {"ok": bool(ok), "detail": detail}
        print(f"{'PASS' if ok else 'FAIL'} {name}: {detail}", file=sys.stderr, flush=True)

    def require(rc: int, name: str, log: pathlib.Path) -> None:
        if rc != 0:
            raise SystemExit(f"run {name} failed with status {rc}; its log ends:\n{log.read_text()[-4000:]}")

    # A: one process, eight devices.
    env_8 = subprocess_env(8, fast_compile=True) | {"PYTHONPATH": env["PYTHONPATH"]}
    rc, wall["A_1x8"] = run_logged(entry("A"), env_8, out / "A.log")
    require(rc, "A", out / "A.log")
    # B: two processes, four devices each.
    rc, wall["B_2x4"] = run_logged(launcher(2, 4) + entry("B"), env, out / "B.log")
    require(rc, "B", out / "B.log")

    loss_a, loss_b = losses(out / "A"), losses(out / "B")
    worst = max(abs(loss_a[s] - loss_b[s]) for s in loss_a) if loss_a.keys() == loss_b.keys() else float("inf")
    check("losses_2x4_equal_1x8", loss_a.keys() == loss_b.keys() == set(range(1, args.steps + 1))
          and worst <= LOSS_TOLERANCE, {"max_abs_difference": worst, "A": loss_a, "B": loss_b})

    single = frames(out / "A_frames_{process}.jsonl", 1)[0]
    two = frames(out / "B_frames_{process}.jsonl", 2)
    merged = [a + b for a, b in zip(*two)]
    disjoint = all(not set(a) & set(b) for a, b in zip(*two))
    stream = [i for batch in merged for i in batch]
    from anchorvla_jax.data.store import FrameStore

    epoch = len(FrameStore(store).sample_frame_indices())
    counts = np.bincount(np.asarray(stream[:epoch]), minlength=1)
    check("global_batches_equal_1x8", merged == single and disjoint, {"batches": len(merged), "disjoint": disjoint})
    check("first_epoch_each_sample_once", sorted(stream[:epoch]) == sorted(FrameStore(store).sample_frame_indices()
                                                                             .tolist()),
          {"epoch_samples": epoch, "read": len(stream[:epoch]), "distinct": int((counts > 0).sum()),
           "read_twice": int((counts > 1).sum())})

    # C: B's checkpoint in this one-device process, bit-identical to B's final parameters.
    start = time.perf_counter()
    import _train_entry
    from anchorvla_jax.training import setup

    ts, _ = setup.build(_tiny.tiny_config(str(out / "C"), store))
    restored = _tiny.flat(_train_entry.restore_latest(ts, out / "B").params)
    wall["C_restore_1x1"] = time.perf_counter() - start
    final_b = dict(np.load(out / "B_final.npz"))
    same = [k for k in final_b if k in restored and np.array_equal(np.asarray(restored[k]), final_b[k])]
    check("checkpoint_2x4_restores_1x1_bitwise", len(same) == len(final_b) == len(restored),
          {"leaves": len(final_b), "bit_identical": len(same)})

    # D: killed mid-run (process 1 SIGKILLed one step past the checkpoint), then E: resumed.
    marker = out / "D_stalled_{process}"
    command = launcher(2, 4) + entry("D", "--stall-after", half + 1, "--stall-process", 1, "--stall-marker", marker)
    start = time.perf_counter()
    with open(out / "D.log", "w") as log:
        process = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
        stalled = pathlib.Path(str(marker).replace("{process}", "1"))
        while not stalled.exists():
            if process.poll() is not None:
                require(process.returncode or 1, "D (ended before the stall)", out / "D.log")
            time.sleep(0.2)
        os.kill(json.loads(stalled.read_text())["pid"], signal.SIGKILL)
        rc_d = process.wait(timeout=120)
    wall["D_2x4_killed"] = time.perf_counter() - start
    saved = sorted(int(p.name) for p in (out / "D" / "checkpoints").iterdir() if p.name.isdigit())
    check("killed_run_stopped_with_one_checkpoint", rc_d == 128 + signal.SIGKILL and saved == [half],
          {"launcher_status": rc_d, "checkpoints": saved})
    resume = entry_command(out / "D", store, "--record", out / "E_frames_{process}.jsonl", "--final-params",
                           out / "E_final.npz", "--summary", out / "E_summary.json", settings=settings)
    rc, wall["E_2x4_resumed"] = run_logged(launcher(2, 4) + resume, env, out / "E.log")
    require(rc, "E", out / "E.log")
    summary_e = json.loads((out / "E_summary.json").read_text())
    final_e = dict(np.load(out / "E_final.npz"))
    differ = [k for k in final_b if not np.array_equal(final_b[k], final_e.get(k))]
    check("resumed_after_kill_equals_uninterrupted_bitwise",
          summary_e["start_step"] == half and summary_e["end_step"] == args.steps and not differ,
          {"start_step": summary_e["start_step"], "leaves_differing": len(differ)})
    killed = frames(out / "D_frames_{process}.jsonl", 2)
    resumed = frames(out / "E_frames_{process}.jsonl", 2)
    trained = [a + b for a, b in zip(*killed)][:half] + [a + b for a, b in zip(*resumed)]
    check("resume_continues_the_data_stream", trained == merged, {"batches": len(trained)})

    # F: the one-process checkpoint at steps/2 resumed as two processes: the same batches and losses as A's rest.
    shutil.copytree(out / "A" / "checkpoints" / str(half), out / "F" / "checkpoints" / str(half))
    rc, wall["F_1x8_checkpoint_resumed_2x4"] = run_logged(launcher(2, 4) + entry_command(
        out / "F", store, "--record", out / "F_frames_{process}.jsonl", settings=settings), env, out / "F.log")
    require(rc, "F", out / "F.log")
    loss_f = losses(out / "F")
    worst_f = max(abs(loss_f[s] - loss_a[s]) for s in loss_f) if loss_f else float("inf")
    merged_f = [a + b for a, b in zip(*frames(out / "F_frames_{process}.jsonl", 2))]
    check("checkpoint_1x8_resumes_2x4", sorted(loss_f) == list(range(half + 1, args.steps + 1))
          and worst_f <= LOSS_TOLERANCE and merged_f == single[half:],
          {"max_abs_difference": worst_f, "batches_match": merged_f == single[half:]})

    report["all_ok"] = all(c["ok"] for c in report["checks"].values())
    print(json.dumps(report, indent=2))
    if args.out or not args.keep:  # the harness's temporary root: unused with --out
        shutil.rmtree(_harness._STORE_ROOT, ignore_errors=True)
    shutil.rmtree(_harness._CACHE, ignore_errors=True)
    return 0 if report["all_ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
