"""Checkpoints through orbax: train state, data-iterator state, normalisation statistics and config.

Layout of `<workdir>/checkpoints/<step>/`: `state` (orbax PyTree: params, optimizer state, step, rng),
`data` (the loader's JSON state), `meta` (JSON: the full config, the model-config fingerprint, the
normalisation statistics). A checkpoint alone can act: `meta` holds what the policy runtime needs.
Saving is asynchronous; a step directory becomes visible only once complete (orbax commits atomically),
so a process killed mid-save leaves the previous checkpoint as the latest.

Integrity: once a save is committed, process 0 *seals* it: `<step>/checksums.json` lists every file of the step
with its size and CRC32C. A restore verifies the seal; a step with a changed, missing or truncated file is
damaged: training moves it to `checkpoints.damaged/` and resumes from the newest good step, naming both (see
`Checkpointer.restore_latest_good`); `resolve_checkpoint` (evaluation, export, fine-tuning) skips it with a
warning. A step without the file (a run killed in the moment between the commit and the seal, or a checkpoint
written before seals existed) is used unverified, with a warning.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import logging
import os
import pathlib
import re
import shutil
from typing import Any

import jax
import orbax.checkpoint as ocp

from anchorvla_jax.training import distributed

log = logging.getLogger(__name__)
CHECKSUM_FILE = "checksums.json"
DAMAGED_SUFFIX = ".damaged"  # <checkpoints>.damaged/<step>: where training moves a damaged step


class CheckpointConfigError(ValueError):
    """The checkpoint was written by a different model configuration."""


def fingerprint(model_config: dict) -> str:
    """A stable hash of the model configuration: checkpoints from another model are refused."""
    text = json.dumps(model_config, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class CheckpointCorruptError(RuntimeError):
    """A checkpoint's files do not match the checksums written with it (or every checkpoint is damaged)."""


# ------------------------------------------------------------------------------------------ seals


def _crc32c_of_file(path: pathlib.Path) -> str:
    import google_crc32c

    checksum = google_crc32c.Checksum()
    with open(path, "rb") as stream:
        for block in iter(lambda: stream.read(16 << 20), b""):
            checksum.update(block)
    return checksum.hexdigest().decode()


def _step_files(step_dir: pathlib.Path) -> list[str]:
    return sorted(str(p.relative_to(step_dir)) for p in step_dir.rglob("*") if p.is_file() and p.name != CHECKSUM_FILE)


