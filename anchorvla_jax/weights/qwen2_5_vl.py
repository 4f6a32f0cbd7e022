"""Hugging Face Qwen2.5-VL checkpoints <-> Flax parameters.

    from anchorvla_jax.weights import qwen2_5_vl
    model, params = qwen2_5_vl.load_pretrained("/path/to/Qwen2.5-VL-3B-Instruct", dtype="bfloat16")
    hidden = model.apply({"params": params}, input_ids=..., attention_mask=..., pixel_values=..., image_grid_thw=...)
    qwen2_5_vl.save_pretrained(params, model.config, "/path/to/export")   # transformers can load it

Reads a local directory only (config.json plus model.safetensors, or a sharded safetensors index);
nothing is downloaded. Every expected tensor is checked by name and shape, and a mismatch lists all
missing, unexpected and mis-shaped names at once.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from typing import Callable

import jax.numpy as jnp
import numpy as np

from anchorvla_jax.models import layers
from anchorvla_jax.models.qwen2_5_vl import Config, Qwen2_5_VLModel
from anchorvla_jax.models.qwen2_5_vl.model import abstract_params
from anchorvla_jax.weights.common import ConversionError, stack_scanned_layers, unstack_scanned_layers

# The released checkpoint stores `visual.*` and `model.*`; transformers 5 modules call them
# `model.visual.*` and `model.language_model.*`. Both spellings are accepted on load.
_PREFIX_ALIASES = (("model.visual.", "visual."), ("model.language_model.", "model."))


class CheckpointMismatchError(ConversionError):
    """The checkpoint's tensors do not match the model configuration (one error type for every converter)."""

    def __init__(self, where: str, missing: list[str], unexpected: list[str], misshaped: list[str]):
        self.missing, self.unexpected, self.misshaped = missing, unexpected, misshaped

        def block(title, names):
            if not names:
                return ""
            shown = "\n    ".join(names[:50])
            more = f"\n    ... and {len(names) - 50} more" if len(names) > 50 else ""
            return f"\n  {title} ({len(names)}):\n    {shown}{more}"

        super().__init__(
            f"checkpoint {where} does not match the model configuration:"
            + block("missing", missing)
            + block("unexpected", unexpected)
            + block("mis-shaped (name: checkpoint shape -> expected shape)", misshaped)
            + "\n  Check that config.json belongs to these weights, or pass the matching config."
        )


@dataclasses.dataclass(frozen=True)
class _Rule:
    """One Flax leaf <- one Hugging Face tensor, with the layout change between them."""

    flax_name: str
    hf_name: str
    to_flax: Callable[[np.ndarray], np.ndarray]
    to_hf: Callable[[np.ndarray], np.ndarray]


def _linear(flax_prefix: str, hf_prefix: str, bias: bool = True) -> list[_Rule]:
    rules = [_Rule(f"{flax_prefix}/kernel", f"{hf_prefix}.weight", lambda w: w.T, lambda k: k.T)]
    if bias:
        rules.append(_Rule(f"{flax_prefix}/bias", f"{hf_prefix}.bias", lambda b: b, lambda b: b))
    return rules


def _norm(flax_prefix: str, hf_prefix: str) -> list[_Rule]:
    return [_Rule(f"{flax_prefix}/scale", f"{hf_prefix}.weight", lambda w: w, lambda w: w)]


def conversion_rules(config: Config) -> list[_Rule]:
    """Every parameter of the (unscanned) Flax model with its Hugging Face name."""
    v, t = config.vision, config.text
    out_channels = v.hidden_size
    patch_shape = (out_channels, v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size)
    rules = [
        _Rule(
            "visual/patch_embed/kernel",
            "visual.patch_embed.proj.weight",
            lambda w: w.reshape(w.shape[0], -1).T,  # Conv3d with kernel = stride is a Dense on 1176 values
            lambda k: k.T.reshape(patch_shape),
        )
    ]
    for i in range(v.depth):
        f, h = f"visual/blocks/layers_{i}", f"visual.blocks.{i}"
        rules += _norm(f"{f}/norm1", f"{h}.norm1") + _norm(f"{f}/norm2", f"{h}.norm2")
        rules += _linear(f"{f}/qkv", f"{h}.attn.qkv") + _linear(f"{f}/proj", f"{h}.attn.proj")
        for p in ("gate_proj", "up_proj", "down_proj"):
            rules += _linear(f"{f}/mlp/{p}", f"{h}.mlp.{p}")
    rules += _norm("visual/merger/ln_q", "visual.merger.ln_q")
    rules += (
        _linear("visual/merger/mlp_0", "visual.merger.mlp.0") + _linear("visual/merger/mlp_2", "visual.merger.mlp.2")
    )
    rules.append(_Rule("language_model/embed_tokens/embedding", "model.embed_tokens.weight", lambda w: w, lambda w: w))
    for i in range(t.num_hidden_layers):
        f, h = f"language_model/layers/layers_{i}", f"model.layers.{i}"
        rules += _norm(f"{f}/input_layernorm", f"{h}.input_layernorm")
        rules += _norm(f"{f}/post_attention_layernorm", f"{h}.post_attention_layernorm")
        for p in ("q_proj", "k_proj", "v_proj"):
            rules += _linear(f"{f}/{p}", f"{h}.self_attn.{p}")
        rules += _linear(f"{f}/o_proj", f"{h}.self_attn.o_proj", bias=False)
        for p in ("gate_proj", "up_proj", "down_proj"):
            rules += _linear(f"{f}/mlp/{p}", f"{h}.mlp.{p}", bias=False)
    rules += _norm("language_model/norm", "model.norm")
    return rules


