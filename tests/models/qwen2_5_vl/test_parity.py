"""Parity of the Flax Qwen2.5-VL with transformers on random weights saved by `save_pretrained`."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import transformers

from anchorvla_jax.models import qwen2_5_vl as q
from anchorvla_jax.models.layers import StackOptions
from anchorvla_jax.weights import qwen2_5_vl as qw

FP32_TOL = 1e-4
BF16_TOL = 2e-2


def rel_err(ours, theirs, mask=None):
    ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
    if mask is not None:
        ours, theirs = ours[mask], theirs[mask]
    return np.abs(ours - theirs).max() / np.abs(theirs).max()


def make_hf_checkpoint(config: q.Config, path, seed: int, weight_std: float = 0.15, norm_std: float = 0.2):
    """A transformers model with random weights, saved with `save_pretrained`.

    The default scale is wider than transformers' init (0.02), so attention is far from uniform and
    every path matters for fp32 parity. Such a network is chaotic (it amplifies any perturbation
    layer after layer), so the bf16 test uses a scale closer to a trained network's."""
    torch.manual_seed(seed)
    hf_config = transformers.Qwen2_5_VLConfig(**config.to_hf_dict())
    hf_config._attn_implementation = "eager"
    model = transformers.Qwen2_5_VLForConditionalGeneration(hf_config).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            if (name.endswith("norm.weight") or "layernorm" in name or "norm1" in name or "norm2" in name
                    or "ln_q" in name):
                p.copy_(1.0 + norm_std * torch.randn_like(p))
            else:
                p.copy_(weight_std * torch.randn_like(p))
    model.save_pretrained(path)
    return model


def hf_hidden(model, inputs):
    ids = torch.as_tensor(inputs["input_ids"], dtype=torch.long)
    kwargs = dict(input_ids=ids, attention_mask=torch.as_tensor(inputs["attention_mask"]))
    image_token = model.config.image_token_id
    kwargs["mm_token_type_ids"] = (ids == image_token).int()
    if "pixel_values" in inputs:
        kwargs["pixel_values"] = torch.as_tensor(inputs["pixel_values"])
        kwargs["image_grid_thw"] = torch.as_tensor(inputs["image_grid_thw"])
    with torch.no_grad():
        return model.model(**kwargs).last_hidden_state.numpy()


def hf_rope_index(model, inputs):
    ids = torch.as_tensor(inputs["input_ids"], dtype=torch.long)
    pos, deltas = model.model.get_rope_index(
        ids,
        mm_token_type_ids=(ids == model.config.image_token_id).int(),
        image_grid_thw=torch.as_tensor(inputs["image_grid_thw"]) if "image_grid_thw" in inputs else None,
        attention_mask=torch.as_tensor(inputs["attention_mask"]),
    )
    return pos.numpy(), deltas.numpy()


def build_inputs(config, instructions, image_shape, rng, prompt="anchor"):
    tok = q.ByteTokenizer(config.tokens)
    if prompt == "text":
        seqs = [tok.encode(f"<|im_start|>user\n{s}<|im_end|>") for s in instructions]
        return q.pad_batch(seqs, config.tokens.pad)
    proc = q.ImageProcessor()
    n_img = proc.num_image_tokens(*image_shape[:2])
    build = q.anchor_prompt_ids if prompt == "anchor" else q.vanilla_prompt_ids
    seqs = [build(tok, s, n_img) for s in instructions]
    images_per_sample = 2 if prompt == "anchor" else 1
    images = [rng.integers(0, 256, image_shape, dtype=np.uint8) for _ in range(len(instructions) * images_per_sample)]
    return {**q.pad_batch(seqs, config.tokens.pad), **proc(images)}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("qwen_tiny")
    config = q.Config.preset("tiny")
    hf_model = make_hf_checkpoint(config, path, seed=0)
    model, params = qw.load_pretrained(path)
    return {"path": path, "hf": hf_model, "model": model, "params": params}