def seal(step_dir: str | pathlib.Path) -> pathlib.Path:
    """Writes `<step_dir>/checksums.json` (size and CRC32C of every file of the committed step), atomically."""
    step_dir = pathlib.Path(step_dir)
    files = {name: {"bytes": (step_dir / name).stat().st_size, "crc32c": _crc32c_of_file(step_dir / name)}
             for name in _step_files(step_dir)}
    temp = step_dir / f".{CHECKSUM_FILE}.tmp"
    temp.write_text(json.dumps({"algorithm": "crc32c", "files": files}, indent=1))
    os.replace(temp, step_dir / CHECKSUM_FILE)
    return step_dir / CHECKSUM_FILE


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The integrity of one checkpoint step: "sealed" (every file matches), "unsealed" (no checksums file)
    or "damaged" (`problems` names each file that does not match)."""

    status: str
    problems: tuple[str, ...] = ()

    def describe(self) -> str:
        more = f"; and {len(self.problems) - 5} more" if len(self.problems) > 5 else ""
        shown = "; ".join(self.problems[:5]) + more
        return shown or self.status


_verdicts: dict[tuple[str, int], Verdict] = {}  # (step dir, checksums file mtime) -> verdict: hash each once


def verify(step_dir: str | pathlib.Path) -> Verdict:
    """Checks every file of `step_dir` against its checksums.json."""
    step_dir = pathlib.Path(step_dir).absolute()
    seal_path = step_dir / CHECKSUM_FILE
    if not seal_path.exists():
        return Verdict("unsealed")
    key = (str(step_dir), seal_path.stat().st_mtime_ns)
    if key in _verdicts:
        return _verdicts[key]
    try:
        expected = json.loads(seal_path.read_text())["files"]
    except (ValueError, KeyError) as error:
        return Verdict("damaged", (f"{CHECKSUM_FILE} is unreadable ({error})",))
    problems = []
    for name, want in sorted(expected.items()):
        path = step_dir / name
        if not path.is_file():
            problems.append(f"{name} is missing")
        elif path.stat().st_size != want["bytes"]:
            problems.append(f"{name} has {path.stat().st_size} bytes, {want['bytes']} were written")
        elif _crc32c_of_file(path) != want["crc32c"]:
            problems.append(f"{name} fails its checksum (its bytes changed after the save)")
    verdict = Verdict("damaged", tuple(problems)) if problems else Verdict("sealed")
    _verdicts[key] = verdict
    return verdict


def newest_usable_step(directory: pathlib.Path, steps: list[int]) -> tuple[int | None, list[tuple[int, Verdict]]]:
    """(the newest of `steps` that is not damaged, [(newer damaged step, its verdict), ...])."""
    damaged = []
    for step in sorted(steps, reverse=True):
        verdict = verify(directory / str(step))
        if verdict.status != "damaged":
            return step, damaged
        damaged.append((step, verdict))
    return None, damaged


def _warn_unsealed(step_dir: pathlib.Path) -> None:
    log.warning("checkpoint %s has no %s (the run stopped between its save and its seal, or it predates seals): "
                "used without verifying its bytes", step_dir, CHECKSUM_FILE)


# ------------------------------------------------------------------------------------------ the checkpointer


class Checkpointer:
    def __init__(self, directory: str | pathlib.Path, max_to_keep: int = 3, async_save: bool = True):
        self.directory = pathlib.Path(directory).absolute()
        self.async_save = async_save
        self.manager = ocp.CheckpointManager(
            self.directory,
            options=ocp.CheckpointManagerOptions(
                max_to_keep=max_to_keep, enable_async_checkpointing=async_save, create=True
            ),
            item_names=("state", "data", "meta"),
        )
        self._unsealed: list[int] = []  # saved steps not yet sealed (their asynchronous save may still run)
        # Seals of asynchronous saves are written beside training (reading the files back takes seconds at full size).
        self._sealer = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="checkpoint-seal")
        self._seals: list[concurrent.futures.Future] = []
        self._choices = 0

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.manager.all_steps())

    def save(self, step: int, state: Any, data_state: dict, meta: dict, force: bool = False) -> bool:
        self.manager.wait_until_finished()  # orbax waits for the previous save here anyway; then seal it
        self._seal_finished()
        saved = self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state), meta=ocp.args.JsonSave(meta)
            ),
            force=force,
        )
        if saved:
            self._unsealed.append(step)
            if not self.async_save:
                self._seal_finished(background=False)
        return saved

    def poll(self) -> None:
        """Seals the steps whose asynchronous save has finished (the loop calls this after every step)."""
        if self._unsealed and not self.manager.is_saving_in_progress():
            self._seal_finished()

    def _seal_finished(self, background: bool | None = None) -> None:
        """Seals every saved step (their saves must have finished). Only process 0 writes: the step's files are
        on a file system every process shares, and one writer keeps the seal consistent."""
        steps, self._unsealed = self._unsealed, []
        if jax.process_index() != 0:
            return
        for step in steps:
            step_dir = self.directory / str(step)
            if background if background is not None else self.async_save:
                self._seals.append(self._sealer.submit(self._seal_if_kept, step_dir))
            else:
                self._seal_if_kept(step_dir)

    @staticmethod
    def _seal_if_kept(step_dir: pathlib.Path) -> None:
        try:
            seal(step_dir)
        except FileNotFoundError:
            if step_dir.exists():  # not just removed by max_to_keep
                raise

    def wait(self) -> None:
        """Until every save is committed and sealed."""
        self.manager.wait_until_finished()
        self._seal_finished()
        for future in self._seals:
            future.result()
        self._seals = []

    def read_meta(self, step: int | None = None) -> dict:
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]

    def restore_latest_good(self, abstract_state: Any, expect_fingerprint: str | None = None
                            ) -> tuple[Any, dict, dict, list[dict]] | None:
        """(state, data state, meta, damaged) of the newest checkpoint whose seal holds, or None when there is
        no checkpoint. Each newer damaged step is moved to `<checkpoints>.damaged/` (kept for inspection, and out
        of the way of the steps this run saves again) and listed in `damaged` with what was wrong. A checkpoint of
        another model configuration is an error, not damage. With every step damaged nothing is moved and
        CheckpointCorruptError names them all.

        With several processes, process 0 verifies and moves; the others wait at a barrier of the coordination
        service and read its choice (from a file in the checkpoints directory, which every process shares)."""
        damaged_all: list[dict] = []
        while True:
            step, damaged = self._choose_step()
            damaged_all += damaged
            if step is None:
                return None
            try:
                state, data_state, meta = self.restore(abstract_state, step, expect_fingerprint)
            except CheckpointConfigError:
                raise
            except Exception as error:  # noqa: BLE001 - orbax / TensorStore raise many types for missing or bad files
                if jax.process_count() > 1 or verify(self.directory / str(step)).status == "sealed":
                    raise CheckpointCorruptError(
                        f"checkpoint {self.directory / str(step)} cannot be restored ({type(error).__name__}: "
                        f"{error}). Move it out of {self.directory} to resume from the previous one.") from error
                # An unsealed step (one process): its failure to restore is the damage a seal would have shown.
                self._mark_damaged(step, Verdict("damaged", (f"restore failed: {type(error).__name__}: "
                                                             f"{str(error)[:300]}",)))
                damaged_all.append(self._moved[-1])
                continue
            for entry in damaged_all:
                log.warning("checkpoint %s is damaged (%s): moved to %s; resuming from %s", entry["checkpoint"],
                            entry["problem"], entry["moved_to"], self.directory / str(step))
            return state, data_state, meta, damaged_all

    def _choose_step(self) -> tuple[int | None, list[dict]]:
        """Process 0 picks the newest undamaged step and moves the damaged newer ones aside; every process then
        knows the step (after a barrier) and sees the moved directories."""
        self._choices += 1
        choice_file = self.directory / f".restore_choice.{self._choices}.json"
        self._moved: list[dict] = []
        if jax.process_index() == 0:
            steps = self.all_steps()
            step, damaged = newest_usable_step(self.directory, steps)
            if steps and step is None:
                lines = [f"{self.directory / str(s)}: {v.describe()}" for s, v in damaged]
                raise CheckpointCorruptError(
                    "every checkpoint is damaged (nothing was moved):\n  " + "\n  ".join(lines)
                    + f"\nStart again in another workdir, or move these out of {self.directory}.")
            for bad_step, verdict in damaged:
                self._mark_damaged(bad_step, verdict)
            if step is not None and verify(self.directory / str(step)).status == "unsealed":
                _warn_unsealed(self.directory / str(step))
            if jax.process_count() > 1:
                choice_file.write_text(json.dumps({"step": step, "damaged": self._moved}))
        distributed.barrier(f"checkpoint_choice_{self._choices}")
        if jax.process_count() > 1:
            choice = json.loads(choice_file.read_text())
            step, self._moved = choice["step"], choice["damaged"]
            distributed.barrier(f"checkpoint_choice_read_{self._choices}")
            if jax.process_index() == 0:
                choice_file.unlink()
        self.manager.reload()  # the moved steps are gone from every process's view
        return step, list(self._moved)

    def _mark_damaged(self, step: int, verdict: Verdict) -> None:
        source = self.directory / str(step)
        target_root = self.directory.parent / (self.directory.name + DAMAGED_SUFFIX)
        target_root.mkdir(exist_ok=True)
        target = target_root / str(step)
        suffix = 1
        while target.exists():  # the same step damaged again in a later attempt: keep both
            target, suffix = target_root / f"{step}.{suffix}", suffix + 1
        shutil.move(str(source), str(target))
        self._moved.append({"step": step, "checkpoint": str(source), "problem": verdict.describe(),
                            "moved_to": str(target)})
        self.manager.reload()

    def restore(
        self, abstract_state: Any, step: int | None = None, expect_fingerprint: str | None = None
    ) -> tuple[Any, dict, dict]:
        """(state, data_state, meta) of `step` (latest by default), placed as `abstract_state`'s shardings."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {self.directory}")
        meta = self.read_meta(step)
        if expect_fingerprint is not None and meta.get("model_fingerprint") != expect_fingerprint:
            raise CheckpointConfigError(
                f"checkpoint {self.directory / str(step)} was written by a different model configuration "
                f"(fingerprint {meta.get('model_fingerprint')} != {expect_fingerprint}). Use a new workdir, or the "
                "config the checkpoint was trained with (saved in its meta)."
            )
        restored = self.manager.restore(
            step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract_state), data=ocp.args.JsonRestore())
        )
        return restored["state"], restored["data"], meta

    def close(self) -> None:
        self.wait()
        self._sealer.shutdown()
        self.manager.close()