def _canonical_hf_name(name: str) -> str:
    for long, short in _PREFIX_ALIASES:
        if name.startswith(long):
            return short + name[len(long) :]
    return name


# ------------------------------------------------------------------------------------------ reading


def read_config(path: str | os.PathLike) -> Config:
    path = pathlib.Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"Qwen2.5-VL checkpoint directory {path} does not exist")
    config_file = path / "config.json"
    if not config_file.exists():
        raise FileNotFoundError(f"{config_file} is missing: a Hugging Face checkpoint directory holds config.json")
    try:
        values = json.loads(config_file.read_text())
    except (ValueError, UnicodeDecodeError) as error:
        raise ConversionError(f"{config_file} is not valid JSON ({error}): restore it from the checkpoint's "
                              "release") from None
    if not isinstance(values, dict):
        raise ConversionError(f"{config_file} holds a {type(values).__name__}, not the model's settings (a JSON "
                              "object)")
    try:
        return Config.from_hf_dict(values)
    except (TypeError, ValueError, KeyError) as error:
        raise ConversionError(f"{config_file} does not describe a Qwen2.5-VL model ({type(error).__name__}: "
                              f"{error})") from error


def safetensors_files(path: str | os.PathLike) -> list[pathlib.Path]:
    """The safetensors files of a checkpoint directory, checking that every shard of an index exists."""
    path = pathlib.Path(path)
    index = path / "model.safetensors.index.json"
    if index.exists():
        try:
            weight_map = json.loads(index.read_text())["weight_map"]
        except (ValueError, KeyError, TypeError) as error:
            raise ConversionError(f"{index} is not a safetensors index (a JSON object with a 'weight_map'): "
                                  f"{type(error).__name__}: {error}") from None
        files = sorted(set(weight_map.values()))
        missing = [name for name in files if not (path / name).exists()]
        if missing:
            raise FileNotFoundError(f"shard(s) {', '.join(missing)} listed in {index} are missing from {path}")
        return [path / name for name in files]
    single = path / "model.safetensors"
    if single.exists():
        return [single]
    raise FileNotFoundError(f"{path} holds neither model.safetensors nor model.safetensors.index.json")


