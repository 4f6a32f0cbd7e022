"""Issue 23: faults through data.convert, the train loop, eval.py's arguments and the Qwen loader, on this CPU.

    python benchmarks/fault_injection.py [--kills 20] [--seed 0] [--out DIR] [--only table|kills]

1. The fault table: each case of the issue (a user's mistake or a machine's failure) is made and the outcome
   compared with what must happen: an error naming the input, a count, a fallback, a resume. Printed as
   case | expected | observed | pass.
2. The kill loops: `data.convert` (8 shards) and a training run (the real loop, checkpointer and seals on a
   least-squares problem, asynchronous checkpoints every 5 of 40 steps: tests/training/_toy_setup.py) are each
   SIGKILLed at `--kills` random times, then run again to the end; every result must equal the uninterrupted
   run's bit for bit (the store's files; the final train state and data position, one metrics record per step).

Exits 1 when a case or a kill fails. Figures: docs/benchmarks.md ("Fault injection").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import random
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import traceback

from anchorvla_jax.arguments import ArgumentParser

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "training"))
sys.path.insert(0, str(ROOT / "tests" / "data"))
os.environ.setdefault("JAX_PLATFORMS", "cpu")
FIXTURE = ROOT / "tests" / "fixtures" / "bridge_debug" / "bridge_dataset" / "1.0.0"

CASES: list[tuple[str, str, object]] = []


def case(name: str, expected: str):
    def register(function):
        CASES.append((name, expected, function))
        return function

    return register


def raised(function, types, *words) -> tuple[bool, str]:
    """(passed, observed): `function` must raise one of `types` with every word in its message."""
    try:
        function()
    except types as error:
        message = " ".join(str(error).split())
        missing = [w for w in words if w not in str(error)]
        return not missing, (f"{type(error).__name__}: {message[:150]}" + (f" [missing {missing}]" if missing else ""))
    except BaseException as error:  # noqa: BLE001 - any other outcome is the failure to report
        return False, f"unexpected {type(error).__name__}: {' '.join(str(error).split())[:150]}"
    return False, "no error"


# ------------------------------------------------------------------------------------------ data sets


def synthetic_dataset(root: pathlib.Path, num_episodes: int = 4, per_shard: int = 2, steps: int = 4,
                      image_size: int = 16, seed: int = 5) -> pathlib.Path:
    import numpy as np

    import data_test_utils as util
    from anchorvla_jax.data import rlds_writer

    rng = np.random.default_rng(seed)
    episodes = [util.synthetic_episode(steps, rng, image_size=image_size) for _ in range(num_episodes)]
    return rlds_writer.write_rlds_dataset(episodes, root, "synthetic", "train", episodes_per_shard=per_shard)


def fixture_copy(root: pathlib.Path) -> pathlib.Path:
    target = root / "bridge_dataset" / "1.0.0"
    shutil.copytree(FIXTURE, target)
    return target


def edited_dataset(root: pathlib.Path, edit) -> tuple[pathlib.Path, pathlib.Path]:
    """A synthetic dataset whose episode 1 (first shard) is changed by `edit(tf.train.Example)`."""
    import data_test_utils as util

    version_dir = synthetic_dataset(root)
    shard = next(version_dir.glob("synthetic-train.array_record-00000-*"))
    util.rewrite_array_record_shard(shard, lambda index, example: edit(example) if index == 1 else None)
    return version_dir, shard


def files_of(directory: pathlib.Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}


def options(**values):
    from anchorvla_jax.data import convert

    return convert.ConvertOptions(cameras=("image_0",), **values)


# ------------------------------------------------------------------------------------------ conversion cases


@case("convert: truncated TFRecord shard", "error naming the shard; skip mode counts the lost episodes")
def _(tmp):
    from anchorvla_jax.data import convert, rlds

    version_dir = fixture_copy(tmp / "src")
    shard = next(version_dir.glob("*-train.tfrecord-*"))
    with open(shard, "r+b") as stream:
        stream.truncate(int(shard.stat().st_size * 0.6))
    ok, observed = raised(lambda: convert.convert_dataset(version_dir, tmp / "a", options(splits=("train",)),
                                                          progress=False),
                          (rlds.RldsFormatError, convert.BadEpisodeError), str(shard), "truncated")
    manifest = convert.convert_dataset(version_dir, tmp / "b", options(splits=("train",), skip_bad_episodes=True),
                                       progress=False)
    info = manifest["splits"]["train"]
    counted = info["num_episodes"] + info["num_skipped_episodes"] == 25
    return ok and counted, f"{observed}; skip: {info['num_episodes']} kept + {info['num_skipped_episodes']} counted"


@case("convert: one flipped byte in a TFRecord record", "strict: names record 7; skip: costs that one episode")
def _(tmp):
    from anchorvla_jax.data import convert, rlds

    version_dir = fixture_copy(tmp / "src")
    shard = next(version_dir.glob("*-train.tfrecord-*"))
    data = bytearray(shard.read_bytes())
    offset = 0
    for _ in range(7):
        offset += 12 + struct.unpack_from("<Q", data, offset)[0] + 4
    data[offset + 12 + struct.unpack_from("<Q", data, offset)[0] // 2] ^= 1
    shard.write_bytes(bytes(data))
    opts = dict(splits=("train",), verify_images=False)
    ok, observed = raised(lambda: convert.convert_dataset(version_dir, tmp / "a", options(**opts), progress=False),
                          (rlds.RldsFormatError, convert.BadEpisodeError), "record 7", "data checksum")
    info = convert.convert_dataset(version_dir, tmp / "b", options(**opts, skip_bad_episodes=True),
                                   progress=False)["splits"]["train"]
    one = (info["num_episodes"], info["num_skipped_episodes"]) == (24, 1)
    return ok and one, f"{observed}; skip: {info['num_episodes']} kept, {info['num_skipped_episodes']} skipped"


def _bad_episode_case(edit, *words):
    def run(tmp):
        from anchorvla_jax.data import convert, rlds

        version_dir, shard = edited_dataset(tmp / "src", edit)
        ok, observed = raised(lambda: convert.convert_dataset(version_dir, tmp / "a", options(), progress=False),
                              (rlds.RldsFormatError, convert.BadEpisodeError), str(shard), "episode 1", *words)
        info = convert.convert_dataset(version_dir, tmp / "b", options(skip_bad_episodes=True),
                                       progress=False)["splits"]["train"]
        return ok and info["num_skipped_episodes"] == 1, f"{observed}; skip: 1 counted"

    return run


def _corrupt_jpeg(example):
    example.features.feature["steps/observation/image_0"].bytes_list.value[2] = b"\xff\xd8\xff\xe0 not a jpeg"


def _missing_state(example):
    del example.features.feature["steps/observation/state"]


def _nan_state(example):
    example.features.feature["steps/observation/state"].float_list.value[7 * 2 + 1] = math.nan


def _wrong_shape(example):
    import numpy as np

    import data_test_utils as util

    example.features.feature["steps/observation/image_0"].bytes_list.value[2] = util.jpeg_bytes(
        np.zeros((8, 8, 3), np.uint8))


case("convert: corrupt JPEG", "error naming file, episode, step 2, field")(
    _bad_episode_case(_corrupt_jpeg, "step 2", "steps/observation/image_0"))
case("convert: missing feature key", "error naming the missing key")(
    _bad_episode_case(_missing_state, "steps/observation/state", "missing"))
case("convert: NaN in the state", "error naming step and field")(
    _bad_episode_case(_nan_state, "step 2", "steps/observation/state", "nan"))
case("convert: image of the wrong shape", "error naming both shapes")(
    _bad_episode_case(_wrong_shape, "(8, 8, 3)", "(16, 16, 3)"))


@case("convert: killed after the first frame file moved", "re-run resumes to the uninterrupted store")
def _(tmp):
    from anchorvla_jax.data import convert

    version_dir = synthetic_dataset(tmp / "src")
    convert.convert_dataset(version_dir, tmp / "straight", options(), progress=False)
    real_replace = os.replace

    class Killed(BaseException):
        pass

    def replace(source, target):
        real_replace(source, target)
        if pathlib.Path(target).name.startswith("frames-"):
            raise Killed

    convert.os.replace = replace
    try:
        convert.convert_dataset(version_dir, tmp / "store", options(), progress=False)
    except Killed:
        pass
    finally:
        convert.os.replace = real_replace
    convert.convert_dataset(version_dir, tmp / "store", options(), progress=False)
    same = files_of(tmp / "store") == files_of(tmp / "straight")
    return same, "identical store" if same else "stores differ"


@case("convert: finished store, source shrunk 25 -> 10 episodes", "refused, naming 25 -> 10; --overwrite rebuilds")
def _(tmp):
    import data_test_utils as util
    from anchorvla_jax.data import convert, rlds_writer

    version_dir = synthetic_dataset(tmp / "src", num_episodes=25, per_shard=25)
    convert.convert_dataset(version_dir, tmp / "store", options(), progress=False)
    episodes = [e for e in util.raw_split_episodes(version_dir, "train")][:10]
    rlds_writer.write_rlds_dataset(({"steps": {"observation": {"image_0": e["image_0"], "state": e["state"]},
                                        "action": e["action"], "language_instruction": e["instructions"]}}
                             for e in episodes), tmp / "src", "synthetic", "train", episodes_per_shard=25)
    ok, observed = raised(lambda: convert.convert_dataset(version_dir, tmp / "store", options(), progress=False),
                          convert.StoreSourceChangedError, "25 -> 10 episodes", "--overwrite")
    rebuilt = convert.convert_dataset(version_dir, tmp / "store", options(), progress=False, overwrite=True)
    return ok and rebuilt["splits"]["train"]["num_episodes"] == 10, observed


@case("convert + data position: run directory moved", "store reused as it is; the data position resumes")
def _(tmp):
    import json as json_lib

    from anchorvla_jax.data import convert, pipeline

    convert.convert_dataset(synthetic_dataset(tmp / "a" / "src"), tmp / "a" / "store", options(), progress=False)

    def config(store):
        return pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(store)),), global_batch_size=2, seed=3,
                                       image_size=16, augment=False, process_index=0, process_count=1, num_threads=1)

    straight = pipeline.make_iterator(config(tmp / "a" / "store"))
    expected = [next(straight)["frame_index"].tolist() for _ in range(3)][2]
    interrupted = pipeline.make_iterator(config(tmp / "a" / "store"))
    next(interrupted), next(interrupted)
    state = json_lib.loads(json_lib.dumps(interrupted.get_state()))
    written = (tmp / "a" / "store" / "store.json").stat().st_mtime_ns
    os.replace(tmp / "a", tmp / "b")
    convert.convert_dataset(tmp / "b" / "src" / "synthetic" / "1.0.0", tmp / "b" / "store", options(), progress=False)
    reused = (tmp / "b" / "store" / "store.json").stat().st_mtime_ns == written
    resumed = pipeline.make_iterator(config(tmp / "b" / "store"))
    resumed.set_state(state)
    same = next(resumed)["frame_index"].tolist() == expected
    return reused and same, f"store reused: {reused}; batch 3 after resume as straight: {same}"


@case("convert: --dst is a file", "error naming it")
def _(tmp):
    from anchorvla_jax.data import convert

    (tmp / "file").write_text("x")
    return raised(lambda: convert.convert_dataset(synthetic_dataset(tmp / "src"), tmp / "file", options(),
                                                  progress=False), FileExistsError, "is a file, not a directory")


@case("convert: unknown camera", "error naming the camera and the dataset's cameras")
def _(tmp):
    from anchorvla_jax.data import convert

    return raised(lambda: convert.convert_dataset(synthetic_dataset(tmp / "src"), tmp / "a",
                                                  convert.ConvertOptions(cameras=("image_9",)), progress=False),
                  ValueError, "image_9", "image_0")


@case("convert: shard listed in dataset_info.json missing", "error naming the shard")
def _(tmp):
    from anchorvla_jax.data import convert, rlds

    version_dir = synthetic_dataset(tmp / "src")
    shard = next(version_dir.glob("synthetic-train.array_record-00001-*"))
    shard.unlink()
    return raised(lambda: convert.convert_dataset(version_dir, tmp / "a", options(), progress=False),
                  rlds.RldsFormatError, str(shard), "missing")


@case("training data: corrupt JPEG stored with --no-verify-images", "error naming store, frame, episode, camera")
def _(tmp):
    from anchorvla_jax.data import convert, pipeline
    from anchorvla_jax.data.store import FrameStoreError

    version_dir, shard = edited_dataset(tmp / "src", _corrupt_jpeg)
    convert.convert_dataset(version_dir, tmp / "store", options(verify_images=False), progress=False)
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(tmp / "store")),), image_size=None,
                                     augment=False, num_epochs=1, process_index=0, process_count=1)
    return raised(lambda: list(pipeline.make_sample_dataset(config)), FrameStoreError, "frame 6 (episode 1, step 2",
                  "camera image_0", str(shard))


# ------------------------------------------------------------------------------------------ training cases


def toy_run(workdir, total_steps, checkpoint_every=2, tx=None, learning_rate=0.05, **loop_options):
    from _toy_setup import toy_loop_config, toy_setup
    from anchorvla_jax.training import loop

    config = toy_loop_config(workdir, total_steps=total_steps, checkpoint_every=checkpoint_every, **loop_options)
    return loop.run(toy_setup(tx=tx, learning_rate=learning_rate), config)


def saved_steps(workdir) -> list[int]:
    return sorted(int(p.name) for p in (pathlib.Path(workdir) / "checkpoints").iterdir() if p.name.isdigit())


@case("train: learning rate 1e39", "stops at step 1, nothing saved, 'none yet'")
def _(tmp):
    from anchorvla_jax.training import loop

    ok, observed = raised(lambda: toy_run(tmp, 4, learning_rate=1e39), loop.NonFiniteLossError, "at step 1",
                          "none yet")
    return ok and not saved_steps(tmp), observed + f"; saved steps {saved_steps(tmp)}"


@case("train: learning rate jumps to 1e39 at step 3", "stops at step 3 naming checkpoint 2, which is finite")
def _(tmp):
    import numpy as np

    import _tiny
    from _toy_setup import learning_rate_jump
    from anchorvla_jax.training import loop

    ok, observed = raised(lambda: toy_run(tmp, 6, tx=learning_rate_jump(2, 0.05, 1e39)), loop.NonFiniteLossError,
                          "at step 3", str(tmp / "checkpoints" / "2"))
    state = _tiny.checkpoint_state(tmp)
    finite = all(np.isfinite(np.asarray(v)).all() for v in _tiny.flat(state).values()
                 if np.issubdtype(np.asarray(v).dtype, np.floating))
    return ok and finite, observed + f"; checkpoint 2 finite: {finite}"


def _config_case(field, value, *words):
    def run(tmp):
        from anchorvla_jax.training import config as config_lib

        c = config_lib.from_file(ROOT / "configs" / "sim_tiny.py")
        c.optimizer[field] = value
        return raised(lambda: config_lib.validate(c), ValueError, *words)

    return run


case("config: negative learning rate", "refused at validation")(
    _config_case("learning_rate", -2e-5, "learning_rate must be positive"))
case("config: NaN learning rate", "refused at validation")(
    _config_case("learning_rate", float("nan"), "learning_rate must be a finite number"))
case("config: b2 = 1", "refused at validation")(_config_case("b2", 1.0, "b2 must be in [0, 1)"))


@case("train: NaN loss at step 3 (nan_policy stop)", "stops naming step 3 and checkpoint 2")
def _(tmp):
    from _toy_setup import toy_loop_config, toy_setup
    from anchorvla_jax.training import loop

    setup = toy_setup()
    real_next = type(setup.batches).__next__

    class Poisoned(type(setup.batches)):
        def __next__(self):
            batch = real_next(self)
            return {**batch, "y": batch["y"] * float("nan")} if self.position == 3 else batch

    setup.batches = Poisoned()
    return raised(lambda: loop.run(setup, toy_loop_config(tmp, total_steps=6)), loop.NonFiniteLossError,
                  "non-finite loss", "at step 3", str(tmp / "checkpoints" / "2"))


def _damaged_case(damage):
    def run(tmp):
        toy_run(tmp, 4)
        latest = tmp / "checkpoints" / "4"
        victim = max((p for p in (latest / "state").rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
        if damage == "flip":
            data = bytearray(victim.read_bytes())
            for i in range(64):
                data[(len(data) // 3 + i) % len(data)] ^= 0xFF
            victim.write_bytes(bytes(data))
        else:
            victim.unlink()
        summary = toy_run(tmp, 6)
        damaged = summary["damaged_checkpoints"]
        ok = summary["start_step"] == 2 and summary["end_step"] == 6 and [d["step"] for d in damaged] == [4]
        return ok, f"resumed from 2 (step 4: {damaged[0]['problem'][:70]}...)" if damaged else "nothing detected"

    return run


case("checkpoint: 64 flipped bytes in the newest", "detected; moved aside; resumes from the previous, naming both")(
    _damaged_case("flip"))
case("checkpoint: a file of the newest deleted", "detected; resumes from the previous, naming both")(
    _damaged_case("delete"))


@case("checkpoint: every one damaged", "error naming each; nothing moved, nothing started afresh")
def _(tmp):
    from anchorvla_jax.training import checkpoint as ckpt_lib

    toy_run(tmp, 4)
    for step in (2, 4):
        (tmp / "checkpoints" / str(step) / "meta" / "metadata").write_text("{}")
    ok, observed = raised(lambda: toy_run(tmp, 6), ckpt_lib.CheckpointCorruptError, "every checkpoint is damaged")
    return ok and saved_steps(tmp) == [2, 4], observed


@case("checkpoint: written by another model configuration", "refused naming the checkpoint")
def _(tmp):
    from _toy_setup import toy_loop_config, toy_setup
    from anchorvla_jax.training import checkpoint as ckpt_lib
    from anchorvla_jax.training import loop

    toy_run(tmp, 2)
    setup = toy_setup()
    setup.meta = {"model_fingerprint": "another-model"}
    return raised(lambda: loop.run(setup, toy_loop_config(tmp, total_steps=4)), ckpt_lib.CheckpointConfigError,
                  "different model configuration", str(tmp / "checkpoints" / "2"))


@case("train: metrics.jsonl after a kill past the checkpoint", "one record per step")
def _(tmp):
    toy_run(tmp, 4)
    shutil.rmtree(tmp / "checkpoints" / "4")
    toy_run(tmp, 6)
    steps = [json.loads(line)["step"] for line in (tmp / "metrics.jsonl").read_text().splitlines()]
    return steps == [1, 2, 3, 4, 5, 6], f"steps {steps}"


TOY_TRAIN = """
import json, pathlib, sys
sys.path.insert(0, {training_tests!r})
from _toy_setup import toy_loop_config, toy_setup
from anchorvla_jax.training import loop, run
import dataclasses
workdir, total, every, async_save = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4] == "async"
cfg = dataclasses.replace(toy_loop_config(workdir, total_steps=total, checkpoint_every=every),
                          async_checkpoints=async_save)
