"""Subprocess entry point of the training tests: builds the tiny config, wraps the real data iterator
for observation (and, on request, for fault injection) and runs the real `setup.build` + `loop.run`.

    python tests/training/_train_entry.py --workdir W --store S [--set train.total_steps=4 ...]
        [--record frames.jsonl] [--stall-after K [--stall-process I]] [--nan-at K] [--final-params params.npz]
        [--summary out.json]
    python tests/training/_train_entry.py --workdir W --store S --restore-from RUN --restore-report out.json
        (no training: restores RUN's latest checkpoint onto this process's mesh and reports the loss of the
        first batch, the parameters' sharding and checksums)

Run under `python -m anchorvla_jax.training.launch` it is one of several JAX processes: `{process}` in
--record / --stall-marker becomes this process's index, --stall-process picks the one that stalls, and
--final-params (written by process 0) holds the final parameters gathered from all processes.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


class ObservedBatches:
    """Forwards the real BatchIterator; records each served batch's frame indices, can stall (so a test can
    kill the process in mid-run) or poison one batch's actions with NaN. State calls pass through."""

    def __init__(self, inner, record: str | None = None, stall_after: int | None = None, nan_at: int | None = None,
                 stall_marker: str | None = None):
        self.inner = inner
        self.record = open(record, "a") if record else None
        self.stall_after = stall_after
        self.nan_at = nan_at
        self.stall_marker = stall_marker
        self.served = 0

    def __iter__(self):
        return self

    def __next__(self):
        if self.stall_after is not None and self.served >= self.stall_after:
            if self.stall_marker:
                pathlib.Path(self.stall_marker).write_text(json.dumps({"served": self.served, "pid": os.getpid()}))
            time.sleep(3600)
        batch = next(self.inner)
        self.served += 1
        if self.record is not None:
            self.record.write(json.dumps([int(i) for i in batch["frame_index"]]) + "\n")
            self.record.flush()
        if self.nan_at is not None and self.served == self.nan_at:
            batch = dict(batch)
            batch["action_chunk"] = batch["action_chunk"] * float("nan")
        return batch

    def get_state(self):
        return self.inner.get_state()

    def set_state(self, state):
        self.inner.set_state(state)


def parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def param_layouts(params):
    """(name, leaf, partition spec, number of distinct shards) of each parameter, in tree order."""
    import jax

    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)
        shards = {tuple((s.start, s.stop) for s in shard.index) for shard in leaf.addressable_shards}
        yield name, leaf, str(leaf.sharding.spec), len(shards)


def capture_initial_params(sink: dict):
    """A `post_init` hook that records the freshly initialised parameters (host copies and their device
    shardings) and returns them unchanged."""
    import numpy as np

    def hook(params):
        for name, leaf, spec, distinct in param_layouts(params):
            sink[name] = {"value": np.asarray(leaf), "spec": spec, "shape": list(leaf.shape),
                          "distinct_shards": distinct}
        return params

    return hook


def build_and_run(workdir, store, settings: dict, record=None, stall_after=None, nan_at=None, stall_marker=None,
                  initial_params: dict | None = None, final_params: str | None = None):
    """(summary, config) of one real training run of the tiny config; `final_params`: an .npz path for the
    final parameters (full arrays, gathered from every process; process 0 writes)."""
    import _tiny
    from anchorvla_jax.training import loop, setup

    config = _tiny.tiny_config(workdir, store, **settings)
    train_setup, loop_cfg = setup.build(config)
    train_setup.batches = ObservedBatches(train_setup.batches, record, stall_after, nan_at, stall_marker)
    if initial_params is not None:
        train_setup.post_init = capture_initial_params(initial_params)
    summary, state = loop.run(train_setup, loop_cfg, return_state=True)
    if final_params:
        import jax
        import numpy as np
        from jax.experimental import multihost_utils

        gathered = state.params
        if jax.process_count() > 1:  # every process takes part; each leaf comes back whole
            gathered = multihost_utils.process_allgather(state.params, tiled=True)
        if jax.process_index() == 0:
            np.savez(final_params, **{k: np.asarray(v) for k, v in _tiny.flat(gathered).items()})
    return summary, config


