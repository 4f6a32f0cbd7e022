"""Experiment configs: every file loads and validates; unknown keys and inconsistent options are errors before any
compilation; `--config.a.b=value` overrides work through train.py's flags; placeholders are reported."""

from __future__ import annotations

import pathlib
import subprocess
import sys

import pytest
from absl import flags
from ml_collections import config_flags

from anchorvla_jax.training import config as config_lib

ROOT = pathlib.Path(__file__).resolve().parents[2]
CONFIGS = sorted(p for p in (ROOT / "configs").glob("*.py") if not p.name.startswith("_"))
FULL_SIZE = [p for p in CONFIGS if not p.name.startswith("sim_")]  # the simulator's configs train on sim demos


def parse(argv: list[str]):
    """Parses argv with a fresh flag set defined exactly as train.py defines its config flag."""
    argv = ["train.py", *argv]
    values = flags.FlagValues()
    # config_flags reads the overrides from the argv given at definition (sys.argv for train.py itself).
    holder = config_flags.DEFINE_config_file("config", None, "experiment config", flag_values=values,
                                             lock_config=True, sys_argv=argv)
    values(argv)
    return holder.value


def test_the_expected_configs_exist():
    names = {p.stem for p in CONFIGS}
    expected = {"bridge_vanilla", "bridge_anchor", "bridge_anchor4d", "bridge_anchor4d_reference_scripts",
                "finetune_anchor4d", "finetune_anchor", "finetune_vanilla", "ablation_se_unfrozen",
                "ablation_se_removed_at_inference", "ablation_head_cross_attention", "ablation_decoder_cross_attention",
                "ablation_anchor_previous_3", "ablation_anchor_stride_20", "ablation_no_proprio",
                "ablation_anchor_first_frame"}
    assert expected <= names, expected - names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_loads_validates_and_documents_itself(path):
    config = parse(["--config", str(path)])
    policy = config_lib.validate(config)
    if path in FULL_SIZE:  # the sim_* configs train on simulated demos
        doc = path.read_text().split('"""')[1]
        assert f"--config configs/{path.name}" in doc, "the docstring gives the exact command"
        assert "Hardware:" in doc and "Run time" in doc and "Expected outcome:" in doc
        assert config.model.vlm.preset == "3b" and policy.head.depth >= 24 or config.model.head.size == "L"
        # The frame store and pretrained weights are placeholders: named, with their overrides, before any work.
        with pytest.raises(FileNotFoundError, match=r"--config\.data\.datasets\[0\]\.store_dir="):
            config_lib.check_paths(config)


def test_paper_recipes():
    a4d = parse(["--config", str(ROOT / "configs/bridge_anchor4d.py")])
    o, t = a4d.optimizer, a4d.train
    assert (o.b1, o.b2, o.learning_rate, o.schedule, o.weight_decay, o.grad_clip_norm) == (
        0.9, 0.999, 2e-5, "constant", 0.01, None)
    assert (t.global_batch_size, t.total_steps) == (512, 30_000)
    ref = parse(["--config", str(ROOT / "configs/bridge_anchor4d_reference_scripts.py")]).optimizer
    assert (ref.schedule, ref.warmup_fraction, ref.grad_clip_norm) == ("cosine", 0.1, 0.01)
    ft = parse(["--config", str(ROOT / "configs/finetune_anchor4d.py")])
    assert (ft.optimizer.schedule, ft.train.total_steps, ft.train.global_batch_size) == ("cosine", 15_000, 256)
    assert ft.optimizer.frozen and ft.init.checkpoint_path
    head = parse(["--config", str(ROOT / "configs/ablation_head_cross_attention.py")]).model.head
    assert head.cross_attention_layers == (7, 15, 23)
    assert parse(["--config", str(ROOT / "configs/bridge_vanilla.py")]).model.variant == "vanilla"