CASES = {
    "text_only": dict(instructions=["pick up the spoon"], image_shape=None, prompt="text"),
    "one_image": dict(instructions=["put carrot on plate"], image_shape=(224, 224, 3), prompt="vanilla"),
    "two_images": dict(instructions=["put the spoon on the towel"], image_shape=(224, 224, 3), prompt="anchor"),
    "batch_right_padding": dict(
        instructions=["stack the green block on the yellow block", "put eggplant into yellow basket, carefully please"],
        image_shape=(112, 112, 3),
        prompt="anchor",
    ),
    "non_square": dict(instructions=["open the drawer"], image_shape=(224, 280, 3), prompt="anchor"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_hidden_states_and_positions_match_transformers(tiny, case):
    spec = CASES[case]
    rng = np.random.default_rng(hash(case) % 2**32)
    inputs = build_inputs(tiny["model"].config, spec["instructions"], spec["image_shape"], rng, spec["prompt"])
    theirs = hf_hidden(tiny["hf"], inputs)
    ours = tiny["model"].apply({"params": tiny["params"]}, **inputs)
    valid = inputs["attention_mask"].astype(bool)
    assert ours.shape == theirs.shape
    assert rel_err(ours, theirs, valid) <= FP32_TOL
    if "image_grid_thw" in inputs:
        pos_theirs, deltas_theirs = hf_rope_index(tiny["hf"], inputs)
        pos_ours, deltas_ours = tiny["model"].apply(
            {"params": tiny["params"]}, inputs["input_ids"], inputs["image_grid_thw"], inputs["attention_mask"],
            method=q.Qwen2_5_VLModel.position_ids,
        )
        np.testing.assert_array_equal(np.asarray(pos_ours), pos_theirs)
        np.testing.assert_array_equal(np.asarray(deltas_ours), deltas_theirs)


def test_rope_index_with_left_padding_and_mixed_image_sizes(tiny):
    """Positions for any mask and any mix of image sizes, beyond what the policy uses."""
    config = tiny["model"].config
    tok = q.ByteTokenizer(config.tokens)
    from anchorvla_jax.models.qwen2_5_vl.prompt import chat_prompt_ids

    ids_a = chat_prompt_ids(tok, "a <image> b <image> c", [4, 9])
    ids_b = chat_prompt_ids(tok, "only text here", [])
    length = max(len(ids_a), len(ids_b)) + 3
    input_ids = np.full((2, length), config.tokens.pad, np.int64)
    mask = np.zeros((2, length), np.int64)
    input_ids[0, 3 : 3 + len(ids_a)] = ids_a  # left and right padding around sample 0
    mask[0, 3 : 3 + len(ids_a)] = 1
    input_ids[1, : len(ids_b)] = ids_b
    mask[1, : len(ids_b)] = 1
    grids = np.array([[1, 4, 4], [1, 6, 6]])
    inputs = {"input_ids": input_ids, "attention_mask": mask, "image_grid_thw": grids}
    pos_theirs, deltas_theirs = hf_rope_index(tiny["hf"], inputs)
    pos_ours, deltas_ours = jax.jit(
        lambda i, m: q.get_rope_index(
            i, grids, image_token_id=config.tokens.image_pad, spatial_merge_size=2, attention_mask=m
        )
    )(input_ids, mask)
    np.testing.assert_array_equal(np.asarray(pos_ours), pos_theirs)
    np.testing.assert_array_equal(np.asarray(deltas_ours), deltas_theirs)


def test_bfloat16_compute_within_tolerance(tmp_path):
    config = q.Config.preset("tiny")
    hf_model = make_hf_checkpoint(config, tmp_path, seed=2, weight_std=0.05, norm_std=0.1)
    inputs = build_inputs(config, ["put the spoon on the towel"], (224, 224, 3), np.random.default_rng(3), "anchor")
    theirs = hf_hidden(hf_model, inputs)
    model, params = qw.load_pretrained(tmp_path, dtype="bfloat16", param_dtype="float32")
    ours = model.apply({"params": params}, **inputs)
    assert ours.dtype == jnp.bfloat16
    err = rel_err(ours.astype(jnp.float32), theirs, inputs["attention_mask"].astype(bool))
    assert err <= BF16_TOL, err


def test_real_3b_layer_pattern_scanned_and_rematerialised(tmp_path):
    """Tiny widths with the released depth pattern: 32 vision blocks (full attention at 7/15/23/31,
    window 112) and 36 decoder layers with 16/2 heads; run scanned with remat to cover that path."""
    config = q.Config.preset("tiny_3b_pattern")
    assert config.vision.fullatt_block_indexes == (7, 15, 23, 31) and config.vision.window_size == 112
    hf_model = make_hf_checkpoint(config, tmp_path, seed=1)
    model, params = qw.load_pretrained(
        tmp_path, vision_stack=StackOptions(scan=True, remat="full"), text_stack=StackOptions(scan=True, remat="dots")
    )
    assert params["language_model"]["layers"]["layers"]["q_proj"]["kernel"].shape[0] == 36
    inputs = build_inputs(config, ["put carrot on plate"], (224, 224, 3), np.random.default_rng(5), "anchor")
    theirs = hf_hidden(hf_model, inputs)
    ours = jax.jit(
        lambda p, i, m, pv: model.apply(
            {"params": p}, input_ids=i, attention_mask=m, pixel_values=pv, image_grid_thw=inputs["image_grid_thw"]
        )
    )(params, inputs["input_ids"], inputs["attention_mask"], inputs["pixel_values"])
    assert rel_err(ours, theirs, inputs["attention_mask"].astype(bool)) <= FP32_TOL


def test_export_loads_in_transformers_with_the_same_outputs(tiny, tmp_path):
    config = tiny["model"].config
    qw.save_pretrained(tiny["params"], config, tmp_path, max_shard_bytes=200_000)  # force several shards
    assert (tmp_path / "model.safetensors.index.json").exists()
    reloaded = transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tmp_path, attn_implementation="eager"
    ).eval()
    inputs = build_inputs(config, ["put the spoon on the towel"], (112, 112, 3), np.random.default_rng(7), "anchor")
    np.testing.assert_allclose(hf_hidden(reloaded, inputs), hf_hidden(tiny["hf"], inputs), rtol=0, atol=1e-5)
    # and our own loader reads the sharded export back to the same tree
    _, params = qw.load_pretrained(tmp_path)
    jax.tree_util.tree_map(np.testing.assert_array_equal, params, tiny["params"])
