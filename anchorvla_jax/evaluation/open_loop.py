"""Open-loop check: a trained checkpoint's action chunks on held-out scripted-expert frames against the expert's.

    python -m anchorvla_jax.evaluation.open_loop --checkpoint runs/sim_tiny [--episodes 2] [--seed 1000]

collects fresh expert episodes (random layouts, never canonical ones; the seed should differ from the training
data's `data.seed` so that the layouts are held out), then feeds each episode's recorded frames to the policy in
order, exactly as the closed loop would (the episode's first frame is the anchor, the state at that frame as
proprio), and compares every predicted chunk with the expert's next `horizon` actions, per dimension:

* `cmd`: the actions the expert sent the env (Bridge convention: dxyz, drpy, gripper 1 open / 0 closed);
* `label`: the training target for the same frames (the store's standardisation, e.g. s[t+1] - s[t]);
* `mean`: a constant predictor (the training data's mean action) against the labels, the bar to beat.

Errors are mean absolute errors in the units of each dimension and normalised by the training data's q01..q99
half-range (1.0 = the whole range's half); the gripper is scored as agreement of open (> 0.5) vs closed and
by the number of open/close switches of the executed (first) actions per episode, the expert's beside it.
If open-loop errors are small and the closed loop still fails, the bug is in the loop; if they are large, it is
in training or the data.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.data.standardize import StandardizeConfig, standardize_episode
from anchorvla_jax.evaluation.model_runtime import PolicyRuntime
from anchorvla_jax.sim import collect, tasks
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.training.config import sim_demos_standardize

DIM_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")


def expert_episodes(task_ids, image_size: int, seed: int, noise: float, backend: str = "auto") -> list[dict]:
    """Successful expert episodes on random (non-canonical) layouts, one per entry of `task_ids` (retried until
    each task has its count)."""

    env = env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=True, image_width=image_size, image_height=image_size,
                                                    backend=backend))
    wanted = {}
    for t in task_ids:
        wanted[int(t)] = wanted.get(int(t), 0) + 1
    out, rng = [], jax.random.PRNGKey(seed)
    for _ in range(50):
        remaining = [t for t, n in wanted.items() if n > 0]
        if not remaining:
            return out
        batch = np.array([remaining[i % len(remaining)] for i in range(len(task_ids))])
        rng, key = jax.random.split(rng)
        for episode in collect.collect_episodes(env, batch, key, noise, keep_failures=False):
            if wanted[episode["task"]] > 0:
                wanted[episode["task"]] -= 1
                out.append(episode)
    raise RuntimeError(f"open_loop: the expert did not succeed often enough; still missing {wanted}")


def policy_chunks(runtime, episodes: list[dict], seed: int = 0) -> np.ndarray:
    """(B, T, horizon, 7) un-normalised chunks the policy predicts at every frame of every episode (frames past an
    episode's end repeat its last one and are masked out by the caller)."""
    lengths = [len(e["state"]) for e in episodes]
    t_max = max(lengths)
    task_ids = np.array([e["task"] for e in episodes])
    rngs = jnp.stack([jax.random.fold_in(jax.random.PRNGKey(seed), i) for i in range(len(episodes))])
    memory = runtime.initial_memory(task_ids, rngs)
    chunks = []
    for t in range(t_max):
        image = np.stack([e["image"][min(t, n - 1)] for e, n in zip(episodes, lengths)])
        state = np.stack([e["state"][min(t, n - 1)] for e, n in zip(episodes, lengths)])
        _, memory, chunk = runtime.act_with_chunk({"image": image, "state": state}, memory)
        chunks.append(np.asarray(jax.device_get(chunk)))
    return np.stack(chunks, axis=1)


def training_labels(episode: dict, standardize_config) -> tuple[np.ndarray, np.ndarray]:
    """(actions (T, 7), valid (T,)): the store's targets for the episode's frames (`data.standardize`)."""

    out = standardize_episode(episode["state"], episode["action"], ["x"], standardize_config)
    return out["action"], out["action_valid"]


def chunk_targets(actions: np.ndarray, valid: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(T, horizon, 7) targets a[t + j] and their mask (t + j inside the episode and valid from t on)."""
    n = len(actions)
    index = np.arange(n)[:, None] + np.arange(horizon)[None, :]
    inside = index < n
    index = np.minimum(index, n - 1)
    ok = valid[index] & inside
    ok = np.cumprod(ok, axis=1).astype(bool)
    return actions[index], ok


def switches(gripper_open: np.ndarray) -> int:
    return int(np.sum(gripper_open[1:] != gripper_open[:-1]))


def compare(chunks: np.ndarray, episodes: list[dict], stats: dict, standardize_config) -> dict:
    """Per-dimension errors of predicted chunks against the expert's commands and the training labels."""
    horizon = chunks.shape[2]
    q01, q99, mean = (np.asarray(stats[k], np.float64) for k in ("q01", "q99", "mean"))
    half_range = np.maximum((q99 - q01) / 2, 1e-8)
    err = {"cmd": [], "label": [], "mean": []}
    first = {"cmd": [], "label": []}
    grip_agree, grip_agree_first, pred_switches, expert_switches = [], [], [], []
    for b, episode in enumerate(episodes):
        n = len(episode["state"])
        pred = chunks[b, :n].astype(np.float64)
        cmd, cmd_ok = chunk_targets(episode["action"], np.ones(n, bool), horizon)
        labels, valid = training_labels(episode, standardize_config)
        lab, lab_ok = chunk_targets(labels, valid, horizon)
        err["cmd"].append(np.abs(pred - cmd)[cmd_ok])
        err["label"].append(np.abs(pred - lab)[lab_ok])
        err["mean"].append(np.abs(mean[None, None] - lab)[lab_ok])
        first["cmd"].append(np.abs(pred[:, 0] - cmd[:, 0])[cmd_ok[:, 0]])
        first["label"].append(np.abs(pred[:, 0] - lab[:, 0])[lab_ok[:, 0]])
        grip_agree.append(((pred[..., 6] > 0.5) == (cmd[..., 6] > 0.5))[cmd_ok])
        grip_agree_first.append(((pred[:, 0, 6] > 0.5) == (cmd[:, 0, 6] > 0.5)))
        pred_switches.append(switches(pred[:, 0, 6] > 0.5))
        expert_switches.append(switches(episode["action"][:, 6] > 0.5))

    def table(rows):
        values = np.concatenate(rows, axis=0)
        mae = values.mean(0)
        return {"mae": mae.tolist(), "normalised_mae": (mae / half_range).tolist(), "count": int(len(values))}

    return {
        "dims": list(DIM_NAMES),
        "chunk_vs_cmd": table(err["cmd"]), "chunk_vs_label": table(err["label"]), "mean_vs_label": table(err["mean"]),
        "first_vs_cmd": table(first["cmd"]), "first_vs_label": table(first["label"]),
        "gripper_agreement_chunk": float(np.concatenate(grip_agree).mean()),
        "gripper_agreement_first": float(np.concatenate(grip_agree_first).mean()),
        "gripper_switches_policy": pred_switches, "gripper_switches_expert": expert_switches,
        "episodes": [{"task": int(e["task"]), "length": int(len(e["state"])),
                      "layout": [float(v) for v in e["layout"]]} for e in episodes],
    }


def format_report(report: dict) -> str:
    lines = ["normalised MAE (1 = half the q01..q99 range)   " + " ".join(f"{d:>7}" for d in DIM_NAMES)]
    for key in ("chunk_vs_label", "chunk_vs_cmd", "first_vs_label", "first_vs_cmd", "mean_vs_label"):
        lines.append(f"  {key:<44}" + " ".join(f"{v:7.3f}" for v in report[key]["normalised_mae"]))
    lines.append(f"gripper open/closed agreement: chunk {report['gripper_agreement_chunk']:.3f}, first action "
                 f"{report['gripper_agreement_first']:.3f}")
    lines.append(f"gripper switches per episode (first actions): policy {report['gripper_switches_policy']}, "
                 f"expert {report['gripper_switches_expert']}")
    return "\n".join(lines)


def run(checkpoint, task_ids, episodes_per_task: int, seed: int, noise: float, image_size: int | None = None,
        backend: str = "auto", episodes: list[dict] | None = None, runtime=None) -> dict:

    runtime = runtime or PolicyRuntime.from_checkpoint(checkpoint)
    config = runtime.experiment_config
    size = image_size or int(config.data.sim_demos.image_size or config.model.image_size)
    if episodes is None:
        episodes = expert_episodes([t for t in task_ids for _ in range(episodes_per_task)], size, seed, noise, backend)
    chunks = policy_chunks(runtime, episodes)

    # the labels the checkpoint was trained on (a config saved before sim_demos.action_labels: relabelled)
    standardize = sim_demos_standardize(config) if config.data.sim_demos.enabled else StandardizeConfig()
    stats = runtime.policy.action_stats
    report = compare(chunks, episodes, stats, standardize)
    report["per_task"] = {}
    for task in sorted(set(int(e["task"]) for e in episodes)):
        chosen = [i for i, e in enumerate(episodes) if e["task"] == task]
        sub = compare(chunks[chosen], [episodes[i] for i in chosen], stats, standardize)
        report["per_task"][str(task)] = {k: sub[k] for k in ("chunk_vs_label", "gripper_agreement_first",
                                                             "gripper_switches_policy", "gripper_switches_expert")}
    return report


def main(argv=None):

    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--tasks", default="all")
    p.add_argument("--episodes", type=int, default=2, help="held-out expert episodes per task")
    p.add_argument("--seed", type=int, default=1000, help="collection seed (not the training data's)")
    p.add_argument("--noise", type=float, default=0.5, help="expert noise (the collector's default)")
    p.add_argument("--backend", default="auto")
    p.add_argument("--output", default=None, help="JSON report")
    args = p.parse_args(argv)
    names = tasks.TASK_NAMES if args.tasks == "all" else tuple(t.strip() for t in args.tasks.split(","))
    report = run(args.checkpoint, [tasks.task_id(n) for n in names], args.episodes, args.seed, args.noise,
                 backend=args.backend)
    print(format_report(report))
    for task, sub in report["per_task"].items():
        print(f"{tasks.TASK_NAMES[int(task)]:<32} chunk-vs-label " + " ".join(
            f"{v:6.3f}" for v in sub["chunk_vs_label"]["normalised_mae"]) +
            f"  gripper first-action agreement {sub['gripper_agreement_first']:.2f}")
    if args.output:
        pathlib.Path(args.output).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.output).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