def test_recipes_the_audit_found_off():
    """The anchor-format ablation starts from VanillaVLA (4k steps on the task subsets, no SE), VanillaVLA samples
    50 DDIM steps, and the head's cross-attention reads the spatial tokens at the head's width (Paper §IV-C, §V)."""
    for name in ("ablation_anchor_first_frame", "ablation_anchor_previous_3", "ablation_anchor_stride_20"):
        c = parse(["--config", str(ROOT / f"configs/{name}.py")])
        assert (c.model.variant, c.train.total_steps, c.init.any4d_path) == ("anchor", 4_000, ""), name
        assert "vanilla" in c.init.checkpoint_path and c.data.datasets[0]["name"] == "bridge_tasks", name
    assert parse(["--config", str(ROOT / "configs/ablation_anchor_stride_20.py")]).model.anchor_format == "stride_20"
    for name in ("bridge_vanilla", "finetune_vanilla", "ablation_no_proprio"):
        d = parse(["--config", str(ROOT / f"configs/{name}.py")]).model.diffusion
        assert (d.num_train_timesteps, d.num_inference_steps) == (50, 50), name
    head_ca = config_lib.validate(parse(["--config", str(ROOT / "configs/ablation_head_cross_attention.py")]))
    assert head_ca.spatial_encoder.out_dim == head_ca.head.width == 1024
    assert parse(["--config", str(ROOT / "configs/bridge_anchor4d.py")]).model.prompt_length == 0  # derived


def test_overrides_through_the_flag_parser():
    path = str(ROOT / "configs/bridge_anchor4d.py")
    config = parse(["--config", path, "--config.train.total_steps=7", "--config.optimizer.schedule=cosine",
                    "--config.data.datasets[0].store_dir=/data/store", "--config.model.spatial_encoder.trainable=all",
                    "--config.optimizer.frozen=('^vlm/visual/',)", "--config.optimizer.grad_clip_norm=0.01"])
    assert config.train.total_steps == 7 and config.optimizer.schedule == "cosine"
    assert config.data.datasets[0]["store_dir"] == "/data/store"
    assert config.model.spatial_encoder.trainable == "all"
    assert tuple(config.optimizer.frozen) == ("^vlm/visual/",)
    assert config.optimizer.grad_clip_norm == 0.01
    config_lib.validate(config)


def test_unknown_keys_are_errors():
    path = str(ROOT / "configs/bridge_anchor4d.py")
    with pytest.raises((KeyError, AttributeError, flags.Error)):
        parse(["--config", path, "--config.train.totl_steps=7"])
    with pytest.raises((KeyError, AttributeError, flags.Error)):
        parse(["--config", path, "--config.model.head.sise=H"])
    config = config_lib.base_config()
    config.lock()
    with pytest.raises(AttributeError):
        config.optimizer.learning_rat = 1.0


def test_train_py_rejects_an_unknown_key_before_doing_anything(tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs/bridge_anchor4d.py"),
         "--config.train.nonexistent=1", f"--config.train.workdir={tmp_path / 'w'}"],
        capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0
    assert "nonexistent" in result.stderr
    assert not (tmp_path / "w").exists()


def _invalid(**overrides):
    c = config_lib.from_file(ROOT / "configs/bridge_anchor4d.py")
    for key, value in overrides.items():
        target = c
        *parents, leaf = key.split("__")
        for p in parents:
            target = target[p]
        target[leaf] = value
    return c


@pytest.mark.parametrize("overrides, message", [
    (dict(train__global_batch_size=512, train__grad_accum_steps=3), "not divisible by train.grad_accum_steps"),
    (dict(model__variant="vanilla", model__injection="head_cross_attention"), "needs the spatial encoder"),
    (dict(model__injection="head_cross_attention"), "cross_attention_layers"),
    (dict(model__variant="vanilla", model__anchor_format="previous_3"), "meaningless for the vanilla variant"),
    (dict(train__nan_policy="ignore"), "nan_policy"),
    (dict(optimizer__schedule="linear"), "optimizer.schedule"),
    (dict(optimizer__learning_rate=-2e-5), "optimizer.learning_rate must be positive"),
    (dict(optimizer__frozen=("^vlm/(",)), "not a regular expression"),
    (dict(model__head__size="XL"), "model.head.size"),
    (dict(model__image_size=100), "multiple of 28"),
    (dict(init__checkpoint_path="/x"), "exclude each other"),
    (dict(train__eval_occlusion="arm"), "train.eval_occlusion must be one of"),
])
def test_inconsistent_options_fail_in_validate(overrides, message):
    with pytest.raises(ValueError, match=message.replace(".", r"\.").replace("(", r"\(")):
        config_lib.validate(_invalid(**overrides))