print("READY", flush=True)
summary = loop.run(toy_setup(), cfg)
pathlib.Path(workdir, "summary.json").write_text(json.dumps(summary))
sys.exit(run.exit_status(summary))  # as train.py
""".format(training_tests=str(ROOT / "tests" / "training"))


def toy_process(workdir, total, every, async_save=True) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", TOY_TRAIN, str(workdir), str(total), str(every),
                             "async" if async_save else "sync"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)})


def _signal_case(signum, status):
    def run(tmp):
        from anchorvla_jax.training import checkpoint as ckpt_lib

        process = toy_process(tmp, 10 ** 7, 10 ** 6)
        metrics = tmp / "metrics.jsonl"
        deadline = time.monotonic() + 300
        while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 20) and time.monotonic() < deadline:
            time.sleep(0.05)
        process.send_signal(signum)
        process.communicate(timeout=120)
        summary = json.loads((tmp / "summary.json").read_text())
        step = summary["end_step"]
        sealed = ckpt_lib.verify(tmp / "checkpoints" / str(step)).status == "sealed"
        ok = process.returncode == status and sealed and saved_steps(tmp)[-1] == step
        return ok, f"exit {process.returncode}, checkpoint of step {step} sealed: {sealed}"

    return run


case("train: SIGTERM", "checkpoint of the current step, exit 143")(_signal_case(signal.SIGTERM, 143))
case("train: SIGINT", "checkpoint of the current step, exit 130")(_signal_case(signal.SIGINT, 130))


@case("train.py: unknown config key", "error naming the key before anything runs")
def _(tmp):
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs/sim_tiny.py"),
                             "--config.train.nonexistent=1", f"--config.train.workdir={tmp / 'w'}"],
                            capture_output=True, text=True, timeout=300, cwd=ROOT)
    ok = result.returncode != 0 and "nonexistent" in result.stderr and not (tmp / "w").exists()
    return ok, f"exit {result.returncode}; names the key: {'nonexistent' in result.stderr}"


@case("train: frame store path missing", "error naming the path and the override")
def _(tmp):
    from anchorvla_jax.training import config as config_lib

    c = config_lib.from_file(ROOT / "configs" / "bridge_anchor4d.py")
    c.data.datasets[0]["store_dir"] = str(tmp / "no_store")
    c.init.update(vlm_path="", scaledp_path="", any4d_path="")
    return raised(lambda: config_lib.check_paths(c), FileNotFoundError, str(tmp / "no_store"), "store_dir")


# ------------------------------------------------------------------------------------------ eval.py cases


def _eval_case(arguments, *words):
    def run(tmp):
        import contextlib
        import io

        from anchorvla_jax.evaluation import cli

        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            ok, observed = raised(lambda: cli.parse_args(["--policy", "expert"] + arguments), SystemExit)
        text = err.getvalue()
        missing = [w for w in words if w not in text]
        line = next((x for x in text.splitlines() if "error:" in x), text)
        return ok and not missing, line.strip()[:150] + (f" [missing {missing}]" if missing else "")

    return run


case("eval.py --episodes 0", "error naming --episodes")(_eval_case(["--episodes", "0"], "--episodes 0"))
case("eval.py --seeds ,", "error naming --seeds")(_eval_case(["--seeds", ","], "names no seed"))
case("eval.py --max-steps -5", "error naming --max-steps")(_eval_case(["--max-steps", "-5"], "--max-steps -5"))
case("eval.py --batch-size -4", "error naming --batch-size")(_eval_case(["--batch-size", "-4"], "--batch-size -4"))
case("eval.py --episodes 30", "error: needs --random-layouts")(_eval_case(["--episodes", "30"], "--random-layouts"))


# ------------------------------------------------------------------------------------------ Qwen loader cases


def tiny_qwen(directory: pathlib.Path) -> pathlib.Path:
    """A tiny Qwen2.5-VL checkpoint with random weights of the right shapes (no init compile)."""
    import jax
    import numpy as np

    from anchorvla_jax.models import qwen2_5_vl as q
    from anchorvla_jax.models.qwen2_5_vl.model import abstract_params
    from anchorvla_jax.weights import qwen2_5_vl as qw

    config = q.Config.preset("tiny")
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda s: rng.normal(0, 0.02, s.shape).astype(np.float32),
                                    abstract_params(config))
    qw.save_pretrained(params, config, directory)
    return directory


def _qwen_case(damage, *words):
    def run(tmp):
        from anchorvla_jax.weights import qwen2_5_vl as qw

        path = tiny_qwen(tmp / "qwen")
        damage(path)
        return raised(lambda: qw.load_pretrained(path), qw.ConversionError, *words)

    return run


def _bad_json(path):
    (path / "config.json").write_text("{ not json")


def _truncated(path):
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])


def _edit_tensor(change):
    def damage(path):
        from safetensors.numpy import load_file, save_file

        tensors = load_file(str(path / "model.safetensors"))
        tensors["model.norm.weight"] = change(tensors["model.norm.weight"])
        save_file(tensors, str(path / "model.safetensors"), metadata={"format": "pt"})

    return damage


def _nan(tensor):
    tensor = tensor.copy()
    tensor[0] = float("nan")
    return tensor


case("Qwen loader: config.json not JSON", "error naming config.json")(
    _qwen_case(_bad_json, "config.json", "not valid JSON"))
case("Qwen loader: safetensors truncated", "error naming the file")(
    _qwen_case(_truncated, "model.safetensors", "truncated or corrupt"))
case("Qwen loader: a NaN weight", "refused naming tensor and file")(
    _qwen_case(_edit_tensor(_nan), "model.norm.weight", "non-finite", "model.safetensors"))
case("Qwen loader: integer weights", "refused naming tensor and file")(
    _qwen_case(_edit_tensor(lambda t: t.astype("int32")), "model.norm.weight", "int32"))


@case("torch converter: a pickle with code", "refused unless trust_pickle")
def _(tmp):
    import pickle

    from anchorvla_jax.weights.common import ConversionError, load_torch_checkpoint

    class Payload:
        def __reduce__(self):
            return (print, ("this ran",))

    (tmp / "evil.pt").write_bytes(pickle.dumps({"weight": Payload()}))
    return raised(lambda: load_torch_checkpoint(tmp / "evil.pt"), ConversionError, "trust_pickle")


# ------------------------------------------------------------------------------------------ kill loops


CONVERT_PROCESS = """
import sys
from anchorvla_jax.data import convert, rlds, rlds_writer
rlds._tfds()  # the slow import, before the clock starts
print("READY", flush=True)
sys.exit(convert.main(["--src", sys.argv[1], "--dst", sys.argv[2], "--workers", "1", "--no-progress"]))
"""


def timed_process(code: str, *arguments, kill_after: float | None = None) -> tuple[int, float, bool, str]:
    """Runs `python -c code arguments`; after READY, SIGKILLs it at `kill_after` seconds if still running.
    Returns (exit status, seconds after READY, killed, its output)."""
    process = subprocess.Popen([sys.executable, "-c", code, *map(str, arguments)], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, env={**os.environ, "JAX_PLATFORMS": "cpu",
                                                              "PYTHONPATH": str(ROOT)})
    for line in process.stdout:
        if line.strip() == b"READY":
            break
    start = time.monotonic()
    killed = False
    if kill_after is not None:
        while process.poll() is None and time.monotonic() - start < kill_after:
            time.sleep(0.005)
        if process.poll() is None:
            process.kill()
            killed = True
    output = process.communicate()[0]
    if process.returncode not in (0, -signal.SIGKILL):
        raise RuntimeError(f"exit {process.returncode}:\n{output.decode()[-3000:]}")
    return process.returncode, time.monotonic() - start, killed, output.decode(errors="replace")


def kill_loop_conversion(tmp: pathlib.Path, kills: int, rng: random.Random) -> dict:
    version_dir = synthetic_dataset(tmp / "src", num_episodes=24, per_shard=3, steps=12, image_size=64)
    _, work_s, _, _ = timed_process(CONVERT_PROCESS, version_dir, tmp / "straight")
    expected = files_of(tmp / "straight")
    counts = {"runs": kills, "killed_mid_run": 0, "resumed": 0, "identical": 0, "work_s": round(work_s, 2)}
    for attempt in range(kills):
        dst = tmp / f"store_{attempt}"
        kill_at = rng.uniform(0, work_s)
        _, _, killed, _ = timed_process(CONVERT_PROCESS, version_dir, dst, kill_after=kill_at)
        counts["killed_mid_run"] += killed
        status, _, _, _ = timed_process(CONVERT_PROCESS, version_dir, dst)
        counts["resumed"] += status == 0
        counts["identical"] += files_of(dst) == expected
        print(f"conversion kill {attempt + 1}/{kills} at {kill_at:.2f} s: {counts}", file=sys.stderr, flush=True)
        shutil.rmtree(dst)
    return counts


def kill_loop_training(tmp: pathlib.Path, kills: int, rng: random.Random, total: int = 40, every: int = 5) -> dict:
    import numpy as np

    import _tiny

    code = TOY_TRAIN
    _, work_s, _, _ = timed_process(code, tmp / "straight", total, every, "async")
    expected = _tiny.flat(_tiny.checkpoint_state(tmp / "straight", total))
    end_step = json.loads((tmp / "straight" / "summary.json").read_text())["end_step"]
    counts = {"runs": kills, "killed_mid_run": 0, "resumed": 0, "identical": 0, "one_record_per_step": 0,
              "unsealed_restores": 0, "work_s": round(work_s, 2)}
    for attempt in range(kills):
        workdir = tmp / f"run_{attempt}"
        kill_at = rng.uniform(0, work_s)
        _, _, killed, _ = timed_process(code, workdir, total, every, "async", kill_after=kill_at)
        counts["killed_mid_run"] += killed
        status, _, _, output = timed_process(code, workdir, total, every, "async")
        # Killed between a save's commit and its seal: the resume used that step unverified (and said so).
        counts["unsealed_restores"] += "used without verifying" in output
        summary = json.loads((workdir / "summary.json").read_text())
        counts["resumed"] += status == 0 and summary["end_step"] == end_step
        state = _tiny.flat(_tiny.checkpoint_state(workdir, total))
        counts["identical"] += state.keys() == expected.keys() and all(np.array_equal(state[k], expected[k])
                                                                        for k in expected)
        steps = [json.loads(line)["step"] for line in (workdir / "metrics.jsonl").read_text().splitlines()]
        counts["one_record_per_step"] += steps == list(range(1, total + 1))
        print(f"training kill {attempt + 1}/{kills} at {kill_at:.2f} s: {counts}", file=sys.stderr, flush=True)
        shutil.rmtree(workdir)
    return counts


# ------------------------------------------------------------------------------------------ main


def run_table(root: pathlib.Path) -> list[dict]:
    rows = []
    for index, (name, expected, function) in enumerate(CASES):
        tmp = root / f"case_{index:02d}"
        tmp.mkdir(parents=True)
        start = time.perf_counter()
        try:
            passed, observed = function(tmp)
        except Exception as error:  # noqa: BLE001 - a crash is the observed outcome of the case
            passed, observed = False, f"crashed: {type(error).__name__}: {error}"
            traceback.print_exc()
        observed = observed.replace(str(tmp), "<tmp>")
        rows.append({"case": name, "expected": expected, "observed": observed, "pass": bool(passed),
                     "s": round(time.perf_counter() - start, 1)})
        print(f"{'PASS' if passed else 'FAIL'} {name}: {observed}", file=sys.stderr, flush=True)
    return rows


def print_table(rows: list[dict]) -> None:
    print("| # | case | expected | observed | pass |\n|---|---|---|---|---|")
    for i, row in enumerate(rows, 1):
        observed = row["observed"].replace("|", "/")
        print(f"| {i} | {row['case']} | {row['expected']} | {observed} | {'yes' if row['pass'] else 'NO'} |")


def main(argv=None) -> int:
    parser = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kills", type=int, default=20, help="random kill times per loop")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="working directory (default: a temporary one, removed)")
    parser.add_argument("--only", choices=("table", "kills"), default=None)
    args = parser.parse_args(argv)
    root = pathlib.Path(args.out or tempfile.mkdtemp(prefix="fault_injection_"))
    root.mkdir(parents=True, exist_ok=True)
    report: dict = {"date": time.strftime("%Y-%m-%d"), "cpus": os.cpu_count(), "kills": args.kills, "seed": args.seed}
    start = time.perf_counter()
    try:
        if args.only in (None, "table"):
            rows = run_table(root / "table")
            print_table(rows)
            report["cases"] = len(rows)
            report["cases_passed"] = sum(r["pass"] for r in rows)
            report["rows"] = rows
        if args.only in (None, "kills"):
            rng = random.Random(args.seed)
            report["conversion_kills"] = kill_loop_conversion(root / "convert_kills", args.kills, rng)
            report["training_kills"] = kill_loop_training(root / "train_kills", args.kills, rng)
            for loop_name in ("conversion_kills", "training_kills"):
                print(f"{loop_name}: {json.dumps(report[loop_name])}")
    finally:
        if args.out is None:
            shutil.rmtree(root, ignore_errors=True)
    report["wall_s"] = round(time.perf_counter() - start, 1)
    print(json.dumps({k: v for k, v in report.items() if k != "rows"}, indent=1))
    failed = report.get("cases_passed", 0) != report.get("cases", 0)
    for loop_name in ("conversion_kills", "training_kills"):
        counts = report.get(loop_name)
        if counts and not counts["resumed"] == counts["identical"] == counts["runs"]:
            failed = True
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
