"""models.layers: the padded self-attention the fused kernel gets (checked here through XLA, which computes the
same function on any host)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anchorvla_jax.models.layers import padded_self_attention


@pytest.mark.parametrize("is_causal,with_lengths", [(False, False), (True, False), (False, True)])
def test_padded_self_attention_equals_the_unpadded_call_values_and_gradients(is_causal, with_lengths):
    q, k, v = (jax.random.normal(jax.random.key(i), (2, 13, 4, 8)) for i in range(3))
    lengths = jnp.array([13, 9], jnp.int32) if with_lengths else None
    cotangent = jax.random.normal(jax.random.key(9), (2, 13, 4, 8))

    def loss(fn, *qkv):
        return jnp.sum(fn(*qkv) * cotangent)

    def plain(q_, k_, v_):
        return jax.nn.dot_product_attention(q_, k_, v_, is_causal=is_causal, key_value_seq_lengths=lengths)

    def padded(q_, k_, v_):
        return padded_self_attention(q_, k_, v_, is_causal=is_causal, key_value_seq_lengths=lengths,
                                     implementation="xla", multiple=8)

    np.testing.assert_allclose(padded(q, k, v), plain(q, k, v), rtol=1e-5, atol=1e-6)
    assert padded(q, k, v).shape == (2, 13, 4, 8)
    grads_plain = jax.grad(lambda *a: loss(plain, *a), argnums=(0, 1, 2))(q, k, v)
    grads_padded = jax.grad(lambda *a: loss(padded, *a), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(grads_padded, grads_plain):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # The padding is what was masked: without the key lengths, the zero keys would take softmax weight.
    unmasked = jax.nn.dot_product_attention(*(jnp.pad(x, ((0, 0), (0, 3), (0, 0), (0, 0))) for x in (q, k, v)))
    assert not np.allclose(unmasked[:, :13], plain(q, k, v), atol=1e-3) or is_causal
