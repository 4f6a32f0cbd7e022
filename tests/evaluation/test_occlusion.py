"""The occlusion-stress tasks (issue 19, deliverable 4; `BridgeEnvConfig.occlusion = "target"`, eval.py --occlusion):
the first frame is the unoccluded one, every later frame lacks the task's target and differs from the unoccluded
frame only where the target was, the physics and the success rule are untouched (the scripted expert, which reads
state, runs the same episodes), and an evaluation refuses an env built for other tasks (eval.py's flag itself:
test_eval_arguments).

One canonical episode per task on MuJoCo's C engine at the evaluation tests' 32 x 32 camera: the unoccluded run is
conftest's `eval_env` (its expert rollout is test_eval's, compiled once), the occluded one its twin."""

from __future__ import annotations

import io

import jax
import numpy as np
import pytest

from anchorvla_jax.evaluation import cli, rollout
from anchorvla_jax.sim import expert, tasks, visual

BATCH, IMAGE, MAX_STEPS = 4, 32, 40  # conftest's: one episode of each task, eval_env's camera and step limit


def _record(env, state, expert_state):
    return {"image": state.obs["image"], "state": state.obs["state"], "geom_xpos": state.data.geom_xpos,
            "geom_xmat": state.data.geom_xmat}


@pytest.fixture(scope="module")
def occluded_env():
    return rollout.make_env(IMAGE, MAX_STEPS, backend="mujoco", occlusion="target")


@pytest.fixture(scope="module")
def expert_runs(eval_env, occluded_env):
    """The scripted expert on canonical episode 0 of each task, on the tasks as they are and occluded."""
    assert tasks.NUM_TASKS == BATCH
    args = (jax.random.PRNGKey(0), np.zeros(BATCH, np.int32), np.arange(BATCH, dtype=np.int32))
    plain = expert.rollout(eval_env, *args, num_steps=eval_env.trace_length)  # test_eval's rollout: compiled once
    occluded = expert.rollout(occluded_env, *args, num_steps=occluded_env.trace_length, record_fn=_record)
    return jax.device_get(plain), jax.device_get(occluded)


def test_the_physics_and_the_expert_are_those_of_the_unoccluded_tasks(expert_runs):
    (plain, (plain_obs, plain_actions, _)), (occluded, (occluded_obs, occluded_actions, _)) = expert_runs
    np.testing.assert_array_equal(occluded_obs["state"], plain_obs["state"])
    np.testing.assert_array_equal(occluded_actions, plain_actions)
    np.testing.assert_array_equal(occluded.data.qpos, plain.data.qpos)
    for key in ("success", "ever_success", "grasp", "retries", "invalid"):
        np.testing.assert_array_equal(occluded.metrics[key], plain.metrics[key])
    assert occluded.metrics["success"].sum() >= 3  # the expert, reading state, still solves the occluded tasks


def test_the_first_frame_is_whole_and_later_ones_lack_only_the_target(expert_runs, occluded_env):
    (_, (plain_obs, _, _)), (_, (occluded_obs, _, _)) = expert_runs
    plain_images, images = plain_obs["image"], occluded_obs["image"]  # (T, B, H, W, 3), before each step
    np.testing.assert_array_equal(images[0], plain_images[0])  # the anchor frame shows everything
    num_steps = images.shape[0]
    vs = visual.build_visual_scene(occluded_env.mj_model, IMAGE, IMAGE, occlusion=True)
    segment = jax.jit(jax.vmap(lambda p, m, t, hide: visual.render_frame(vs, p, m, t, hide).segmentation))
    task_ids = np.tile(np.arange(BATCH), num_steps)
    flat = lambda a: a.reshape((-1,) + a.shape[2:])
    poses = flat(occluded_obs["geom_xpos"]), flat(occluded_obs["geom_xmat"])
    seg_whole = np.asarray(segment(*poses, task_ids, np.zeros(len(task_ids), bool))).reshape(images.shape[:-1])
    seg_hidden = np.asarray(segment(*poses, task_ids, np.ones(len(task_ids), bool))).reshape(images.shape[:-1])
    changed = np.any(images != plain_images, axis=-1)  # (T, B, H, W)
    assert not changed[0].any()
    # The sink's basket is part of the photo: what may change is where the painted-out photo differs.
    painted = np.any(np.asarray(vs.backgrounds_without_target[1]) != np.asarray(vs.backgrounds[1]), axis=-1)
    for task in range(BATCH):
        target_geom = int(occluded_env.index.target_geom[task])
        if tasks.SCENE_OF_TASK[task] == "flat":
            target = seg_whole[1:, task] == target_geom
            assert target[0].sum() > 0, tasks.TASK_NAMES[task]  # in view when it is first hidden
            assert not (changed[1:, task] & ~target).any(), tasks.TASK_NAMES[task]  # nothing else changed
            assert changed[1:, task].sum() >= 0.9 * target.sum(), tasks.TASK_NAMES[task]  # the target is gone
        else:
            assert painted.sum() > 0.05 * painted.size  # the basket is a large part of the frame
            assert not (changed[1:, task] & ~painted[None]).any()
            assert changed[1:, task].sum(axis=(1, 2)).min() > 0.5 * painted.sum()
        assert not (seg_hidden[:, task] == target_geom).any()  # hidden: the ray caster draws no target


def test_the_sink_photo_loses_its_basket_and_nothing_else():
    photo = visual.load_photo("sink")
    region = visual.basket_region(photo)
    without = visual.photo_without_target("sink")
    assert 0.05 < region.mean() < 0.3  # the basket's share of the 640 x 480 photo
    rows, cols = np.nonzero(region)
    assert cols.max() < 0.6 * photo.shape[1] and rows.max() < 0.7 * photo.shape[0]  # the photo's upper left
    np.testing.assert_array_equal(without[~region], photo[~region])
    yellow_before = (visual.basket_coloured(photo) & region).sum()
    assert yellow_before > 0.3 * region.sum()
    assert (visual.basket_coloured(without) & region).sum() < 0.01 * yellow_before  # no basket colour is left
    np.testing.assert_array_equal(visual.photo_without_target("flat"), visual.load_photo("flat"))


def test_eval_refuses_an_env_of_other_tasks_and_the_env_a_bad_option(occluded_env, eval_env):
    # (eval.py's flag itself: test_eval_arguments, the bad value named and the value reaching make_env)
    base = ["--policy", "expert", "--no-progress"]
    assert cli.parse_args(base).occlusion == "none"
    with pytest.raises(cli.ArgumentError, match="built with occlusion 'none'"):
        cli.run_evaluation(cli.parse_args(base + ["--occlusion", "target"]), out=io.StringIO(), env=eval_env)
    assert occluded_env.config.occlusion == "target" and occluded_env.config.occlusion_start_step == 1
    with pytest.raises(ValueError, match="occlusion must be one of"):
        rollout.make_env(IMAGE, MAX_STEPS, render=False, backend="mujoco", occlusion="arm")