def test_build_rejects_a_batch_the_mesh_cannot_split(tmp_root, store_dir):
    import _tiny
    from anchorvla_jax.training import setup

    config = _tiny.tiny_config(str(tmp_root / "mesh"), store_dir, **{"train.global_batch_size": 6, "mesh.data": 1,
                                                                      "mesh.fsdp": -1,
                                                                      "train.grad_accum_steps": 2})
    setup.build(config)  # 1 device: 6 = 2 x 3 splits
    import jax

    with pytest.raises(ValueError, match="does not match"):
        setup.build(_tiny.tiny_config(str(tmp_root / "mesh2"), store_dir,
                                      **{"mesh.data": 2, "mesh.fsdp": jax.device_count()}))


def _leaf_keys(c, prefix=""):
    for name in c.keys():
        value = c[name]
        if hasattr(value, "keys") and not isinstance(value, dict):
            yield from _leaf_keys(value, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}"


def test_train_keys_lists_every_key_with_its_meaning():
    """`python train.py --keys` (issue 22): every key of the base config, its type and value, and the meaning its
    declaration in `base_config` gives (a key declared without one fails here)."""
    keys = sorted(_leaf_keys(config_lib.base_config()))
    assert len(keys) > 90
    meanings = config_lib.key_meanings()
    assert not [k for k in keys if not meanings.get(k)], "keys declared without a meaning in base_config"
    listing = subprocess.run([sys.executable, "train.py", "--keys", "--config", "configs/sim_tiny.py"], cwd=ROOT,
                             capture_output=True, text=True, timeout=120, check=True).stdout.splitlines()
    listed = {line.split()[0]: line.split()[1:] for line in listing if line and not line.startswith(" ")}
    assert sorted(listed) == keys
    assert listed["model.image_size"] == ["int", "56"]  # the file's value, not the default (224)
    assert meanings["train.nan_policy"] in "\n".join(listing)


def test_the_train_and_optimizer_keys_are_their_dataclasses_fields():
    """One declaration per key (issue 22): `train.*` and `optimizer.*` are made from LoopConfig's and
    OptimizerConfig's fields, and the typed configs are read back from the keys, an override included."""
    import dataclasses

    from anchorvla_jax.training.loop import LoopConfig
    from anchorvla_jax.training.optimizer import OptimizerConfig

    c = config_lib.base_config()
    loop_fields = {f.name: f.default for f in dataclasses.fields(LoopConfig)}
    assert {k: c.train[k] for k in loop_fields} == loop_fields
    assert set(c.train) - set(loop_fields) == {"global_batch_size", "max_truncated_fraction", "eval_episodes",
                                              "eval_seeds", "eval_execute_steps", "eval_batch_size",
                                              "eval_occlusion"}
    optimizer_fields = {f.name: f.default for f in dataclasses.fields(OptimizerConfig) if f.name != "total_steps"}
    assert {k: c.optimizer[k] for k in optimizer_fields} == optimizer_fields
    assert set(c.optimizer) == set(optimizer_fields)
    c = parse(["--config", str(ROOT / "configs" / "sim_tiny.py"), "--config.train.max_skipped_steps=7",
               "--config.optimizer.grad_clip_norm=0.5", "--config.optimizer.frozen=('^vlm/',)"])
    assert config_lib.loop_config(c).max_skipped_steps == 7
    optimizer = config_lib.optimizer_config(c)
    assert optimizer.grad_clip_norm == 0.5 and optimizer.frozen == ("^vlm/",)
    assert optimizer.total_steps == c.train.total_steps == 4000
    with pytest.raises(ValueError, match="nan_policy"):
        c.train.nan_policy = "ignore"
        config_lib.validate(c)
