"""The train loop: resume, step, log, checkpoint, and stop cleanly on signals or a non-finite step.

Everything model- or data-specific arrives in a `TrainSetup`; this file is the part one person can
hold in their head.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import time
from typing import Any, Callable, Iterator

import flax.linen as nn
import jax
import optax
from tqdm.auto import tqdm

from anchorvla_jax.training import checkpoint as ckpt_lib
from anchorvla_jax.training import distributed
from anchorvla_jax.training import sharding as shard_lib
from anchorvla_jax.training.metrics import MetricsWriter, peak_flops_per_device
from anchorvla_jax.training.train_step import (
    TrainState,
    init_train_state,
    make_train_step,
)

log = logging.getLogger(__name__)


class NonFiniteLossError(RuntimeError):
    pass


@dataclasses.dataclass
class LoopConfig:
    """The loop's options; also the declaration of the experiment config's `train.*` keys (`config.base_config`
    makes that section from these fields: each field's default is the key's default, its comment the key's
    meaning in `train.py --keys`)."""

    workdir: str = "runs/default"  # checkpoints, metrics, logs; a rerun resumes from here
    total_steps: int = 30_000  # optimizer steps
    log_every: int = 10  # steps between metrics records (and between copies of step results to the host)
    checkpoint_every: int = 1000  # steps between checkpoints
    keep_checkpoints: int = 3  # checkpoints kept (older ones are deleted)
    async_checkpoints: bool = True  # write checkpoints while training goes on
    grad_accum_steps: int = 1  # micro-batches per step (the batch is split, the gradients summed)
    nan_policy: str = "stop"  # a non-finite step: stop (naming it and the last good checkpoint) or skip
    max_skipped_steps: int = 100  # with nan_policy skip: stop after this many skipped steps
    seed: int = 0  # seed of the initialisation and the diffusion noise
    progress_bar: bool = True  # a tqdm bar on the console
    tensorboard: bool = True  # TensorBoard event files beside metrics.jsonl

    def __post_init__(self):
        if self.nan_policy not in ("stop", "skip"):
            raise ValueError(f"train.nan_policy must be 'stop' or 'skip', got {self.nan_policy!r}")


@dataclasses.dataclass
class TrainSetup:
    mesh: jax.sharding.Mesh
    boxed_abstract_params: Any  # leaves nn.LogicallyPartitioned(ShapeDtypeStruct): shapes + logical axes
    init_params: Callable[[jax.Array], Any]  # rng -> plain params (random or pretrained)
    loss_fn: Callable  # (params, device batch, rng) -> (loss, aux)
    labels: Any  # TRAIN / FROZEN per parameter
    tx: optax.GradientTransformation
    batches: Iterator[dict]  # host batches; has get_state() / set_state()
    to_device: Callable[[dict], dict]  # host batch -> sharded device batch
    global_batch_size: int
    meta: dict  # saved with every checkpoint: config, model fingerprint, normalisation stats
    flops_per_sample: float | None = None
    # Applied once to freshly initialised (sharded) params, outside jit: loads pretrained weights.
    post_init: Callable[[Any], Any] | None = None
    # Host-side counters merged into each metrics record (e.g. prompts cut since the previous record).
    host_metrics: Callable[[], dict] | None = None


class _StopFlag:
    """SIGTERM / SIGINT set a flag; the loop saves a checkpoint at the end of the current step."""

    def __init__(self):
        self.signal: int | None = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGTERM, signal.SIGINT):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, _frame):
        self.signal = signum

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def train_state_shardings(setup: TrainSetup) -> TrainState:
    """The sharding of every leaf of the train state: parameters by their logical axes (FSDP rules),
    optimizer moments like their parameters, scalars replicated."""
    mesh = setup.mesh
    param_shardings = shard_lib.param_shardings(setup.boxed_abstract_params, mesh)
    repl = shard_lib.replicated(mesh)
    abstract_params = nn.meta.unbox(setup.boxed_abstract_params)
    abstract_opt = jax.eval_shape(setup.tx.init, abstract_params)

    # multi_transform's inner states hold MaskedNode (an empty subtree) at the other group's
    # parameters: keep them as they are, and give every parameter-shaped leaf its parameter's sharding.
    def is_masked(x):
        return isinstance(x, optax.MaskedNode)

    opt_shardings = optax.tree_map_params(
        setup.tx, lambda leaf, s: leaf if is_masked(leaf) else s, abstract_opt, param_shardings,
        transform_non_params=lambda _: repl, is_leaf=is_masked,
    )
    return TrainState(step=repl, params=param_shardings, opt_state=opt_shardings, rng=repl, skipped_steps=repl)


def fresh_state_fn(setup: TrainSetup) -> Callable[[jax.Array], TrainState]:
    """rng -> a freshly initialised train state (to be jitted with the state's shardings)."""

    def fresh_state(rng):
        init_rng, state_rng = jax.random.split(rng)
        return init_train_state(setup.init_params(init_rng), setup.tx, state_rng)

    return fresh_state


def abstract_train_state(setup: TrainSetup, state_shardings: TrainState, seed: int = 0) -> TrainState:
    """Shapes, dtypes and shardings of the train state, nothing allocated: the target of a checkpoint
    restore and of ahead-of-time compilation."""
    shapes = jax.eval_shape(fresh_state_fn(setup), jax.random.PRNGKey(seed))
    return jax.tree_util.tree_map(
        lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), shapes, state_shardings
    )


