"""eval.py's arguments and defaults (issue 23, case 6; issue 17, Defaults): every bad argument is named before
anything is built; SimplerEnv's per-task step limits unless --max-steps is given; more than 24 episodes only with
--random-layouts; episodes made invalid by non-finite actions are counted in the printed table."""

from __future__ import annotations

import io
import json

import jax.numpy as jnp
import pytest

from anchorvla_jax.evaluation import baselines, cli, rollout

BASE = ["--policy", "expert", "--no-progress"]


@pytest.mark.parametrize("arguments, named", [
    (["--episodes", "0"], "--episodes 0: must be a number >= 1"),
    (["--seeds", ","], "--seeds ',' names no seed"),
    (["--seeds", "0,x"], "--seeds '0,x': not comma-separated integers"),
    (["--seeds", "1,1"], "repeats a seed"),
    (["--max-steps", "-5"], "--max-steps -5: must be a number >= 0"),
    (["--batch-size", "-4"], "--batch-size -4: must be a number >= 0"),
    (["--execute-steps", "0"], "--execute-steps 0"),
    (["--episodes", "30"], "pass --random-layouts"),
    (["--tasks", "widowx_nothing"], "unknown task 'widowx_nothing'"),
    (["--tasks", ","], "names no task"),
    (["--occlusion", "arm"], "--occlusion 'arm': must be one of none, target"),
    (["--checkpoint", "/no/such/run", "--policy", "model"], "--checkpoint /no/such/run does not exist"),
])
def test_each_bad_argument_is_named_before_anything_is_built(arguments, named, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.parse_args(BASE + arguments)
    assert exit_.value.code == 2
    assert named in capsys.readouterr().err


def test_every_bad_argument_is_named_at_once(capsys):
    with pytest.raises(SystemExit):
        cli.parse_args(BASE + ["--episodes", "0", "--seeds", ",", "--max-steps", "-1", "--batch-size", "-2"])
    err = capsys.readouterr().err
    assert all(name in err for name in ("--episodes 0", "--seeds ','", "--max-steps -1", "--batch-size -2")), err


def test_a_namespace_built_elsewhere_is_checked_too():
    args = cli.parse_args(BASE)
    args.episodes = -1
    with pytest.raises(cli.ArgumentError, match="--episodes -1"):
        cli.run_evaluation(args, out=io.StringIO())
    with pytest.raises(cli.ArgumentError, match="needs --checkpoint"):  # unless the caller brings a policy
        cli.run_evaluation(cli.parse_args(["--policy", "model"]), out=io.StringIO())



def test_simplerenv_step_limits_by_default_and_random_layouts_on_request(monkeypatch):
    built = []

    def make_env(image_size, max_steps, render=True, backend=None, occlusion=None):
        built.append((max_steps, occlusion))
        raise KeyboardInterrupt  # stop before anything is compiled

    monkeypatch.setattr(rollout, "make_env", make_env)
    for arguments in ([], ["--max-steps", "0"], ["--max-steps", "120", "--occlusion", "target"]):
        with pytest.raises(KeyboardInterrupt):
            cli.run_evaluation(cli.parse_args(BASE + arguments), out=io.StringIO())
    # None: the env's per-task limits, tasks.MAX_EPISODE_STEPS = 60/60/60/120
    assert built == [(None, "none"), (None, "none"), (120, "target")]
    assert cli.parse_args(BASE + ["--episodes", "30", "--random-layouts"]).episodes == 30
    with pytest.raises(ValueError, match="random_layouts"):
        rollout.episode_specs([0], 25, [0])
    specs = rollout.episode_specs([0], 25, [0], random_layouts=True)
    assert [s.episode_id for s in specs[23:]] == [23, -1]


class _NonFiniteForTheFirstEnv(baselines.RandomPolicy):
    def act(self, observation, memory):
        actions, memory = super().act(observation, memory)
        return actions.at[0].set(jnp.nan), memory


def test_invalid_episodes_are_counted_in_the_printed_table(eval_env, tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "build_policy", lambda args, env=None: _NonFiniteForTheFirstEnv())
    out = io.StringIO()
    results = cli.run_evaluation(cli.parse_args(["--policy", "random", "--episodes", "1", "--seeds", "0",
                                                 "--no-progress", "--output", str(tmp_path / "r.json")]),
                                 out=out, env=eval_env)
    assert [e["invalid"] for e in results["episodes"]] == [True, False, False, False]
    text = out.getvalue()
    row = next(line for line in text.splitlines() if line.startswith("  invalid"))
    assert row.split()[1:] == ["1/1", "0/1", "0/1", "0/1", "1/4"]
    assert "1 of 4 episodes ended invalid" in text


def test_compare_needs_no_policy(tmp_path):
    from anchorvla_jax.evaluation import metrics
    from anchorvla_jax.sim import tasks

    episodes = [{"task": name, "success": i % 2 == 0, "seed": 0, "grasp": True, "retries": 0, "invalid": False}
                for i, name in enumerate(tasks.TASK_NAMES)]
    paths = []
    for label in ("a", "b"):
        paths.append(tmp_path / f"{label}.json")
        paths[-1].write_text(json.dumps({"settings": {"label": label}, "summary": metrics.summarize(episodes)}))
    result = cli.run_evaluation(cli.parse_args(["--compare", *map(str, paths), "--output", str(tmp_path / "c.png")]),
                                out=io.StringIO())
    assert result["labels"] == ["a", "b"] and (tmp_path / "c.png").exists()
