"""A least-squares problem run through the real train loop (`loop.run`: guard, checkpoints, restore, signals),
compiled in well under a second: for the fault tests that need the loop's behaviour, not the policy's.

`toy_setup(tx)` is a `TrainSetup` whose model is y = x . w (3 weights, named like a parameter of the policy so
the sharding rules apply), whose data is a seeded stream with a JSON-able position, and whose optimizer is `tx`
(the project's AdamW by default).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import linen as nn

from anchorvla_jax.training import loop
from anchorvla_jax.training import optimizer as opt
from anchorvla_jax.training import sharding as shard_lib

TRUE_WEIGHTS = np.asarray([1.0, -2.0, 0.5], np.float32)
BATCH = 4


class SeededBatches:
    """Batch k is drawn from default_rng(k): the position alone restores the stream."""

    def __init__(self):
        self.position = 0

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        rng = np.random.default_rng(self.position)
        self.position += 1
        x = rng.normal(size=(BATCH, 3)).astype(np.float32)
        return {"x": x, "y": x @ TRUE_WEIGHTS}

    def get_state(self) -> dict:
        return {"position": self.position}

    def set_state(self, state: dict) -> None:
        self.position = int(state["position"])


def _loss(params, batch, rng):
    del rng
    error = batch["x"] @ params["w"] - batch["y"]
    return jnp.mean(error ** 2), {}


def toy_setup(tx: optax.GradientTransformation | None = None, learning_rate: float = 0.05) -> loop.TrainSetup:
    mesh = shard_lib.make_mesh()
    boxed = {"w": nn.LogicallyPartitioned(jax.ShapeDtypeStruct((3,), jnp.float32), names=("embed",))}
    labels = {"w": opt.TRAIN}
    if tx is None:
        tx = opt.make_optimizer(opt.OptimizerConfig(learning_rate=learning_rate, weight_decay=0.0), labels)
    return loop.TrainSetup(
        mesh=mesh, boxed_abstract_params=boxed, init_params=lambda rng: {"w": jnp.zeros((3,), jnp.float32)},
        loss_fn=_loss, labels=labels, tx=tx, batches=SeededBatches(),
        to_device=lambda batch: shard_lib.put_batch(batch, mesh), global_batch_size=BATCH,
        meta={"model_fingerprint": "toy-least-squares"})


def toy_loop_config(workdir, total_steps: int, checkpoint_every: int = 2, log_every: int = 1,
                    **overrides) -> loop.LoopConfig:
    return loop.LoopConfig(total_steps=total_steps, workdir=str(workdir), log_every=log_every,
                           checkpoint_every=checkpoint_every, async_checkpoints=False, progress_bar=False,
                           tensorboard=False, **overrides)


def learning_rate_jump(at_step: int, before: float, after: float) -> optax.GradientTransformation:
    """Adam whose learning rate is `before` for steps < `at_step` and `after` from then on."""
    schedule = optax.join_schedules([optax.constant_schedule(before), optax.constant_schedule(after)], [at_step])
    return optax.multi_transform({opt.TRAIN: optax.adam(schedule), opt.FROZEN: optax.set_to_zero()},
                                 {"w": opt.TRAIN})
