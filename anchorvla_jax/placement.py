"""Jitted calls whose array arguments are committed to a device, so that each compiles once.

jit keys its executables on whether each argument is committed to a device, not only on shapes and dtypes: host
(numpy) arrays and arrays made outside jit by `jnp` are uncommitted, a jitted call on them returns uncommitted arrays,
and a call with any committed argument (a policy's parameters, or anything computed from them) returns committed
ones. A loop that feeds one call's outputs, or a policy's actions, back into another jitted call therefore met a
second, otherwise identical compile at its second step (measured in eval.py on the C engine: the renderer compiled 4
times, the controller and the bookkeeping 3 times, the policy twice; MJX's step twice after
`MjxBridgeEnv.from_state`). `committed_inputs(jax.jit(f))` commits every uncommitted array argument (numpy or
jax) to the device of the call's committed arguments (the default device when there are none) before the call.
Committed arrays and tracers (the call traced inside other jitted code) pass unchanged, and so does everything
when a committed argument spans several devices (a sharded batch: jit places the rest).
"""

from __future__ import annotations

import functools

import jax
import numpy as np


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def _target_device(leaves):
    """The one device of the committed arrays among `leaves` (the default device if none is committed); None when a
    leaf is a tracer or a committed array spans several devices."""
    for x in leaves:
        if isinstance(x, jax.core.Tracer):
            return None
        if isinstance(x, jax.Array) and x.committed:
            devices = x.sharding.device_set
            return next(iter(devices)) if len(devices) == 1 else None
    default = jax.config.jax_default_device
    return default if isinstance(default, jax.Device) else jax.devices()[0]


def commit(tree, device=None):
    """`tree` with its uncommitted arrays (numpy arrays and uncommitted jax arrays) placed on `device` (default: as
    the module doc says); committed arrays, tracers and other leaves unchanged."""
    if device is None:
        device = _target_device(jax.tree.leaves(tree))
        if device is None:
            return tree

    def one(x):
        if isinstance(x, jax.core.Tracer) or not _is_array(x) or (isinstance(x, jax.Array) and x.committed):
            return x
        return jax.device_put(x, device)

    return jax.tree.map(one, tree)


def committed_inputs(fn):
    """`fn` (a jitted function) called with its positional arguments committed (`commit`); `__wrapped__` is `fn`."""

    @functools.wraps(fn)
    def call(*args):
        return fn(*commit(args))

    return call
