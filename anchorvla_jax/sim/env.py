"""Batched environment for the four SimplerEnv WidowX Bridge tasks, in MuJoCo Playground's style, on either
of two physics backends of the same scene (`scene.build_model`), controller, tasks and success rules:

    env = BridgeEnv(BridgeEnvConfig(render=False))     # backend "auto": the C engine on CPU hosts, else MJX
    state = env.reset(rng, episode_ids, task_ids)      # (B,) int arrays; episode id < 0 = random layout
    state = env.step(state, actions)                   # actions (B, 7)

* `backend="mjx"` (`MjxBridgeEnv`, this module): MJX-JAX; `reset` and `step` are jitted and may be used inside
  other jitted code (`env.jittable`), e.g. a `lax.scan` over a whole episode on an accelerator.
* `backend="mujoco"` (`sim.mujoco_env.MujocoBridgeEnv`): MuJoCo's C engine stepping the envs on a thread pool;
  `reset` and `step` are host functions (`env.jittable` is False) around jitted controller, bookkeeping and
  rendering. On a CPU it is one to two orders of magnitude faster than MJX.

Both return the same `EnvState` (field names, shapes and meaning of `obs`, `metrics`, `info`, and of the
`data` fields the expert, the renderer and the tests read: qpos, qvel, xpos, xmat, mocap_pos, geom_xpos,
geom_xmat, site_xpos, site_xmat). Everything but the physics is this module's code, shared by both. An
environment whose episode has ended (`done`) is frozen: later steps leave it unchanged, so
`metrics["success"]` after the last step is SimplerEnv's number, the success at the final step.

MJX batching: on accelerators each env is vmapped. On CPU the environments run one after another inside
the same compiled call (`lax.map`): XLA:CPU executes MJX's vmapped step several times slower per
environment than the unbatched one (measured: 2.7 ms vs 0.55 ms per env-step on this model), so
`batch_mode="auto"` picks `map` on CPU and `vmap` elsewhere.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
from typing import Callable, Optional

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

with contextlib.redirect_stdout(io.StringIO()):  # MJX's optional Warp backend prints "Failed to import warp" here
    from mujoco import mjx

from anchorvla_jax import sim
from anchorvla_jax.placement import committed_inputs
from anchorvla_jax.sim import controller, scene, tasks

# A contact "touches" when its normal force exceeds this (SimplerEnv: impulse > 1e-6 N s over a 2 ms
# PhysX step, i.e. 5e-4 N).
CONTACT_FORCE_THRESHOLD = 5e-4
# Grasp: both fingers in contact with the normal within 60 degrees of the closing direction, for
# GRASP_CONSECUTIVE_STEPS control steps (MS2).
GRASP_MAX_ANGLE_COS = np.cos(np.deg2rad(60.0))
GRASP_CONSECUTIVE_STEPS = 5
# A simulation whose speeds exceed these has blown up: the env is marked invalid.
DIVERGED_QVEL = 1e3
DIVERGED_QPOS = 10.0
GRIPPER_CLOSED_BELOW = 0.0  # gripper action < 0 commands closing


BACKENDS = sim.BACKENDS


def default_backend() -> str:
    """The C engine on CPU hosts (MJX-JAX compiles for minutes there and steps two orders of magnitude slower),
    MJX on accelerators."""
    return "mujoco" if jax.default_backend() == "cpu" else "mjx"


def resolve_backend(name: str) -> str:
    if name == "auto":
        return default_backend()
    if name not in BACKENDS:
        raise ValueError(f"backend must be 'auto' or one of {BACKENDS}, got {name!r}")
    return name


def diverged(qpos, qvel, xp=jnp):
    """Whether a simulation has blown up (non-finite, or beyond DIVERGED_QPOS / DIVERGED_QVEL), over the last
    axis: one env's (nq,), (nv,) or a batch's. `xp`: jax.numpy in traced code, numpy on the host."""
    return (~xp.all(xp.isfinite(qpos), axis=-1) | ~xp.all(xp.isfinite(qvel), axis=-1)
            | xp.any(xp.abs(qvel) > DIVERGED_QVEL, axis=-1) | xp.any(xp.abs(qpos) > DIVERGED_QPOS, axis=-1))


@dataclasses.dataclass(frozen=True)
class BridgeEnvConfig:
    render: bool = True
    image_width: int = 224
    image_height: int = 224
    physics_timestep: float = scene.PHYSICS_TIMESTEP
    control_dt: float = scene.CONTROL_DT
    solver_iterations: int = 10  # fewer let MJX-JAX inject energy into light stacked boxes
    ls_iterations: int = 10
    # None: SimplerEnv's per-task limits (60, 60, 60, 120). An int applies to every task (the
    # paper may have used 120 for all four).
    max_episode_steps: Optional[int] = None
    batch_mode: str = "auto"  # MJX only: "auto" | "vmap" | "map"
    backend: str = "auto"  # "auto" (`default_backend`), "mujoco" (the C engine) or "mjx"
    threads: int = 0  # C engine only: threads stepping the envs; 0: one per CPU core this process may use
    # C engine only: integrate force-clamped actuators as MJX-JAX does (`mujoco_env.MjxClampedDamping`), so that both
    # backends follow the same trajectories; False: MuJoCo's own C semantics.
    mjx_clamped_damping: bool = True
    # The occlusion stress (issue 19; `sim.OCCLUSIONS`): "none", or "target": from step `occlusion_start_step` on,
    # the camera frames lack the task's target (`sim.visual`); physics, controller and success rules are unchanged.
    # The default 1 keeps only the reset frame, the policy's anchor, whole.
    occlusion: str = "none"
    occlusion_start_step: int = 1

    @property
    def n_substeps(self) -> int:
        n = int(round(self.control_dt / self.physics_timestep))
        if abs(n * self.physics_timestep - self.control_dt) > 1e-9:
            raise ValueError(f"control_dt {self.control_dt} is not a multiple of "
                             f"physics_timestep {self.physics_timestep}")
        return n


# The `EnvState.data` fields both backends have, with MJX's names and shapes (per env): the physics state the
# engines integrate (`mjSTATE_INTEGRATION` less applied forces, equality switches and user data, which stay at the
# model's defaults), and the poses the last physics step's forward pass computed, which the rules, the expert and
# the renderer read.
PHYSICS_STATE_FIELDS = ("time", "qpos", "qvel", "act", "ctrl", "mocap_pos", "mocap_quat", "qacc_warmstart")
POSE_FIELDS = ("xpos", "xmat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat")


@flax.struct.dataclass
class EnvState:
    data: mjx.Data  # or, on the C engine, `mujoco_env.HostData` (host arrays with the same field names)
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


RenderFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # (geom_xpos, geom_xmat, task) -> rgb


def default_render_fn(mj_model: mujoco.MjModel, width: int, height: int) -> RenderFn:
    """SimplerEnv's visual matching (`sim.visual`): the robot and the task's objects drawn by the project's JAX
    ray caster with SimplerEnv's camera of the task's scene, composited over that scene's real photo."""
    from anchorvla_jax.sim import visual  # deferred: physics-only runs do not need the photos and the ray caster

    return visual.make_render_fn(mj_model, width, height)


