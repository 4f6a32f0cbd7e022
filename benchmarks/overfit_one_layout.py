"""The ladder's overfit rung (issue 19): one task, one layout, a few expert demonstrations of it; train the embedded
default's tiny model on them until it reproduces them, then run it closed-loop on that same layout.

    python benchmarks/overfit_one_layout.py --task widowx_spoon_on_towel --episode 0 --demos 8 --steps 1000 \
        --workdir runs/overfit_spoon

A debugging experiment, not an evaluation: it trains on one layout and evaluates on that same layout (by default
canonical layout `--episode` of the task, so that eval's rollout places it without new code), to tell bugs in the
loop (normalisation, action conversion, chunk execution, gripper mapping, preprocessing) from a lack of data. No
setting of the embedded default is chosen from its closed-loop result on a canonical layout.
Prints the open-loop errors on the training demonstrations and the closed-loop success over `--trials` policy
seeds, and writes both to WORKDIR/overfit.json.
"""

from __future__ import annotations

import argparse
import io
import json
import pathlib
import time

import jax
import numpy as np

from anchorvla_jax.arguments import ArgumentParser


def collect_one_layout(task: int, episode_id: int, demos: int, image_size: int, noise: float, seed: int):
    from anchorvla_jax.sim import collect, env as env_lib, expert

    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=True, image_width=image_size, image_height=image_size))
    task_ids = np.full((demos,), task)
    out, rng = [], jax.random.PRNGKey(seed)
    for _ in range(10):
        rng, key = jax.random.split(rng)
        state, (records, actions, done_before) = expert.rollout(
            env, key, np.full((demos,), episode_id), task_ids, noise, record_fn=collect._record_with_phase)
        records, actions, done_before = jax.device_get((records, actions, done_before))
        success = np.asarray(state.metrics["success"])
        layouts = np.asarray(state.info["layout"])
        for b in range(demos):
            if not success[b] or len(out) >= demos:
                continue
            length = int((~done_before[:, b]).sum())
            retreat = np.where(records["phase"][:, b] == expert.RETREAT)[0]
            if retreat.size:
                length = min(length, int(retreat[0]) + collect.TAIL_STEPS_AFTER_RELEASE)
            out.append({"task": task, "image": records["image"][:length, b],
                        "state": records["state"][:length, b].astype(np.float32),
                        "action": collect.bridge_action(actions[:length, b]), "success": True, "layout": layouts[b]})
        if len(out) >= demos:
            return out
    raise RuntimeError(f"the expert succeeded only {len(out)} times on this layout")


def main(argv=None):
    from anchorvla_jax.evaluation import metrics, open_loop, rollout
    from anchorvla_jax.evaluation.model_runtime import PolicyRuntime
    from anchorvla_jax.inference.policy import PolicyOptions
    from anchorvla_jax.sim import collect, tasks
    from anchorvla_jax.training import config as config_lib
    from anchorvla_jax.training.run import train

    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="configs/sim_tiny.py")
    p.add_argument("--task", default="widowx_spoon_on_towel")
    p.add_argument("--episode", type=int, default=0, help="canonical layout id of the task")
    p.add_argument("--demos", type=int, default=8)
    p.add_argument("--noise", type=float, default=0.5)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--trials", type=int, default=8, help="closed-loop episodes (policy seeds) on the layout")
    p.add_argument("--execute-steps", type=int, default=1)
    p.add_argument("--workdir", default="runs/overfit")
    p.add_argument("--set", action="append", default=[], help="config override a.b=value (repeatable)")
    args = p.parse_args(argv)

    task = tasks.task_id(args.task)
    c = config_lib.from_file(args.config)
    workdir = pathlib.Path(args.workdir)
    c.train.workdir = str(workdir)
    c.train.total_steps = args.steps
    c.train.checkpoint_every = args.steps
    c.data.sim_demos.out_dir = str(workdir / "sim_demos")
    c.data.sim_demos.tasks = args.task
    c.data.sim_demos.episodes_per_task = args.demos
    for item in args.set:
        key, value = item.split("=", 1)
        exec(f"c.{key} = {value}")  # a Python literal: --set optimizer.learning_rate=3e-4
    size = int(c.data.sim_demos.image_size)
    t0 = time.perf_counter()
    rlds_dir = workdir / "sim_demos" / "rlds"
    if not (workdir / "sim_demos" / "collect_settings.json").exists():
        demos = collect_one_layout(task, args.episode, args.demos, size, args.noise, seed=1)
        collect.write_dataset(demos, rlds_dir)
        # The settings prepare_sim_demos compares with, so that it uses these demonstrations.
        (workdir / "sim_demos" / "collect_settings.json").write_text(json.dumps(
            {"tasks": c.data.sim_demos.tasks, "episodes_per_task": int(args.demos), "image_size": size,
             "seed": int(c.data.seed)}))
    t_collect = time.perf_counter() - t0
    summary = train(c)
    t_train = time.perf_counter() - t0 - t_collect

    from PIL import Image

    from anchorvla_jax.data import rlds

    version = next(rlds_dir.glob("*/*/dataset_info.json")).parent
    demos = []
    for ep in rlds.RldsDataset(version).iter_episodes("train", ["image_0"]):
        s = ep["steps"]
        frames = [np.asarray(Image.open(io.BytesIO(bytes(f))).convert("RGB")) for f in s["observation"]["image_0"]]
        demos.append({"task": task, "image": np.stack(frames),
                      "state": np.asarray(s["observation"]["state"], np.float32),
                      "action": np.asarray(s["action"], np.float32), "layout": np.zeros(6)})
    runtime = PolicyRuntime.from_checkpoint(workdir, PolicyOptions(execute_steps=args.execute_steps))
    report = open_loop.run(None, [task], 0, 0, 0.0, episodes=demos, runtime=runtime)
    print("open loop on the training demonstrations (JPEG-decoded frames, as training read them):")
    print(open_loop.format_report(report))
    env = rollout.make_env(size, None)
    result = rollout.evaluate(env, runtime, [task], 1, list(range(args.trials)), progress=False)
    result["episodes"] = [dict(e, episode_id=args.episode) for e in result["episodes"]]
    summary_eval = metrics.summarize(result["episodes"])
    print(metrics.format_table(summary_eval, f"overfit {args.task}#{args.episode}"))
    switches = [e["retries"] for e in result["episodes"]]
    print("closed-loop retries per episode:", switches, "grasp:", [e["grasp"] for e in result["episodes"]])
    out = {"args": vars(args), "train": summary, "open_loop": report, "closed_loop": summary_eval,
           "episodes": result["episodes"], "collect_s": t_collect, "train_s": t_train}
    (workdir / "overfit.json").write_text(json.dumps(out, indent=1, default=str))


if __name__ == "__main__":
    main()