def read_safetensors(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """All tensors of a checkpoint directory as numpy arrays (bfloat16 stays bfloat16, via ml_dtypes). A file that
    cannot be read, and a tensor that is not floating point or holds a NaN or an infinity, are errors naming the
    file (and the tensor): weights like that would load and train silently wrong."""
    from safetensors import safe_open

    tensors = {}
    for file in safetensors_files(path):
        try:
            with safe_open(str(file), framework="flax") as f:
                for name in f.keys():
                    tensors[name] = np.asarray(f.get_tensor(name))
                    _check_weight(tensors[name], name, file)
        except ConversionError:
            raise
        except Exception as error:  # noqa: BLE001 - safetensors raises its own and OS errors for a bad file
            raise ConversionError(f"{file}: cannot read it as safetensors ({type(error).__name__}: {error}); the "
                                  "file is truncated or corrupt: download it again") from error
    return tensors


def _check_weight(tensor: np.ndarray, name: str, file: pathlib.Path) -> None:
    if not jnp.issubdtype(tensor.dtype, jnp.floating):  # jnp's test knows bfloat16
        raise ConversionError(f"{file}: tensor {name} has dtype {tensor.dtype}, not a floating-point weight: the file "
                              "is not a Qwen2.5-VL checkpoint or was written wrongly")
    flat = tensor.reshape(-1)
    chunk = 1 << 24  # a bounded temporary: the embedding alone has 311 M values
    bad = sum(int((~np.isfinite(flat[i:i + chunk])).sum()) for i in range(0, flat.size, chunk))
    if bad:
        raise ConversionError(f"{file}: tensor {name} holds {bad} non-finite values (NaN or inf) of {tensor.size}: "
                              "the checkpoint is damaged; download it again")


def hf_to_flax(tensors: dict[str, np.ndarray], config: Config, where: str = "(in memory)", param_dtype=None) -> dict:
    """Maps a Hugging Face state dict onto the Flax parameter tree of `config` (scanned or not)."""
    unscanned = config.replace(vision_stack=layers.StackOptions(), text_stack=layers.StackOptions())
    expected = layers.flatten_names(abstract_params(unscanned))
    by_name = {_canonical_hf_name(k): v for k, v in tensors.items()}
    flat, missing, misshaped = {}, [], []
    used = set()
    for rule in conversion_rules(unscanned):
        if rule.hf_name not in by_name:
            missing.append(rule.hf_name)
            continue
        used.add(rule.hf_name)
        value = rule.to_flax(by_name[rule.hf_name])
        want = tuple(expected[rule.flax_name].shape)
        if tuple(value.shape) != want:
            misshaped.append(f"{rule.hf_name}: {tuple(by_name[rule.hf_name].shape)} -> {want} (as {rule.flax_name})")
            continue
        flat[rule.flax_name] = value
    ignorable = {"lm_head.weight"} if config.tie_word_embeddings else set()
    unexpected = sorted(n for n in by_name if n not in used and n not in ignorable)
    if missing or unexpected or misshaped:
        raise CheckpointMismatchError(where, missing, unexpected, misshaped)
    dtype = layers.as_dtype(param_dtype or config.param_dtype)
    # Stacked on the host, then moved: the per-layer copies never reach the device.
    flat = stack_for_config({k: np.asarray(v).astype(dtype, copy=False) for k, v in flat.items()}, config)
    return layers.unflatten_names({k: jnp.asarray(v) for k, v in flat.items()})


def _scanned_stacks(config: Config) -> list[tuple[str, int]]:
    """(flat path prefix, number of layers) of every layer stack that `config` scans."""
    stacks = []
    if config.vision_stack.scan:
        stacks.append(("visual/blocks", config.vision.depth))
    if config.text_stack.scan:
        stacks.append(("language_model/layers", config.text.num_hidden_layers))
    return stacks


def stack_for_config(flat: dict, config: Config) -> dict:
    """Flat 'visual/blocks/layers_<i>/...' entries -> one stacked 'visual/blocks/layers/...' where the config scans."""
    for prefix, n in _scanned_stacks(config):
        flat = stack_scanned_layers(flat, prefix, n)
    return flat


def unstack_for_config(flat: dict, config: Config) -> dict:
    for prefix, n in _scanned_stacks(config):
        flat = unstack_scanned_layers(flat, prefix, n)
    return flat


def load_pretrained(
    path: str | os.PathLike, dtype: str = "float32", param_dtype: str | None = None, **config_overrides
) -> tuple[Qwen2_5_VLModel, dict]:
    """(model, params) from a local Hugging Face directory.

    `dtype` is the compute dtype; `param_dtype` defaults to `dtype`. `config_overrides` are Config
    fields such as `attention_impl="cudnn"` or `text_stack=StackOptions(scan=True, remat="full")`.
    """
    config = read_config(path).replace(dtype=dtype, param_dtype=param_dtype or dtype, **config_overrides)
    params = hf_to_flax(read_safetensors(path), config, where=str(path))
    return Qwen2_5_VLModel(config), params


# ------------------------------------------------------------------------------------------ writing


def flax_to_hf(params: dict, config: Config) -> dict[str, np.ndarray]:
    flat = unstack_for_config(layers.flatten_names(params), config)
    out = {}
    for rule in conversion_rules(config):
        out[rule.hf_name] = np.ascontiguousarray(rule.to_hf(np.asarray(flat[rule.flax_name])))
    return out


def save_pretrained(params: dict, config: Config, path: str | os.PathLike, max_shard_bytes: int = 4 << 30) -> None:
    """Writes config.json and safetensors (sharded with an index above `max_shard_bytes`) that
    transformers' `Qwen2_5_VLForConditionalGeneration.from_pretrained` loads."""
    from safetensors.flax import save_file

    path = pathlib.Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tensors = flax_to_hf(params, config)
    hf_config = config.to_hf_dict()
    hf_config["dtype"] = str(np.dtype(next(iter(tensors.values())).dtype)) if tensors else "float32"
    with open(path / "config.json", "w") as f:
        json.dump(hf_config, f, indent=2)
    shards, current, size = [], {}, 0
    for name, value in tensors.items():
        if current and size + value.nbytes > max_shard_bytes:
            shards.append(current)
            current, size = {}, 0
        current[name] = value
        size += value.nbytes
    shards.append(current)
    if len(shards) == 1:
        save_file(
            {k: jnp.asarray(v) for k, v in shards[0].items()},
            str(path / "model.safetensors"),
            metadata={"format": "pt"},
        )
        return
    weight_map = {}
    for i, shard in enumerate(shards):
        name = f"model-{i + 1:05d}-of-{len(shards):05d}.safetensors"
        save_file({k: jnp.asarray(v) for k, v in shard.items()}, str(path / name), metadata={"format": "pt"})
        weight_map.update({k: name for k in shard})
    total = sum(v.nbytes for v in tensors.values())
    with open(path / "model.safetensors.index.json", "w") as f:
        json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2)

