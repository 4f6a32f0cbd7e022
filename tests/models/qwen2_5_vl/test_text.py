"""The text decoder's 'flash' attention layout (causal flag + key lengths; placeholder queries after a cached
prefix) against the explicit masks, on every valid (non-padding) position."""

import jax
import numpy as np

from anchorvla_jax.models import layers
from anchorvla_jax.models.qwen2_5_vl import config as qconfig
from anchorvla_jax.models.qwen2_5_vl import text
from anchorvla_jax.models.qwen2_5_vl.rope import mrope_cos_sin

CONFIG = qconfig.Config.preset("tiny").text


def test_flash_layout_with_and_without_a_cached_prefix_equals_the_masks():
    rng = np.random.default_rng(0)
    batch, length, past = 2, 12, 5
    embeds = rng.normal(size=(batch, length, CONFIG.hidden_size)).astype(np.float32)
    mask = np.ones((batch, length), np.int32)
    mask[1, 9:] = 0  # right padding in the second sample
    positions = np.broadcast_to(np.arange(length), (3, batch, length))
    cos, sin = mrope_cos_sin(positions, CONFIG.head_dim, CONFIG.rope_theta, CONFIG.mrope_section)
    decoders = {impl: text.TextDecoder(CONFIG, impl, layers.StackOptions(scan=True)) for impl in ("xla", "flash")}
    params = decoders["xla"].init(jax.random.PRNGKey(0), embeds, cos, sin, mask)
    valid = mask.astype(bool)

    # The whole sequence.
    whole = {impl: np.asarray(jax.jit(d.apply)(params, embeds, cos, sin, mask)) for impl, d in decoders.items()}
    np.testing.assert_allclose(whole["flash"][valid], whole["xla"][valid], rtol=1e-5, atol=1e-5)

    # The last length - past tokens after a cached prefix of `past` tokens (keys and values sown by the prefix pass).
    @jax.jit
    def prefix_kv(params):  # the prefix pass of either decoder sows the same keys and values
        _, sown = decoders["xla"].apply(params, embeds[:, :past], cos[:, :past], sin[:, :past], mask[:, :past],
                                        mutable=[text.KV_CACHE])
        return text.collect_kv(sown[text.KV_CACHE], CONFIG.num_hidden_layers)

    kv = prefix_kv(params)
    rest = {
        impl: np.asarray(jax.jit(d.apply)(params, embeds[:, past:], cos[:, past:], sin[:, past:], mask[:, past:], kv))
        for impl, d in decoders.items()
    }
    np.testing.assert_allclose(rest["flash"][valid[:, past:]], rest["xla"][valid[:, past:]], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rest["flash"][valid[:, past:]], whole["xla"][:, past:][valid[:, past:]],
                               rtol=1e-5, atol=1e-5)
