"""The environment on MuJoCo's C engine: `BridgeEnv(BridgeEnvConfig(backend="mujoco"))`, the default on CPU hosts.

The same model (`scene.build_model`), layouts, controller, success rules and state layout as MJX (`sim.env`):
everything but the physics is `env.BridgeEnv`'s code. A control step is

1. jitted: the controller (inverse kinematics) of every env -> actuator targets (`BridgeEnv._control`);
2. on the host: each running env's physics state is loaded into an `MjData`, stepped `n_substeps` times by
   `mujoco.mj_step` (which releases the GIL) and read back; the envs are split over `threads` worker threads,
   one `MjData` each. Envs that are done or got a non-finite action are not stepped;
3. jitted: the episode bookkeeping shared with MJX (`BridgeEnv._episode_update`) and the JAX renderer
   (`sim.visual`) on the new geom poses.

The physics state stays on the host in float64 (`HostData`), so that the C engine integrates exactly what it
computed; the jitted parts see it in float32, as MJX's state is. `reset` and `step` are host functions
(`jittable` is False): code that scans over episodes (`expert.rollout`) runs a host loop instead.

Contacts: the C engine's contacts vary in number; `HostData` keeps, per env, those of the task's source object
(the only ones the success and grasp rules read) in fixed-size arrays whose unused rows have distance +1, and
the size grows (a retrace of the jitted parts) if an env ever has more.
"""

from __future__ import annotations

import concurrent.futures
import copy
import os
from typing import Optional

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from anchorvla_jax.placement import committed_inputs
from anchorvla_jax.sim import env as env_lib
from anchorvla_jax.sim import scene

# Contact rows kept per env to start with (the source touching two finger pads, the table and its target:
# at most 8 + 8 + 4 + 8 for boxes); more grow the arrays.
INITIAL_CONTACT_ROWS = 32
# Distance of an unused contact row: not touching (the rules need distance < 0).
UNUSED_CONTACT_DIST = 1.0
# XLA options for programs that run once per batch of episodes, where compile time is all that counts.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


@flax.struct.dataclass
class HostData:
    """The physics data of a batch of envs on the host (leading axis: env), with MJX's field names and shapes for
    what the rest of the code reads: `env.PHYSICS_STATE_FIELDS` (what the C engine integrates), `env.POSE_FIELDS`
    and the contacts of each env's source, all from the last physics step."""

    time: np.ndarray  # (B,)
    qpos: np.ndarray  # (B, nq)
    qvel: np.ndarray  # (B, nv)
    act: np.ndarray  # (B, na)
    ctrl: np.ndarray  # (B, nu)
    mocap_pos: np.ndarray  # (B, nmocap, 3)
    mocap_quat: np.ndarray  # (B, nmocap, 4)
    qacc_warmstart: np.ndarray  # (B, nv)
    xpos: np.ndarray  # (B, nbody, 3)
    xmat: np.ndarray  # (B, nbody, 3, 3)
    geom_xpos: np.ndarray  # (B, ngeom, 3)
    geom_xmat: np.ndarray  # (B, ngeom, 3, 3)
    site_xpos: np.ndarray  # (B, nsite, 3)
    site_xmat: np.ndarray  # (B, nsite, 3, 3)
    contact_geom: np.ndarray  # (B, K, 2) int32: the contacts of the env's source object
    contact_normal: np.ndarray  # (B, K, 3) from geom 0 towards geom 1
    contact_force: np.ndarray  # (B, K) normal force
    contact_dist: np.ndarray  # (B, K); UNUSED_CONTACT_DIST in unused rows


def _empty_host_data(model: mujoco.MjModel, batch: int, contact_rows: int) -> HostData:
    shapes = {
        "time": (), "qpos": (model.nq,), "qvel": (model.nv,), "act": (model.na,), "ctrl": (model.nu,),
        "mocap_pos": (model.nmocap, 3), "mocap_quat": (model.nmocap, 4), "qacc_warmstart": (model.nv,),
        "xpos": (model.nbody, 3), "xmat": (model.nbody, 3, 3), "geom_xpos": (model.ngeom, 3),
        "geom_xmat": (model.ngeom, 3, 3), "site_xpos": (model.nsite, 3), "site_xmat": (model.nsite, 3, 3),
        "contact_normal": (contact_rows, 3), "contact_force": (contact_rows,),
    }
    fields = {name: np.zeros((batch,) + shape) for name, shape in shapes.items()}
    fields["contact_geom"] = np.full((batch, contact_rows, 2), -1, np.int32)
    fields["contact_dist"] = np.full((batch, contact_rows), UNUSED_CONTACT_DIST)
    return HostData(**fields)


