"""The Qwen2.5-VL text decoder: GQA with q/k/v biases, M-RoPE, RMSNorm, gated SiLU MLP."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from anchorvla_jax.models import layers
from anchorvla_jax.models.qwen2_5_vl.config import TextConfig
from anchorvla_jax.models.qwen2_5_vl.rope import apply_rotary

# The collection the decoder layers sow their keys and values into when a caller makes it mutable.
KV_CACHE = "kv_cache"


class Embedding(nn.Module):
    num_embeddings: int
    features: int
    dtype: layers.Dtype = jnp.float32
    param_dtype: layers.Dtype = jnp.float32

    def setup(self):
        self.embedding = self.param(
            "embedding",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), ("vocab", "embed")),
            (self.num_embeddings, self.features),
            self.param_dtype,
        )

    def __call__(self, ids: jax.Array) -> jax.Array:
        return jnp.take(self.embedding, ids, axis=0).astype(self.dtype)


class DecoderLayer(nn.Module):
    config: TextConfig
    attention_impl: str = "xla"
    dtype: layers.Dtype = jnp.float32
    param_dtype: layers.Dtype = jnp.float32

    @nn.compact
    def __call__(self, x, cos, sin, mask, kv_lengths, past_kv=None):
        """`past_kv` (keys, values), each (batch, past, kv heads, head_dim), come before this call's tokens:
        a cached prefix. With the "kv_cache" collection mutable, this call's keys (after M-RoPE) and values
        are sown there, which is how a prefix is cached."""
        c = self.config
        batch, length, _ = x.shape
        norm = functools.partial(layers.RMSNorm, eps=c.rms_norm_eps, dtype=self.dtype, param_dtype=self.param_dtype)
        dense = functools.partial(layers.Dense, dtype=self.dtype, param_dtype=self.param_dtype)
        h = norm(name="input_layernorm")(x)

        def projection(features, axes, name):
            return layers.checkpoint_name(dense(features, axes, name=name)(h), layers.QKV_PROJ)

        q = projection(c.num_attention_heads * c.head_dim, ("embed", "heads"), "q_proj")
        k = projection(c.num_key_value_heads * c.head_dim, ("embed", "kv"), "k_proj")
        v = projection(c.num_key_value_heads * c.head_dim, ("embed", "kv"), "v_proj")
        q = apply_rotary(q.reshape(batch, length, c.num_attention_heads, c.head_dim), cos, sin)
        k = apply_rotary(k.reshape(batch, length, c.num_key_value_heads, c.head_dim), cos, sin)
        v = v.reshape(batch, length, c.num_key_value_heads, c.head_dim)
        if self.is_mutable_collection(KV_CACHE) and not self.is_initializing():
            self.sow(KV_CACHE, "key", k)
            self.sow(KV_CACHE, "value", v)
        impl = self.attention_impl
        if impl == "auto":
            impl = "cudnn" if layers.fused_attention_available(q.dtype) else "xla"
        past = 0
        if past_kv is not None:
            past = past_kv[0].shape[1]
            k = jnp.concatenate([past_kv[0].astype(k.dtype), k], axis=1)
            v = jnp.concatenate([past_kv[1].astype(v.dtype), v], axis=1)
            if impl != "flash":
                impl = "xla"  # queries after a prefix need the explicit mask; cuDNN's causal flag aligns them to key 0
        if impl == "cudnn":
            # Causal plus key lengths is exact for right padding (the padded keys come after every
            # valid query); cuDNN's fused kernel takes it without a dense mask.
            out = jax.nn.dot_product_attention(
                q, k, v, is_causal=True, key_value_seq_lengths=kv_lengths, implementation="cudnn"
            )
        elif impl == "flash":
            if past:
                # The causal flag aligns query 0 with key 0, but these queries sit at positions past..past+L-1:
                # placeholder queries in front put each one on its own diagonal, so the fused kernel's causal mask
                # is the prefix-offset one (their rows are computed and dropped; attention is a few % of a layer).
                q = jnp.concatenate([jnp.zeros((batch, past, *q.shape[2:]), q.dtype), q], axis=1)
            out = layers.attention(q, k, v, is_causal=True, key_value_seq_lengths=kv_lengths, implementation="flash")
            out = out[:, past:]
        else:
            out = layers.attention(q, k, v, mask=mask, implementation="xla")
        out = layers.checkpoint_name(out.reshape(batch, length, c.num_attention_heads * c.head_dim), layers.ATTN_OUT)
        out = dense(c.hidden_size, ("heads", "embed"), use_bias=False, name="o_proj")(out)
        x = x + layers.checkpoint_name(out, layers.OUT_PROJ)
        mlp = layers.GatedMLP(
            c.hidden_size,
            c.intermediate_size,
            use_bias=False,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            name="mlp",
        )
        x = x + mlp(norm(name="post_attention_layernorm")(x))
        return x


class TextDecoder(nn.Module):
    """inputs_embeds (B, S, D) + M-RoPE cos/sin + attention mask -> final hidden states after the last norm."""

    config: TextConfig
    attention_impl: str = "xla"
    stack: layers.StackOptions = layers.StackOptions()
    dtype: layers.Dtype = jnp.float32
    param_dtype: layers.Dtype = jnp.float32

    def setup(self):
        c = self.config
        self.embed_tokens = Embedding(c.vocab_size, c.hidden_size, self.dtype, self.param_dtype)
        self.layers = layers.BlockStack(
            DecoderLayer,
            {"config": c, "attention_impl": self.attention_impl, "dtype": self.dtype, "param_dtype": self.param_dtype},
            c.num_hidden_layers,
            self.stack,
            per_layer_args=(4,),  # past_kv: (keys, values) with a leading layer axis, or None
        )
        self.norm = layers.RMSNorm(eps=c.rms_norm_eps, dtype=self.dtype, param_dtype=self.param_dtype)

    def embed(self, input_ids: jax.Array) -> jax.Array:
        return self.embed_tokens(input_ids)

    def __call__(self, inputs_embeds: jax.Array, cos: jax.Array, sin: jax.Array, attention_mask: jax.Array,
                 past_kv: tuple[jax.Array, jax.Array] | None = None) -> jax.Array:
        """`past_kv`: the keys and values of a prefix that precedes these tokens, each
        (layers, batch, prefix, kv heads, head_dim) as `collect_kv` returns them; the prefix has no padding."""
        batch, length, _ = inputs_embeds.shape
        past = 0 if past_kv is None else past_kv[0].shape[2]
        key_valid = attention_mask.astype(bool)
        if past:
            key_valid = jnp.concatenate([jnp.ones((batch, past), bool), key_valid], axis=1)
        query_position = past + jnp.arange(length)[:, None]
        key_position = jnp.arange(past + length)[None, :]
        mask = (key_position <= query_position)[None, None] & key_valid[:, None, None, :]
        # A fully padded query row would have no key; let it see itself so softmax stays finite.
        mask = mask | (key_position == query_position)[None, None]
        kv_lengths = key_valid.sum(axis=-1).astype(jnp.int32)
        # The residual stream stays in float32 (matmuls run in the compute dtype): it costs little and
        # keeps 36 layers of bf16 rounding out of the sum.
        x = self.layers(inputs_embeds.astype(jnp.float32), cos, sin, mask, kv_lengths, past_kv)
        return self.norm(x)


def collect_kv(sown: dict, num_layers: int) -> tuple[jax.Array, jax.Array]:
    """The keys and values a `TextDecoder` sowed into `KV_CACHE` (`sown` is its subtree of that collection),
    each stacked to (layers, batch, length, kv heads, head_dim), whether its layers are scanned or not."""
    per_layer = layers.sown_per_layer(sown["layers"], num_layers)
    return per_layer["key"], per_layer["value"]
