"""Full-size training step on one accelerator: step time, samples/s and MFU at the largest batch that fits.

    PYTHONPATH=. python benchmarks/train_step_gpu.py --batch-sizes 48,32,16 [--out f.json]
    PYTHONPATH=. python benchmarks/train_step_gpu.py --tiny --batch-sizes 4,2      # smoke test on a CPU
    PYTHONPATH=. python benchmarks/train_step_gpu.py --batch-sizes 60 --profile /tmp/prof   # and a device profile

The step is the one `train.py` runs (`training.loop.jit_train_step`: loss, grads, AdamW with the frozen
groups masked, NaN guard, the state donated), built by `training.setup.build` from
`configs/bridge_anchor4d.py` with random weights (bf16 compute, fp32 master weights and Adam state, remat
as configured). One synthetic batch in the BridgeData V2 layout sits on the device, so the figure is
the device's, not the host loader's (docs/benchmarks.md has the loader's).

Batch sizes are tried in the order given, largest first; the first that runs ends the search (`--all-sizes` times all;
`--fit` times all and then searches for the largest batch that fits from a line through the compiled memories).
Each is compiled ahead of time first; one whose compiled memory (temporaries + arguments + outputs not aliased
to the donated state) exceeds what the device has free is skipped without running, and an out-of-memory error at
run time moves on to the next.
`--deadline-s` stops trying new sizes once that much wall time has gone.

`--update` also measures the optimizer half of the step alone (`training.train_step.guarded_update`: gradient
norm, finite check, AdamW, frozen groups kept), the part that does not depend on the batch size: XLA's bytes
accessed for it and, on a device, its time. `--batch-sizes "" --update --compile-only` gives the bytes on a CPU
in seconds.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.95")

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.models import policy as P
from anchorvla_jax.models import random_params
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import loop
from anchorvla_jax.training import setup as setup_lib
from anchorvla_jax.training.metrics import peak_flops_per_device, xla_cost
from anchorvla_jax.training.optimizer import FROZEN, TRAIN
from anchorvla_jax.training.train_step import guarded_update

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import trace_summary  # noqa: E402  (benchmarks/, beside this script)


CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "bridge_anchor4d.py")
GIB = 1024**3


def apply_settings(c, settings: list[str]) -> None:
    """`key.path=value` overrides (values as Python literals, else strings); an unknown key is an error."""
    for setting in settings:
        path, sep, text = setting.partition("=")
        if not sep:
            raise SystemExit(f"--set wants key.path=value, got {setting!r}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        *parents, leaf = path.split(".")
        node = c
        for name in parents:
            node = node[name]
        if leaf not in node:
            raise SystemExit(f"--set: unknown config key {path!r}")
        node[leaf] = value


def make_config(batch_size: int, tiny: bool, store_dir: str, settings: list[str] = ()):
    c = config_lib.from_file(CONFIG)
    apply_settings(c, list(settings))
    for key in ("checkpoint_path",) + config_lib.COMPONENT_INIT_KEYS:
        c.init[key] = ""  # random weights: the timing does not depend on their values
    c.data.datasets = [dict(store_dir=store_dir, split="train", weight=1.0, name="synthetic")]
    c.train.global_batch_size = batch_size
    c.train.grad_accum_steps = 1
    if tiny:
        config_lib.use_tiny_sizes(c.model)
    return c


def build_setup(batch_size: int, args, store_dir: str):
    """(config, TrainSetup) of the benchmark at one batch size."""
    c = make_config(batch_size, args.tiny, store_dir, args.set)
    ts, _ = setup_lib.build(c, batches=iter(()), stats={})
    if not args.flax_init:  # the step's time does not depend on the values; its compile-free init saves minutes
        model = P.AnchorVLA4D(config_lib.policy_config(c.model))
        ts = dataclasses.replace(ts, init_params=lambda rng, model=model: random_params.timing_params(model, seed=0))
    return c, ts


def synthetic_batch(batch_size: int, image_size: int, horizon: int, seed: int = 0) -> dict:
    """One host batch as the data pipeline yields it (anchor = the episode's first frame)."""
    rng = np.random.default_rng(seed)
    instructions = ["put the spoon on the towel", "put carrot on plate", "stack the green block on the yellow block",
                    "put eggplant into yellow basket"]
    return {
        "instruction": np.array([instructions[i % 4] for i in range(batch_size)]),
        "anchor_image": rng.integers(0, 256, (batch_size, image_size, image_size, 3), dtype=np.uint8),
        "current_image": rng.integers(0, 256, (batch_size, image_size, image_size, 3), dtype=np.uint8),
        "state": rng.uniform(-1, 1, (batch_size, 7)).astype(np.float32),
        "action_chunk": rng.uniform(-1, 1, (batch_size, horizon, 7)).astype(np.float32),
        "action_chunk_mask": np.ones((batch_size, horizon), bool),
    }


def free_bytes(device) -> int | None:
    stats = device.memory_stats() or {}
    if "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"] - stats.get("bytes_in_use", 0))


