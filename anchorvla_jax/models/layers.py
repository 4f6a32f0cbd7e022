"""Building blocks shared by every model of the package.

Every parameter is created through `logical_param` so that it carries logical axis names
(`embed`, `mlp`, `heads`, `kv`, `vocab`, `layers`, ...); the training code maps those names to
mesh axes with one table of rules. Models never know how they are sharded.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

Dtype = Any
Initializer = Callable[..., jax.Array]

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}


def as_dtype(name_or_dtype: str | Dtype) -> Dtype:
    """Accepts a config string ('bfloat16') or a dtype and returns the jnp dtype."""
    if isinstance(name_or_dtype, str):
        if name_or_dtype not in DTYPES:
            raise ValueError(f"unknown dtype {name_or_dtype!r}; expected one of {sorted(DTYPES)}")
        return DTYPES[name_or_dtype]
    return name_or_dtype


# Names the transformer blocks give their activations (`checkpoint_name`), so that a remat policy can keep
# chosen ones for the backward pass instead of all (dots) or none (full). `checkpoint_name` is the identity
# outside a remat.
QKV_PROJ = "qkv_proj"  # the query / key / value projections
ATTN_OUT = "attn_out"  # attention's output, before the output projection
OUT_PROJ = "out_proj"  # the output projection
MLP_IN = "mlp_in"  # the MLP's up projections (gate and up; fc1), its widest activations
MLP_OUT = "mlp_out"  # the MLP's down projection
CHECKPOINT_NAMES = (QKV_PROJ, ATTN_OUT, OUT_PROJ, MLP_IN, MLP_OUT)


def torch_linear_init(fan_in: int) -> tuple[Initializer, Initializer]:
    """PyTorch's default nn.Linear init (kaiming-uniform with a=sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in)).

    The reference code (ScaleDP, the fusion MLPs) relies on PyTorch defaults rather than a custom init,
    so the faithful mode of those modules uses this.
    """
    bound = 1.0 / np.sqrt(max(fan_in, 1))

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init, init


class Dense(nn.Module):
    """A linear layer whose kernel (in, out) and bias (out,) carry logical axis names."""

    features: int
    axes: tuple[str | None, str | None] = ("embed", "mlp")
    use_bias: bool = True
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32
    kernel_init: Initializer = nn.initializers.normal(0.02)
    bias_init: Initializer = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(self.kernel_init, self.axes),
            (x.shape[-1], self.features),
            self.param_dtype,
        )
        y = jnp.dot(x.astype(self.dtype), kernel.astype(self.dtype))
        if self.use_bias:
            bias = self.param(
                "bias",
                nn.with_logical_partitioning(self.bias_init, (self.axes[-1],)),
                (self.features,),
                self.param_dtype,
            )
            y = y + bias.astype(self.dtype)
        return y


class GatedMLP(nn.Module):
    """down(silu(gate(x)) * up(x)): the SwiGLU MLP of Qwen's vision tower (with biases) and decoder (without)."""

    features: int
    hidden_features: int
    use_bias: bool = False
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        def dense(n, axes, name):
            return Dense(n, axes, use_bias=self.use_bias, dtype=self.dtype, param_dtype=self.param_dtype, name=name)

        gate = checkpoint_name(dense(self.hidden_features, ("embed", "mlp"), "gate_proj")(x), MLP_IN)
        up = checkpoint_name(dense(self.hidden_features, ("embed", "mlp"), "up_proj")(x), MLP_IN)
        return checkpoint_name(dense(self.features, ("mlp", "embed"), "down_proj")(nn.silu(gate) * up), MLP_OUT)


class RMSNorm(nn.Module):
    """RMSNorm computed in float32 and cast back, as Qwen2 does (the scale multiplies after the cast)."""

    eps: float = 1e-6
    axis_name: str = "embed"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param(
            "scale",
            nn.with_logical_partitioning(nn.initializers.ones, (self.axis_name,)),
            (x.shape[-1],),
            self.param_dtype,
        )
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return scale.astype(self.dtype) * normed.astype(self.dtype)


