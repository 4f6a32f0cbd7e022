"""Scripted-expert demonstrations as an RLDS dataset in the BridgeData V2 schema.

    python -m anchorvla_jax.sim.collect --tasks all --episodes 50 --out /tmp/sim_demos

writes `OUT/bridge_sim/1.0.0/` (TFDS ArrayRecord, readable with `tfds.builder_from_directory` /
`tfds.data_source` and the project's data pipeline) with, per step: `observation/image_0` (JPEG,
the third-person camera), `observation/state` [x, y, z, roll, pitch, yaw, gripper opening],
`action` [dx, dy, dz, droll, dpitch, dyaw, gripper 1 open / 0 closed], `language_instruction`.

The dataset is written by `data.rlds_writer.write_rlds_dataset` (TFDS FeaturesDict + array_record, no TensorFlow),
the writer every RLDS dataset of the project goes through, so the schema is defined once.
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax import sim
from anchorvla_jax.data import rlds_writer
from anchorvla_jax.sim import controller, expert, tasks
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.arguments import ArgumentParser

DATASET_NAME = "bridge_sim"
# Steps kept after the expert has let go and started its retreat (the demonstrations end there
# instead of idling until the time limit).
TAIL_STEPS_AFTER_RELEASE = 2
# Written into the dataset's version directory by `main`: per task, the episodes attempted, dropped (expert failures,
# layouts that coincide with canonical ones) and kept, and each kept episode's layout.
REPORT_FILE = "collect_report.json"


def bridge_action(env_action: np.ndarray) -> np.ndarray:
    """Env action (axis-angle rotation, gripper -1 closed / +1 open) -> Bridge action
    (delta rpy = rpy of the same rotation, gripper 1 open / 0 closed): the inverse of SimplerEnv's
    policy adapters (`euler2axangle`, `2 * (open > 0.5) - 1`)."""
    env_action = np.asarray(env_action, np.float32)
    rot = jax.vmap(controller.axis_angle_to_matrix)(jnp.asarray(env_action[:, 3:6]))
    rpy = np.asarray(jax.vmap(controller.matrix_to_rpy)(rot))
    gripper = (env_action[:, 6:7] > 0).astype(np.float32)
    return np.concatenate([env_action[:, :3], rpy, gripper], axis=1).astype(np.float32)


def new_report() -> dict:
    """What `collect_episodes` ran and dropped, per task name: attempted, failed (the expert did not succeed; dropped
    unless failures are kept), coincident (the layout coincides with a canonical evaluation layout:
    `tasks.coincides_with_canonical`; always dropped)."""
    return {name: {"attempted": 0, "failed": 0, "coincident": 0} for name in tasks.TASK_NAMES}


def collect_episodes(env, task_ids: np.ndarray, rng, noise_scale: float, keep_failures: bool,
                     report: dict | None = None) -> list[dict]:
    """Runs one batch of random-layout expert episodes; returns trimmed per-episode arrays (each with its
    `layout`, [source x, y, yaw, target x, y, yaw]). Episodes on a layout that coincides with a canonical one are
    dropped (`random_layout` avoids them; this is the check), and so are failures unless `keep_failures`;
    `report` (from `new_report`) counts both."""
    k_roll, _ = jax.random.split(rng)
    episode_ids = -np.ones_like(task_ids)
    state, (records, actions, done_before) = expert.rollout(env, k_roll, episode_ids, task_ids, noise_scale,
                                                              record_fn=_record_with_phase)
    records, actions, done_before = jax.device_get((records, actions, done_before))
    final_success = np.asarray(jax.device_get(state.metrics["success"]))
    layouts = np.asarray(jax.device_get(state.info["layout"]), np.float64)
    coincident = tasks.coincides_with_canonical(np.asarray(task_ids), layouts[:, :2], layouts[:, 2], layouts[:, 3:5])
    report = new_report() if report is None else report
    episodes = []
    for b, task in enumerate(task_ids):
        counts = report[tasks.TASK_NAMES[int(task)]]
        counts["attempted"] += 1
        counts["coincident"] += int(coincident[b])
        counts["failed"] += int(not final_success[b])
        if coincident[b] or not (final_success[b] or keep_failures):
            continue
        length = int((~done_before[:, b]).sum())
        retreat = np.where(records["phase"][:, b] == expert.RETREAT)[0]
        if final_success[b] and retreat.size:
            length = min(length, int(retreat[0]) + TAIL_STEPS_AFTER_RELEASE)
        episodes.append({
            "task": int(task),
            "image": records["image"][:length, b],
            "state": records["state"][:length, b].astype(np.float32),
            "action": bridge_action(actions[:length, b]),
            "success": bool(final_success[b]),
            "layout": layouts[b].astype(np.float32),
        })
    return episodes


def _record_with_phase(env, state, expert_state):
    return {"state": state.obs["state"], "image": state.obs["image"], "phase": expert_state.phase}


def rlds_episode(episode: dict, episode_id: int) -> dict:
    """One collected episode in the mapping `data.rlds_writer.write_rlds_dataset` takes: the third-person camera as
    `image_0` (the writer fills the absent cameras with zeros and `has_image_k` = False, as BridgeData V2
    does), the reward 1 on the last step of a successful episode only (failures are kept with
    `--keep-failures`)."""
    n = len(episode["state"])
    reward = ((np.arange(n) == n - 1) & bool(episode["success"])).astype(np.float32)
    return {
        "steps": {
            "observation": {"image_0": np.asarray(episode["image"], np.uint8), "state": episode["state"]},
            "action": episode["action"],
            "reward": reward,
            "language_instruction": tasks.INSTRUCTIONS[episode["task"]],
        },
        "episode_metadata": {"file_path": f"sim/{tasks.TASK_NAMES[episode['task']]}/{episode_id}",
                             "episode_id": episode_id},
    }


def write_dataset(episodes: Sequence[dict], out_dir, split: str = "train",
                  episodes_per_shard: int = 500) -> pathlib.Path:
    """Writes `episodes` (from `collect_episodes`) as `OUT/bridge_sim/1.0.0/`, a TFDS ArrayRecord dataset in the
    BridgeData V2 schema, through the project's one RLDS writer (`data.rlds`, TensorFlow-free)."""

    return rlds_writer.write_rlds_dataset(  # refuses an empty list itself
        (rlds_episode(e, i) for i, e in enumerate(episodes)), out_dir, DATASET_NAME, split,
        episodes_per_shard=episodes_per_shard,
        description="Scripted-expert demonstrations of the SimplerEnv WidowX tasks (anchorvla_jax.sim.collect), "
                    "BridgeData V2 schema.",
    )


