"""Train state and the one jitted train step (loss, grads, optional accumulation, optimizer, NaN guard)."""

from __future__ import annotations

from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import optax

from anchorvla_jax.training.optimizer import FROZEN, apply_updates

LossFn = Callable[[Any, dict, jax.Array], tuple[jax.Array, dict]]


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer steps taken
    params: Any
    opt_state: Any
    rng: jax.Array  # typed key data (uint32), so it checkpoints as a plain array
    skipped_steps: jax.Array  # int32 scalar: steps dropped for a non-finite loss, gradient or update


def _freeze(params: Any, labels: Any) -> Any:
    """stop_gradient on frozen leaves: their weight gradients are never computed, while gradients
    still flow through them to the trainable parameters before them."""
    return jax.tree_util.tree_map(lambda p, lbl: jax.lax.stop_gradient(p) if lbl == FROZEN else p, params, labels)


def all_finite(tree: Any) -> jax.Array:
    """True when every floating-point value of `tree` is finite (integer leaves, such as Adam's count, cannot
    overflow into inf)."""
    checks = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(checks)) if checks else jnp.asarray(True)


def guarded_update(tx: optax.GradientTransformation, labels: Any, params: Any, opt_state: Any, grads: Any,
                   loss: jax.Array) -> tuple[Any, Any, jax.Array, jax.Array]:
    """The optimizer half of the train step: `(new params, new opt state, grad norm, finite)`. The step is taken
    only when the loss and the gradient norm are finite and so are the parameters and optimizer moments it would
    produce (a finite gradient times an overflowing learning rate, 1e39, makes infinite weights); otherwise the
    params and the optimizer state stay as they were and `finite` is False. The part of a step that does not
    depend on the batch size; benchmarks/train_step_gpu.py times it on its own."""
    grad_norm = optax.global_norm(grads)
    inputs_finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)

    def candidate(operand):
        params, opt_state, grads = operand
        updates, new_opt_state = tx.update(grads, opt_state, params)
        return apply_updates(params, updates, labels), new_opt_state

    def update_is_finite(operand):
        # Only the verdict leaves this branch, so XLA fuses the candidate update into the reductions instead of
        # holding a second copy of the state; the update is then computed again below, in place. The price is
        # one more elementwise pass over parameters, gradients and moments.
        return all_finite(candidate(operand))

    def keep(operand):
        params, opt_state, _ = operand
        return params, opt_state

    operand = (params, opt_state, grads)
    finite = jax.lax.cond(inputs_finite, update_is_finite, lambda _: jnp.asarray(False), operand)
    # A conditional, not jnp.where(finite, new, old): a select keeps the old and the new parameters
    # and moments alive together (one extra copy of the fp32 state, 17 GiB at full size), while each
    # branch of a cond updates the donated buffers in place.
    new_params, new_opt_state = jax.lax.cond(finite, candidate, keep, operand)
    return new_params, new_opt_state, grad_norm, finite


def make_train_step(
    loss_fn: LossFn, tx: optax.GradientTransformation, labels: Any, grad_accum_steps: int = 1
) -> Callable:
    """Returns `step(state, batch) -> (state, metrics)`, pure, to be jitted with the state donated.

    With `grad_accum_steps` = k the batch's leading axis is split into k micro-batches whose gradients
    are averaged in a `lax.scan` (memory of one micro-batch). A non-finite loss or gradient leaves the
    state unchanged except `skipped_steps`; `metrics["finite"]` tells the host, which stops or goes on
    as configured. So does a step whose update would make a parameter or an optimizer moment non-finite
    (`guarded_update`): every state this returns, and so every checkpoint, is finite.
    """

    def grads_of(params, batch, rng):
        def f(p):
            loss, aux = loss_fn(_freeze(p, labels), batch, rng)
            return loss, aux

        (loss, aux), grads = jax.value_and_grad(f, has_aux=True)(params)
        return loss, aux, grads

    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        rng, step_rng = jax.random.split(jax.random.wrap_key_data(state.rng))
        if grad_accum_steps == 1:
            loss, aux, grads = grads_of(state.params, batch, step_rng)
        else:
            # Micro-batch i takes rows i, i+k, i+2k, ...: splitting the batch axis this way keeps every
            # micro-batch spread over the batch-sharded devices (the scanned axis stays unsharded).
            micro = jax.tree_util.tree_map(
                lambda x: x.reshape(x.shape[0] // grad_accum_steps, grad_accum_steps, *x.shape[1:]).swapaxes(0, 1),
                batch,
            )
            zeros = jax.tree_util.tree_map(jnp.zeros_like, state.params)

            def body(carry, xs):
                grad_sum, loss_sum, aux_sum = carry
                mb, i = xs
                loss, aux, grads = grads_of(state.params, mb, jax.random.fold_in(step_rng, i))
                grad_sum = jax.tree_util.tree_map(jnp.add, grad_sum, grads)
                aux_sum = jax.tree_util.tree_map(jnp.add, aux_sum, aux)
                return (grad_sum, loss_sum + loss, aux_sum), None

            aux_shape = jax.eval_shape(
                lambda: grads_of(state.params, jax.tree_util.tree_map(lambda x: x[0], micro), step_rng)[1]
            )
            aux0 = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), aux_shape)
            (grads, loss, aux), _ = jax.lax.scan(
                body, (zeros, jnp.zeros(()), aux0), (micro, jnp.arange(grad_accum_steps))
            )
            scale = 1.0 / grad_accum_steps
            grads = jax.tree_util.tree_map(lambda g: g * scale, grads)
            loss = loss * scale
            aux = jax.tree_util.tree_map(lambda a: a * scale, aux)

        new_params, new_opt_state, grad_norm, finite = guarded_update(
            tx, labels, state.params, state.opt_state, grads, loss
        )

        new_state = TrainState(
            step=state.step + jnp.where(finite, 1, 0).astype(state.step.dtype),
            params=new_params,
            opt_state=new_opt_state,
            rng=jax.random.key_data(rng),
            skipped_steps=state.skipped_steps + jnp.where(finite, 0, 1).astype(state.skipped_steps.dtype),
        )
        metrics = {"loss": loss, "grad_norm": grad_norm, "finite": finite, **aux}
        return new_state, metrics

    return step


def init_train_state(params: Any, tx: optax.GradientTransformation, rng: jax.Array) -> TrainState:
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=tx.init(params),
        rng=jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng,
        skipped_steps=jnp.zeros((), jnp.int32),
    )