def compiled_bytes(compiled) -> dict:
    m = compiled.memory_analysis()
    if m is None:
        return {}
    return {
        "temp_gib": m.temp_size_in_bytes / GIB,
        "argument_gib": m.argument_size_in_bytes / GIB,
        "output_gib": m.output_size_in_bytes / GIB,
        "alias_gib": m.alias_size_in_bytes / GIB,
        "generated_code_gib": m.generated_code_size_in_bytes / GIB,
    }


def measure_update(ts, shardings, state, steps: int) -> dict:
    """The optimizer half of the step alone (`training.train_step.guarded_update`: gradient norm, finite check,
    AdamW, the frozen groups kept), which does not depend on the batch size: XLA's bytes accessed for it and,
    with a device `state`, its median time on zero gradients. Frozen leaves get zero gradients inside, as
    the step's stop_gradient gives them, so their gradient buffers are never read."""

    def update(params, opt_state, grads):
        grads = jax.tree_util.tree_map(lambda g, lbl: jnp.zeros_like(g) if lbl == FROZEN else g, grads, ts.labels)
        new_params, new_opt_state, _, _ = guarded_update(ts.tx, ts.labels, params, opt_state, grads, jnp.zeros(()))
        return new_params, new_opt_state

    fn = jax.jit(update, in_shardings=(shardings.params, shardings.opt_state, shardings.params),
                 out_shardings=(shardings.params, shardings.opt_state), donate_argnums=(0, 1))
    abstract = loop.abstract_train_state(ts, shardings) if state is None else state
    grads = jax.tree_util.tree_map(lambda p, s: jax.ShapeDtypeStruct(p.shape, p.dtype, sharding=s), abstract.params,
                                   shardings.params)
    t0 = time.perf_counter()
    with jax.set_mesh(ts.mesh):
        compiled = fn.lower(abstract.params, abstract.opt_state, grads).compile()
    cost = xla_cost(compiled)
    result = {"compile_s": time.perf_counter() - t0, "xla_flops": cost["flops"],
              "xla_bytes_accessed": cost["bytes_accessed"],
              "trainable_params": ts.meta["parameter_counts"][TRAIN]}
    result["bytes_per_trainable_param"] = result["xla_bytes_accessed"] / max(result["trainable_params"], 1)
    if state is None:
        return result
    with jax.set_mesh(ts.mesh):
        zeros = jax.jit(lambda p: jax.tree_util.tree_map(jnp.zeros_like, p),
                        out_shardings=shardings.params)(state.params)
        params, opt_state = state.params, state.opt_state
        times = []
        for i in range(steps + 2):  # two warm-up calls
            t0 = time.perf_counter()
            params, opt_state = compiled(params, opt_state, zeros)
            jax.block_until_ready(params)
            if i >= 2:
                times.append(time.perf_counter() - t0)
    result["update_s"] = float(np.median(times))
    result["achieved_bytes_per_s"] = result["xla_bytes_accessed"] / result["update_s"]
    result["state"] = dataclasses.replace(state, params=params, opt_state=opt_state)  # the donated state, rebound
    return result


