"""The four SimplerEnv WidowX Bridge tasks: instructions, the 24 canonical placements, random
placements for data collection, and SimplerEnv's success rule (REFERENCE 3.1, 3.4, 3.5).

Placements are given in SimplerEnv's world frame (as its configs are) and converted to the robot
base frame, which is the model's world frame (`scene.world_to_base_xy`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.sim import scene

TASK_NAMES = (
    "widowx_spoon_on_towel",
    "widowx_carrot_on_plate",
    "widowx_stack_cube",
    "widowx_put_eggplant_in_basket",
)
SIMPLER_ENV_IDS = (
    "PutSpoonOnTableClothInScene-v0",
    "PutCarrotOnPlateInScene-v0",
    "StackGreenCubeOnYellowCubeBakedTexInScene-v0",
    "PutEggplantInBasketScene-v0",
)
INSTRUCTIONS = (
    "put the spoon on the towel",
    "put carrot on plate",
    "stack the green block on the yellow block",
    "put eggplant into yellow basket",
)
# The column titles of the paper's Table 1, by task name.
TASK_TITLES = {
    "widowx_spoon_on_towel": "Spoon on Towel",
    "widowx_carrot_on_plate": "Carrot on Plate",
    "widowx_stack_cube": "Stack Cube",
    "widowx_put_eggplant_in_basket": "Eggplant in Basket",
}
MAX_EPISODE_STEPS = (60, 60, 60, 120)
SCENE_OF_TASK = ("flat", "flat", "flat", "sink")
NUM_TASKS = 4
NUM_CANONICAL_EPISODES = 24
SPOON, CARROT, CUBE, EGGPLANT = range(4)

# The success z window above the target: 0.02 m, 0.06 m for the eggplant (MS2 evaluate).
Z_WINDOW = np.array([0.02, 0.02, 0.02, 0.06])
XY_SLACK = 0.003
# Carrot and cube also require that the source touches nothing but its target or the robot.
REQUIRES_ONLY_TARGET_CONTACT = np.array([False, True, True, False])

SOURCE_HALF = np.array([np.asarray(s.size) / 2 for s in scene.SOURCE_OBJECTS])  # (4, 3)
TARGET_HALF = np.array([np.asarray(t.size) / 2 for t in scene.TARGET_OBJECTS])
# The surface each task's source starts on: the table (z = 0 in the base frame) or the sink's basin floor; and its
# target's: the table or the sink's basket floor. The centre heights of objects resting there follow.
SOURCE_SURFACE_Z = np.array([0.0, 0.0, 0.0, scene.sink_surface_z("sink_basin_floor")])
TARGET_SURFACE_Z = np.array([0.0, 0.0, 0.0, scene.sink_surface_z("sink_basket_floor")])
SOURCE_REST_Z = SOURCE_SURFACE_Z + SOURCE_HALF[:, 2]
TARGET_REST_Z = TARGET_SURFACE_Z + TARGET_HALF[:, 2]
XY_RADIUS = np.linalg.norm(TARGET_HALF[:, :2], axis=1) + XY_SLACK


def task_id(name: str) -> int:
    if name not in TASK_NAMES:
        raise ValueError(f"unknown task {name!r}; expected one of {TASK_NAMES}")
    return TASK_NAMES.index(name)


def _corner_pair_configs(center, half_edge):
    """All ordered pairs (source corner, target corner) of a square's 4 corners, source outer."""
    corners = np.array([[0, 0], [0, 1], [1, 0], [1, 1]]) * 2 * half_edge - half_edge + np.asarray(center)
    return [(corners[i], corners[j]) for i in range(4) for j in range(4) if i != j]