def restore_latest(train_setup, run_dir):
    """`run_dir`'s latest checkpoint restored onto the shardings of `train_setup`'s mesh."""
    from anchorvla_jax.training import loop
    from anchorvla_jax.training.checkpoint import Checkpointer

    abstract = loop.abstract_train_state(train_setup, loop.train_state_shardings(train_setup))
    ckpt = Checkpointer(pathlib.Path(run_dir) / "checkpoints", async_save=False)
    try:
        state, _, _ = ckpt.restore(abstract)
    finally:
        ckpt.close()
    return state


def first_batch_loss(train_setup):
    """params -> the loss on the first batch of `train_setup`'s (fresh) iterator under PRNGKey(3)."""
    import jax

    batch = train_setup.to_device(next(train_setup.batches))
    loss = jax.jit(lambda p: train_setup.loss_fn(p, batch, jax.random.PRNGKey(3))[0])
    return lambda params: float(loss(params))


def restore_and_report(workdir, store, settings: dict, run_dir, report_path) -> None:
    """Restores `run_dir`'s latest checkpoint onto the shardings of this process's mesh (as `settings` set it)
    and writes a JSON report: the step, `first_batch_loss`, each parameter's partition spec and number of
    distinct shards, and per-parameter sums for comparison."""
    import jax
    import numpy as np

    import _tiny
    from anchorvla_jax.training import setup

    ts, _ = setup.build(_tiny.tiny_config(workdir, store, **settings))
    state = restore_latest(ts, run_dir)
    params = {name: {"spec": spec, "distinct_shards": distinct, "sum": float(np.asarray(leaf, np.float64).sum())}
              for name, leaf, spec, distinct in param_layouts(state.params)}
    report = {"device_count": jax.device_count(), "step": int(state.step), "loss": first_batch_loss(ts)(state.params),
              "params": params}
    pathlib.Path(report_path).write_text(json.dumps(report))


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--store", required=True)
    parser.add_argument("--set", action="append", default=[], help="dotted.key=json_value")
    parser.add_argument("--record")
    parser.add_argument("--stall-after", type=int)
    parser.add_argument("--stall-marker")
    parser.add_argument("--stall-process", type=int, help="with --stall-after: only this process stalls")
    parser.add_argument("--final-params", help="write the final parameters here (.npz, full arrays)")
    parser.add_argument("--nan-at", type=int)
    parser.add_argument("--summary")
    parser.add_argument("--shardings", help="write the initial parameters' shardings here (JSON)")
    parser.add_argument("--restore-from", help="restore this run's latest checkpoint instead of training")
    parser.add_argument("--restore-report", help="with --restore-from: write the report here (JSON)")
    args = parser.parse_args(argv)
    from anchorvla_jax.training import distributed

    with distributed.exit_at_once_on_error(distributed.maybe_initialize_distributed()):  # as run.train does
        run_entry(args)


def run_entry(args) -> None:
    import jax

    process = jax.process_index()
    record, marker = (None if path is None else path.replace("{process}", str(process))
                      for path in (args.record, args.stall_marker))
    stall_after = args.stall_after if args.stall_process in (None, process) else None
    settings = {}
    for item in args.set:
        key, value = item.split("=", 1)
        settings[key] = parse_value(value)
        if isinstance(settings[key], list):
            settings[key] = tuple(settings[key])
    if args.restore_from:
        restore_and_report(args.workdir, args.store, settings, args.restore_from, args.restore_report)
        return
    initial = {} if args.shardings else None
    summary, _ = build_and_run(args.workdir, args.store, settings, record, stall_after, args.nan_at, marker, initial,
                               args.final_params)
    if args.shardings:
        info = {k: {f: v for f, v in d.items() if f != "value"} for k, d in initial.items()}
        pathlib.Path(args.shardings).write_text(json.dumps({"device_count": jax.device_count(), "params": info}))
    if args.summary and process == 0:
        pathlib.Path(args.summary).write_text(json.dumps(summary))
    print("SUMMARY " + json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