def to_host(data: HostData) -> HostData:
    """`data` as host arrays of the engine's dtypes (float64; int32 geom ids): callers may have replaced fields by
    JAX arrays (a test placing objects) or fetched float32 copies."""
    return jax.tree.map(lambda x: np.asarray(x, np.int32 if np.issubdtype(np.asarray(x).dtype, np.integer)
                                             else np.float64), data)


def _pad_contacts(data: HostData, rows: int) -> HostData:
    """`data` with its contact arrays grown to `rows` rows (unused rows appended)."""
    extra = rows - data.contact_dist.shape[1]
    if extra <= 0:
        return data
    pad = lambda x, value: np.concatenate([x, np.full((x.shape[0], extra) + x.shape[2:], value, x.dtype)], axis=1)
    return data.replace(contact_geom=pad(data.contact_geom, -1), contact_normal=pad(data.contact_normal, 0.0),
                        contact_force=pad(data.contact_force, 0.0),
                        contact_dist=pad(data.contact_dist, UNUSED_CONTACT_DIST))


class MjxClampedDamping:
    """MJX-JAX's integration of force-limited actuators, reproduced on the C engine.

    With `implicitfast` both engines integrate an actuator's velocity term (a position servo's -kv) implicitly,
    (M - dt dF/dv) qacc = f. MuJoCo's C engine leaves out the term of an actuator whose force is clamped by its
    forcerange in that sub-step, since the clamped force no longer depends on the velocity (`mjd_actuator_vel`);
    MJX-JAX keeps it (`mjx._src.derivative.deriv_smooth_vel`), so that a saturated joint responds as if dt * kv
    were added to its inertia (the wrist: 1.0 kg m^2 beside its 0.1 armature) for as long as it is saturated, which
    it is in every fast move of this arm. The scene, the scripted expert and MJX's figures were made with MJX's
    behaviour; so that both backends follow the same trajectories (docs/deviations.md), the C engine steps a copy
    of the model in which these actuators have no force (nor control) limits, so that its implicit matrix always
    holds their velocity term as MJX's does, and before each sub-step the control of an actuator whose force would
    leave its range is replaced by the control that gives exactly the clamped force at that sub-step's state.
    Covers joint-transmission actuators with fixed or affine gain, affine bias and no activation dynamics; a model
    with another kind of force-limited, velocity-dependent actuator is refused."""

    def __init__(self, model: mujoco.MjModel):
        affine_gain = model.actuator_gaintype == int(mujoco.mjtGain.mjGAIN_AFFINE)
        affine_bias = model.actuator_biastype == int(mujoco.mjtBias.mjBIAS_AFFINE)
        gain_vel = np.where(affine_gain, model.actuator_gainprm[:, 2], 0.0)
        bias_vel = np.where(affine_bias, model.actuator_biasprm[:, 2], 0.0)
        selected = np.nonzero(model.actuator_forcelimited.astype(bool) & ((gain_vel != 0) | (bias_vel != 0)))[0]
        for i in selected:
            joint = model.actuator_trnid[i, 0]
            supported = (model.actuator_trntype[i] == int(mujoco.mjtTrn.mjTRN_JOINT)
                         and model.jnt_type[joint] in (int(mujoco.mjtJoint.mjJNT_HINGE),
                                                       int(mujoco.mjtJoint.mjJNT_SLIDE))
                         and model.actuator_dyntype[i] == int(mujoco.mjtDyn.mjDYN_NONE)
                         and model.actuator_gaintype[i] in (int(mujoco.mjtGain.mjGAIN_FIXED),
                                                            int(mujoco.mjtGain.mjGAIN_AFFINE))
                         and model.actuator_biastype[i] in (int(mujoco.mjtBias.mjBIAS_NONE),
                                                            int(mujoco.mjtBias.mjBIAS_AFFINE))
                         and not (affine_gain[i] and np.any(model.actuator_gainprm[i, 1:3] != 0))
                         and model.actuator_gainprm[i, 0] != 0)
            if not supported:
                name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, int(i))
                raise NotImplementedError(
                    f"actuator {name!r}: the C engine reproduces MJX's integration of force-clamped actuators only for "
                    "joint (hinge / slide) transmissions with a constant nonzero gain, affine bias and no dynamics")
        self.actuators = selected
        joints = model.actuator_trnid[selected, 0]
        self.qpos_adr, self.dof_adr = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
        self.gear = model.actuator_gear[selected, 0]
        self.gain = model.actuator_gainprm[selected, 0]
        self.bias = np.where(affine_bias[selected, None], model.actuator_biasprm[selected, :3], 0.0)
        self.ctrl_limited = model.actuator_ctrllimited[selected].astype(bool)
        self.ctrl_range = model.actuator_ctrlrange[selected]
        self.force_range = model.actuator_forcerange[selected]
        # Read only after this: the worker threads share it.
        self.model = copy.copy(model)
        self.model.actuator_forcelimited[selected] = 0
        self.model.actuator_ctrllimited[selected] = 0

    def step(self, d: mujoco.MjData, nstep: int):
        """`nstep` physics steps of `d` (on `self.model`); `d.ctrl` is left as it was given."""
        commanded = d.ctrl.copy()
        if len(self.actuators) == 0:
            mujoco.mj_step(self.model, d, nstep=nstep)
            return
        ctrl = commanded[self.actuators]
        ctrl = np.where(self.ctrl_limited, np.clip(ctrl, self.ctrl_range[:, 0], self.ctrl_range[:, 1]), ctrl)
        try:
            for _ in range(nstep):
                length = self.gear * d.qpos[self.qpos_adr]
                bias = self.bias[:, 0] + self.bias[:, 1] * length + self.bias[:, 2] * self.gear * d.qvel[self.dof_adr]
                force = self.gain * ctrl + bias
                clamped = np.clip(force, self.force_range[:, 0], self.force_range[:, 1])
                d.ctrl[self.actuators] = np.where(clamped == force, ctrl, (clamped - bias) / self.gain)
                mujoco.mj_step(self.model, d)
        finally:
            d.ctrl[:] = commanded


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS
        return os.cpu_count() or 1