def occluded_render_fn(config: BridgeEnvConfig, mj_model: mujoco.MjModel, render_fn: Optional[RenderFn]):
    """The render function (geom_xpos, geom_xmat, task, hide_target) -> rgb of `config.occlusion`
    (`visual.make_occluded_render_fn`), or None when the env shows the tasks unoccluded or renders nothing."""
    if config.occlusion not in sim.OCCLUSIONS:
        raise ValueError(f"occlusion must be one of {sim.OCCLUSIONS}, got {config.occlusion!r}")
    if config.occlusion_start_step < 0:
        raise ValueError(f"occlusion_start_step must be >= 0, got {config.occlusion_start_step}")
    if config.occlusion == "none" or not config.render:
        return None
    if render_fn is not None:
        raise ValueError(f"occlusion {config.occlusion!r} draws with the default renderer (`sim.visual`), not a "
                         "render_fn of the caller's")
    from anchorvla_jax.sim import visual  # deferred, as in default_render_fn

    return visual.make_occluded_render_fn(mj_model, config.image_width, config.image_height)


def backend_class(name: str) -> type:
    if resolve_backend(name) == "mjx":
        return MjxBridgeEnv
    from anchorvla_jax.sim import mujoco_env  # deferred: it builds on this module (an import cycle at the top)

    return mujoco_env.MujocoBridgeEnv


