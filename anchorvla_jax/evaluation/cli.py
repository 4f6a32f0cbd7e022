"""`python eval.py ...`: argument parsing and the one function it calls (`run_evaluation`)."""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Sequence

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.evaluation.videos import VIDEO_SELECTIONS
from anchorvla_jax import sim
from anchorvla_jax.sim import tasks as tasks_lib

DESCRIPTION = """Closed-loop evaluation on the four SimplerEnv WidowX Bridge tasks in the simulator (MuJoCo's C engine
on CPU hosts, MJX on accelerators: --backend).

  python eval.py --config configs/sim_tiny.py --checkpoint runs/sim_tiny
  python eval.py --policy expert --episodes 24 --seeds 0          # the scripted expert (no checkpoint)
  python eval.py --checkpoint runs/sim_tiny --occlusion target    # the occlusion stress: the target hidden after
                                                                  # the first frame (the anchor)
  python eval.py --compare a.json b.json --output compare.png     # success per task side by side
"""


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = ArgumentParser(description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="experiment config file (configs/*.py); optional: the checkpoint holds its config")
    p.add_argument("--checkpoint", help="a training workdir, its checkpoints/ dir or a checkpoints/<step>/ dir, or "
                                        "a policy directory written by `python -m anchorvla_jax.inference.export`")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--policy", choices=("model", "expert", "random"), default="model")
    p.add_argument("--tasks", default="all", help="'all' or comma-separated task names (widowx_...)")
    p.add_argument("--episodes", type=int, default=24,
                   help="episodes per task: SimplerEnv's canonical layouts 0..23 (more needs --random-layouts)")
    p.add_argument("--random-layouts", action="store_true",
                   help="allow --episodes above 24: episodes 24.. get random layouts drawn from the seed")
    p.add_argument("--max-steps", type=int, default=None,
                   help="the same step limit for every task (the paper: 120); default (or 0): SimplerEnv's per-task "
                        "limits, 60 / 60 / 60 / 120")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (policy sampling noise, random layouts)")
    p.add_argument("--batch-size", type=int, default=0, help="envs per batch (0: all episodes in one batch)")
    p.add_argument("--backend", choices=("auto",) + sim.BACKENDS, default="auto",
                   help="the simulator's physics: MuJoCo's C engine on a thread pool, or MJX (auto: mujoco on a CPU "
                        "host, else mjx); both run the same scene, controller and success rules")
    p.add_argument("--occlusion", default="none", metavar="{" + ",".join(sim.OCCLUSIONS) + "}",
                   help="the occlusion stress: 'target' hides each task's target (towel, plate, yellow cube, the "
                        "sink's basket) from every frame after the first, which the anchor keeps; physics and "
                        "success rules unchanged (default: none, SimplerEnv's tasks)")
    p.add_argument("--image-size", type=int, default=0,
                   help="camera resolution (0: the config's sim_demos.image_size, else the model's image size)")
    p.add_argument("--execute-steps", type=int, default=1, help="actions executed per policy call (k)")
    p.add_argument("--temporal-ensemble", action="store_true", help="ACT-style temporal ensembling (k = 1)")
    p.add_argument("--ensemble-weight", type=float, default=0.01)
    p.add_argument("--num-inference-steps", type=int, default=0, help="DDIM steps (0: the config's)")
    p.add_argument("--anchor-refresh-threshold", type=float, default=None,
                   help="replace the anchor by the current frame when their mean |pixel difference| (0..255) "
                        "exceeds this")
    p.add_argument("--dataset-name", default=None, help="whose normalisation statistics un-normalise the actions")
    p.add_argument("--tokenizer", default=None,
                   help="the checkpoint's tokenizer directory when its run's copy (<workdir>/tokenizer) is not "
                        "found; refused unless it is the tokenizer the checkpoint recorded")
    p.add_argument("--no-anchor-cache", action="store_true",
                   help="recompute the anchor's ViT embeddings and the decoder's prefix every step, as the reference "
                        "does (the cached path is exact; this is for checking it)")
    p.add_argument("--output", default="results.json", help="per-episode results and the summary (JSON)")
    p.add_argument("--video-dir", default=None, help="one GIF per episode and one contact sheet per task")
    p.add_argument("--videos", choices=VIDEO_SELECTIONS, default="all",
                   help="with --video-dir: a GIF of every episode, or of each task's first success and first failure")
    p.add_argument("--label", default=None, help="row label in the table (default: the policy / checkpoint)")
    p.add_argument("--compare", nargs="+", default=None, metavar="RESULTS_JSON",
                   help="plot success per task of several result files side by side (to --output, a .png)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    problems = argument_problems(args)
    if problems:  # before anything is built or compiled; argparse prints the usage and exits with status 2
        p.error("\n  ".join(problems))
    return args


class ArgumentError(ValueError):
    """eval.py's arguments do not make sense (the message names each bad one)."""


def argument_problems(args: argparse.Namespace) -> list[str]:
    """Every bad argument, each named with what it must be (empty when all are good)."""
    problems = []

    def at_least(name: str, minimum: int | float, allowed_none: bool = False):
        value = getattr(args, name)
        if value is None and allowed_none:
            return
        if value is None or not math.isfinite(value) or value < minimum:
            problems.append(f"--{name.replace('_', '-')} {value}: must be a number >= {minimum}")

    if args.compare:
        problems += [f"--compare: {path} does not exist" for path in args.compare if not pathlib.Path(path).is_file()]
        return problems
    at_least("episodes", 1)
    if args.episodes > tasks_lib.NUM_CANONICAL_EPISODES and not getattr(args, "random_layouts", False):
        problems.append(f"--episodes {args.episodes}: SimplerEnv has {tasks_lib.NUM_CANONICAL_EPISODES} canonical "
                        "layouts per task; pass --random-layouts to run the episodes past them on random layouts "
                        "drawn from the seed, or ask for at most 24")
    at_least("max_steps", 0, allowed_none=True)
    at_least("batch_size", 0)
    at_least("image_size", 0)
    at_least("execute_steps", 1)
    at_least("num_inference_steps", 0)
    at_least("step", 0, allowed_none=True)
    at_least("ensemble_weight", 0)
    at_least("anchor_refresh_threshold", 0, allowed_none=True)
    occlusion = getattr(args, "occlusion", "none")
    if occlusion not in sim.OCCLUSIONS:
        problems.append(f"--occlusion {occlusion!r}: must be one of {', '.join(sim.OCCLUSIONS)} ('target' hides each "
                        "task's target after the first frame)")
    if args.temporal_ensemble and args.execute_steps != 1:
        problems.append(f"--temporal-ensemble with --execute-steps {args.execute_steps}: ensembling averages a "
                        "prediction for every step, so it needs --execute-steps 1")
    try:
        seeds = seed_list(args.seeds)
    except ValueError as error:
        problems.append(str(error))
    else:
        if not seeds:
            problems.append(f"--seeds {args.seeds!r} names no seed (give comma-separated integers, e.g. 0,1,2)")
    try:
        if not task_list(args.tasks):
            problems.append(f"--tasks {args.tasks!r} names no task ('all' or comma-separated names)")
    except ValueError as error:
        problems.append(f"--tasks: {error}")
    for name in ("checkpoint", "config", "tokenizer"):
        path = getattr(args, name)
        if path and not pathlib.Path(path).exists():
            problems.append(f"--{name} {path} does not exist")
    if is_policy_export(args.checkpoint):
        for name in ("step", "tokenizer"):
            if getattr(args, name) is not None:
                problems.append(f"--{name} with --checkpoint {args.checkpoint}, a policy export: an export holds one "
                                "step and its own tokenizer")
    if args.output and pathlib.Path(args.output).is_dir():
        problems.append(f"--output {args.output} is a directory; give the results file's path (e.g. results.json)")
    return problems


def seed_list(text: str) -> list[int]:
    parts = [part.strip() for part in str(text).split(",") if part.strip()]
    try:
        seeds = [int(part) for part in parts]
    except ValueError:
        raise ValueError(f"--seeds {text!r}: not comma-separated integers") from None
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"--seeds {text!r} repeats a seed (its episodes would count twice in the interval)")
    return seeds


