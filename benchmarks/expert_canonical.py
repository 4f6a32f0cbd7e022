"""The scripted expert on all 4 x 24 canonical SimplerEnv episodes (physics only), by the env's own rule, on one or both
physics backends.

    PYTHONPATH=. python benchmarks/expert_canonical.py [--backends mujoco] [--min-rate 0.9]
    PYTHONPATH=. python benchmarks/expert_canonical.py --backends mujoco,mjx --min-agreement 0.95 --out expert96.json
    PYTHONPATH=. python benchmarks/expert_canonical.py --backends mujoco --baselines

`--baselines` also runs two policies that never grasp on the same episodes and backends, the push-only policy
(`expert.pusher_action`) and the random policy (`evaluation.baselines.RandomPolicy`, seed 0), and prints their
success per task (issue 17's acceptance: 0 of 24 on every task; reported, not enforced).

Prints the success, grasp and retry rates per task and backend and exits 1 when any task's success is below
`--min-rate` (the simulation issue's acceptance: 90%) or, with two backends, when the share of episodes whose final
success is the same on both is below `--min-agreement` (the C-engine issue's acceptance: 95%). The C engine takes
well under a minute on two CPU cores, MJX about 15 minutes there.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax import sim
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import expert, tasks


def run_backend(backend: str, episode_ids: np.ndarray, task_ids: np.ndarray) -> dict:
    t0 = time.perf_counter()
    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=False, backend=backend))
    final, _ = expert.rollout(env, jax.random.PRNGKey(0), episode_ids, task_ids)
    final = jax.device_get(final)
    wall = time.perf_counter() - t0
    m = final.metrics
    rows = {}
    for t in range(tasks.NUM_TASKS):
        mine = task_ids == t
        rows[tasks.TASK_NAMES[t]] = {
            "success": float(m["success"][mine].mean()),
            "grasp": float(m["grasp"][mine].mean()),
            "mean_retries": float(m["retries"][mine].mean()),
            "invalid": int(m["invalid"][mine].sum()),
            "failed_episodes": [int(e) for e in np.where(~m["success"][mine])[0]],
        }
    return {"tasks": rows, "wall_s": wall, "success": [bool(s) for s in m["success"]]}


def run_baseline(backend: str, policy: str, episode_ids: np.ndarray, task_ids: np.ndarray) -> dict:
    from anchorvla_jax.evaluation import baselines  # deferred: only --baselines drives the evaluation's policy

    t0 = time.perf_counter()
    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=False, backend=backend))
    state = env.reset(jax.random.PRNGKey(0), episode_ids, task_ids)
    if policy == "push":
        memory = expert.init_pusher(len(task_ids))
    else:
        random_policy = baselines.RandomPolicy()
        memory = random_policy.initial_memory(task_ids, jax.random.split(jax.random.PRNGKey(0), len(task_ids)))
    step = env.step if not env.jittable else jax.jit(env.step)
    for _ in range(env.trace_length):
        if policy == "push":
            actions, memory = expert.pusher_action(env, state, memory)
        else:
            actions, memory = random_policy.act({"env_state": state}, memory)
            actions = actions[:, 0]
        state = step(state, actions)
    m = jax.device_get(state.metrics)
    rows = {tasks.TASK_NAMES[t]: {"successes": int(m["success"][task_ids == t].sum()),
                                  "ever_success": int(m["ever_success"][task_ids == t].sum()),
                                  "episodes": int((task_ids == t).sum())} for t in range(tasks.NUM_TASKS)}
    return {"tasks": rows, "wall_s": time.perf_counter() - t0}


def main() -> int:
    parser = ArgumentParser()
    parser.add_argument("--backends", default="auto",
                        help=f"comma-separated, each 'auto' or one of {sim.BACKENDS} (auto: the C engine on a CPU "
                             "host)")
    parser.add_argument("--min-rate", type=float, default=0.9)
    parser.add_argument("--min-agreement", type=float, default=0.95)
    parser.add_argument("--out", default=None)
    parser.add_argument("--baselines", action="store_true",
                        help="also run the push-only and the random policy (never grasping) on the same episodes")
    args = parser.parse_args()
    backends = [env_lib.resolve_backend(b.strip()) for b in args.backends.split(",") if b.strip()]
    episode_ids = np.tile(np.arange(tasks.NUM_CANONICAL_EPISODES), tasks.NUM_TASKS)
    task_ids = np.repeat(np.arange(tasks.NUM_TASKS), tasks.NUM_CANONICAL_EPISODES)
    results, ok = {}, True
    for backend in backends:
        results[backend] = result = run_backend(backend, episode_ids, task_ids)
        print(f"backend {backend}: {'task':34s} success  grasp  retries  invalid")
        for name, r in result["tasks"].items():
            print(f"  {name:42s} {r['success']:7.3f} {r['grasp']:6.3f} {r['mean_retries']:8.2f} {r['invalid']:8d}")
            ok &= r["success"] >= args.min_rate
        print(f"  {len(episode_ids)} episodes in {result['wall_s']:.1f} s (env build and compile included)", flush=True)
    summary = {"backends": results, "device": jax.devices()[0].device_kind}
    if len(backends) == 2:
        a, b = (np.asarray(results[k]["success"]) for k in backends)
        agreement = float(np.mean(a == b))
        differ = [(tasks.TASK_NAMES[int(task_ids[i])], int(episode_ids[i])) for i in np.where(a != b)[0]]
        summary.update(agreement=agreement, differing_episodes=differ)
        print(f"per-episode success agrees in {agreement:.1%} of episodes; differing (task, episode): {differ}")
        ok &= agreement >= args.min_agreement
    if args.baselines:
        for backend in backends:
            for policy in ("push", "random"):
                result = run_baseline(backend, policy, episode_ids, task_ids)
                summary.setdefault("baselines", {}).setdefault(backend, {})[policy] = result
                print(f"{policy} policy on {backend}: final-step successes / ever successes of 24 per task: "
                      + ", ".join(f"{name} {r['successes']}/{r['ever_success']}" for name, r in result["tasks"].items())
                      + f" ({result['wall_s']:.1f} s)", flush=True)
    print(f"device {summary['device']}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
