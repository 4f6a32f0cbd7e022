"""eval.py's code path end to end: the scripted expert reproduces the simulator's own expert rollout, a
random policy scores (near) zero, a trained checkpoint writes the JSON, the table and the videos, and the
JSON's numbers are the printed table's."""

from __future__ import annotations

import io
import json
import re

import jax
import numpy as np
import pytest

from anchorvla_jax.evaluation import cli
from anchorvla_jax.sim import expert, tasks

BATCH = 4  # conftest.BATCH: one episode of each task


def _args(tmp_path, *extra):
    return cli.parse_args(["--tasks", "all", "--episodes", "1", "--seeds", "0", "--no-progress",
                           "--output", str(tmp_path / "results.json"), *extra])


def _run(args, env):
    out = io.StringIO()
    results = cli.run_evaluation(args, out=out, env=env)
    return results, out.getvalue()


def _table_rates(text: str, label: str) -> list[float]:
    row = next(line for line in text.splitlines() if line.startswith(label + " "))
    return [float(v) for v in re.findall(r"(\d+\.\d)%", row)]


@pytest.fixture(scope="module")
def expert_results(eval_env, tmp_path_factory):
    assert tasks.NUM_TASKS == BATCH
    return _run(_args(tmp_path_factory.mktemp("expert"), "--policy", "expert"), eval_env)


def test_expert_through_eval_matches_the_simulators_expert_rollout(eval_env, expert_results):
    results, text = expert_results
    episodes = results["episodes"]
    assert [e["task"] for e in episodes] == list(tasks.TASK_NAMES) and all(e["episode_id"] == 0 for e in episodes)
    final, _ = expert.rollout(eval_env, jax.random.PRNGKey(0), np.zeros(BATCH, np.int32),
                              np.arange(BATCH, dtype=np.int32), num_steps=eval_env.trace_length)
    final = jax.device_get(final)
    np.testing.assert_array_equal([e["success"] for e in episodes], final.metrics["success"])
    np.testing.assert_array_equal([e["retries"] for e in episodes], final.metrics["retries"])
    np.testing.assert_array_equal([e["grasp"] for e in episodes], final.metrics["grasp"])
    assert results["summary"]["average"]["success_rate"] >= 0.75  # the expert solves the tasks
    assert _table_rates(text, "expert")[-1] == round(100 * results["summary"]["average"]["success_rate"], 1)


def test_random_policy_scores_near_zero(eval_env, tmp_path):
    results, _ = _run(_args(tmp_path, "--policy", "random"), eval_env)
    assert sum(e["success"] for e in results["episodes"]) <= 1
    assert results["summary"]["latency"]["calls"] == eval_env.trace_length


def test_checkpoint_evaluates_end_to_end_and_json_equals_table(eval_env, tiny_checkpoint, tmp_path, expert_results):
    video_dir = tmp_path / "videos"
    args = _args(tmp_path, "--checkpoint", str(tiny_checkpoint), "--video-dir", str(video_dir), "--label", "tiny")
    results, text = _run(args, eval_env)
    written = json.loads((tmp_path / "results.json").read_text())
    summary = written["summary"]
    assert len(written["episodes"]) == BATCH
    for e in written["episodes"]:
        assert len(e["success_trace"]) == eval_env.trace_length and e["steps"] == eval_env.trace_length
        assert e["success"] == e["success_trace"][-1]
    # Table 1 row: the four tasks then the average, as written in the JSON.
    expected = [round(100 * summary["tasks"][n]["success_rate"], 1) for n in tasks.TASK_NAMES]
    expected.append(round(100 * summary["average"]["success_rate"], 1))
    assert _table_rates(text, "tiny") == expected
    retries = summary["retries"]
    retry_row = next(line for line in text.splitlines() if line.startswith("tiny ") and "%" not in line)
    assert retry_row.split()[1] == f"{retries['overall']:.2f}"
    assert np.isclose(retries["overall"], np.mean([e["retries"] for e in written["episodes"]]))
    # The expert, random and model policies' steps all met one executable of each of the env's jitted parts.
    for jitted in (eval_env._control_batch, eval_env._update_batch, eval_env._images):
        assert jitted.__wrapped__._cache_size() == 1
    assert summary["latency"]["mean_s"] > 0 and "policy latency" in text
    gifs = sorted(video_dir.glob("*.gif"))
    sheets = sorted(video_dir.glob("*_contact_sheet.png"))
    assert len(gifs) == BATCH and len(sheets) == BATCH
    from PIL import Image

    with Image.open(gifs[0]) as gif:
        assert gif.n_frames == eval_env.trace_length + 1 and min(gif.size) >= 256
    # --compare: the expert's and this checkpoint's results side by side
    (tmp_path / "expert.json").write_text(json.dumps(expert_results[0]))
    plot = tmp_path / "compare.png"
    compare = cli.run_evaluation(cli.parse_args(["--compare", str(tmp_path / "expert.json"),
                                                 str(tmp_path / "results.json"), "--output", str(plot)]),
                                 out=io.StringIO())
    assert compare["labels"] == ["expert", "tiny"]
    with Image.open(plot) as image:
        assert image.size[0] > 300


def test_outcome_videos_are_each_tasks_first_success_and_failure(tmp_path):
    from anchorvla_jax.evaluation import videos

    episodes = [{"task": t, "episode_id": i, "seed": 0, "success": s, "grasp": s, "retries": 0, "steps": 2,
                 "success_trace": [False, s, s], "instruction": "do it"}
                for i, (t, s) in enumerate([("widowx_stack_cube", False), ("widowx_stack_cube", True),
                                            ("widowx_stack_cube", True), ("widowx_carrot_on_plate", False),
                                            ("widowx_carrot_on_plate", False)])]
    assert videos.outcome_examples(episodes) == {0, 1, 3}
    frames = [np.zeros((3, 8, 8, 3), np.uint8)] * len(episodes)
    written = videos.write_videos(episodes, frames, tmp_path, select="outcomes")
    assert len([p for p in written if p.suffix == ".gif"]) == 3 and len(written) == 5  # + one sheet per task
    with pytest.raises(ValueError, match="video selection 'some'"):
        videos.write_videos(episodes, frames, tmp_path, select="some")