def task_list(text: str) -> list[int]:
    if text == "all":
        return list(range(tasks_lib.NUM_TASKS))
    return [tasks_lib.task_id(t.strip()) for t in text.split(",") if t.strip()]


def build_policy(args, env=None):
    # deferred (here and below): `--help` and argument errors answer before jax and the simulator load
    from anchorvla_jax.evaluation import baselines
    from anchorvla_jax.evaluation.model_runtime import PolicyRuntime
    from anchorvla_jax.inference.policy import PolicyOptions

    if args.policy == "expert":
        return baselines.ExpertPolicy(env)
    if args.policy == "random":
        return baselines.RandomPolicy()
    if not args.checkpoint:  # parse_args refuses this; a Namespace built elsewhere may not have been checked
        raise ValueError("--policy model needs --checkpoint (a workdir or a checkpoints/<step> directory)")
    options = PolicyOptions(
        execute_steps=args.execute_steps, temporal_ensemble=args.temporal_ensemble,
        ensemble_weight=args.ensemble_weight,
        anchor_refresh_threshold=args.anchor_refresh_threshold, num_inference_steps=args.num_inference_steps or None,
        dataset_name=args.dataset_name, cache_anchor_embeddings=not args.no_anchor_cache,
        cache_anchor_prefix=not args.no_anchor_cache,
    )
    if is_policy_export(args.checkpoint):
        return PolicyRuntime.from_pretrained(args.checkpoint, options)
    return PolicyRuntime.from_checkpoint(args.checkpoint, options, step=args.step, tokenizer=args.tokenizer)


