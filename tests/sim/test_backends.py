"""The MJX backend still compiles and steps a batch, and agrees with MuJoCo's C engine, which every other simulator test
uses. One MJX compile (the step at batch SMALL_BATCH, checked): the episodes are the C engine's resets, continued on MJX
(`MjxBridgeEnv.from_state`), so MJX's reset is not compiled here (`benchmarks/expert_canonical.py --backends
mujoco,mjx` runs both backends' own resets and the 96 canonical expert episodes)."""

import jax
import numpy as np
import pytest

from anchorvla_jax.sim import env as env_lib
from tests.sim.conftest import OPEN, PLACED_ON_TARGETS_SUCCESS, SMALL_BATCH, hand_placed_on_targets, place_sources

# Free space (the arm moving, the objects at rest): the two engines integrate the same model and the same actuator
# targets (the controller is shared code), in float64 and float32, with their own constraint solvers; 3 mm is the
# gap they keep (docs/benchmarks.md: below 1 mm over 20 steps), a tenth of the smallest object (the 30 mm cubes).
FREE_SPACE_TOLERANCE = 3e-3


@pytest.fixture(scope="module")
def mjx_env():
    return env_lib.BridgeEnv(env_lib.BridgeEnvConfig(render=False, backend="mjx"))


def test_mjx_continues_the_c_engines_episodes_alike(physics_env, mjx_env):
    c_env = physics_env
    assert (c_env.backend, mjx_env.backend) == ("mujoco", "mjx") and mjx_env.jittable and not c_env.jittable
    # Free space: one canonical episode per task, the same random small moves of the open gripper on both.
    state = c_env.reset(jax.random.PRNGKey(0), np.array([0, 7, 14, 21]), np.arange(SMALL_BATCH))
    actions = np.array(jax.random.uniform(jax.random.PRNGKey(3), (6, SMALL_BATCH, 7), minval=-0.02, maxval=0.02))
    actions[..., 6] = 1.0
    on_c, on_mjx = state, mjx_env.from_state(state)
    for action in actions:
        on_c, on_mjx = c_env.step(on_c, action), mjx_env.step(on_mjx, action)
        for read in (lambda env, s: env.tcp(s)[0], lambda env, s: env.source_pose(s)[0]):
            gap = np.linalg.norm(np.asarray(read(c_env, on_c)) - np.asarray(read(mjx_env, on_mjx)), axis=-1)
            assert gap.max() < FREE_SPACE_TOLERANCE, gap
    np.testing.assert_allclose(np.asarray(on_c.obs["state"]), np.asarray(on_mjx.obs["state"]),
                               atol=FREE_SPACE_TOLERANCE)
    assert np.asarray(on_mjx.info["step"]).tolist() == [len(actions)] * SMALL_BATCH
    assert mjx_env.step.__wrapped__._cache_size() == 1  # `from_state`'s state and `step`'s own: one MJX compile
    # Contacts: objects placed on and beside their targets settle to the same successes on both (MJX's contact
    # rows against the C engine's contact list, through the one success rule).
    state, poses = hand_placed_on_targets(c_env)
    placed = place_sources(c_env, state, poses)
    on_c, on_mjx = placed, mjx_env.from_state(placed)
    hold = np.tile(OPEN, (SMALL_BATCH, 1))
    for _ in range(3):
        on_c, on_mjx = c_env.step(on_c, hold), mjx_env.step(on_mjx, hold)
    assert np.asarray(on_c.metrics["success"]).tolist() == PLACED_ON_TARGETS_SUCCESS
    assert np.asarray(on_mjx.metrics["success"]).tolist() == PLACED_ON_TARGETS_SUCCESS
    gap = np.linalg.norm(np.asarray(c_env.source_pose(on_c)[0]) - np.asarray(mjx_env.source_pose(on_mjx)[0]), axis=-1)
    assert gap.max() < FREE_SPACE_TOLERANCE, gap