class MujocoBridgeEnv(env_lib.BridgeEnv):
    """The environment on MuJoCo's C engine (module docstring)."""

    backend = "mujoco"
    jittable = False

    def __init__(self, config: env_lib.BridgeEnvConfig = env_lib.BridgeEnvConfig(),
                 render_fn: Optional[env_lib.RenderFn] = None):
        super().__init__(config, render_fn)
        if config.threads < 0:
            raise ValueError(f"BridgeEnvConfig.threads must be >= 0 (0: one per CPU core), got {config.threads}")
        self.threads = config.threads or _cpu_count()
        model = self.mj_model
        if model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL:
            self._normal_rows = lambda dim: np.where(dim == 1, 1, 2 * (dim - 1))  # pyramid edges all push along n
        else:
            self._normal_rows = lambda dim: np.ones_like(dim)  # elliptic: the first row is the normal force
        self._datas = [mujoco.MjData(model) for _ in range(self.threads)]
        self._clamped_damping = MjxClampedDamping(model) if config.mjx_clamped_damping else None
        self._pool = concurrent.futures.ThreadPoolExecutor(self.threads) if self.threads > 1 else None
        self.contact_rows = INITIAL_CONTACT_ROWS
        self._source_geom = np.asarray(self.index.source_geom)
        # Run once per batch of episodes: compiled with fewer optimizations, in half the time.
        # Arguments committed (`placement`): host arrays, this env's outputs and a policy's actions alike, so that
        # each of these compiles once.
        self._reset_values_batch = committed_inputs(jax.jit(self._reset_values_batch_impl,
                                                            compiler_options=FAST_COMPILE))
        self._control_batch = committed_inputs(jax.jit(jax.vmap(self._control)))
        self._after_settle = committed_inputs(jax.jit(self._after_settle_impl, compiler_options=FAST_COMPILE))
        self._update_batch = committed_inputs(jax.jit(self._update_batch_impl))
        # Its own jitted call, shared by reset and step: the renderer is the largest program and compiles once.
        self._images = committed_inputs(jax.jit(self._images_impl))

    # -- the jitted parts -------------------------------------------------------------------------------
    def _reset_values_batch_impl(self, rng, episode_ids, task_ids):
        """Each env's initial configuration, info and metrics (`BridgeEnv._reset_values`) and observed state."""
        rngs = jax.random.split(rng, episode_ids.shape[0])  # as MJX's reset: the same layouts from the same key
        return jax.vmap(self._reset_values)(rngs, episode_ids, task_ids)

    def _after_settle_impl(self, info, qpos, xpos):
        """The info (`BridgeEnv._settled`) and observed state of every env once its objects have settled."""
        return jax.vmap(self._settled)(info, xpos), jax.vmap(self._bridge_state)(qpos)

    def _update_batch_impl(self, core, control, data, invalid):
        return jax.vmap(self._episode_update)(core, control, data, invalid)

    def _images_impl(self, geom_xpos, geom_xmat, task_ids, steps, old_image, keep_old):
        image = self._render_images(geom_xpos, geom_xmat, task_ids, steps)
        return jnp.where(keep_old[:, None, None, None], old_image, image)

    def _attach_image(self, new: env_lib.EnvState, old: Optional[env_lib.EnvState] = None) -> env_lib.EnvState:
        """`new` with its camera image (when rendering); envs that were already done keep `old`'s image (as
        `BridgeEnv._with_image` does on MJX)."""
        if self._render_fn is None:
            return new
        data, task_ids = new.data, new.info["task_id"]
        if old is None:  # reset: nothing to keep
            shape = (len(task_ids), self.config.image_height, self.config.image_width, 3)
            old_image, keep_old = jnp.zeros(shape, jnp.uint8), jnp.zeros(len(task_ids), bool)
        else:
            old_image, keep_old = old.obs["image"], old.done
        image = self._images(data.geom_xpos, data.geom_xmat, task_ids, new.info["step"], old_image, keep_old)
        return new.replace(obs={**new.obs, "image": image})

    def contact_summary(self, data: HostData, task):
        """(source touches something other than target/robot, left finger grasps, right finger grasps) for the
        task's source object, from the contacts of the last physics step (one env's `HostData`)."""
        return self._contact_flags(data.contact_geom, data.contact_normal, data.contact_force, data.contact_dist,
                                   data.xmat[self.index.gripper_body], task)

    # -- the host physics --------------------------------------------------------------------------------
    @staticmethod
    def _load(d: mujoco.MjData, data: HostData, b: int):
        d.time = data.time[b]
        for name in env_lib.PHYSICS_STATE_FIELDS:
            if name != "time":
                getattr(d, name)[:] = getattr(data, name)[b]

    def _store(self, d: mujoco.MjData, out: HostData, b: int, source_geom: int) -> int:
        """Writes env b's data from `d` into `out`; returns how many contacts of its source there were (rows past
        `out`'s contact arrays are dropped: the caller grows them and runs the env again)."""
        for name in env_lib.PHYSICS_STATE_FIELDS + env_lib.POSE_FIELDS:
            target = getattr(out, name)
            target[b] = np.reshape(getattr(d, name), target.shape[1:])  # MjData's matrices are rows of 9
        out.contact_geom[b] = -1
        out.contact_normal[b] = 0.0
        out.contact_force[b] = 0.0
        out.contact_dist[b] = UNUSED_CONTACT_DIST
        if d.ncon == 0:
            return 0
        contact = d.contact
        geom = contact.geom
        mine = np.nonzero((geom[:, 0] == source_geom) | (geom[:, 1] == source_geom))[0]
        n = min(len(mine), out.contact_dist.shape[1])
        if n == 0:
            return 0
        rows = mine[:n]
        address = contact.efc_address[rows]
        count = np.where(address >= 0, self._normal_rows(contact.dim[rows]), 0)
        offsets = np.arange(max(int(count.max()), 1))
        take = offsets[None, :] < count[:, None]
        forces = d.efc_force[np.where(take, address[:, None] + offsets[None, :], 0)]
        out.contact_geom[b, :n] = geom[rows]
        out.contact_normal[b, :n] = contact.frame[rows, :3]
        out.contact_force[b, :n] = np.sum(np.where(take, forces, 0.0), axis=1)
        out.contact_dist[b, :n] = contact.dist[rows]
        return len(mine)

    def _run_envs(self, work, envs: np.ndarray) -> np.ndarray:
        """Runs work(mjdata, env) for every env of `envs` on the thread pool (contiguous chunks, one MjData per
        thread); returns the results in the order of `envs`."""
        if len(envs) == 0:
            return np.zeros((0,), np.int64)
        chunks = [c for c in np.array_split(envs, min(self.threads, len(envs))) if len(c)]
        run_chunk = lambda args: [work(self._datas[args[0]], int(b)) for b in args[1]]
        if self._pool is None or len(chunks) == 1:
            results = [run_chunk((i, c)) for i, c in enumerate(chunks)]
        else:
            results = list(self._pool.map(run_chunk, enumerate(chunks)))
        return np.asarray([r for chunk in results for r in chunk])

    def _with_room_for_contacts(self, run, *datas):
        """Runs `run(*datas)` -> (out, contact counts, ...) again with grown contact arrays while some env had
        more contacts of its source than the arrays hold."""
        while True:
            result = run(*datas)
            needed = int(result[1].max(initial=0))
            if needed <= self.contact_rows:
                return result
            self.contact_rows = int(2 ** np.ceil(np.log2(needed)))
            datas = tuple(_pad_contacts(d, self.contact_rows) for d in datas)

    def _forward_all(self, qpos, mocap_pos, mocap_quat, ctrl, task_ids):
        model = self.mj_model
        out = _empty_host_data(model, len(task_ids), self.contact_rows)

        def work(d, b):
            mujoco.mj_resetData(model, d)
            d.qpos[:] = qpos[b]
            d.mocap_pos[:] = mocap_pos[b]
            d.mocap_quat[:] = mocap_quat[b]
            d.ctrl[:] = ctrl[b]
            mujoco.mj_forward(model, d)
            self._physics_steps(d, scene.SETTLE_STEPS)  # the objects drop and settle (`BridgeEnv._reset_values`)
            return self._store(d, out, b, int(self._source_geom[task_ids[b]]))

        return out, self._run_envs(work, np.arange(len(task_ids)))

    def _physics_steps(self, d: mujoco.MjData, nstep: int):
        if self._clamped_damping is None:
            mujoco.mj_step(self.mj_model, d, nstep=nstep)
        else:
            self._clamped_damping.step(d, nstep)

    def _simulate(self, old: HostData, ctrl, running, task_ids):
        """The next data of every env: `n_substeps` physics steps for the `running` ones, a copy of `old` for the
        others. Returns (data, contact counts, bad: the engine met a non-finite or huge acceleration, which it
        answers by resetting the env)."""
        out = jax.tree.map(np.copy, old)
        bad = np.zeros(len(task_ids), bool)
        badqacc = int(mujoco.mjtWarning.mjWARN_BADQACC)

        def work(d, b):
            self._load(d, old, b)
            d.ctrl[:] = ctrl[b]
            d.warning[badqacc].number = 0
            self._physics_steps(d, self.n_substeps)
            bad[b] = d.warning[badqacc].number > 0
            return self._store(d, out, b, int(self._source_geom[task_ids[b]]))

        counts = np.zeros(len(task_ids), np.int64)
        counts[running] = self._run_envs(work, np.nonzero(running)[0])
        return out, counts, bad

    # -- the interface -------------------------------------------------------------------------------------
    def reset(self, rng, episode_ids, task_ids) -> env_lib.EnvState:
        episode_ids = jnp.asarray(episode_ids, jnp.int32)
        task_ids = jnp.asarray(task_ids, jnp.int32)
        config, info, metrics = self._reset_values_batch(rng, episode_ids, task_ids)
        qpos, mocap_pos, mocap_quat, ctrl = (np.asarray(x, np.float64) for x in config)
        tasks_host = np.asarray(task_ids)
        data, _ = self._with_room_for_contacts(lambda: self._forward_all(qpos, mocap_pos, mocap_quat, ctrl,
                                                                         tasks_host))
        info, observed = self._after_settle(info, data.qpos, data.xpos)
        batch = len(tasks_host)
        state = env_lib.EnvState(data=data, obs={"state": observed}, reward=jnp.zeros(batch),
                                 done=jnp.zeros(batch, bool), metrics=metrics, info=info)
        return self._attach_image(state)

    def step(self, state: env_lib.EnvState, actions) -> env_lib.EnvState:
        done = np.asarray(state.done)
        if done.all():  # every env is frozen: stepping changes nothing
            return state
        control = self._control_batch(state.info, jnp.asarray(actions, jnp.float32))
        ctrl = np.asarray(control["ctrl"], np.float64)
        invalid_action = np.asarray(control["invalid_action"])
        old = _pad_contacts(to_host(state.data), self.contact_rows)
        running = ~done & ~invalid_action
        task_ids = np.asarray(state.info["task_id"])
        data, _, bad = self._with_room_for_contacts(lambda o: self._simulate(o, ctrl, running, task_ids), old)
        old = _pad_contacts(old, self.contact_rows)
        blown_up = running & (bad | env_lib.diverged(data.qpos, data.qvel, xp=np))
        invalid = np.asarray(state.metrics["invalid"]) | invalid_action | blown_up
        # A blown-up env keeps its last good state (as on MJX), so that NaNs never spread.
        data = jax.tree.map(lambda new, prev: np.where(blown_up.reshape((-1,) + (1,) * (new.ndim - 1)), prev, new),
                            data, old)
        # `data` is already frozen where an env is done: the bookkeeping's own freeze of the data is a no-op.
        core = state.replace(data=data, obs={"state": state.obs["state"]})
        return self._attach_image(self._update_batch(core, control, data, invalid).replace(data=data), state)