def _canonical_world_layouts(task: int):
    """(source xy, source yaw, target xy, target yaw) in SimplerEnv's world frame for ids 0..23."""
    if task in (SPOON, CARROT):
        xy_configs = _corner_pair_configs((-0.16, 0.0), 0.075)
        yaws = (0.0, np.pi / 2) if task == SPOON else (np.pi, -np.pi / 2)
    elif task == CUBE:
        xy_configs = _corner_pair_configs((-0.16, 0.0), 0.05) + _corner_pair_configs((-0.16, 0.0), 0.10)
        yaws = (0.0,)
    else:
        xy_configs = [((x, y), (-0.125, 0.025)) for x in (-0.115, -0.095) for y in (0.191, 0.201, 0.211, 0.221)]
        yaws = (0.0, np.pi / 4, -np.pi / 4)
    n_xy, n_yaw = len(xy_configs), len(yaws)
    layouts = []
    for episode in range(NUM_CANONICAL_EPISODES):
        src_xy, tgt_xy = xy_configs[(episode % (n_xy * n_yaw)) // n_yaw]
        layouts.append((np.asarray(src_xy), yaws[episode % n_yaw], np.asarray(tgt_xy), 0.0))
    return layouts


def canonical_layouts() -> dict:
    """Arrays (4 tasks, 24 episodes, ...) in the base frame: source_xy, source_yaw, target_xy,
    target_yaw."""
    out = {k: np.zeros((NUM_TASKS, NUM_CANONICAL_EPISODES) + s) for k, s in
           (("source_xy", (2,)), ("source_yaw", ()), ("target_xy", (2,)), ("target_yaw", ()))}
    for task in range(NUM_TASKS):
        for episode, (sxy, syaw, txy, tyaw) in enumerate(_canonical_world_layouts(task)):
            # The base is yawed 180 degrees in SimplerEnv's world, so yaws shift by pi.
            out["source_xy"][task, episode] = scene.world_to_base_xy(sxy, SCENE_OF_TASK[task])
            out["target_xy"][task, episode] = scene.world_to_base_xy(txy, SCENE_OF_TASK[task])
            out["source_yaw"][task, episode] = syaw - np.pi
            out["target_yaw"][task, episode] = tyaw - np.pi
    return out


# Random placements for data collection, in the base frame: a rectangle around the canonical
# workspace (flat table: x 0.21..0.41, y -0.12..0.12), source and target at least MIN_SEPARATION
# apart so they start clear of each other.
RANDOM_REGION_LOW = {"flat": np.array([0.21, -0.12]), "sink": np.array([0.20, -0.17])}
RANDOM_REGION_HIGH = {"flat": np.array([0.41, 0.12]), "sink": np.array([0.28, -0.10])}
MIN_SEPARATION = np.array([0.13, 0.13, 0.06, 0.15])

# When a layout coincides with a canonical one (random layouts never do, so that demonstrations are never
# collected on the evaluation's layouts): for the same task, the source within COINCIDE_XY_TOLERANCE of the
# canonical source, the target within COINCIDE_XY_TOLERANCE of the canonical target, and the source's yaw
# within COINCIDE_YAW_TOLERANCE of the canonical yaw modulo the source's symmetry (every source is a box: a
# half turn maps it onto itself, a quarter turn too for the cube). The targets' yaw is -pi in every layout,
# canonical or random, so it is not compared. 2 cm is twice the finest spacing of the canonical grids (the
# eggplant's 1 cm).
COINCIDE_XY_TOLERANCE = 0.02
COINCIDE_YAW_TOLERANCE = float(np.deg2rad(20.0))
SOURCE_YAW_PERIOD = np.array([np.pi, np.pi, np.pi / 2, np.pi])


def coincides_with_canonical(task, source_xy, source_yaw, target_xy, xp=np):
    """Whether a layout coincides with any of the task's 24 canonical layouts (rule above). Broadcasts over
    leading axes of `task` (...), `source_xy` (..., 2), `source_yaw` (...), `target_xy` (..., 2); `xp` is numpy
    on the host or jax.numpy inside `random_layout`."""
    c = canonical_layouts()
    task = xp.asarray(task)
    canon_src = xp.asarray(c["source_xy"])[task]  # (..., 24, 2)
    canon_tgt = xp.asarray(c["target_xy"])[task]
    canon_yaw = xp.asarray(c["source_yaw"])[task]  # (..., 24)
    period = xp.asarray(SOURCE_YAW_PERIOD)[task][..., None]
    near_src = xp.linalg.norm(xp.asarray(source_xy)[..., None, :] - canon_src, axis=-1) < COINCIDE_XY_TOLERANCE
    near_tgt = xp.linalg.norm(xp.asarray(target_xy)[..., None, :] - canon_tgt, axis=-1) < COINCIDE_XY_TOLERANCE
    yaw_diff = xp.mod(xp.asarray(source_yaw)[..., None] - canon_yaw, period)
    near_yaw = xp.minimum(yaw_diff, period - yaw_diff) < COINCIDE_YAW_TOLERANCE
    return xp.any(near_src & near_tgt & near_yaw, axis=-1)


def random_layout(rng, task):
    """A random (source_xy, source_yaw, target_xy, target_yaw) for one env (jittable; task traced), never one that
    coincides with a canonical layout (`coincides_with_canonical`).

    The eggplant's basket stays at its canonical place (it sits in the sink); its source moves.
    """
    k_src, k_tgt, k_yaw = jax.random.split(rng, 3)
    is_sink = task == EGGPLANT
    low = jnp.where(is_sink, jnp.asarray(RANDOM_REGION_LOW["sink"]), jnp.asarray(RANDOM_REGION_LOW["flat"]))
    high = jnp.where(is_sink, jnp.asarray(RANDOM_REGION_HIGH["sink"]), jnp.asarray(RANDOM_REGION_HIGH["flat"]))
    flat_low, flat_high = jnp.asarray(RANDOM_REGION_LOW["flat"]), jnp.asarray(RANDOM_REGION_HIGH["flat"])
    # Rejection sampling with a fixed number of candidates keeps shapes static.
    candidates = 64
    src = jax.random.uniform(k_src, (candidates, 2), minval=low, maxval=high)
    tgt = jax.random.uniform(k_tgt, (candidates, 2), minval=flat_low, maxval=flat_high)
    basket = jnp.asarray(canonical_layouts()["target_xy"][EGGPLANT, 0])
    tgt = jnp.where(is_sink, basket[None, :], tgt)
    yaw = jax.random.uniform(k_yaw, (candidates,), minval=-np.pi, maxval=np.pi)
    ok = jnp.linalg.norm(src - tgt, axis=-1) >= jnp.asarray(MIN_SEPARATION)[task]
    ok = ok & ~coincides_with_canonical(jnp.full((candidates,), task), src, yaw, tgt, xp=jnp)
    # If no candidate qualifies (rare: under 1e-4 per draw) the first is taken; `sim.collect` checks every
    # layout it keeps again on the host and drops one that coincides.
    first = jnp.argmax(ok)
    return src[first], yaw[first], tgt[first], jnp.asarray(-np.pi)


def success_flags(task, source_pos, target_pos, touches_other):
    """SimplerEnv's `PutOnInSceneEnv.evaluate` for one env (jittable).

    source_pos / target_pos: centre-of-mass positions (3,). touches_other: the source touches
    something other than its target or the robot (only used by carrot and cube).
    Half extents are those of the settled pose; all our placements are yaw-only, which leaves the
    xy norm and the z half-extent unchanged.
    Returns (success, xy_flag, z_flag).
    """
    xy_radius = jnp.asarray(XY_RADIUS)[task]
    offset = source_pos - target_pos
    xy_flag = jnp.linalg.norm(offset[:2]) <= xy_radius
    z_limit = jnp.asarray(TARGET_HALF[:, 2])[task] + jnp.asarray(SOURCE_HALF[:, 2])[task] + jnp.asarray(Z_WINDOW)[task]
    z_flag = (offset[2] > 0) & (offset[2] <= z_limit)
    contact_ok = ~(jnp.asarray(REQUIRES_ONLY_TARGET_CONTACT)[task] & touches_other)
    return xy_flag & z_flag & contact_ok, xy_flag, z_flag