def jit_train_step(setup: TrainSetup, grad_accum_steps: int, state_shardings: TrainState) -> Callable:
    """The jitted `(state, device batch) -> (state, metrics)` with the state donated: what the loop runs
    and what benchmarks/train_step_gpu.py times."""
    return jax.jit(
        make_train_step(setup.loss_fn, setup.tx, setup.labels, grad_accum_steps),
        in_shardings=(state_shardings, None),
        out_shardings=(state_shardings, shard_lib.replicated(setup.mesh)),
        donate_argnums=0,
    )


def run(setup: TrainSetup, cfg: LoopConfig, return_state: bool = False) -> dict | tuple[dict, TrainState]:
    """Trains to `cfg.total_steps`, resuming from the latest checkpoint in `cfg.workdir` if any.

    Returns a summary: first and last loss, steps run, skipped steps, stop reason, last checkpoint; with
    `return_state`, (summary, the final train state). With several processes every process runs this, in
    step: each feeds its rows of the global batch, and they stop and save together.
    """
    mesh = setup.mesh
    state_shardings = train_state_shardings(setup)
    param_shardings, opt_shardings = state_shardings.params, state_shardings.opt_state
    fresh_state = fresh_state_fn(setup)
    checkpointer = ckpt_lib.Checkpointer(
        os.path.join(cfg.workdir, "checkpoints"), cfg.keep_checkpoints, cfg.async_checkpoints
    )
    abstract_state = abstract_train_state(setup, state_shardings, cfg.seed)
    fingerprint = setup.meta.get("model_fingerprint")
    # The newest checkpoint whose checksums hold; damaged newer ones are moved aside and named.
    restored = checkpointer.restore_latest_good(abstract_state, expect_fingerprint=fingerprint)
    damaged = [] if restored is None else restored[3]
    if restored is not None:
        state, data_state, _, _ = restored
        setup.batches.set_state(data_state)
        log.info("resumed from %s at step %d", checkpointer.directory, int(state.step))
    else:
        with jax.set_mesh(mesh):
            state = jax.jit(fresh_state, out_shardings=state_shardings)(jax.random.PRNGKey(cfg.seed))
        if setup.post_init is not None:
            params = setup.post_init(state.params)
            params = jax.tree_util.tree_map(lambda x, s: jax.device_put(x, s), params, param_shardings)
            state = state.replace(params=params, opt_state=jax.jit(setup.tx.init, out_shardings=opt_shardings)(params))

    step_fn = jit_train_step(setup, cfg.grad_accum_steps, state_shardings)
    compiled_step = None
    start_step = int(state.step)
    writer = MetricsWriter(cfg.workdir, cfg.tensorboard, resume_step=start_step)
    peak = peak_flops_per_device()
    summary = {"start_step": start_step, "first_loss": None, "last_loss": None, "stop_reason": "finished",
               "damaged_checkpoints": damaged}
    last_saved = checkpointer.latest_step()

    def save(force: bool = False):
        """Saves the state at the host's step count, which a flush has just made exact."""
        nonlocal last_saved
        if step == last_saved:
            return
        data_state = setup.batches.get_state()
        # Process 0 writes the data position for all: it must be the same everywhere.
        distributed.check_same_on_all_processes(data_state, f"the data iterator state at step {step}")
        checkpointer.save(step, state, data_state, setup.meta, force=force)
        last_saved = step

    bar = tqdm(total=cfg.total_steps, initial=start_step, disable=not cfg.progress_bar or jax.process_index() != 0,
               desc="train", dynamic_ncols=True)
    # The host counts steps as taken when it dispatches them and learns better at a flush, the only place where
    # step results come to the host (as in openpi and big_vision): the device runs ahead of the host between
    # log steps instead of waiting for a copy after every step. A refused (non-finite) step leaves the state
    # unchanged on the device, so acting on it a few steps late loses nothing.
    step = start_step
    pending: list = []  # device metrics of the steps dispatched since the last flush, in order
    window_start, window_steps = time.perf_counter(), 0

    def flush(log_step: bool) -> None:
        """Fetches the pending steps' metrics (one transfer), acts on each in order: a non-finite one stops the
        run (naming its step) or is counted and skipped; the count of taken steps is set to the device's."""
        nonlocal step, pending, window_start, window_steps
        if not pending:
            return
        fetched, taken, skipped = _fetch((pending, state.step, state.skipped_steps))
        pending = []
        true_step = step - len(fetched)  # exact: the previous flush made it so
        skipped_before = int(skipped) - sum(not bool(m["finite"]) for m in fetched)
        last_finite = None
        for metrics in fetched:
            if not bool(metrics["finite"]):
                skipped_before += 1
                if cfg.nan_policy == "stop" or skipped_before > cfg.max_skipped_steps:
                    checkpointer.wait()
                    # Every saved state passed the guard, so the latest checkpoint is a good one.
                    raise NonFiniteLossError(
                        f"{_non_finite_cause(metrics)} at step {true_step + 1}; the state was not "
                        f"updated. Last good checkpoint: "
                        f"{checkpointer.directory / str(last_saved) if last_saved is not None else 'none yet'}. "
                        "Set train.nan_policy='skip' to skip such steps."
                    )
                log.warning("skipped step %d: %s (%d skipped so far)", true_step + 1, _non_finite_cause(metrics),
                            skipped_before)
                writer.write(true_step + 1, {"skipped_steps": skipped_before})
                continue
            true_step += 1
            window_steps += 1
            last_finite = metrics
            if summary["first_loss"] is None:
                summary["first_loss"] = float(metrics["loss"])
            summary["last_loss"] = float(metrics["loss"])
        if true_step != int(taken):
            raise RuntimeError(f"the loop counted {true_step} steps, the train state {int(taken)}")
        step = true_step
        bar.n = step
        bar.refresh()
        if log_step and last_finite is not None:
            elapsed = time.perf_counter() - window_start
            steps_per_s = window_steps / max(elapsed, 1e-9)
            samples_per_s = steps_per_s * setup.global_batch_size
            record = {k: v for k, v in last_finite.items() if k != "finite"}
            record.update(steps_per_s=steps_per_s, samples_per_s=samples_per_s,
                          samples_per_s_per_device=samples_per_s / jax.device_count())
            if setup.flops_per_sample and peak:
                record["mfu"] = samples_per_s * setup.flops_per_sample / (peak * jax.device_count())
            if setup.host_metrics is not None:
                record.update(setup.host_metrics())
            writer.write(step, record)
            bar.set_postfix(loss=f"{float(last_finite['loss']):.4f}", sps=f"{samples_per_s:.1f}", refresh=False)
            window_start, window_steps = time.perf_counter(), 0

    try:
        with _StopFlag() as stop, jax.set_mesh(mesh):
            while step < cfg.total_steps:
                host_batch = next(setup.batches)
                batch = setup.to_device(host_batch)
                if compiled_step is None:
                    # Compiled before the first step, which the processes then start together: one may compile
                    # minutes longer than another (only process 0 writes the compile cache), and a collective
                    # between CPU processes fails after 30 s of waiting for its peers.
                    compiled_step = step_fn.lower(state, batch).compile()
                    distributed.barrier("anchorvla_train_step_compiled")
                state, metrics = compiled_step(state, batch)
                pending.append(metrics)
                step += 1  # until the flush says otherwise
                bar.update(1)
                checkpointer.poll()  # seals a finished asynchronous save
                # A signal may reach the hosts at different steps: all stop after the first step any saw it.
                stopping = _stopped(stop, summary)
                log_step = step % cfg.log_every == 0 or step >= cfg.total_steps
                if log_step or step % cfg.checkpoint_every == 0 or stopping:
                    flush(log_step)
                    if step % cfg.checkpoint_every == 0 or step == cfg.total_steps:
                        save()
                if stopping:
                    break
            flush(log_step=True)
            save(force=True)
    finally:
        bar.close()
        checkpointer.close()
        writer.close()
    summary.update(
        end_step=int(state.step),
        skipped_steps=int(state.skipped_steps),
        last_checkpoint=str(checkpointer.directory / str(last_saved)) if last_saved is not None else None,
    )
    return (summary, state) if return_state else summary


