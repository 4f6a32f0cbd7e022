"""AdamW options: the first moment in bfloat16, and which tensors weight decay reaches."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import linen as nn

from anchorvla_jax.models import layers
from anchorvla_jax.training import optimizer as opt


def test_bf16_first_moment_halves_its_memory_and_tracks_the_float32_update():
    rng = np.random.default_rng(0)
    params = {"w": jnp.asarray(rng.normal(size=(64, 32)), jnp.float32), "b": jnp.zeros((32,), jnp.float32)}
    grads = [jax.tree_util.tree_map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32) * 0.1, params)
             for _ in range(5)]
    labels = opt.trainable_labels(params)
    final = {}
    for mu_dtype in ("float32", "bfloat16"):
        tx = opt.make_optimizer(opt.OptimizerConfig(learning_rate=1e-2, mu_dtype=mu_dtype), labels)
        state = tx.init(params)
        p = params
        for g in grads:
            u, state = tx.update(g, state, p)
            p = opt.apply_updates(p, u, labels)
        mu, nu = optax.tree_utils.tree_get(state, "mu"), optax.tree_utils.tree_get(state, "nu")
        assert mu["w"].dtype == jnp.dtype(mu_dtype) and nu["w"].dtype == jnp.float32
        final[mu_dtype] = p
    assert mu["w"].nbytes * 2 == params["w"].nbytes
    moved = np.asarray(final["float32"]["w"] - params["w"])
    gap = np.asarray(final["bfloat16"]["w"] - final["float32"]["w"])
    assert np.abs(moved).mean() > 1e-2  # five steps of about lr each
    assert np.abs(gap).max() < 0.02 * np.abs(moved).max()  # bf16 rounding of the first moment only


def test_unknown_mu_dtype_is_refused():
    with pytest.raises(ValueError, match="mu_dtype"):
        opt.OptimizerConfig(mu_dtype="float16")


class _Block(nn.Module):
    @nn.compact
    def __call__(self, x):
        return layers.RMSNorm(name="norm")(layers.Dense(8, axes=("embed", "embed"), name="proj")(x))


class _Decoder(nn.Module):
    """A stack named `layers`, as the text decoder names its own (`language_model/layers/layers/...` scanned)."""

    scan: bool

    @nn.compact
    def __call__(self, x):
        return layers.BlockStack(_Block, {}, num_layers=3, options=layers.StackOptions(scan=self.scan),
                                 name="layers")(x)


def _decay_by_path(scan: bool) -> tuple[dict, dict]:
    """({'a/b/c' path: decayed}, boxed params) of a three-layer stack of Dense + RMSNorm."""
    boxed = _Decoder(scan=scan).init(jax.random.PRNGKey(0), jnp.ones((2, 8)))["params"]
    flat = jax.tree_util.tree_leaves_with_path(opt.decay_mask(boxed))
    return {"/".join(str(k.key) for k in path): bool(v) for path, v in flat}, boxed


def test_weight_decay_reaches_the_same_tensors_whether_a_stack_is_scanned_or_not():
    scanned, boxed = _decay_by_path(scan=True)
    unrolled, _ = _decay_by_path(scan=False)
    assert nn.meta.unbox(boxed)["layers"]["layers"]["proj"]["bias"].shape == (3, 8)  # 2-d through the layer axis only
    assert scanned == {"layers/layers/proj/kernel": True, "layers/layers/proj/bias": False,
                       "layers/layers/norm/scale": False}
    assert unrolled == {f"layers/layers_{i}/{name}": decayed for i in range(3)
                        for name, decayed in (("proj/kernel", True), ("proj/bias", False), ("norm/scale", False))}

    # Through the optimizer: zero gradients, so only weight decay moves anything.
    params = nn.meta.unbox(boxed)
    params = jax.tree_util.tree_map(lambda x: x + 1.0, params)  # non-zero biases and kernels
    labels = opt.trainable_labels(params)
    tx = opt.make_optimizer(opt.OptimizerConfig(learning_rate=1e-1, weight_decay=0.5), labels,
                            decay=opt.decay_mask(boxed))
    updates, _ = tx.update(jax.tree_util.tree_map(jnp.zeros_like, params), tx.init(params), params)
    moved = jax.tree_util.tree_map(lambda u: bool(jnp.any(u != 0)), updates)["layers"]["layers"]
    assert moved == {"proj": {"kernel": True, "bias": False}, "norm": {"scale": False}}