class BridgeEnv:
    """The environment's interface and all of it that is not physics: layouts and the initial configuration,
    the controller, the success / grasp / retry bookkeeping, the privileged accessors and rendering.
    `BridgeEnv(config)` builds the backend that `config.backend` picks (`MjxBridgeEnv` or
    `mujoco_env.MujocoBridgeEnv`), so that callers never name one."""

    backend = ""  # "mjx" or "mujoco"
    jittable = False  # whether reset / step may be traced inside other jitted code

    def __new__(cls, config: BridgeEnvConfig = BridgeEnvConfig(), render_fn: Optional[RenderFn] = None):
        if cls is BridgeEnv:
            cls = backend_class(config.backend)
        return super().__new__(cls)

    def __init__(self, config: BridgeEnvConfig = BridgeEnvConfig(), render_fn: Optional[RenderFn] = None):
        self.config = config
        self.mj_model = scene.build_model(config.physics_timestep, config.solver_iterations, config.ls_iterations)
        self.index = scene.scene_index(self.mj_model)
        self.n_substeps = config.n_substeps
        limits = tasks.MAX_EPISODE_STEPS if config.max_episode_steps is None else (config.max_episode_steps,) * 4
        self.max_episode_steps = np.asarray(limits, np.int32)
        self.trace_length = int(self.max_episode_steps.max())
        self.layouts = {k: jnp.asarray(v, jnp.float32) for k, v in tasks.canonical_layouts().items()}
        self._render_fn = render_fn
        if config.render and render_fn is None:
            self._render_fn = default_render_fn(self.mj_model, config.image_width, config.image_height)
        self._occluded_render_fn = occluded_render_fn(config, self.mj_model, render_fn)

    # -- properties in Playground's style ------------------------------------------------------------
    @property
    def action_size(self) -> int:
        return 7

    @property
    def dt(self) -> float:
        return self.config.control_dt

    @property
    def sim_dt(self) -> float:
        return self.config.physics_timestep

    # -- reset ------------------------------------------------------------------------------------------
    def _layout(self, rng, episode_id, task):
        canonical = jnp.clip(episode_id, 0, tasks.NUM_CANONICAL_EPISODES - 1)
        rnd = tasks.random_layout(rng, task)
        use_random = episode_id < 0
        pick = lambda r, key: jnp.where(use_random, r, self.layouts[key][task, canonical])
        return (pick(rnd[0], "source_xy"), pick(rnd[1], "source_yaw"), pick(rnd[2], "target_xy"),
                pick(rnd[3], "target_yaw"))

    def _reset_values(self, rng, episode_id, task):
        """One env at reset: its configuration (qpos, mocap_pos, mocap_quat, ctrl), from which each backend makes
        its physics data and lets the objects settle (`scene.SETTLE_STEPS`, then `_settled`), and its info and
        metrics. The task's objects start `scene.DROP_HEIGHT` above their resting heights (SimplerEnv drops them)."""
        idx = self.index
        src_xy, src_yaw, tgt_xy, tgt_yaw = self._layout(rng, episode_id, task)
        qpos = jnp.asarray(self.mj_model.qpos0, jnp.float32)
        init_q = jnp.where(task == tasks.EGGPLANT, jnp.asarray(scene.INIT_QPOS_SINK, jnp.float32),
                           jnp.asarray(scene.INIT_QPOS_FLAT, jnp.float32))
        qpos = qpos.at[idx.arm_qpos_adr].set(init_q[:6]).at[idx.finger_qpos_adr].set(init_q[6:])
        mocap_pos = jnp.asarray(self.mj_model.body_pos[self.mj_model.body_mocapid >= 0][
            np.argsort(self.mj_model.body_mocapid[self.mj_model.body_mocapid >= 0])], jnp.float32)
        mocap_quat = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (self.mj_model.nmocap, 1))

        def place_free(qpos, adr, active, xy, yaw, z):
            pose = jnp.concatenate([xy, jnp.array([z + scene.DROP_HEIGHT]), yaw_quat(yaw)])
            return qpos.at[adr:adr + 7].set(jnp.where(active, pose, qpos[adr:adr + 7]))

        # The task's objects at their layout; the others stay parked (qpos0 / the model's mocap poses).
        for k in range(tasks.NUM_TASKS):
            active = task == k
            qpos = place_free(qpos, int(idx.source_qpos_adr[k]), active, src_xy, src_yaw,
                              float(tasks.SOURCE_REST_Z[k]))
            if idx.target_qpos_adr[k] >= 0:
                qpos = place_free(qpos, int(idx.target_qpos_adr[k]), active, tgt_xy, tgt_yaw,
                                  float(tasks.TARGET_REST_Z[k]))
            else:
                mid = int(idx.target_mocap[k])
                pos = jnp.concatenate([tgt_xy, jnp.array([float(tasks.TARGET_REST_Z[k])])])
                mocap_pos = mocap_pos.at[mid].set(jnp.where(active, pos, mocap_pos[mid]))
                mocap_quat = mocap_quat.at[mid].set(jnp.where(active, yaw_quat(tgt_yaw), mocap_quat[mid]))
        in_sink = task == tasks.EGGPLANT
        sink = idx.sink_mocap
        mocap_pos = mocap_pos.at[sink].set(jnp.where(in_sink, jnp.asarray(scene.sink_origin_in_base(), jnp.float32),
                                                     mocap_pos[sink]))
        mocap_quat = mocap_quat.at[sink].set(yaw_quat(jnp.float32(scene.sink_yaw_in_base())))
        finger_target = jnp.asarray(scene.FINGER_TARGET_RANGE[1], jnp.float32)
        ctrl = jnp.concatenate([init_q[:6], finger_target[None], finger_target[None]])
        tcp_pos, tcp_rot = controller.tcp_pose(init_q[:6])
        info = {
            "task_id": task.astype(jnp.int32),
            "episode_id": episode_id.astype(jnp.int32),
            "step": jnp.zeros((), jnp.int32),
            "max_steps": jnp.asarray(self.max_episode_steps)[task],
            "target_pos": tcp_pos,
            "target_rot": tcp_rot,
            "arm_joint_target": init_q[:6],
            "finger_target": finger_target,
            "ik_ok": jnp.array(True),
            "gripper_closed_cmd": jnp.array(False),
            "source_init_pos": jnp.zeros(3, jnp.float32),  # the settled position (`_settled`)
            # [source x, y, yaw, target x, y, yaw] of this episode (base frame): `sim.collect` checks it
            "layout": jnp.stack([src_xy[0], src_xy[1], src_yaw, tgt_xy[0], tgt_xy[1], tgt_yaw]).astype(jnp.float32),
        }
        metrics = {
            "success": jnp.array(False),
            "success_trace": jnp.zeros((self.trace_length,), bool),
            "ever_success": jnp.array(False),
            "grasped_now": jnp.array(False),
            "consecutive_grasp": jnp.zeros((), jnp.int32),
            "grasp": jnp.array(False),
            "retries": jnp.zeros((), jnp.int32),
            "invalid": jnp.array(False),
            "invalid_action": jnp.array(False),
            "ik_failures": jnp.zeros((), jnp.int32),
        }
        return (qpos, mocap_pos, mocap_quat, ctrl), info, metrics

    def _settled(self, info, xpos):
        """One env's info once its objects have settled (`xpos`: the body positions after the settle steps)."""
        return {**info, "source_init_pos": xpos[jnp.asarray(self.index.source_body)[info["task_id"]]]}

    # -- step --------------------------------------------------------------------------------------------
    def _bridge_state(self, qpos):
        """The observation's state of one env (`controller.bridge_state`) from its joint positions."""
        tcp_pos, tcp_rot = controller.tcp_pose(qpos[jnp.asarray(self.index.arm_qpos_adr)])
        return controller.bridge_state(tcp_pos, tcp_rot, qpos[int(self.index.finger_qpos_adr[0])])

    def _contact_flags(self, geom, normal, normal_force, dist, gripper_rot, task):
        """(source touches something other than target/robot, left finger grasps, right finger grasps) for the
        task's source object, from one env's contacts of the last physics step: geom pairs (K, 2), normals (K, 3)
        pointing from geom 0 to geom 1, normal forces (K,) and distances (K,); unused rows have distance >= 0."""
        idx = self.index
        touching = (normal_force > CONTACT_FORCE_THRESHOLD) & (dist < 0.0)
        g0, g1 = geom[:, 0], geom[:, 1]
        src = jnp.asarray(idx.source_geom)[task]
        involves_src = (g0 == src) | (g1 == src)
        other = jnp.where(g0 == src, g1, g0)
        tgt = jnp.asarray(idx.target_geom)[task]
        robot = jnp.isin(other, jnp.asarray(idx.robot_geoms))
        touches_other = jnp.any(touching & involves_src & ~robot & (other != tgt))
        closing_y = gripper_rot[:, 1]

        def finger_grasps(pads, closing_dir):
            pads = jnp.asarray(pads)
            is_pair = involves_src & jnp.isin(other, pads)
            # Normal from the finger towards the object.
            n = jnp.where(jnp.isin(g0, pads)[:, None], normal, -normal)
            aligned = n @ closing_dir >= GRASP_MAX_ANGLE_COS
            return jnp.any(touching & is_pair & aligned)

        left = finger_grasps(idx.left_pad_geoms, -closing_y)
        right = finger_grasps(idx.right_pad_geoms, closing_y)
        return touches_other, left, right

    def _control(self, info, action):
        """One env's controller step for `action`: the actuator targets (ctrl) and the controller's new targets.
        A non-finite action is flagged and replaced by zeros."""
        invalid_action = ~jnp.all(jnp.isfinite(action))
        safe_action = jnp.where(invalid_action, jnp.zeros_like(action), action)
        target_pos, target_rot, arm_q_target, finger_target, ik_ok = controller.apply_action(
            safe_action, info["target_pos"], info["target_rot"], info["arm_joint_target"])
        return {"ctrl": jnp.concatenate([arm_q_target, finger_target[None], finger_target[None]]),
                "invalid_action": invalid_action, "closed_cmd": safe_action[6] < GRIPPER_CLOSED_BELOW,
                "target_pos": target_pos, "target_rot": target_rot, "arm_joint_target": arm_q_target,
                "finger_target": finger_target, "ik_ok": ik_ok}

    def _episode_update(self, state: EnvState, control, data, invalid):
        """One env after the physics sub-steps of `control`: `data` is the new physics data (the old one where the
        env is `invalid`, its new invalid flag). Success, grasp, retries, done; a finished env stays frozen."""
        idx = self.index
        info, metrics = state.info, state.metrics
        task = info["task_id"]
        source_pos = data.xpos[jnp.asarray(idx.source_body)[task]]
        target_pos_obj = data.xpos[jnp.asarray(idx.target_body)[task]]
        touches_other, left, right = self.contact_summary(data, task)
        success, xy_flag, _ = tasks.success_flags(task, source_pos, target_pos_obj, touches_other)
        success = success & ~invalid
        grasped_now = left & right
        consecutive = jnp.where(grasped_now, metrics["consecutive_grasp"] + 1, 0)
        closed_cmd = control["closed_cmd"]
        # A retry: the gripper re-opens after a closing, before the task has succeeded, with the
        # source not over its target (a failed grasp or a drop, not a placement).
        reopened = info["gripper_closed_cmd"] & ~closed_cmd
        retry = reopened & ~metrics["ever_success"] & ~xy_flag & ~invalid
        step = info["step"] + 1
        new_metrics = {
            "success": success,
            "success_trace": metrics["success_trace"].at[info["step"]].set(success),
            "ever_success": metrics["ever_success"] | success,
            "grasped_now": grasped_now,
            "consecutive_grasp": consecutive,
            "grasp": metrics["grasp"] | (consecutive >= GRASP_CONSECUTIVE_STEPS),
            "retries": metrics["retries"] + retry.astype(jnp.int32),
            "invalid": invalid,
            "invalid_action": metrics["invalid_action"] | control["invalid_action"],
            "ik_failures": metrics["ik_failures"] + (~control["ik_ok"]).astype(jnp.int32),
        }
        new_info = {**info, "step": step, "target_pos": control["target_pos"], "target_rot": control["target_rot"],
                    "arm_joint_target": control["arm_joint_target"], "finger_target": control["finger_target"],
                    "ik_ok": control["ik_ok"], "gripper_closed_cmd": closed_cmd}
        done = (step >= info["max_steps"]) | invalid
        new_state = EnvState(data=data, obs={"state": self._bridge_state(data.qpos)},
                             reward=success.astype(jnp.float32), done=done, metrics=new_metrics, info=new_info)
        # Finished episodes are frozen.
        return jax.tree.map(lambda new, old: jnp.where(state.done, old, new), new_state,
                            state.replace(obs={"state": state.obs["state"]}))

    def _render_images(self, geom_xpos, geom_xmat, task_ids, steps):
        """The camera images (B, H, W, 3) of a batch whose episodes are at `steps` (info["step"]); under
        `config.occlusion`, those from `config.occlusion_start_step` on hide what it names."""
        if self._occluded_render_fn is None:
            return jax.vmap(self._render_fn)(geom_xpos, geom_xmat, task_ids)
        hide = jnp.asarray(steps) >= self.config.occlusion_start_step
        return jax.vmap(self._occluded_render_fn)(geom_xpos, geom_xmat, task_ids, hide)

    def _render_batch(self, state):
        return self._render_images(state.data.geom_xpos, state.data.geom_xmat, state.info["task_id"],
                                   state.info["step"])

    def _with_image(self, new: EnvState, old: Optional[EnvState] = None) -> EnvState:
        """`new` with its camera image (when rendering); envs that were already done keep `old`'s image."""
        if self._render_fn is None:
            return new
        image = self._render_batch(new)
        if old is not None and "image" in old.obs:
            image = jnp.where(old.done[:, None, None, None], old.obs["image"], image)
        return new.replace(obs={**new.obs, "image": image})

    # -- privileged accessors used by the expert and the tests ---------------------------------------------
    def source_pose(self, state: EnvState):
        """(position (B, 3), rotation (B, 3, 3)) of each env's source object."""
        body = jnp.asarray(self.index.source_body)[state.info["task_id"]]
        b = jnp.arange(body.shape[0])
        return state.data.xpos[b, body], state.data.xmat[b, body]

    def target_position(self, state: EnvState):
        """Position (B, 3) of each env's target object (free or mocap)."""
        body = jnp.asarray(self.index.target_body)[state.info["task_id"]]
        return state.data.xpos[jnp.arange(body.shape[0]), body]

    def tcp(self, state: EnvState):
        """Measured TCP position (B, 3) and rotation (B, 3, 3) from MuJoCo's site."""
        return (state.data.site_xpos[:, self.index.tcp_site],
                state.data.site_xmat[:, self.index.tcp_site].reshape(-1, 3, 3))