def profile_steps(compiled, state, batch, ts, args, batch_size: int):
    """`--profile-calls` steps under the profiler, reduced to tables in --profile's directory; (state, headline)."""
    holder = {"state": state}

    def step(_):
        holder["state"], _metrics = compiled(holder["state"], batch)
        return holder["state"]

    name = f"train_b{batch_size}"
    title = f"train step, batch {batch_size}" + (f" ({', '.join(args.set)})" if args.set else "")
    try:
        with jax.set_mesh(ts.mesh):
            summary = trace_summary.profile_calls(step, args.profile_calls, args.profile, name, title,
                                                  **trace_summary.backend_patterns())
    except Exception as e:  # noqa: BLE001 - the timing above stands; a profile that fails (memory) is reported
        state = holder["state"]
        if any(x.is_deleted() for x in jax.tree_util.tree_leaves(state)):
            state = None  # donated into the failed step: re-made where needed
        return state, {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"}
    if "error" in summary:
        return holder["state"], {"error": summary["error"]}
    classes = {r["name"]: r["share"] for r in summary["kernel_classes"]}
    return holder["state"], {"idle_share": summary["idle"]["idle_share"], "wall_ms": summary["idle"]["wall_ms"],
                             "class_shares": classes, "table": f"{name}.md"}


def is_oom(error: Exception) -> bool:
    text = str(error)
    return "RESOURCE_EXHAUSTED" in text or "Out of memory" in text or "out of memory" in text


def bracket(runs: list[dict]) -> tuple[int | None, int | None]:
    """(largest batch that ran, smallest larger batch that was refused by memory or an OOM), None where absent."""
    low = max((r["batch_size"] for r in runs if "step_s" in r), default=None)
    high = min((r["batch_size"] for r in runs if ("skipped" in r or "error" in r) and r["batch_size"] > (low or 0)),
               default=None)
    return low, high


def predict_largest_fit(runs: list[dict], multiple: int, safety: float = 0.97) -> dict | None:
    """The largest batch that the compiled memory says fits, from a straight line through the (batch, need) points.

    XLA's temporaries grow linearly in the batch (activations) over a fixed part (gradients, optimizer
    temporaries), so two compiled sizes predict the rest. `next_batch` is that prediction rounded down to
    `multiple`, if it lies strictly between the largest batch that ran and the smallest that did not (so
    the search never repeats a size); None when the bracket is already as tight as `multiple` allows.
    """
    points = {r["batch_size"]: r["need_gib"] for r in runs if "need_gib" in r}
    free = [r["free_gib_before"] for r in runs if r.get("free_gib_before") is not None]
    if len(points) < 2 or not free:
        return None
    b = np.array(sorted(points), float)
    need = np.array([points[int(x)] for x in b])
    slope, intercept = np.polyfit(b, need, 1)
    budget = min(free) * safety
    low, high = bracket(runs)
    low = low or 0
    fit = {"gib_per_sample": float(slope), "fixed_gib": float(intercept), "budget_gib": float(budget),
           "next_batch": None}
    if slope <= 0:
        return fit
    largest = int((budget - intercept) / slope) // multiple * multiple
    fit["predicted_largest"] = largest
    tried = {r["batch_size"] for r in runs}
    if largest > low and (high is None or largest < high) and largest not in tried:
        fit["next_batch"] = largest
    elif high is not None and high - low > multiple:  # the line was off: halve the bracket instead
        middle = (low + high) // 2 // multiple * multiple
        if low < middle < high and middle not in tried:
            fit["next_batch"] = middle
    return fit


def main(argv=None):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-sizes", default="32,16,8")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per batch size (after 2 warm-up steps)")
    parser.add_argument("--deadline-s", type=float, default=1e9)
    parser.add_argument("--tiny", action="store_true", help="tiny sizes, to smoke-test on a CPU")
    parser.add_argument("--flax-init", action="store_true",
                        help="initialise through the model's own init (compiles the forward pass; slow at full size) "
                             "instead of random_params.timing_params")
    parser.add_argument("--compile-only", action="store_true",
                        help="compile against abstract shapes and report the compiled memory (no state is allocated)")
    parser.add_argument("--all-sizes", action="store_true", help="time every size, not only the largest that runs")
    parser.add_argument("--fit", action="store_true",
                        help="after the sizes given, fit compiled memory against batch size and try the predicted "
                             "largest batch that fits, until the largest that ran and the smallest refused are "
                             "--fit-multiple apart")
    parser.add_argument("--fit-multiple", type=int, default=4)
    parser.add_argument("--update", action="store_true",
                        help="also time the optimizer half of the step alone (the batch-independent part) and report "
                             "XLA's bytes accessed for it; with --compile-only, only the bytes")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, repeatable (for example --set model.vlm.remat=dots)")
    parser.add_argument("--profile", default=None, metavar="DIR",
                        help="after timing a batch size, profile --profile-calls more steps and write the reduced "
                             "tables (benchmarks/trace_summary.py) into DIR")
    parser.add_argument("--profile-calls", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    device = jax.devices()[0]
    peak = peak_flops_per_device()
    results = {"device": device.device_kind, "devices": jax.device_count(), "date": time.strftime("%Y-%m-%d"),
               "jax": jax.__version__, "peak_flops_per_device": peak, "settings": args.set, "runs": []}
    store_dir = tempfile.mkdtemp(prefix="train_bench_store_")  # named by the config; never read (batches given)
    state = ts = None
    queue = [int(b) for b in args.batch_sizes.split(",") if b.strip()]  # empty: --update alone
    while queue:
        batch_size = queue.pop(0)
        if time.perf_counter() - start > args.deadline_s:
            print(f"deadline reached; batch {batch_size} not tried", flush=True)
            break
        c, ts = build_setup(batch_size, args, store_dir)
        host = synthetic_batch(batch_size, c.model.image_size, c.model.action_horizon)
        shardings = loop.train_state_shardings(ts)
        if args.compile_only:
            abstract = loop.abstract_train_state(ts, shardings)
            t0 = time.perf_counter()
            with jax.set_mesh(ts.mesh):
                compiled = loop.jit_train_step(ts, 1, shardings).lower(abstract, ts.to_device(host)).compile()
            run = {"batch_size": batch_size, "compile_s": time.perf_counter() - t0, **compiled_bytes(compiled)}
            print(f"batch {batch_size}: {json.dumps(run)}", flush=True)
            results["runs"].append(run)
            continue
        if state is None:  # the state does not depend on the batch size: made once, donated through
            t0 = time.perf_counter()
            with jax.set_mesh(ts.mesh):
                state = jax.jit(loop.fresh_state_fn(ts), out_shardings=shardings)(jax.random.PRNGKey(0))
            jax.block_until_ready(state)
            results["init_s"] = time.perf_counter() - t0
            results["state_gib"] = sum(x.nbytes for x in jax.tree_util.tree_leaves(state)) / GIB
            results["flops_per_sample"] = ts.flops_per_sample
            print(f"train state {results['state_gib']:.1f} GiB on {device.device_kind} "
                  f"(init {results['init_s']:.0f}s); {ts.flops_per_sample / 1e12:.2f} TFLOP per sample", flush=True)
        batch = ts.to_device(host)
        step_fn = loop.jit_train_step(ts, 1, shardings)
        run = {"batch_size": batch_size}
        try:
            t0 = time.perf_counter()
            with jax.set_mesh(ts.mesh):
                compiled = step_fn.lower(state, batch).compile()
            run["compile_s"] = time.perf_counter() - t0
            run.update(compiled_bytes(compiled))
            free = free_bytes(device)
            need = (run.get("temp_gib", 0) + run.get("output_gib", 0) - run.get("alias_gib", 0)) * GIB
            run["free_gib_before"] = None if free is None else free / GIB
            run["need_gib"] = need / GIB
            print(f"batch {batch_size}: compiled in {run['compile_s']:.0f}s, "
                  f"temporaries {run.get('temp_gib', 0):.1f} GiB, "
                  f"free {run['free_gib_before'] if free is not None else float('nan'):.1f} GiB", flush=True)
            if free is not None and need > free:
                run["skipped"] = "compiled memory exceeds free device memory"
                results["runs"].append(run)
                print(f"batch {batch_size}: skipped ({need / GIB:.1f} GiB needed)", flush=True)
                continue
            with jax.set_mesh(ts.mesh):
                for _ in range(2):
                    state, metrics = compiled(state, batch)
                jax.block_until_ready(state)
                times = []
                for _ in range(args.steps):
                    t0 = time.perf_counter()
                    state, metrics = compiled(state, batch)
                    jax.block_until_ready(state)
                    times.append(time.perf_counter() - t0)
            step_s = float(np.median(times))
            run.update(step_s=step_s, step_s_min=float(np.min(times)), samples_per_s=batch_size / step_s,
                       loss=float(metrics["loss"]), finite=bool(metrics["finite"]))
            run["samples_per_s_per_device"] = run["samples_per_s"] / jax.device_count()
            if peak:
                run["mfu"] = run["samples_per_s"] * ts.flops_per_sample / (peak * jax.device_count())
            stats = device.memory_stats() or {}
            if "peak_bytes_in_use" in stats:
                run["peak_gib"] = stats["peak_bytes_in_use"] / GIB
            if args.profile:
                state, run["profile"] = profile_steps(compiled, state, batch, ts, args, batch_size)
            print(f"batch {batch_size}: step {step_s * 1e3:.0f} ms, {run['samples_per_s']:.1f} samples/s, "
                  f"MFU {run.get('mfu', float('nan')):.1%}, peak {run.get('peak_gib', float('nan')):.1f} GiB, "
                  f"loss {run['loss']:.3f}", flush=True)
        except Exception as e:  # noqa: BLE001 - an OOM at one size moves on to the next
            if not is_oom(e):
                raise
            run["error"] = str(e).splitlines()[0][:300]
            print(f"batch {batch_size}: out of memory ({run['error'][:120]})", flush=True)
            if state is not None and any(x.is_deleted() for x in jax.tree_util.tree_leaves(state)):
                state = None  # donated into the failed call: re-made for the next size
        results["runs"].append(run)
        if args.fit and not queue:
            predicted = predict_largest_fit(results["runs"], args.fit_multiple)
            if predicted is not None:
                results["fit"] = predicted
                print(f"memory fit: {json.dumps(predicted)}", flush=True)
                if predicted["next_batch"] is not None:
                    queue.append(predicted["next_batch"])
        if args.out:
            with open(args.out, "w") as f:
                json.dump(results, f, indent=2)
        if "step_s" in run and not (args.all_sizes or args.fit):
            break  # sizes go largest first: the first that runs is the largest that fits
    if args.update:
        if ts is None:  # no batch sizes: the update alone (it does not depend on the batch size)
            _, ts = build_setup(1, args, store_dir)
            shardings = loop.train_state_shardings(ts)
        if state is None and not args.compile_only:  # no size ran, or the last failed with the state donated
            with jax.set_mesh(ts.mesh):
                state = jax.jit(loop.fresh_state_fn(ts), out_shardings=shardings)(jax.random.PRNGKey(0))
        update = measure_update(ts, shardings, None if args.compile_only else state, args.steps)
        state = update.pop("state", state)
        results["update"] = update
        line = f"optimizer update alone: XLA reads and writes {update['xla_bytes_accessed'] / 1e9:.1f} GB " \
               f"({update['bytes_per_trainable_param']:.1f} bytes per trainable parameter)"
        if "update_s" in update:
            line += f", {update['update_s'] * 1e3:.1f} ms ({update['achieved_bytes_per_s'] / 1e12:.2f} TB/s)"
        print(line, flush=True)
    results["largest_batch_run"], results["smallest_batch_refused"] = bracket(results["runs"])
    timed = [(r["batch_size"], r["step_s"]) for r in results["runs"] if "step_s" in r]
    if len({b for b, _ in timed}) >= 2:  # step = fixed (optimizer update, launch) + per sample (forward/backward)
        per_sample, fixed = np.polyfit([b for b, _ in timed], [t for _, t in timed], 1)
        results["step_fit"] = {"fixed_ms": float(fixed * 1e3), "per_sample_ms": float(per_sample * 1e3)}
        print(f"step time fit: {fixed * 1e3:.0f} ms fixed + {per_sample * 1e3:.1f} ms per sample", flush=True)
    print(json.dumps(results, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    return 0 if args.compile_only or any("step_s" in r for r in results["runs"]) else 1


if __name__ == "__main__":
    sys.exit(main())