def abstract_like(tree: Any) -> Any:
    """ShapeDtypeStructs with the shardings of a concrete tree (the restore target)."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


class CheckpointLayoutError(FileNotFoundError):
    """The path is not a training workdir, a checkpoints/ directory or a checkpoints/<step>/ directory."""


def _check_usable(step_dir: pathlib.Path) -> None:
    verdict = verify(step_dir)
    if verdict.status == "damaged":
        raise CheckpointCorruptError(f"checkpoint {step_dir} is damaged: {verdict.describe()}. Use another step "
                                     "(its checkpoints directory gives the newest good one).")
    if verdict.status == "unsealed" and str(step_dir) not in _warned_unsealed:
        _warned_unsealed.add(str(step_dir))
        _warn_unsealed(step_dir)


_warned_unsealed: set[str] = set()


def resolve_checkpoint(path: str | pathlib.Path, step: int | None = None) -> tuple[pathlib.Path, int]:
    """(checkpoints directory, step) of a workdir, a checkpoints/ directory or a checkpoints/<step>/ directory
    (the newest good step unless `step` is given: a damaged newer one is skipped with a warning naming it; a named
    step that is damaged is an error)."""
    path = pathlib.Path(path).absolute()
    expected = (
        "expected a training workdir (holding checkpoints/<step>/), a checkpoints/ directory (holding <step>/ "
        "directories) or one checkpoints/<step>/ directory (holding 'state' and 'meta')"
    )
    if not path.is_dir():
        raise CheckpointLayoutError(f"checkpoint path {path} does not exist or is not a directory; {expected}")

    def steps_in(d: pathlib.Path) -> list[int]:
        return sorted(int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit() and (p / "meta").exists()
                      and (p / "state").exists())

    if (path / "state").is_dir() and (path / "meta").exists() and path.name.isdigit():
        if step is not None and step != int(path.name):
            raise ValueError(f"{path} is the checkpoint of step {path.name}, not of the requested step {step}")
        _check_usable(path)
        return path.parent, int(path.name)
    for candidate in (path / "checkpoints", path):
        if candidate.is_dir():
            steps = steps_in(candidate)
            if steps:
                if step is None:
                    step, damaged = newest_usable_step(candidate, steps)
                    for bad_step, verdict in damaged:
                        log.warning("checkpoint %s is damaged (%s); using %s", candidate / str(bad_step),
                                    verdict.describe(), candidate / str(step) if step is not None else "none")
                    if step is None:
                        raise CheckpointCorruptError(f"every checkpoint in {candidate} is damaged (steps {steps})")
                elif step not in steps:
                    raise ValueError(f"no checkpoint of step {step} in {candidate}; it holds steps {steps}")
                _check_usable(candidate / str(step))
                return candidate, step
    listing = sorted(p.name for p in path.iterdir())[:12]
    raise CheckpointLayoutError(f"no checkpoint found at {path} (it holds {listing}); {expected}")


def resolve_checkpoint_dir(path: str | pathlib.Path, step: int | None = None) -> pathlib.Path:
    """The checkpoints/<step>/ directory that `resolve_checkpoint` finds."""
    directory, step = resolve_checkpoint(path, step)
    return directory / str(step)


def read_meta(path: str | pathlib.Path, step: int | None = None) -> tuple[dict, pathlib.Path]:
    """(the `meta` dict, the checkpoints/<step>/ directory) of any layout `resolve_checkpoint` accepts."""
    directory, step = resolve_checkpoint(path, step)
    checkpointer = Checkpointer(directory, async_save=False)
    try:
        meta = checkpointer.read_meta(step)
    finally:
        checkpointer.close()
    return meta, directory / str(step)


def restore_params(path: str | pathlib.Path, params: Any, fresh: tuple[str, ...] = ()) -> Any:
    """The parameters (only) of the checkpoint at `path`, placed like `params` (concrete or abstract leaves
    with shardings). The optimizer state of that run is not read, so a run with other frozen groups can
    start from it; a missing or mis-shaped parameter is an error that names it. Parameters whose path
    ("head/x_embedder/kernel") matches a regex of `fresh` are not read: they keep their value in `params`
    (a model whose head changed shape fine-tunes from one that did not)."""
    step_dir = resolve_checkpoint_dir(path)
    patterns = [re.compile(p) for p in fresh]
    names = {param_name(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]}
    unused = [p.pattern for p in patterns if not any(p.search(n) for n in names)]
    if unused:
        raise ValueError(f"fresh-parameter pattern(s) {unused} match no parameter of the model")
    kept = {n for n in names if not any(p.search(n) for p in patterns)}
    target = {"params": _select(params, kept)}
    target = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), target)
    restore_args = jax.tree_util.tree_map(
        lambda x: ocp.ArrayRestoreArgs(sharding=x.sharding, global_shape=x.shape, dtype=x.dtype), target
    )
    with ocp.PyTreeCheckpointer() as checkpointer:
        saved = checkpointer.metadata(step_dir / "state")
        saved_tree = getattr(saved, "item_metadata", saved)
        saved_tree = getattr(saved_tree, "tree", saved_tree)
        _check_params_match(saved_tree["params"], target["params"], step_dir)
        restored = checkpointer.restore(step_dir / "state", args=ocp.args.PyTreeRestore(
            target, restore_args=restore_args, partial_restore=True))
    if len(kept) == len(names):
        return restored["params"]
    return _merge(params, restored["params"])


def param_name(path) -> str:
    """"head/x_embedder/kernel" for a parameter's tree path."""
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def _select(tree: Any, names: set[str], prefix: str = "") -> Any:
    """The sub-tree (nested dicts) of the leaves named in `names`."""
    out = {}
    for key, value in tree.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            sub = _select(value, names, name + "/")
            if sub:
                out[key] = sub
        elif name in names:
            out[key] = value
    return out


def _merge(base: Any, update: Any) -> Any:
    return {k: (_merge(v, update[k]) if isinstance(v, dict) else update[k]) if k in update else v
            for k, v in base.items()}


def _check_params_match(saved: Any, wanted: Any, where: pathlib.Path) -> None:
    def by_path(tree):
        return {param_name(p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}

    have, need = by_path(saved), by_path(wanted)
    missing = sorted(set(need) - set(have))
    shaped = sorted(k for k in need if k in have and tuple(getattr(have[k], "shape", ())) != tuple(need[k].shape))
    if missing or shaped:
        lines = [f"missing: {k}" for k in missing[:20]] + [
            f"shape {tuple(have[k].shape)} != {tuple(need[k].shape)}: {k}" for k in shaped[:20]]
        raise CheckpointConfigError(f"the parameters in {where} do not fit this model ({len(missing)} missing, "
                                    f"{len(shaped)} mis-shaped):\n  " + "\n  ".join(lines))
