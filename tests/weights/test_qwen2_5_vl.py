"""Loading errors of the Qwen2.5-VL converter: every mismatch is named, missing files give one line."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from anchorvla_jax.models import qwen2_5_vl as q
from anchorvla_jax.models.qwen2_5_vl.model import init_params
from anchorvla_jax.weights import qwen2_5_vl as qw


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    config = q.Config.preset("tiny")
    params = init_params(config, jax.random.PRNGKey(0))
    path = tmp_path_factory.mktemp("saved")
    qw.save_pretrained(params, config, path)
    return config, params, path


def test_round_trip_through_hf_layout(saved):
    config, params, path = saved
    model, loaded = qw.load_pretrained(path)
    assert (model.config.text == config.text and model.config.vision == config.vision
            and model.config.tokens == config.tokens)
    jax.tree_util.tree_map(np.testing.assert_array_equal, loaded, params)


def test_mismatch_lists_missing_unexpected_and_misshaped(saved, tmp_path):
    config, params, path = saved
    tensors = qw.read_safetensors(path)
    tensors.pop("model.layers.1.mlp.up_proj.weight")  # missing
    tensors["model.layers.7.mlp.up_proj.weight"] = tensors["model.layers.0.mlp.up_proj.weight"]  # unexpected
    tensors["visual.merger.mlp.2.bias"] = np.zeros(3, np.float32)  # mis-shaped
    with pytest.raises(qw.CheckpointMismatchError) as info:
        qw.hf_to_flax(tensors, config, where="test")
    err = info.value
    assert err.missing == ["model.layers.1.mlp.up_proj.weight"]
    assert err.unexpected == ["model.layers.7.mlp.up_proj.weight"]
    assert len(err.misshaped) == 1 and err.misshaped[0].startswith("visual.merger.mlp.2.bias: (3,)")
    text = str(err)
    for name in ("model.layers.1.mlp.up_proj.weight", "model.layers.7.mlp.up_proj.weight", "visual.merger.mlp.2.bias"):
        assert name in text


def test_config_that_does_not_match_the_weights_is_refused(saved, tmp_path):
    _, _, path = saved
    bigger = q.Config.preset("tiny")
    bigger = bigger.replace(text=bigger.text.__class__(**{**bigger.text.__dict__, "num_hidden_layers": 3}))
    with pytest.raises(qw.CheckpointMismatchError, match=r"missing \(12\)"):
        qw.hf_to_flax(qw.read_safetensors(path), bigger)


def test_missing_directory_and_missing_shard_give_one_line_errors(saved, tmp_path):
    config, params, _ = saved
    with pytest.raises(FileNotFoundError) as info:
        qw.load_pretrained(tmp_path / "does-not-exist")
    assert "does-not-exist" in str(info.value) and "\n" not in str(info.value)

    sharded = tmp_path / "sharded"
    qw.save_pretrained(params, config, sharded, max_shard_bytes=100_000)
    index = json.loads((sharded / "model.safetensors.index.json").read_text())
    victim = sorted(set(index["weight_map"].values()))[1]
    (sharded / victim).unlink()
    with pytest.raises(FileNotFoundError) as info:
        qw.load_pretrained(sharded)
    assert victim in str(info.value) and "\n" not in str(info.value)

    (sharded / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        qw.load_pretrained(sharded)


def _copy(saved, tmp_path):
    import shutil

    target = tmp_path / "copy"
    shutil.copytree(saved[2], target)
    return target


@pytest.mark.parametrize("text, named", [
    ("{ not json", "is not valid JSON"),
    ("[1, 2]", "not the model's settings"),
])
def test_a_bad_config_json_is_named(saved, tmp_path, text, named):
    path = _copy(saved, tmp_path)
    (path / "config.json").write_text(text)
    with pytest.raises(qw.ConversionError, match=named) as info:
        qw.load_pretrained(path)
    assert str(path / "config.json") in str(info.value)


def test_a_truncated_safetensors_file_is_named(saved, tmp_path):
    path = _copy(saved, tmp_path)
    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(qw.ConversionError, match="truncated or corrupt") as info:
        qw.load_pretrained(path)
    assert str(weights) in str(info.value)


@pytest.mark.parametrize("bad, named", [
    (lambda t: t.at[0].set(np.nan), "1 non-finite values"),
    (lambda t: t.astype(np.int32), "dtype int32, not a floating-point weight"),
])
def test_nan_or_integer_weights_are_refused_naming_tensor_and_file(saved, tmp_path, bad, named):
    from safetensors.flax import load_file, save_file

    path = _copy(saved, tmp_path)
    tensors = load_file(str(path / "model.safetensors"))
    tensors["model.norm.weight"] = bad(tensors["model.norm.weight"])
    save_file(tensors, str(path / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(qw.ConversionError, match=named) as info:
        qw.load_pretrained(path)
    assert "model.norm.weight" in str(info.value) and str(path / "model.safetensors") in str(info.value)
