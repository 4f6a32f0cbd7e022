"""The embedded default ends with its own checkpoint closed-loop on canonical episodes (issue 19, deliver 5):
`after_training.evaluate_final_checkpoint` prints the success table and returns per-task successes and n for
summary.json, and `evaluate_run` adds it to the run's summary.json.
A random policy and a 3-step, unrendered env stand in for the checkpoint and the 60-120-step episodes."""

from __future__ import annotations

import json

from anchorvla_jax.evaluation import after_training, baselines, model_runtime, rollout
from anchorvla_jax.sim import tasks
from anchorvla_jax.training import config as config_lib


def test_final_checkpoint_evaluation_table_and_summary(tmp_path, monkeypatch, capsys):
    loaded = []
    monkeypatch.setattr(model_runtime.PolicyRuntime, "from_checkpoint",
                        classmethod(lambda cls, path, options, **k: loaded.append((path, options)) or
                                    baselines.RandomPolicy()))
    make_env = rollout.make_env
    monkeypatch.setattr(rollout, "make_env", lambda size, max_steps, render=True, backend="auto", occlusion="none":
                        make_env(size, 3, render=False, backend=backend, occlusion=occlusion))
    c = config_lib.base_config()
    c.data.sim_demos.update(enabled=True, image_size=16)
    c.train.update(workdir=str(tmp_path), progress_bar=False, eval_episodes=2, eval_seeds="0,1", eval_execute_steps=1,
                   eval_occlusion="target")
    evaluation = after_training.evaluate_final_checkpoint(c, tmp_path)
    assert loaded[0][0] == tmp_path and loaded[0][1].execute_steps == 1
    assert evaluation["settings"]["occlusion"] == "target"  # the occlusion-stress tasks (train.eval_occlusion)
    assert set(evaluation["tasks"]) == set(tasks.TASK_NAMES)
    for block in evaluation["tasks"].values():
        assert block["n"] == 4 and 0 <= block["successes"] <= 4 and block["ci95"][0] <= block["ci95"][1]
    assert evaluation["average"]["n"] == 16
    assert evaluation["settings"]["layouts"] == "canonical" and evaluation["settings"]["seeds"] == [0, 1]
    written = json.loads((tmp_path / "eval_results.json").read_text())
    assert len(written["episodes"]) == 16 and {e["episode_id"] for e in written["episodes"]} == {0, 1}
    out = capsys.readouterr().out
    assert "Simulation success rate" in out and "trials" in out and "16 episodes" in out


def test_the_evaluation_joins_summary_json_only_after_a_finished_run(tmp_path, monkeypatch):
    monkeypatch.setattr(after_training, "evaluate_final_checkpoint", lambda c, workdir: {"average": {"n": 16}})
    c = config_lib.base_config()
    c.train.update(workdir=str(tmp_path), eval_episodes=2)
    stopped = {"stop_reason": "signal SIGTERM", "stop_signal": 15}
    assert after_training.evaluate_run(c, stopped) == stopped and not (tmp_path / "summary.json").exists()
    summary = after_training.evaluate_run(c, {"stop_reason": "finished"})
    assert summary["evaluation"] == {"average": {"n": 16}}
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    c.train.eval_episodes = 0
    assert "evaluation" not in after_training.evaluate_run(c, {"stop_reason": "finished"})
