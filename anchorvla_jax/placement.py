"""Jitted calls whose array arguments are committed to a device, so that each compiles once.

jit keys its executables on whether each argument is committed to a device, not only on shapes and dtypes: host
(numpy) arrays and arrays made outside jit by `jnp` are uncommitted, a jitted call on them returns uncommitted arrays,
and a call with any committed argument (a policy's parameters, or anything computed from them) returns committed
ones. A loop that feeds one call's outputs, or a policy's actions, back into another jitted call therefore met a
second, otherwise identical compile at its second step (measured in eval.py on the C engine: the renderer compiled 4
times, the controller and the bookkeeping 3 times, the policy twice; MJX's step twice after
`MjxBridgeEnv.from_state`). `committed_inputs(jax.jit(f))` commits every uncommitted array argument (numpy or
jax) to the default device before the call; committed arrays (sharded ones included) and tracers (the call traced
inside other jitted code) pass unchanged.
"""

from __future__ import annotations

import functools

import jax
import numpy as np


def commit(tree, device=None):
    """`tree` with its uncommitted arrays (numpy arrays and uncommitted jax arrays) placed on `device` (default:
    the first device); committed arrays, tracers and other leaves unchanged."""
    device = jax.devices()[0] if device is None else device

    def one(x):
        if isinstance(x, jax.core.Tracer):
            return x
        if isinstance(x, jax.Array):
            return x if x.committed else jax.device_put(x, device)
        if isinstance(x, (np.ndarray, np.generic)):
            return jax.device_put(x, device)
        return x

    return jax.tree.map(one, tree)


def committed_inputs(fn):
    """`fn` (a jitted function) called with its positional arguments committed (`commit`); `__wrapped__` is `fn`."""

    @functools.wraps(fn)
    def call(*args):
        return fn(*commit(args))

    return call