class LayerNorm(nn.Module):
    """LayerNorm in float32 with optional affine parameters (ScaleDP uses it without)."""

    eps: float = 1e-6
    use_scale: bool = True
    use_bias: bool = True
    axis_name: str = "embed"
    dtype: Dtype = jnp.float32
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x32 = x.astype(jnp.float32)
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.eps)
        features = x.shape[-1]
        if self.use_scale:
            scale = self.param(
                "scale",
                nn.with_logical_partitioning(nn.initializers.ones, (self.axis_name,)),
                (features,),
                self.param_dtype,
            )
            y = y * scale.astype(jnp.float32)
        if self.use_bias:
            bias = self.param(
                "bias",
                nn.with_logical_partitioning(nn.initializers.zeros, (self.axis_name,)),
                (features,),
                self.param_dtype,
            )
            y = y + bias.astype(jnp.float32)
        return y.astype(self.dtype)


def attention(
    query: jax.Array,
    key: jax.Array,
    value: jax.Array,
    *,
    mask: jax.Array | None = None,
    is_causal: bool = False,
    implementation: str = "xla",
    scale: float | None = None,
    key_value_seq_lengths: jax.Array | None = None,
) -> jax.Array:
    """Multi-head attention on (batch, length, heads, head_dim) arrays, grouped-query when kv has fewer heads.

    `mask` is boolean and broadcastable to (batch, heads, q_len, kv_len); True means "may attend".
    `implementation` is 'xla', 'cudnn', 'auto' ('cudnn' on a GPU for 16-bit inputs without a general
    mask, 'xla' otherwise) or 'flash': cuDNN's fused flash kernel on a GPU for 16-bit inputs (XLA, with a
    warning, for a shape cuDNN refuses), XLA elsewhere, and never a dense mask (the callers that choose it
    rewrite their masks as layouts, causality and key lengths, which is what the fused kernel takes).
    Softmax runs in float32 either way.
    """
    impl = implementation
    if impl not in ATTENTION_IMPLEMENTATIONS:
        raise ValueError(f"attention implementation must be one of {ATTENTION_IMPLEMENTATIONS}, got {implementation!r}")
    if impl == "flash" and mask is not None:
        raise ValueError("attention implementation 'flash' takes no dense mask: express it as is_causal and "
                         "key_value_seq_lengths, or use 'xla'")
    if impl in ("auto", "flash"):
        if fused_attention_available(query.dtype) and mask is None:
            try:
                if impl == "flash":
                    return padded_self_attention(query, key, value, is_causal=is_causal, scale=scale,
                                                 key_value_seq_lengths=key_value_seq_lengths, implementation="cudnn")
                return jax.nn.dot_product_attention(
                    query, key, value, is_causal=is_causal, scale=scale, key_value_seq_lengths=key_value_seq_lengths,
                    implementation="cudnn"
                )
            except (ValueError, NotImplementedError, RuntimeError) as e:
                # A shape, layout or cuDNN version the fused kernel does not take: fall back to XLA (said once per
                # shape for 'flash', which was asked for by name).
                if impl == "flash":
                    _warn_once(f"attention 'flash': cuDNN refused q {query.shape} k {key.shape} {query.dtype} "
                               f"({type(e).__name__}: {str(e)[:200]}); using XLA for it")
        impl = "xla"
    return jax.nn.dot_product_attention(
        query, key, value, mask=mask, is_causal=is_causal, scale=scale, key_value_seq_lengths=key_value_seq_lengths,
        implementation=impl
    )


ATTENTION_IMPLEMENTATIONS = ("xla", "cudnn", "auto", "flash")

# Self-attention lengths are padded to a multiple of this for the fused kernel: cuDNN's fused backward refused the
# spatial encoder's 513 tokens (2 x 256 patches + the scale token) on the H200 (docs/benchmarks.md, 2026-12-24).
FUSED_LENGTH_MULTIPLE = 64


