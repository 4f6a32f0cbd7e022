"""`train(config)`: what `python train.py --config ...` runs."""

from __future__ import annotations

import json
import logging
import os
import pathlib

import jax
import ml_collections

from anchorvla_jax.compile_cache import enable_compile_cache
from anchorvla_jax.data import convert as convert_lib
from anchorvla_jax.logs import quiet_library_logs
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import distributed, loop, setup
from anchorvla_jax.training.plots import plot_curves

log = logging.getLogger(__name__)


def prepare_sim_demos(c: ml_collections.ConfigDict) -> dict:
    """Collects scripted-expert demonstrations (RLDS, BridgeData V2 schema) unless cached, converts them
    into a frame store, and returns its DatasetSpec fields. Only process 0 writes; the others wait.

    Both are caches of the config: demonstrations collected with other settings (`collect_settings.json` beside
    them) are collected again, and a store whose demonstrations changed is rebuilt (`data.convert` names the
    change); a moved run directory keeps both (the store is identified by content, not by path)."""

    s = c.data.sim_demos
    root = pathlib.Path(s.out_dir or os.path.join(c.train.workdir, "sim_demos")).absolute()
    rlds_dir = root / "rlds"
    store_dir = root / "store"
    if jax.process_index() == 0:
        settings = {"tasks": s.tasks, "episodes_per_task": int(s.episodes_per_task), "image_size": int(s.image_size),
                    "seed": int(c.data.seed)}
        if float(s.noise) != 0.5:  # (0.5, the collector's default, keeps the settings of earlier caches)
            settings["noise"] = float(s.noise)
        options = convert_lib.ConvertOptions(standardize=config_lib.sim_demos_standardize(c))
        settings_path = root / "collect_settings.json"
        version_dirs = sorted(rlds_dir.glob("*/*/dataset_info.json"))
        if version_dirs and settings_path.exists() and json.loads(settings_path.read_text()) != settings:
            log.warning("the demonstrations in %s were collected with %s; the config asks for %s: collecting again",
                        rlds_dir, settings_path.read_text().strip(), settings)
            version_dirs = []
        if not version_dirs:
            # deferred: the simulator (MuJoCo, MJX) loads only for a run that collects demonstrations, not at the
            # start-up of every train.py
            from anchorvla_jax.sim import collect

            log.info("collecting %d expert demonstrations per task into %s", s.episodes_per_task, rlds_dir)
            args = ["--tasks", s.tasks, "--episodes", str(s.episodes_per_task), "--out", str(rlds_dir),
                    "--seed", str(c.data.seed), "--backend", s.backend, "--noise", str(float(s.noise))]
            if s.image_size:
                args += ["--image-size", str(s.image_size)]
            collect.main(args)
            version_dirs = sorted(rlds_dir.glob("*/*/dataset_info.json"))
            settings_path.write_text(json.dumps(settings))
        if not version_dirs:
            raise FileNotFoundError(f"the demonstration collector wrote no RLDS dataset under {rlds_dir}")
        try:
            convert_lib.convert_dataset(version_dirs[0].parent, store_dir, options, progress=c.train.progress_bar)
        except convert_lib.StoreSourceChangedError as error:
            log.warning("the store %s was made from other demonstrations (%s): rebuilding it, it is this run's cache "
                        "of them", store_dir, error.difference)
            convert_lib.convert_dataset(version_dirs[0].parent, store_dir, options, progress=c.train.progress_bar,
                                        overwrite=True)
        except FileExistsError:
            if not (store_dir / convert_lib.STORE_MANIFEST).exists():
                raise  # not a store: never overwritten
            log.warning("the store %s was converted with other options (sim_demos.action_labels %r now): rebuilding it",
                        store_dir, s.action_labels)
            convert_lib.convert_dataset(version_dirs[0].parent, store_dir, options, progress=c.train.progress_bar,
                                        overwrite=True)
    # Not a device collective: collection takes minutes, and gloo (CPU processes) gives up after 30 s.
    distributed.barrier("sim_demos_ready")
    return {"store_dir": str(store_dir), "split": "train", "weight": float(s.weight), "name": "sim_demos"}


# train.py's exit status: 0 when the run reached train.total_steps; 128 + the signal's number when SIGTERM (143) or
# SIGINT (130) stopped it, after the checkpoint of the current step was written (a shell's and SLURM's convention,
# so that a scheduler can tell a preempted run, to be resumed, from a finished one); 1 for an error.
def exit_status(summary: dict) -> int:
    signum = summary.get("stop_signal")
    return 0 if signum is None else 128 + int(signum)


def train(c: ml_collections.ConfigDict) -> dict:
    """Everything `python train.py` does. The console shows the progress bar and the project's messages; the
    libraries' INFO lines (orbax's about every save, absl's, JAX's) go to <workdir>/train.log. In a run of
    several processes an exception ends this process at once, so that the others stop too."""
    quiet_library_logs(None)  # before the backends start: their INFO lines (no TPU found, ...) stay off the console
    distributed_run = distributed.maybe_initialize_distributed()
    enable_compile_cache()
    index = jax.process_index()
    quiet_library_logs(pathlib.Path(c.train.workdir) / ("train.log" if index == 0 else f"train.process{index}.log"))
    with distributed.exit_at_once_on_error(distributed_run):
        return _train(c)


def _train(c: ml_collections.ConfigDict) -> dict:
    config_lib.validate(c)  # every check before collection, conversion or compilation
    config_lib.check_paths(c)
    extra = [prepare_sim_demos(c)] if c.data.sim_demos.enabled else []
    train_setup, loop_cfg = setup.build(c, extra_datasets=extra)
    workdir = pathlib.Path(c.train.workdir)
    if jax.process_index() == 0:
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / "config.json").write_text(json.dumps(config_lib.to_jsonable(c), indent=2))
    log.info("parameters: %s; %s samples per step", train_setup.meta["parameter_counts"], c.train.global_batch_size)
    summary = loop.run(train_setup, loop_cfg)
    if jax.process_index() == 0:
        (workdir / "summary.json").write_text(json.dumps(summary, indent=2))

        png = plot_curves(workdir / "metrics.jsonl", workdir / "loss.png", title=f"{workdir.name}: diffusion loss")
        if png is not None:
            log.info("loss curve: %s", png)
    return summary
