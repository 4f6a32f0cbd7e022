"""After `train.py` trains: the run's final checkpoint closed-loop in the simulator (`train.eval_episodes` canonical
episodes of every task), its table printed and its result added to the run's summary.json. Training knows nothing
of evaluation; train.py, the command on top of both, calls this after `training.run.train`."""

from __future__ import annotations

import json
import logging
import pathlib

import jax
import ml_collections

from anchorvla_jax.evaluation import metrics, rollout
from anchorvla_jax.evaluation.model_runtime import PolicyRuntime
from anchorvla_jax.inference.policy import PolicyOptions
from anchorvla_jax.sim import tasks as tasks_lib

log = logging.getLogger(__name__)


def evaluate_run(c: ml_collections.ConfigDict, summary: dict) -> dict:
    """`summary` (train's) with "evaluation" added and summary.json rewritten, when the config asks for a
    train-end evaluation (`train.eval_episodes` > 0) and the run finished (not stopped by a signal); process 0 only.
    """
    if jax.process_index() != 0 or not c.train.eval_episodes or summary.get("stop_signal") is not None:
        return summary
    workdir = pathlib.Path(c.train.workdir)
    summary = dict(summary, evaluation=evaluate_final_checkpoint(c, workdir))
    (workdir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def evaluate_final_checkpoint(c: ml_collections.ConfigDict, workdir: pathlib.Path) -> dict:
    """The run's latest checkpoint closed-loop on canonical episodes 0..train.eval_episodes-1 of every task x
    train.eval_seeds, in the simulator the demonstrations came from (sim_demos' camera size and backend), on the
    tasks train.eval_occlusion names (the occlusion stress or not). Prints
    the success table (Wilson 95% intervals), writes every episode to <workdir>/eval_results.json and returns the
    per-task successes and trials (what summary.json keeps)."""
    t = c.train
    seeds = [int(v) for v in str(t.eval_seeds).split(",") if v.strip()]
    policy = PolicyRuntime.from_checkpoint(workdir, PolicyOptions(execute_steps=int(t.eval_execute_steps)))
    size = int(c.data.sim_demos.image_size or c.model.image_size)
    occlusion = str(t.eval_occlusion)
    env = rollout.make_env(size, None, backend=c.data.sim_demos.backend, occlusion=occlusion)
    log.info("evaluating the final checkpoint: %d canonical episodes per task x seeds %s on the %s backend"
             " (occlusion: %s)", t.eval_episodes, seeds, env.backend, occlusion)
    result = rollout.evaluate(env, policy, range(tasks_lib.NUM_TASKS), int(t.eval_episodes), seeds,
                              int(t.eval_batch_size) or None, progress=bool(t.progress_bar))
    summary = metrics.summarize(result["episodes"])
    print(metrics.format_table(summary, workdir.name), flush=True)
    print(f"{len(result['episodes'])} episodes in {result['wall_s']:.0f} s (canonical layouts 0..{t.eval_episodes - 1}"
          f" of each task, seeds {seeds}); per-episode results in {workdir / 'eval_results.json'}", flush=True)
    settings = {"episodes_per_task": int(t.eval_episodes), "seeds": seeds, "execute_steps": int(t.eval_execute_steps),
                "image_size": size, "backend": env.backend, "layouts": "canonical", "occlusion": occlusion,
                "interval": "Wilson score, 95%, over episodes x seeds"}
    (workdir / "eval_results.json").write_text(json.dumps(
        {"settings": settings, "summary": summary, "episodes": result["episodes"], "wall_s": result["wall_s"]},
        indent=1))

    def block(b: dict) -> dict:
        return {"successes": b["successes"], "n": b["trials"], "success_rate": b["success_rate"], "ci95": b["ci95"],
                "grasp_rate": b["grasp_rate"]}

    return {"settings": settings, "tasks": {name: block(b) for name, b in summary["tasks"].items()},
            "average": block(summary["average"]), "retries_per_episode": summary["retries"]["overall"],
            "wall_s": round(result["wall_s"], 1)}