def _fetch(tree: Any) -> Any:
    """The loop's one device-to-host copy of step results (at log steps, checkpoint steps, a stop and the end)."""
    return jax.device_get(tree)


def _non_finite_cause(metrics: dict) -> str:
    """What the train step's guard refused (`train_step.guarded_update`), from the step's metrics."""
    loss, grad_norm = float(metrics["loss"]), float(metrics["grad_norm"])
    if not math.isfinite(loss):
        return f"non-finite loss ({loss})"
    if not math.isfinite(grad_norm):
        return f"non-finite gradient (norm {grad_norm})"
    return (f"an update that would make parameters or optimizer moments non-finite (loss {loss:.4g} and gradient "
            f"norm {grad_norm:.4g} are finite: is optimizer.learning_rate too large?)")


def _stopped(stop: _StopFlag, summary: dict) -> bool:
    """Whether this or another process received SIGTERM / SIGINT (a collective: every process asks after every
    step); if so the summary records the signal, from which train.py's exit status follows (`run.exit_status`)."""
    signum = distributed.signal_on_any_process(stop.signal)
    if signum is None:
        return False
    where = "" if stop.signal == signum else " on another process"
    summary.update(stop_reason=f"signal {signal.Signals(signum).name}{where}", stop_signal=signum)
    return True
