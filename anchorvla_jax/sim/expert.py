"""Scripted expert: pick the task's source object and place it on its target, from simulator state.

A per-env state machine, jittable and vmapped over the batch:

    APPROACH (above the object, gripper open, yaw aligned to close across the object's short side)
    -> DESCEND -> CLOSE -> LIFT (back to APPROACH if the object did not come up)
    -> CARRY (closed loop on the object's measured xy) -> LOWER -> RELEASE -> RETREAT

Actions follow the env's convention: [dx, dy, dz, axis-angle (3), gripper -1 closed / +1 open] in the
base frame, applied to the controller's previous target. `noise_scale` > 0 perturbs the actions,
the grasp point along the object and the carry height, for varied demonstrations.
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.sim import controller, scene, tasks

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT = range(8)

MAX_TRANSLATION_PER_STEP = 0.03  # m per 5 Hz step (BridgeData's typical action magnitude)
MAX_ROTATION_PER_STEP = 0.25  # rad per step
HOVER_HEIGHT = 0.07  # above the grasp height
CARRY_HEIGHT = 0.11  # TCP height above the source's starting surface while carrying
# In the sink the eggplant is lifted over the ridge between basin and basket (its top 6 cm above the basin floor):
# the TCP carries 4.5 cm above the ridge, so that the held eggplant (its bottom ~2 cm below the TCP) clears it.
RIDGE_CLEARANCE = 0.045
MIN_GRASP_TCP_Z = 0.016  # above the surface: the pads reach 12 mm below the TCP; keep them clear of it
PLACE_CLEARANCE = 0.012  # object bottom above the target's top when released
EGGPLANT_PLACE_CLEARANCE = 0.03  # the eggplant's, above the basket floor: less lowering inside the basket
CLOSE_STEPS, RELEASE_STEPS = 3, 4
# Opening in small finger steps lets the contacts relax: snapping the fingers open releases the
# contact penetration at once and can throw a light object off its target.
RELEASE_FINGER_STEP = 0.003
# After the release the gripper opens fully where it is for this many steps before it lifts straight up: opening and
# lifting at once dragged a released spoon (on its free towel) off the towel on MJX.
RETREAT_PAUSE = 2
# The eggplant is lowered into the basket at this speed (m per step): lowered at the full speed, one held off-centre
# slipped in the grasp (MJX) or caught the basket's far wall (the C engine). The other tasks' 60 steps leave no time.
LOWER_SPEED = 0.015
REACHED_TOLERANCE = 0.008
PHASE_TIMEOUT = 12
LOST_DISTANCE = 0.06  # object this far from the TCP while carrying: it was dropped
LIFT_CHECK = 0.02  # the object must have risen this much by the end of LIFT
# Down-pointing TCP with tool y along base y (Bridge's rpy = 0).
ROT_DOWN = jnp.asarray(controller.BRIDGE_DEFAULT_ROT)
# Grasp symmetry: boxes look the same after a half turn, cubes after a quarter turn.
YAW_PERIOD = jnp.asarray([np.pi, np.pi, np.pi / 2, np.pi])


@flax.struct.dataclass
class ExpertState:
    phase: jax.Array
    phase_steps: jax.Array
    grasp_yaw: jax.Array
    hold_offset_z: jax.Array  # TCP z minus object z while held
    grasp_shift: jax.Array  # grasp point along the object's long axis (m)
    carry_offset: jax.Array  # added to `carry_height(task)`
    release_from: jax.Array  # finger position when the release starts
    rng: jax.Array


def carry_height(task):
    """TCP height (base frame) while carrying the task's source: CARRY_HEIGHT above its surface, and over the sink's
    ridge for the eggplant."""
    surface = jnp.asarray(tasks.SOURCE_SURFACE_Z)[task]
    ridge = scene.sink_surface_z("sink_ridge") + RIDGE_CLEARANCE
    return jnp.where(task == tasks.EGGPLANT, jnp.maximum(surface + CARRY_HEIGHT, ridge), surface + CARRY_HEIGHT)


def init_expert(rng, batch_size: int, noise_scale: float = 0.0) -> ExpertState:
    rngs = jax.random.split(rng, batch_size + 1)
    k_shift, k_height = jax.random.split(rngs[0])
    return ExpertState(
        phase=jnp.zeros((batch_size,), jnp.int32),
        phase_steps=jnp.zeros((batch_size,), jnp.int32),
        grasp_yaw=jnp.zeros((batch_size,)),
        hold_offset_z=jnp.zeros((batch_size,)),
        grasp_shift=noise_scale * jax.random.uniform(k_shift, (batch_size,), minval=-0.012, maxval=0.012),
        carry_offset=noise_scale * jax.random.uniform(k_height, (batch_size,), minval=-0.02, maxval=0.03),
        release_from=jnp.zeros((batch_size,)),
        rng=rngs[1:],
    )


def _rz(yaw):
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap_near(angle, reference, period):
    return angle + period * jnp.round((reference - angle) / period)


def _finger_target_to_gripper_action(finger_target):
    lo, hi = scene.FINGER_TARGET_RANGE
    return jnp.clip(2.0 * (finger_target - lo) / (hi - lo) - 1.0, -1.0, 1.0)


def _expert_one(es, target_pos, target_rot, tcp_pos, src_pos, src_rot, tgt_pos, task, finger_q, noise_scale):
    phase, steps = es.phase, es.phase_steps
    src_half_z = jnp.asarray(tasks.SOURCE_HALF[:, 2])[task]
    tgt_top = tgt_pos[2] + jnp.asarray(tasks.TARGET_HALF[:, 2])[task]
    long_axis = src_rot[:, 0]
    object_yaw = jnp.arctan2(src_rot[1, 0], src_rot[0, 0])
    current_tool_yaw = jnp.arctan2(-target_rot[0, 1], target_rot[1, 1])
    yaw_candidate = _wrap_near(object_yaw, current_tool_yaw, YAW_PERIOD[task])
    grasp_xy = src_pos[:2] + es.grasp_shift * long_axis[:2]
    grasp_z = jnp.maximum(src_pos[2], jnp.asarray(tasks.SOURCE_SURFACE_Z)[task] + MIN_GRASP_TCP_Z)
    carry_z = carry_height(task) + es.carry_offset
    # Lock the yaw once the descent starts so the gripper does not turn with a nudged object.
    grasp_yaw = jnp.where(phase == APPROACH, yaw_candidate, es.grasp_yaw)
    goal_rot = _rz(grasp_yaw) @ ROT_DOWN
    carry_xy = tcp_pos[:2] + (tgt_pos[:2] - src_pos[:2])  # move the held object over the target
    clearance = jnp.where(task == tasks.EGGPLANT, EGGPLANT_PLACE_CLEARANCE, PLACE_CLEARANCE)
    place_z = tgt_top + src_half_z + clearance + es.hold_offset_z

    goal = jnp.select(
        [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == LIFT, phase == CARRY,
         phase == LOWER, phase == RELEASE],
        [jnp.append(grasp_xy, grasp_z + HOVER_HEIGHT), jnp.append(grasp_xy, grasp_z), target_pos,
         jnp.append(target_pos[:2], carry_z), jnp.append(carry_xy, carry_z),
         jnp.append(target_pos[:2], place_z), target_pos],
        jnp.where(steps < RETREAT_PAUSE, target_pos, jnp.append(target_pos[:2], carry_z + 0.03)),
    )
    close = (phase >= CLOSE) & (phase <= LOWER)
    reached = jnp.linalg.norm(tcp_pos - goal) < REACHED_TOLERANCE
    rot_err = controller.matrix_to_axis_angle(goal_rot @ target_rot.T)
    aligned = jnp.linalg.norm(rot_err) < 0.05
    lifted = src_pos[2] - src_half_z - jnp.asarray(tasks.SOURCE_SURFACE_Z)[task] > LIFT_CHECK
    over_target = jnp.linalg.norm(src_pos[:2] - tgt_pos[:2]) < 0.006
    timeout = steps >= PHASE_TIMEOUT

    advance = jnp.select(
        [phase == APPROACH, phase == DESCEND, phase == CLOSE, phase == LIFT, phase == CARRY,
         phase == LOWER, phase == RELEASE],
        [(reached & aligned) | timeout, reached | timeout, steps >= CLOSE_STEPS - 1, reached | timeout,
         (over_target & reached) | timeout, reached | timeout, steps >= RELEASE_STEPS - 1],
        False,
    )
    # A grasp that did not lift the object, or an object lost on the way: open and start again.
    lost = ((phase == CARRY) | (phase == LOWER)) & (jnp.linalg.norm(src_pos - tcp_pos) > LOST_DISTANCE)
    regrasp = ((phase == LIFT) & advance & ~lifted) | lost
    next_phase = jnp.where(regrasp, APPROACH, jnp.where(advance, jnp.minimum(phase + 1, RETREAT), phase))
    hold_offset_z = jnp.where((phase == LIFT) & advance, tcp_pos[2] - src_pos[2], es.hold_offset_z)

    k_pos, k_rot, k_next = jax.random.split(es.rng, 3)
    delta = goal - target_pos
    speed = jnp.where((phase == LOWER) & (task == tasks.EGGPLANT), LOWER_SPEED, MAX_TRANSLATION_PER_STEP)
    delta = delta * jnp.minimum(1.0, speed / (jnp.linalg.norm(delta) + 1e-9))
    moving = (phase != CLOSE) & (phase != RELEASE)
    delta = delta + moving * noise_scale * 0.004 * jax.random.normal(k_pos, (3,))
    rot = rot_err * jnp.minimum(1.0, MAX_ROTATION_PER_STEP / (jnp.linalg.norm(rot_err) + 1e-9))
    rot = rot + moving * noise_scale * 0.01 * jax.random.normal(k_rot, (3,))
    release = _finger_target_to_gripper_action(es.release_from + RELEASE_FINGER_STEP * (steps + 1))
    gripper = jnp.where(close & ~regrasp, -1.0, jnp.where(phase == RELEASE, release, 1.0))
    release_from = jnp.where((phase == LOWER) & advance, finger_q, es.release_from)
    action = jnp.concatenate([delta, rot, gripper[None]])
    new_state = ExpertState(
        phase=next_phase,
        phase_steps=jnp.where(next_phase != phase, 0, steps + 1),
        grasp_yaw=grasp_yaw,
        hold_offset_z=hold_offset_z,
        grasp_shift=es.grasp_shift,
        carry_offset=es.carry_offset,
        release_from=release_from,
        rng=k_next,
    )
    return action, new_state


def expert_action(env, env_state, expert_state: ExpertState, noise_scale: float = 0.0):
    """(actions (B, 7), new expert state) for a batch; jittable (env is static)."""
    tcp_pos, _ = env.tcp(env_state)
    src_pos, src_rot = env.source_pose(env_state)
    tgt_pos = env.target_position(env_state)
    info = env_state.info
    finger_q = env_state.data.qpos[:, env.index.finger_qpos_adr[0]]
    return jax.vmap(_expert_one, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, 0, None))(
        expert_state, info["target_pos"], info["target_rot"], tcp_pos, src_pos, src_rot, tgt_pos,
        info["task_id"], finger_q, noise_scale)


def rollout(env, rng, episode_ids, task_ids, noise_scale: float = 0.0, num_steps: int | None = None,
            record_fn=None):
    """Run the expert for `num_steps` control steps (default: the env's longest episode): in one jitted scan
    where the env's step can be traced (MJX), else in a host loop around the jitted expert (the C engine).
    Returns the final env state and the per-step records stacked on axis 0: by default
    (obs before the step, action, done before the step); `record_fn(env, state, expert_state)`
    replaces the obs part with its own pytree."""
    num_steps = int(env.trace_length if num_steps is None else num_steps)
    k_reset, k_expert = jax.random.split(rng)
    episode_ids, task_ids = jnp.asarray(episode_ids, jnp.int32), jnp.asarray(task_ids, jnp.int32)
    if not env.jittable:
        return _host_rollout(env, k_reset, k_expert, episode_ids, task_ids, noise_scale, num_steps, record_fn)

    @jax.jit
    def run(k_reset, k_expert, episode_ids, task_ids):
        state = env.reset(k_reset, episode_ids, task_ids)
        es = init_expert(k_expert, episode_ids.shape[0], noise_scale)

        def body(carry, _):
            state, es = carry
            action, es = expert_action(env, state, es, noise_scale)
            new_state = env.step(state, action)
            recorded = state.obs if record_fn is None else record_fn(env, state, es)
            out = (recorded, action, state.done)
            return (new_state, es), out

        (state, es), trajectory = jax.lax.scan(body, (state, es), None, length=num_steps)
        return state, trajectory

    return run(k_reset, k_expert, episode_ids, task_ids)


@functools.partial(jax.jit, static_argnames=("env", "noise_scale", "record_fn"))
def _expert_and_record(env, state, expert_state, noise_scale, record_fn):
    action, new_expert_state = expert_action(env, state, expert_state, noise_scale)
    recorded = state.obs if record_fn is None else record_fn(env, state, expert_state)
    return action, new_expert_state, (recorded, action, state.done)


def _host_rollout(env, k_reset, k_expert, episode_ids, task_ids, noise_scale, num_steps, record_fn):
    """`rollout`'s scan as a host loop: the same expert, records and result."""
    state = env.reset(k_reset, episode_ids, task_ids)
    es = init_expert(k_expert, episode_ids.shape[0], noise_scale)
    records = []
    for _ in range(num_steps):
        action, es, record = _expert_and_record(env, state, es, noise_scale, record_fn)
        records.append(jax.device_get(record))
        state = env.step(state, action)
    return state, jax.tree.map(lambda *steps: np.stack(steps), *records)


# ---------------------------------------------------------------------------------------------------------------------
# A push-only policy: the test that a task cannot be solved without a grasp (issue 17). The gripper stays closed; the
# TCP goes down behind the source (on the far side from the target), to just above the surface, and pushes: the
# closed fingers drive the source along the surface towards the target's centre, closed loop on the source's measured
# position, for the rest of the episode.
PUSH_BEHIND, PUSH_DOWN, PUSH = range(3)
PUSH_STANDOFF = 0.05  # start this far behind the source's centre (beyond its half length and the pads)
PUSH_TCP_Z = MIN_GRASP_TCP_Z  # above the surface: the pads' lowest point 4 mm above it


@flax.struct.dataclass
class PusherState:
    phase: jax.Array
    phase_steps: jax.Array
    direction: jax.Array  # (B, 2) the push direction, fixed when the descent starts


def init_pusher(batch_size: int) -> PusherState:
    return PusherState(phase=jnp.zeros((batch_size,), jnp.int32), phase_steps=jnp.zeros((batch_size,), jnp.int32),
                       direction=jnp.zeros((batch_size, 2)))


def _pusher_one(ps, target_pos, target_rot, tcp_pos, src_pos, tgt_pos, task):
    phase, steps = ps.phase, ps.phase_steps
    offset = tgt_pos[:2] - src_pos[:2]
    direction = jnp.where(phase == PUSH_BEHIND, offset / (jnp.linalg.norm(offset) + 1e-9), ps.direction)
    surface = jnp.asarray(tasks.SOURCE_SURFACE_Z)[task]
    behind = src_pos[:2] - PUSH_STANDOFF * direction
    push_xy = tcp_pos[:2] + offset  # drive the source's centre onto the target's
    goal = jnp.select([phase == PUSH_BEHIND, phase == PUSH_DOWN],
                      [jnp.append(behind, surface + HOVER_HEIGHT), jnp.append(behind, surface + PUSH_TCP_Z)],
                      jnp.append(push_xy, surface + PUSH_TCP_Z))
    reached = jnp.linalg.norm(tcp_pos - goal) < REACHED_TOLERANCE
    advance = (phase < PUSH) & (reached | (steps >= PHASE_TIMEOUT))
    next_phase = jnp.where(advance, phase + 1, phase)
    delta = goal - target_pos
    delta = delta * jnp.minimum(1.0, MAX_TRANSLATION_PER_STEP / (jnp.linalg.norm(delta) + 1e-9))
    rot_err = controller.matrix_to_axis_angle(ROT_DOWN @ target_rot.T)
    rot = rot_err * jnp.minimum(1.0, MAX_ROTATION_PER_STEP / (jnp.linalg.norm(rot_err) + 1e-9))
    action = jnp.concatenate([delta, rot, jnp.array([-1.0])])
    return action, PusherState(phase=next_phase, phase_steps=jnp.where(advance, 0, steps + 1), direction=direction)


@jax.jit
def _pusher_batch(ps, target_pos, target_rot, tcp_pos, src_pos, tgt_pos, task):
    return jax.vmap(_pusher_one)(ps, target_pos, target_rot, tcp_pos, src_pos, tgt_pos, task)


def pusher_action(env, env_state, pusher_state: PusherState):
    """(actions (B, 7), new pusher state) for a batch (host function; the policy itself is jitted)."""
    tcp_pos, _ = env.tcp(env_state)
    src_pos, _ = env.source_pose(env_state)
    info = env_state.info
    return _pusher_batch(pusher_state, info["target_pos"], info["target_rot"], tcp_pos, src_pos,
                         env.target_position(env_state), info["task_id"])