def is_policy_export(path) -> bool:
    """A directory `inference.export` wrote (its policy.json), not a training run."""
    return bool(path) and (pathlib.Path(path) / "policy.json").is_file()


def camera_size(args, policy, config) -> int:
    if args.image_size:
        return args.image_size
    if config is not None and config.data.sim_demos.image_size:
        return int(config.data.sim_demos.image_size)
    if getattr(policy, "config", None) is not None:
        return int(policy.config.image_size)
    if config is not None:
        return int(config.model.image_size)
    return 224


def run_evaluation(args: argparse.Namespace, out=sys.stdout, env=None, policy=None) -> dict:
    """Everything `eval.py` does; returns the results dict that was written to `--output`. `env` (tests):
    an already compiled `BridgeEnv` to use instead of building one from `--image-size` / `--max-steps`.
    `policy` (benchmarks, tests): an already built `PolicyRuntime` to use instead of `--checkpoint`."""
    problems = argument_problems(args)  # a Namespace that did not come through parse_args (benchmarks, tests)
    if not args.compare and policy is None and args.policy == "model" and not args.checkpoint:  # or bring a policy
        problems.append("--policy model (the default) needs --checkpoint (a workdir or a checkpoints/<step> "
                        "directory), or use --policy expert / random")
    if problems:
        raise ArgumentError("bad arguments:\n  " + "\n  ".join(problems))
    if args.compare:
        return run_compare(args, out)
    # deferred: the arguments are checked before jax loads
    from anchorvla_jax.evaluation import metrics, rollout, videos
    from anchorvla_jax.training import config as config_lib

    config = config_lib.from_file(args.config) if args.config else None
    warnings = []
    if policy is not None:
        config = config if config is not None else policy.experiment_config
    elif args.policy == "model":
        policy = build_policy(args)
        config = config if config is not None else policy.experiment_config
        if args.config:
            from_file = config_lib.model_dict(config_lib.from_file(args.config))
            saved = config_lib.model_dict(policy.experiment_config)
            if from_file != saved:
                warnings.append(f"the model section of {args.config} differs from the checkpoint's; "
                                "the checkpoint's is used")
    if env is None:
        env = rollout.make_env(camera_size(args, policy, config), args.max_steps or None, backend=args.backend,
                               occlusion=getattr(args, "occlusion", "none"))
    elif env.config.occlusion != getattr(args, "occlusion", "none"):
        raise ArgumentError(f"--occlusion {args.occlusion!r}, but the env given was built with occlusion "
                            f"{env.config.occlusion!r}")
    size = env.config.image_width
    max_steps = env.config.max_episode_steps
    if policy is None:
        policy = build_policy(args, env)
    seeds = seed_list(args.seeds)
    task_ids = task_list(args.tasks)
    result = rollout.evaluate(env, policy, task_ids, args.episodes, seeds, args.batch_size or None,
                              record_frames=bool(args.video_dir), progress=not args.no_progress,
                              random_layouts=getattr(args, "random_layouts", False))
    summary = metrics.summarize(result["episodes"])
    summary["latency"] = policy.latency_summary()
    summary["wall_s"] = result["wall_s"]
    from_checkpoint = args.policy == "model" and args.checkpoint
    label = args.label or (pathlib.Path(args.checkpoint).name if from_checkpoint else args.policy)
    described = policy.describe()
    if summary["invalid_episodes"]:
        warnings.append(f"{summary['invalid_episodes']} of {summary['episodes']} episodes ended invalid (non-finite "
                        "actions or a blown-up simulation) and count as failures; the table's 'invalid' row has them "
                        "per task")
    if described.get("prompt_truncated"):
        warnings.append(f"{described['prompt_truncated']} episodes' instructions were cut to the prompt length "
                        f"{described['prompt_length']}: {described['truncated_instructions']}")
    settings = {
        "policy": described, "label": label, "tasks": [tasks_lib.TASK_NAMES[t] for t in task_ids],
        "episodes": args.episodes, "seeds": seeds, "max_steps": max_steps or "per-task", "image_size": size,
        "backend": env.backend, "occlusion": env.config.occlusion,
        "batch_size": args.batch_size or len(result["episodes"]),
        "interval": "Wilson score, 95%, over episodes x seeds",
        "config": args.config,
    }
    results = {"settings": settings, "summary": summary, "episodes": result["episodes"], "warnings": warnings}
    for w in warnings:
        print(f"warning: {w}", file=out)
    if env.config.occlusion != "none":
        print(f"occlusion stress: the {env.config.occlusion} hidden from step {env.config.occlusion_start_step} on "
              "(the first frame, the anchor, shows it)", file=out)
    print(metrics.format_table(summary, label), file=out)
    print("", file=out)
    print(metrics.format_retries(summary, label), file=out)
    print(metrics.format_latency(summary["latency"]), file=out)
    print(f"{len(result['episodes'])} episodes in {result['wall_s']:.1f} s", file=out)
    if args.video_dir:
        written = videos.write_videos(result["episodes"], result["frames"], args.video_dir, args.videos)
        results["videos"] = [str(p) for p in written]
        print(f"wrote {len(written)} videos / contact sheets to {args.video_dir}", file=out)
    if args.output:
        path = pathlib.Path(args.output)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=1))
        print(f"wrote {path}", file=out)
    return results