def padded_self_attention(query, key, value, *, is_causal: bool = False, scale: float | None = None,
                          key_value_seq_lengths: jax.Array | None = None, implementation: str = "cudnn",
                          multiple: int = FUSED_LENGTH_MULTIPLE) -> jax.Array:
    """Self-attention (q_len == kv_len) with the length padded at the end to a multiple of `multiple`: the padded
    keys are masked by key lengths (the real length, or the caller's shorter ones), the padded queries' rows are
    dropped, so outputs and gradients are those of the unpadded call. Other shapes pass through unchanged."""
    length = query.shape[1]
    pad = -length % multiple
    if pad == 0 or key.shape[1] != length:
        return jax.nn.dot_product_attention(query, key, value, is_causal=is_causal, scale=scale,
                                            key_value_seq_lengths=key_value_seq_lengths, implementation=implementation)
    widths = ((0, 0), (0, pad), (0, 0), (0, 0))
    lengths = jnp.full((query.shape[0],), length, jnp.int32)
    if key_value_seq_lengths is not None:
        lengths = jnp.minimum(lengths, key_value_seq_lengths.astype(jnp.int32))
    out = jax.nn.dot_product_attention(jnp.pad(query, widths), jnp.pad(key, widths), jnp.pad(value, widths),
                                       is_causal=is_causal, scale=scale, key_value_seq_lengths=lengths,
                                       implementation=implementation)
    return out[:, :length]


_WARNED: set[str] = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        logging.getLogger(__name__).warning(message)


def fused_attention_available(dtype) -> bool:
    """Whether cuDNN's fused attention can run here: a GPU backend and 16-bit inputs."""
    return jax.default_backend() == "gpu" and jnp.dtype(dtype) in (jnp.dtype(jnp.bfloat16), jnp.dtype(jnp.float16))


_save = jax.checkpoint_policies.save_only_these_names
REMAT_POLICIES = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.checkpoint_dots,
    "dots_no_batch": jax.checkpoint_policies.checkpoint_dots_with_no_batch_dims,
    # Named policies (MaxText-style): keep only the named activations, recompute the rest. Per decoder layer
    # and 256-token sample, in bf16: qkv 1.3 MB, mlp_in 11.3 MB (of the 15 MB of matmul outputs "dots" keeps).
    "save_qkv": _save(QKV_PROJ),
    # The attention's projections kept: the MLP, the norms and the attention kernel itself are recomputed.
    "save_attn": _save(QKV_PROJ, ATTN_OUT, OUT_PROJ),
    "save_mlp": _save(MLP_IN),  # the MLP's up projections kept: 2/3 of a layer's matmul FLOPs not recomputed
    "save_mlp_qkv": _save(MLP_IN, QKV_PROJ),
    "minimal": _save(*CHECKPOINT_NAMES),  # every named matmul output: like "dots", through the names
}


@dataclasses.dataclass(frozen=True)
class StackOptions:
    """How a stack of identical blocks is built: Python-unrolled or `nn.scan`ned, and rematerialised or not."""

    scan: bool = False
    remat: str = "none"

    def __post_init__(self):
        if self.remat not in REMAT_POLICIES:
            raise ValueError(f"remat must be one of {sorted(REMAT_POLICIES)}, got {self.remat!r}")


def _scan_adaptor(block_cls: type[nn.Module]) -> type[nn.Module]:
    """A subclass of `block_cls` whose __call__ returns (carry, None), the form `nn.scan` wants."""

    class Scanned(block_cls):  # type: ignore[misc, valid-type]
        def __call__(self, x, *args):
            return super().__call__(x, *args), None

    Scanned.__name__ = f"Scanned{block_cls.__name__}"
    return Scanned


# Collections that blocks may `sow` into (only when the caller makes them mutable); a scanned stack gives
# each sown value a leading layer axis, as an unscanned one gives it a `layers_<i>` entry.
STACKED_COLLECTIONS = ("intermediates", "kv_cache")


# The logical name of the leading axis that a scanned BlockStack gives its layers' parameters.
LAYER_AXIS = "layers"


