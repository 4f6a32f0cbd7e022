"""Issue 17's collisions and sink (acceptance 2 and 3), on the session's C-engine env (batches of SMALL_BATCH):
the tool point stays above the surface under any commanded action, a knocked plate moves, and a policy that never
grasps does not solve the tasks: the random policy on one canonical episode per task, the push-only policy
(`expert.pusher_action`) on the eggplant, whose ridge it cannot cross. The figures over all 24 episodes per task
are `benchmarks/expert_canonical.py --baselines` (docs/benchmarks.md)."""

import jax
import numpy as np

from anchorvla_jax.evaluation import baselines
from anchorvla_jax.sim import expert, scene, tasks
from tests.sim.conftest import SMALL_BATCH

DOWN = np.array([0, 0, -0.24, 0, 0, 0, -1.0], np.float32)  # the commanded -24 cm, gripper closed


def test_the_tool_point_cannot_go_below_the_surface(physics_env):
    """Each step commands 24 cm down (and, for two envs, random turns and sideways moves): the finger pads, the
    gripper and the lower links collide with the table (and the sink's floor), so the TCP stays above the table. (In
    the sink the arm, pressing down, slides the closed fingers off the basin floor's side, where the sink's wall is
    not modelled, onto the table.)"""
    env = physics_env
    task_ids = np.array([tasks.SPOON, tasks.CARROT, tasks.CUBE, tasks.EGGPLANT])
    state = env.reset(jax.random.PRNGKey(0), np.array([0, 5, 10, 3]), task_ids)
    rng = np.random.default_rng(0)
    lowest = np.full(SMALL_BATCH, np.inf)
    for _ in range(8):
        actions = np.tile(DOWN, (SMALL_BATCH, 1))
        actions[1, 3:6] = rng.uniform(-0.5, 0.5, 3)
        actions[2, :2] = rng.uniform(-0.05, 0.05, 2)
        actions[2, 3:6] = rng.uniform(-0.5, 0.5, 3)
        state = env.step(state, actions)
        lowest = np.minimum(lowest, np.asarray(env.tcp(state)[0])[:, 2])
    assert not np.asarray(state.metrics["invalid"]).any()
    # The pads reach 12 mm below the TCP; their soft contacts give up to ~1 cm when the arm, driven at its force
    # limits, drops the fingers off the sink's floor onto the table.
    assert (lowest > 0.002).all(), lowest
    # And the commanded target is far below: it is the contacts that hold the tool up.
    assert (np.asarray(state.info["target_pos"])[:, 2] < -0.5).all()


def _toward(target_pos, goal, step=0.03):
    delta = goal - target_pos
    return delta * min(1.0, step / (np.linalg.norm(delta) + 1e-9))


def test_a_knocked_plate_moves(physics_env):
    """The closed gripper, lowered beside the carrot task's plate, sweeps through where the plate lies: the plate
    (a free body since issue 17) is pushed away, and stays on the table."""
    env = physics_env
    task_ids = np.full(SMALL_BATCH, tasks.CARROT)
    state = env.reset(jax.random.PRNGKey(0), np.arange(SMALL_BATCH), task_ids)
    plate0 = np.asarray(env.target_position(state))
    plate_half = tasks.TARGET_HALF[tasks.CARROT]
    # Start beyond the plate's edge on the side away from the carrot, sweep 12 cm across its centre, the pads' lowest
    # point 2 mm above the table (below the plate's 6 mm top).
    away = plate0[:, :2] - np.asarray(state.info["source_init_pos"])[:, :2]
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    start = plate0[:, :2] + (plate_half[0] + 0.03) * away
    end = start - 0.12 * away
    tcp_z = 0.014
    waypoints = [np.c_[start, np.full(SMALL_BATCH, 0.06)], np.c_[start, np.full(SMALL_BATCH, tcp_z)],
                 np.c_[end, np.full(SMALL_BATCH, tcp_z)]]
    for goal, steps in zip(waypoints, (10, 4, 6)):
        for _ in range(steps):
            target = np.asarray(state.info["target_pos"])
            actions = np.tile(DOWN, (SMALL_BATCH, 1))
            actions[:, :3] = [_toward(target[b], goal[b]) for b in range(SMALL_BATCH)]
            state = env.step(state, actions)
    plate = np.asarray(env.target_position(state))
    moved = np.linalg.norm(plate[:, :2] - plate0[:, :2], axis=1)
    assert (moved > 0.03).all(), moved
    assert np.allclose(plate[:, 2], tasks.TARGET_REST_Z[tasks.CARROT], atol=0.003), plate[:, 2]
    assert not np.asarray(state.metrics["invalid"]).any()


def test_policies_that_never_grasp_fail(physics_env):
    """The random policy (one canonical episode per task) and the push-only policy (four eggplant episodes, one per
    yaw and row of the grid) solve nothing; the push-only policy does move the eggplant, into the ridge."""
    env = physics_env
    task_ids = np.arange(SMALL_BATCH)
    state = env.reset(jax.random.PRNGKey(0), np.array([0, 7, 14, 21]), task_ids)
    policy = baselines.RandomPolicy()
    memory = policy.initial_memory(task_ids, jax.random.split(jax.random.PRNGKey(1), SMALL_BATCH))
    for _ in range(env.trace_length):
        actions, memory = policy.act({"env_state": state}, memory)
        state = env.step(state, actions[:, 0])
    assert not np.asarray(state.metrics["ever_success"]).any()

    eggplant = np.full(SMALL_BATCH, tasks.EGGPLANT)
    state = env.reset(jax.random.PRNGKey(0), np.array([0, 5, 13, 22]), eggplant)
    pusher = expert.init_pusher(SMALL_BATCH)
    start = np.asarray(state.info["source_init_pos"])
    for _ in range(env.trace_length):
        actions, pusher = expert.pusher_action(env, state, pusher)
        state = env.step(state, actions)
    assert np.asarray(state.done).all() and not np.asarray(state.metrics["ever_success"]).any()
    source = np.asarray(env.source_pose(state)[0])
    assert (np.linalg.norm(source[:, :2] - start[:, :2], axis=1) > 0.02).any()
    ridge_y = scene.sink_origin_in_base()[1] - np.asarray(scene.SINK_BOXES["sink_ridge"][0][1])
    basket_y = np.asarray(env.target_position(state))[:, 1]
    assert (np.sign(source[:, 1] - ridge_y) != np.sign(basket_y - ridge_y)).all()  # never past the ridge