def run_compare(args, out=sys.stdout) -> dict:
    # deferred: comparing result files needs no jax
    from anchorvla_jax.evaluation import charts, metrics

    results = [json.loads(pathlib.Path(p).read_text()) for p in args.compare]
    labels = [r.get("settings", {}).get("label") or pathlib.Path(p).stem for r, p in zip(results, args.compare)]
    for r, label in zip(results, labels):
        print(metrics.format_table(r["summary"], label), file=out)
        print("", file=out)
    pairs = []
    if len(results) > 1:
        print("Differences of the average success (later file - earlier file), trials matched by task, episode, seed:",
              file=out)
        for i in range(len(results)):
            for j in range(i + 1, len(results)):
                if "episodes" not in results[i] or "episodes" not in results[j]:
                    print(f"  {labels[j]} - {labels[i]}: no per-episode results in one of the files", file=out)
                    continue
                c = metrics.paired_comparison(results[j]["episodes"], results[i]["episodes"])
                pairs.append({"first": labels[j], "second": labels[i], **c})
                print("  " + metrics.format_difference(c, labels[j], labels[i]), file=out)
    target = args.output if args.output and args.output.endswith(".png") else "compare.png"
    path = charts.comparison_plot(results, labels, target)
    print(f"wrote {path}", file=out)
    return {"plot": str(path), "labels": labels, "differences": pairs}


def main(argv: Sequence[str] | None = None) -> int:
    # deferred: compile_cache imports jax, and `--help` stays fast without it
    from anchorvla_jax.compile_cache import enable_compile_cache
    from anchorvla_jax.logs import quiet_library_logs

    args = parse_args(argv)
    # The console shows the progress bars, the tables and the project's messages; library INFO lines go beside
    # the results (results.json -> results.log).
    quiet_library_logs(pathlib.Path(args.output or "results.json").with_suffix(".log"))
    enable_compile_cache()
    try:
        run_evaluation(args)
    except ArgumentError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0