class MjxBridgeEnv(BridgeEnv):
    """The environment on MJX-JAX: `reset` and `step` are jitted (module docstring)."""

    backend = "mjx"
    jittable = True

    def __init__(self, config: BridgeEnvConfig = BridgeEnvConfig(), render_fn: Optional[RenderFn] = None):
        super().__init__(config, render_fn)
        self.mjx_model = mjx.put_model(self.mj_model, impl="jax")
        # Each contact slot's first constraint row is fixed by the model (static shapes in MJX).
        self._contact_efc_address = np.asarray(mjx.make_data(self.mj_model, impl="jax")._impl.contact.efc_address)
        mode = config.batch_mode
        if mode == "auto":
            mode = "map" if jax.default_backend() == "cpu" else "vmap"
        if mode not in ("vmap", "map"):
            raise ValueError(f"batch_mode must be 'auto', 'vmap' or 'map', got {config.batch_mode!r}")
        self.batch_mode = mode
        # Called on concrete values, the arguments are committed (`placement`), so that a state from `reset`,
        # `from_state` or `step`, with a policy's actions or host ones, meets one compile of each.
        self.reset = committed_inputs(jax.jit(self._reset_batch))
        self.step = committed_inputs(jax.jit(self._step_batch))

    # -- batching -------------------------------------------------------------------------------------
    def _batched(self, fn):
        if self.batch_mode == "vmap":
            return jax.vmap(fn)
        return lambda *args: jax.lax.map(lambda a: fn(*a), args)

    def _batched_step(self):
        if self.batch_mode == "vmap":
            return jax.vmap(self._step_one)
        # Under lax.map a cond really branches, so finished episodes cost nothing.
        def one(args):
            state, action = args
            return jax.lax.cond(state.done, lambda s, a: s, self._step_one, state, action)
        return lambda state, actions: jax.lax.map(one, (state, actions))

    # -- reset ------------------------------------------------------------------------------------------
    def _reset_one(self, rng, episode_id, task):
        (qpos, mocap_pos, mocap_quat, ctrl), info, metrics = self._reset_values(rng, episode_id, task)
        data = mjx.make_data(self.mj_model, impl="jax")
        data = data.replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat, ctrl=ctrl)
        data = mjx.forward(self.mjx_model, data)
        data = jax.lax.fori_loop(0, scene.SETTLE_STEPS, lambda _, d: mjx.step(self.mjx_model, d), data)
        return EnvState(data=data, obs={"state": self._bridge_state(data.qpos)}, reward=jnp.zeros(()),
                        done=jnp.array(False), metrics=metrics, info=self._settled(info, data.xpos))

    def _reset_batch(self, rng, episode_ids, task_ids):
        episode_ids = jnp.asarray(episode_ids, jnp.int32)
        task_ids = jnp.asarray(task_ids, jnp.int32)
        rngs = jax.random.split(rng, episode_ids.shape[0])
        return self._with_image(self._batched(self._reset_one)(rngs, episode_ids, task_ids))

    # -- step --------------------------------------------------------------------------------------------
    def contact_summary(self, data, task):
        """(source touches something other than target/robot, left finger grasps, right finger
        grasps) for the task's source object, from the contact forces of the last physics step."""
        contact = data._impl.contact
        addr = jnp.asarray(self._contact_efc_address)
        # Pyramidal cone with condim 3: 4 rows per contact whose forces all push along the normal.
        normal_force = jnp.sum(data._impl.efc_force[addr[:, None] + jnp.arange(4)[None, :]], axis=1)
        return self._contact_flags(contact.geom, contact.frame[:, 0, :], normal_force, contact.dist,
                                   data.xmat[self.index.gripper_body], task)

    def _step_one(self, state: EnvState, action):
        control = self._control(state.info, action)
        data = state.data.replace(ctrl=control["ctrl"])
        data = jax.lax.fori_loop(0, self.n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data)
        invalid = state.metrics["invalid"] | control["invalid_action"] | diverged(data.qpos, data.qvel)
        # Keep a blown-up or NaN-driven env at its last good state so that NaNs never spread.
        data = jax.tree.map(lambda new, old: jnp.where(invalid, old, new), data, state.data)
        return self._episode_update(state, control, data, invalid)

    def _step_batch(self, state: EnvState, actions):
        actions = jnp.asarray(actions, jnp.float32)
        core = state.replace(obs={"state": state.obs["state"]})
        return self._with_image(self._batched_step()(core, actions), state)

    def from_state(self, state: EnvState) -> EnvState:
        """`state` of either backend as this env's state: the same episodes continued on MJX (the backends'
        agreement is measured so). Copies the physics state and the poses (PHYSICS_STATE_FIELDS, POSE_FIELDS);
        the contacts are the next step's."""
        batch = np.shape(state.data.qpos)[0]
        data = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), mjx.make_data(self.mj_model, impl="jax"))
        data = data.replace(**{name: jnp.asarray(getattr(state.data, name), jnp.float32)
                               for name in PHYSICS_STATE_FIELDS + POSE_FIELDS})
        return state.replace(data=data)


def yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw), jnp.sin(yaw / 2)])
