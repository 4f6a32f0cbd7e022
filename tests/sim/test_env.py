"""Physics-level tests of the env: hand-placed objects and the success rule, determinism, invalid envs.

All use the session's physics-only env (the C engine) with batches of SMALL_BATCH envs."""

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.sim import tasks
from tests.sim.conftest import OPEN, PLACED_ON_TARGETS_SUCCESS, SMALL_BATCH, hand_placed_on_targets, place_sources


def _settle(env, state, steps=3):
    for _ in range(steps):
        state = env.step(state, np.tile(OPEN, (SMALL_BATCH, 1)))
    return state


def test_hand_placed_successes_and_the_contact_rule(physics_env):
    env = physics_env
    state, poses = hand_placed_on_targets(env)
    state = _settle(env, place_sources(env, state, poses))
    success = np.asarray(state.metrics["success"])
    assert success.tolist() == PLACED_ON_TARGETS_SUCCESS
    # The tipped carrot passes distance and height: it is the table contact that fails it.
    src, _ = env.source_pose(state)
    _, xy_flag, z_flag = tasks.success_flags(tasks.CARROT, src[1], env.target_position(state)[1], jnp.array(False))
    assert bool(xy_flag) and bool(z_flag)
    touches_other, _, _ = env.contact_summary(jax.tree.map(lambda x: x[1], state.data), tasks.CARROT)
    assert bool(touches_other)
    assert not np.any(np.asarray(state.metrics["invalid"]))


def test_hand_placed_failures(physics_env):
    env = physics_env
    task_ids = np.array([tasks.SPOON, tasks.SPOON, tasks.CUBE, tasks.EGGPLANT])
    state = env.reset(jax.random.PRNGKey(1), np.array([0, 0, 0, 0]), task_ids)
    tgt = np.asarray(env.target_position(state))
    half_src, half_tgt = tasks.SOURCE_HALF[task_ids], tasks.TARGET_HALF[task_ids]
    radius = tasks.XY_RADIUS[task_ids]
    poses = [
        (tgt[0, 0] - 0.01, tgt[0, 1] + 0.02, tgt[0, 2] + half_tgt[0, 2] + half_src[0, 2] + 0.001, 0.3),  # on towel
        # On the table, centre 4 mm beyond the xy radius: just outside the distance threshold.
        (tgt[1, 0] + radius[1] + 0.004, tgt[1, 1], half_src[1, 2], 0.0),
        # Green cube on the table beside the yellow one, touching it.
        (tgt[2, 0] + 0.0305, tgt[2, 1], half_src[2, 2], 0.0),
        # Eggplant on the sink's basin floor, on the far side of the ridge from the basket.
        (tgt[3, 0], tgt[3, 1] - 0.12, tasks.SOURCE_REST_Z[3], 0.0),
    ]
    state = _settle(env, place_sources(env, state, poses))
    assert np.asarray(state.metrics["success"]).tolist() == [True, False, False, False]
    trace = np.asarray(state.metrics["success_trace"])
    assert trace[0, :3].all() and not trace[1:, :3].any() and not trace[:, 3:].any()


def test_same_seed_same_episodes_same_outcome(physics_env):
    env = physics_env
    episode_ids = np.array([3, -1, 17, -1])  # -1: a random layout drawn from the seed
    task_ids = np.array([0, 1, 2, 3])
    actions = jax.random.uniform(jax.random.PRNGKey(7), (3, SMALL_BATCH, 7), minval=-0.02, maxval=0.02)
    actions = actions.at[..., 6].set(jnp.array([1.0, -1.0, 1.0]) [:, None])

    def run(seed):
        state = env.reset(jax.random.PRNGKey(seed), episode_ids, task_ids)
        first = np.asarray(state.data.qpos)
        for a in actions:
            state = env.step(state, a)
        return first, np.asarray(state.obs["state"]), np.asarray(state.data.qpos), np.asarray(state.metrics["success"])

    a, b, c = run(0), run(0), run(1)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    # Canonical episodes do not depend on the seed; random layouts do.
    src_adr = env.index.source_qpos_adr
    for env_index, task in enumerate(task_ids):
        sl = slice(int(src_adr[task]), int(src_adr[task]) + 2)
        same = np.array_equal(a[0][env_index, sl], c[0][env_index, sl])
        assert same == (episode_ids[env_index] >= 0)


def test_nan_and_inf_actions_mark_envs_invalid(physics_env):
    env = physics_env
    state = env.reset(jax.random.PRNGKey(0), np.array([0, 1, 2, 3]), np.array([1, 1, 1, 1]))
    actions = np.tile(OPEN, (SMALL_BATCH, 1))
    actions[1, 0] = np.nan
    actions[2, 6] = np.inf
    state = env.step(state, actions)
    invalid = np.asarray(state.metrics["invalid"])
    assert invalid.tolist() == [False, True, True, False]
    assert int(invalid.sum()) == 2
    assert np.asarray(state.done).tolist() == [False, True, True, False]
    assert np.all(np.isfinite(np.asarray(state.data.qpos)))
    # An invalid env is frozen and never a success, whatever happens next.
    frozen = np.asarray(state.data.qpos[1])
    state = env.step(state, np.tile(OPEN, (SMALL_BATCH, 1)))
    np.testing.assert_array_equal(np.asarray(state.data.qpos[1]), frozen)
    assert not np.asarray(state.metrics["success"])[1:3].any()
