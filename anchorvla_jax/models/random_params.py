"""Random-looking weights of a policy for timings, memory figures and tests, made without compiling its `init`:
what the benchmarks, the shape-only tests and `inference.checkpoints.random_bundle` use. Not a training
initialisation (that is `policy.init_params`)."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.models.policy import AnchorVLA4D, abstract_params, init_params


def timing_params(model: AnchorVLA4D, seed: int = 0, std: float = 0.02, shardings: Any = None) -> dict:
    """Random-looking parameters with the policy's shapes and dtypes, made without compiling its `init` or a
    random-number generator: norm scales one, biases zero, every other leaf uniform with standard deviation
    `std` from an integer hash of its element index, the leaf's position and `seed`. For timing and memory
    figures at full size, where a real init costs more than the measurement (XLA compiles threefry for
    4.4B values in about 30 s on a CPU, the hash in about 4 s); not a training initialisation. `shardings` (a
    matching tree) places the leaves as they are made. Small trees (tiny test sizes) are hashed on the host
    with numpy, the same bits without a compile (the compile of hundreds of leaves takes seconds)."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract_params(model, boxed=False))
    half_width = np.float32(float(std) * 3.0 ** 0.5)  # uniform on [-a, a] has standard deviation a / sqrt(3)
    on_host = sum(int(np.prod(leaf.shape)) for _, leaf in leaves) <= _HOST_HASH_ELEMENTS

    def hashed_uniform(xp, shape, index, seed):
        u32 = xp.uint32
        x = xp.arange(int(np.prod(shape)), dtype=u32) * u32(2654435761) + u32(index * 7919 + 1) + seed
        x = (x ^ (x >> u32(15))) * u32(2246822519)
        x = (x ^ (x >> u32(13))) * u32(3266489917)
        x = x ^ (x >> u32(16))
        unit = (x >> u32(8)).astype(xp.float32) * xp.float32(2.0 / (1 << 24)) - xp.float32(1.0)  # 24 bits -> [-1, 1)
        return (half_width * unit).reshape(shape)

    def make(xp, seed):
        out = []
        for index, (path, leaf) in enumerate(leaves):
            name = str(getattr(path[-1], "key", path[-1]))
            if name == "scale":
                out.append(xp.ones(leaf.shape, leaf.dtype))
            elif name == "bias":
                out.append(xp.zeros(leaf.shape, leaf.dtype))
            else:
                out.append(hashed_uniform(xp, leaf.shape, index, seed).astype(leaf.dtype))
        return jax.tree_util.tree_unflatten(treedef, out)

    if on_host:
        host = make(np, np.uint32(seed))
        if shardings is None:
            return jax.tree_util.tree_map(jnp.asarray, host)
        return jax.tree_util.tree_map(jax.device_put, host, shardings)
    return jax.jit(lambda s: make(jnp, s), out_shardings=shardings)(jnp.uint32(seed))


# Up to this many values `timing_params` hashes on the host (tiny and small test sizes); above, on the device.
_HOST_HASH_ELEMENTS = 1 << 24


def benchmark_params(model: AnchorVLA4D, seed: int = 0, flax_init: bool = False) -> dict:
    """Random weights for a timing: `timing_params` (fast), or with `flax_init` the model's own init (unboxed),
    which compiles the forward pass and at full size takes longer than most measurements."""
    if flax_init:
        return jax.jit(lambda r: nn.meta.unbox(init_params(model, r)))(jax.random.PRNGKey(seed))
    return timing_params(model, seed=seed)