class BlockStack(nn.Module):
    """`num_layers` copies of `block_cls(**block_kwargs)` applied in sequence.

    With `options.scan` the parameters are stacked on a leading `layers` axis under `<name>/...`;
    otherwise each block lives under `<name>/layers_<i>`. Extra positional arguments are the same for
    every layer, except those listed in `per_layer_args` (indices into `args`), whose leading axis is
    the layer index (for example a per-layer flag choosing full or windowed attention); such an argument
    may be any pytree of arrays, or None.

    With `collect_outputs` each block returns `(x, y)` instead of `x`, and the stack returns
    `(x, ys)` where every leaf of `ys` gains a leading layer axis (for intermediate features).
    """

    block_cls: type[nn.Module]
    block_kwargs: dict
    num_layers: int
    options: StackOptions = StackOptions()
    per_layer_args: tuple[int, ...] = ()
    collect_outputs: bool = False

    @nn.compact
    def __call__(self, x: jax.Array, *args):
        policy = REMAT_POLICIES[self.options.remat]
        cls = self.block_cls
        if self.options.scan and not self.collect_outputs:
            cls = _scan_adaptor(cls)
        if self.options.remat != "none":
            cls = nn.remat(cls, policy=policy, prevent_cse=not self.options.scan)
        if self.options.scan:
            in_axes = tuple(0 if i in self.per_layer_args else nn.broadcast for i in range(len(args)))
            scanned = nn.scan(
                cls,
                variable_axes={"params": 0, **{col: 0 for col in STACKED_COLLECTIONS}},
                split_rngs={"params": True},
                in_axes=in_axes,
                length=self.num_layers,
                metadata_params={nn.PARTITION_NAME: LAYER_AXIS},
            )(**self.block_kwargs, name="layers")
            x, ys = scanned(x, *args)
            return (x, ys) if self.collect_outputs else x
        ys = []
        for i in range(self.num_layers):
            layer_args = tuple(jax.tree_util.tree_map(lambda leaf: leaf[i], a) if j in self.per_layer_args else a
                               for j, a in enumerate(args))
            out = cls(**self.block_kwargs, name=f"layers_{i}")(x, *layer_args)
            if self.collect_outputs:
                x, y = out
                ys.append(y)
            else:
                x = out
        if self.collect_outputs:
            return x, jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *ys)
        return x


def sown_per_layer(sown: dict, num_layers: int) -> dict[str, jax.Array]:
    """What the blocks of one `BlockStack` sowed (`sown`: the stack's subtree of the collection) as
    {name: value with a leading layer axis}, whether the stack is scanned or not."""
    if "layers" in sown:  # scanned: one entry whose leaves carry the layer axis already
        return {name: values[0] for name, values in sown["layers"].items()}
    per_layer = [sown[f"layers_{i}"] for i in range(num_layers)]
    return {name: jnp.stack([layer[name][0] for layer in per_layer]) for name in per_layer[0]}


def sinusoidal_embedding(
    positions: jax.Array, dim: int, max_period: float = 10000.0, cos_first: bool = True
) -> jax.Array:
    """[cos, sin] (or [sin, cos]) embedding of scalar positions, frequencies max_period^(-k/(dim/2))."""
    half = dim // 2
    freqs = jnp.exp(-np.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = positions.astype(jnp.float32)[..., None] * freqs
    parts = [jnp.cos(args), jnp.sin(args)] if cos_first else [jnp.sin(args), jnp.cos(args)]
    emb = jnp.concatenate(parts, axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
    return emb


def count_params(tree: Any) -> int:
    """Number of scalars in a (possibly abstract, possibly boxed) parameter tree."""
    leaves = jax.tree_util.tree_leaves(nn.meta.unbox(tree))
    return int(sum(int(np.prod(leaf.shape)) for leaf in leaves))


def shape_tree(tree: Any) -> Any:
    """The parameter tree with every leaf replaced by its shape tuple (for error messages and tests)."""
    return jax.tree_util.tree_map(lambda a: tuple(a.shape), nn.meta.unbox(tree))


def flatten_names(tree: Any, sep: str = "/") -> dict[str, Any]:
    """{'a/b/kernel': leaf} for a nested dict tree."""
    flat = {}

    def visit(prefix: Sequence[str], node: Any):
        if isinstance(node, dict) or hasattr(node, "items") and not hasattr(node, "shape"):
            for k, v in node.items():
                visit((*prefix, str(k)), v)
        else:
            flat[sep.join(prefix)] = node

    visit((), nn.meta.unbox(tree))
    return flat


def unflatten_names(flat: dict[str, Any], sep: str = "/") -> dict:
    tree: dict = {}
    for name, leaf in flat.items():
        node = tree
        parts = name.split(sep)
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = leaf
    return tree