def main(argv=None):
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", default="all", help="'all' or comma-separated task names")
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    parser.add_argument("--out", required=True)
    parser.add_argument("--image-size", type=int, default=256, help="BridgeData V2 images are 256 x 256")
    parser.add_argument("--noise", type=float, default=0.5, help="expert noise scale (0 = deterministic)")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep-failures", action="store_true")
    parser.add_argument("--max-batches", type=int, default=1000, help="give up after this many batches")
    parser.add_argument("--backend", choices=("auto",) + sim.BACKENDS, default="auto",
                        help="physics: MuJoCo's C engine or MJX (auto: the C engine on a CPU host, else MJX)")
    parser.add_argument("--occlusion", choices=sim.OCCLUSIONS, default="none",
                        help="record the occlusion-stress tasks: 'target' hides the target from every frame after "
                             "the first (eval.py --occlusion); the expert reads state and acts the same")
    args = parser.parse_args(argv)
    from tqdm import tqdm

    names = tasks.TASK_NAMES if args.tasks == "all" else tuple(t.strip() for t in args.tasks.split(","))
    task_list = [tasks.task_id(n) for n in names]
    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=True, image_width=args.image_size,
                                                    image_height=args.image_size, backend=args.backend,
                                                    occlusion=args.occlusion))
    wanted = {t: args.episodes for t in task_list}
    episodes: list[dict] = []
    report = new_report()
    rng = jax.random.PRNGKey(args.seed)
    with tqdm(total=sum(wanted.values()), desc="demonstrations") as bar:
        for _ in range(args.max_batches):
            remaining = [t for t in task_list if wanted[t] > 0]
            if not remaining:
                break
            # Fill the batch round-robin with the tasks that still need episodes (fixed batch size:
            # one compile).
            task_ids = np.array([remaining[i % len(remaining)] for i in range(args.batch_size)])
            rng, key = jax.random.split(rng)
            for episode in collect_episodes(env, task_ids, key, args.noise, args.keep_failures, report):
                if wanted[episode["task"]] > 0:
                    wanted[episode["task"]] -= 1
                    episodes.append(episode)
                    bar.update(1)
        else:
            raise RuntimeError(f"collect: after {args.max_batches} batches still missing {wanted} episodes; "
                               "the expert fails too often with this noise (try a smaller --noise).")
    path = write_dataset(episodes, args.out)
    report = {name: {**counts, "kept": sum(1 for e in episodes if tasks.TASK_NAMES[e["task"]] == name)}
              for name, counts in report.items() if counts["attempted"]}
    # Beside the dataset's version directory: the expert's drop counts and every kept layout.
    (pathlib.Path(path) / REPORT_FILE).write_text(json.dumps({
        "noise": args.noise, "seed": args.seed, "per_task": report,
        "layouts": [{"task": tasks.TASK_NAMES[e["task"]], "layout": [float(v) for v in e["layout"]]} for e in episodes],
    }, indent=1))
    dropped = ", ".join(f"{n}: {c['kept']} kept of {c['attempted']} ({c['failed']} failed, {c['coincident']} on a "
                        "canonical layout)" for n, c in report.items())
    print(f"wrote {len(episodes)} episodes to {path}; {dropped}")


if __name__ == "__main__":
    main()
