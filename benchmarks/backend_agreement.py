"""How closely MJX follows MuJoCo's C engine on the same episodes (the C-engine issue's agreement, besides the
closed-loop 96-episode comparison of `expert_canonical.py --backends mujoco,mjx`).

    PYTHONPATH=. python benchmarks/backend_agreement.py [--free-envs 24 --free-steps 20] [--replay-per-task 6]
        [--out agreement.json]

1. Free space: `--free-envs` canonical episodes (the tasks in turn), each backend from its own reset with the same key,
   the same random small moves of the open gripper (|d| <= 2 cm, 0.1 rad per step) for `--free-steps` steps: the largest
   and mean gaps of the TCP and of the source objects, per step. Exits 1 when a gap exceeds `--tolerance` (3 mm).
2. Replay: the scripted expert's episodes on the C engine (`--replay-per-task` canonical episodes per task, ids spread
   over 0..23), their action sequences replayed open loop on MJX from the same initial states: the share of episodes
   whose final success is the same. (Open loop, nothing corrects a grasp that lands a millimetre off on MJX: a stricter
   test than the closed-loop comparison.)
The MJX part dominates: about 2 minutes of compiling and 0.1 s per env-step on two CPU cores.
"""

from __future__ import annotations

import json
import sys
import time

import jax
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import expert, tasks


def free_space_actions(key, steps: int, batch: int) -> np.ndarray:
    actions = np.array(jax.random.uniform(key, (steps, batch, 7), minval=-1.0, maxval=1.0))
    actions[..., :3] *= 0.02
    actions[..., 3:6] *= 0.1
    actions[..., 6] = 1.0
    return actions


def play(env, episode_ids, task_ids, actions, reset_key):
    """Runs `actions` (T, B, 7) open loop; returns per step the TCP and source positions and the final state."""
    state = env.reset(reset_key, episode_ids, task_ids)
    tcp, source = [], []
    for action in actions:
        state = env.step(state, action)
        tcp.append(np.asarray(env.tcp(state)[0]))
        source.append(np.asarray(env.source_pose(state)[0]))
    return np.stack(tcp), np.stack(source), jax.device_get(state)


def gaps(a: np.ndarray, b: np.ndarray) -> dict:
    distance = np.linalg.norm(a - b, axis=-1)  # (T, B)
    return {"max_mm": float(distance.max() * 1e3), "mean_mm": float(distance.mean() * 1e3),
            "max_per_step_mm": [round(float(v) * 1e3, 3) for v in distance.max(axis=1)]}


def main() -> int:
    parser = ArgumentParser()
    parser.add_argument("--free-envs", type=int, default=24)
    parser.add_argument("--free-steps", type=int, default=20)
    parser.add_argument("--replay-per-task", type=int, default=6)
    parser.add_argument("--tolerance", type=float, default=3e-3, help="metres")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    envs = {b: env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=False, backend=b)) for b in ("mujoco", "mjx")}
    reset_key = jax.random.PRNGKey(0)
    report = {"device": jax.devices()[0].device_kind}

    t0 = time.perf_counter()
    task_ids = np.arange(args.free_envs) % tasks.NUM_TASKS
    episode_ids = np.arange(args.free_envs) % tasks.NUM_CANONICAL_EPISODES
    actions = free_space_actions(jax.random.PRNGKey(3), args.free_steps, args.free_envs)
    runs = {b: play(env, episode_ids, task_ids, actions, reset_key) for b, env in envs.items()}
    report["free_space"] = {"envs": args.free_envs, "steps": args.free_steps,
                            "tcp": gaps(runs["mujoco"][0], runs["mjx"][0]),
                            "source": gaps(runs["mujoco"][1], runs["mjx"][1]), "wall_s": time.perf_counter() - t0}
    ok = max(report["free_space"]["tcp"]["max_mm"], report["free_space"]["source"]["max_mm"]) <= args.tolerance * 1e3
    free = report["free_space"]
    print(f"free space, {args.free_envs} envs x {args.free_steps} steps: TCP gap max {free['tcp']['max_mm']:.3f} mm "
          f"(mean {free['tcp']['mean_mm']:.3f}), source gap max {free['source']['max_mm']:.3f} mm", flush=True)

    t0 = time.perf_counter()
    per_task = args.replay_per_task
    spread = np.linspace(0, tasks.NUM_CANONICAL_EPISODES - 1, per_task).round().astype(np.int32)
    episode_ids = np.tile(spread, tasks.NUM_TASKS)
    task_ids = np.repeat(np.arange(tasks.NUM_TASKS), per_task).astype(np.int32)
    rollout_key = jax.random.PRNGKey(0)
    final_c, (_, c_actions, _) = expert.rollout(envs["mujoco"], rollout_key, episode_ids, task_ids)
    # expert.rollout resets with the first half of its key: the replay starts from the same states.
    tcp, source, final_mjx = play(envs["mjx"], episode_ids, task_ids, np.asarray(c_actions),
                                  jax.random.split(rollout_key)[0])
    success_c = np.asarray(final_c.metrics["success"])
    success_mjx = np.asarray(final_mjx.metrics["success"])
    differ = [(tasks.TASK_NAMES[int(task_ids[i])], int(episode_ids[i])) for i in np.where(success_c != success_mjx)[0]]
    report["replay"] = {"episodes": len(episode_ids), "agreement": float(np.mean(success_c == success_mjx)),
                        "c_engine_successes": int(success_c.sum()), "mjx_successes": int(success_mjx.sum()),
                        "differing_episodes": differ, "wall_s": time.perf_counter() - t0}
    print(f"replay of the C engine's expert actions on MJX, {len(episode_ids)} episodes: success agrees in "
          f"{report['replay']['agreement']:.1%} (C engine {success_c.sum()}, MJX {success_mjx.sum()}); "
          f"differing: {differ}")
    print(f"device {report['device']}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
