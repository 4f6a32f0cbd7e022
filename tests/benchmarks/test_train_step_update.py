"""The optimizer-update measurement of benchmarks/train_step_gpu.py (`--update`): the step's own update, alone."""

import importlib.util
import pathlib
import tempfile

import jax
import numpy as np

from anchorvla_jax.training import loop
from anchorvla_jax.training import setup as setup_lib
from anchorvla_jax.training import optimizer as opt
from anchorvla_jax.training.optimizer import FROZEN

_PATH = pathlib.Path(__file__).resolve().parents[2] / "benchmarks" / "train_step_gpu.py"
_spec = importlib.util.spec_from_file_location("train_step_gpu_update", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_update_alone_reads_the_state_once_and_keeps_frozen_groups():
    c = bench.make_config(2, tiny=True, store_dir=tempfile.mkdtemp())
    ts, _ = setup_lib.build(c, batches=iter(()), stats={})
    shardings = loop.train_state_shardings(ts)
    labels = jax.tree_util.tree_leaves(ts.labels)
    assert FROZEN in labels and any(lbl != FROZEN for lbl in labels)  # the tiny anchor4d freezes its spatial encoder

    abstract = bench.measure_update(ts, shardings, None, steps=1)
    assert "update_s" not in abstract
    # AdamW must at least read params, gradient and two moments and write three of them: 28 bytes per float32
    # parameter; the frozen groups' buffers must not be counted as trainable.
    assert abstract["bytes_per_trainable_param"] >= 28
    n_trainable = sum(
        x.size
        for x, lbl in zip(jax.tree_util.tree_leaves(loop.abstract_train_state(ts, shardings).params), labels)
        if lbl != FROZEN
    )
    assert abstract["trainable_params"] == n_trainable

    with jax.set_mesh(ts.mesh):
        state = jax.jit(loop.fresh_state_fn(ts), out_shardings=shardings)(jax.random.PRNGKey(0))
    before = [np.asarray(x) for x in jax.tree_util.tree_leaves(state.params)]
    timed = bench.measure_update(ts, shardings, state, steps=2)
    assert timed["update_s"] > 0 and timed["achieved_bytes_per_s"] > 0
    after = [np.asarray(x) for x in jax.tree_util.tree_leaves(timed["state"].params)]
    decayed = jax.tree_util.tree_leaves(opt.decay_mask(ts.boxed_abstract_params))
    # Zero gradients: AdamW's step is 0 / (0 + eps) = 0, so only weight decay moves a trainable weight.
    for b, a, lbl, decay in zip(before, after, labels, decayed):
        moves = lbl != FROZEN and decay and b.any()
        assert np.array_equal(b, a) != moves
    assert any(lbl != FROZEN and d for lbl, d in zip(labels, decayed))
