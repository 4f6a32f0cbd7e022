"""Wall time of the full closed-loop evaluation with a full-size AnchorVLA4D: 4 tasks x 24 canonical
episodes, 120 steps, one policy call per step (the paper's protocol), 224x224 camera, all 96 episodes in
one batch on one accelerator.

    PYTHONPATH=. python benchmarks/eval_full_gpu.py [--out f.json] [--repeat]
    PYTHONPATH=. python benchmarks/eval_full_gpu.py --opt flash,precast,unscan   # the inference layouts
                                                                                 # (docs/benchmarks.md)
    PYTHONPATH=. python benchmarks/eval_full_gpu.py --tiny --episodes 1 --max-steps 4 --image-size 56   # CPU smoke test

It goes through `eval.py`'s own `run_evaluation` (same env, rollout loop, metrics, table and JSON) with a
`PolicyRuntime` built from random weights (`configs/bridge_anchor4d.py`, bf16 compute, fp32 weights as a
training checkpoint restores them) instead of one restored from disk; the restore itself is not timed.
Compilation (env reset and step, the policy's jitted call, at the evaluation's batch size) is done first on a
throw-away batch and reported apart (`--no-warmup` times it inside the evaluation instead); `--repeat` runs the
evaluation a second time.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
import time

import jax
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.evaluation import cli
from anchorvla_jax.evaluation.model_runtime import PolicyRuntime
from anchorvla_jax.inference.checkpoints import PolicyBundle
from anchorvla_jax.inference.policy import Policy, PolicyOptions
from anchorvla_jax.models import policy as P
from anchorvla_jax.models import random_params
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import prompts as prompts_lib

CONFIG = os.path.join(os.path.dirname(__file__), "..", "configs", "bridge_anchor4d.py")


def bridge_like_statistics() -> dict:
    """Bounds that map the normalised [-1, 1] actions to small end-effector deltas (BridgeData V2's
    q01 / q99 are about +-0.03 m and +-0.1 rad); the gripper spans 0..1."""
    act = {"q01": [-0.03] * 3 + [-0.1] * 3 + [0.0], "q99": [0.03] * 3 + [0.1] * 3 + [1.0]}
    state = {"q01": [-0.5] * 6 + [0.0], "q99": [0.5] * 6 + [1.0]}
    return {"action": act, "state": state}


def warm_up(env, runtime, batch_size: int) -> float:
    """Compiles what the evaluation runs (env reset and step, the policy call) at its batch size, on a
    throw-away episode batch; returns the seconds it took."""
    t0 = time.perf_counter()
    task_ids = np.arange(batch_size, dtype=np.int32) % 4
    episode_ids = np.arange(batch_size, dtype=np.int32) // 4 % 24
    state = env.reset(jax.random.PRNGKey(12345), episode_ids, task_ids)
    memory = runtime.initial_memory(task_ids, jax.random.split(jax.random.PRNGKey(1), batch_size))
    observation = {"image": state.obs.get("image"), "state": state.obs["state"], "env_state": state}
    actions, memory = runtime.act(observation, memory)
    memory = runtime.observe(observation, memory)
    jax.block_until_ready(env.step(state, actions[:, 0]))
    return time.perf_counter() - t0


def main(argv=None):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=24)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--repeat", action="store_true", help="run the evaluation a second time")
    parser.add_argument("--no-warmup", action="store_true",
                        help="time the first evaluation cold (compilation included) instead of compiling first")
    parser.add_argument("--flax-init", action="store_true",
                        help="initialise through the model's own init (compiles the forward pass; slow at full size)")
    parser.add_argument("--tiny", action="store_true", help="tiny model sizes, to smoke-test on a CPU")
    parser.add_argument("--tokenizer", default="",
                        help="'byte' or a tokenizer directory (python -m anchorvla_jax.weights.qwen_tokenizer "
                             "--out DIR); the prompt length is derived from it (default: the byte tokenizer)")
    parser.add_argument("--no-anchor-cache", action="store_true",
                        help="recompute the anchor's ViT embeddings and decoder prefix every step "
                             "(eval.py --no-anchor-cache)")
    parser.add_argument("--out", default=None, help="summary JSON (the per-episode results go next to it)")
    parser.add_argument("--opt", default="", help="comma-separated inference options applied to the training-layout "
                        f"weights before the runtime is built: {', '.join(config_lib.INFERENCE_LAYOUTS)} "
                        "(training.config.with_inference_layouts)")
    args = parser.parse_args(argv)
    options = [o for o in args.opt.split(",") if o]
    c = config_lib.from_file(CONFIG)
    if args.tiny:
        config_lib.use_tiny_sizes(c.model)
    for key in ("checkpoint_path",) + config_lib.COMPONENT_INIT_KEYS:
        c.init[key] = ""  # random weights: the timing does not depend on their values
    c.tokenizer = args.tokenizer
    base_policy, prompts = prompts_lib.policy_and_prompts(c)
    c.model.prompt_length = base_policy.prompt_length  # the inference layouts below keep the resolved length
    training_model = P.AnchorVLA4D(base_policy)
    try:
        c = config_lib.with_inference_layouts(c, options)
    except ValueError as e:
        raise SystemExit(f"--opt: {e}") from None
    t0 = time.perf_counter()
    # The weights as a training checkpoint restores them (scanned stacks, float32), then laid out for --opt; the
    # timing does not depend on their values.
    params = random_params.benchmark_params(training_model, seed=0, flax_init=args.flax_init)
    params = P.inference_params(params, config_lib.policy_config(c.model), options)
    jax.block_until_ready(params)
    init_s = time.perf_counter() - t0
    def make_runtime(cache: bool):
        options = PolicyOptions(cache_anchor_embeddings=cache, cache_anchor_prefix=cache)
        bundle = PolicyBundle(c, params, bridge_like_statistics(), "random-init (configs/bridge_anchor4d.py)",
                              tokenizer=prompts.tokenizer)
        return PolicyRuntime(Policy(bundle, options))

    runtime = make_runtime(not args.no_anchor_cache)
    out_json = args.out or "/tmp/eval_full_gpu.json"
    eval_args = cli.parse_args([
        "--episodes", str(args.episodes), "--seeds", "0", "--max-steps", str(args.max_steps),
        "--image-size", str(args.image_size), "--output", out_json.replace(".json", "_episodes.json"),
        "--label", "anchor4d-random",  # progress bar on: a run cut off by its time limit shows how far it got
    ])
    summary = {"device": jax.devices()[0].device_kind, "date": time.strftime("%Y-%m-%d"), "jax": jax.__version__,
               "inference_options": options,
               "params": P.layers.count_params(params), "init_s": init_s, "episodes": 4 * args.episodes,
               "max_steps": args.max_steps, "image_size": args.image_size, "runtime": runtime.describe(), "runs": []}
    from anchorvla_jax.evaluation import rollout

    env = rollout.make_env(args.image_size, args.max_steps)
    if not args.no_warmup:
        try:
            summary["warmup_s"] = warm_up(env, runtime, 4 * args.episodes)
        except Exception as e:  # the GPU time is scarce: a failing cached path still leaves the uncached figure
            if not runtime.policy.caches_anchor:
                raise
            summary["cached_path_error"] = f"{type(e).__name__}: {str(e)[:500]}"
            print(f"the cached runtime failed ({summary['cached_path_error']}); timing the uncached one", flush=True)
            runtime = make_runtime(False)
            summary["runtime"] = runtime.describe()
            summary["warmup_s"] = warm_up(env, runtime, 4 * args.episodes)
        print(f"warm-up (compiling env reset, env step and the policy call at batch {4 * args.episodes}): "
              f"{summary['warmup_s']:.1f} s", flush=True)
    for attempt in range(2 if args.repeat else 1):
        runtime.latencies.clear()
        text = io.StringIO()
        t0 = time.perf_counter()
        results = cli.run_evaluation(eval_args, out=text, env=env, policy=runtime)
        wall = time.perf_counter() - t0
        lat = results["summary"]["latency"]
        run = {"compiled_before": attempt > 0 or not args.no_warmup, "wall_s": wall,
               "rollout_wall_s": results["summary"]["wall_s"],
               "policy_calls": lat["calls"], "policy_first_call_s": lat["first_call_s"],
               "policy_median_s": lat["median_s"], "policy_total_s": float(np.sum(runtime.latencies)),
               "episodes": len(results["episodes"])}
        summary["runs"].append(run)
        print(text.getvalue(), flush=True)
        print(f"run {attempt + 1} ({'compiled' if run['compiled_before'] else 'cold'}): {run['episodes']} episodes x "
              f"{args.max_steps} steps in {wall:.1f} s (rollout {run['rollout_wall_s']:.1f} s; policy "
              f"{run['policy_total_s']:.1f} s over "
              f"{run['policy_calls']} calls, median {run['policy_median_s'] * 1e3:.0f} ms, first "
              f"{run['policy_first_call_s']:.1f} s)", flush=True)
        with open(out_json, "w") as f:
            json.dump(summary, f, indent=2)
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
