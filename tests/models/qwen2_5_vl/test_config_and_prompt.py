"""Configs, parameter count of the 3B model (abstract, nothing allocated), prompts and tokenizers."""

from __future__ import annotations

import numpy as np
import pytest

from anchorvla_jax.models import qwen2_5_vl as q
from anchorvla_jax.models.layers import count_params
from anchorvla_jax.models.qwen2_5_vl.model import abstract_params


def test_3b_parameter_count_from_eval_shape():
    params = abstract_params(q.Config.preset("3b"), boxed=True)
    total = count_params(params)
    assert abs(total - 3.755e9) / 3.755e9 < 0.005, total
    vision = count_params(params["visual"])
    assert abs(vision - 668.7e6) / 668.7e6 < 0.005, vision


def test_3b_parameters_carry_logical_axis_names():
    params = abstract_params(q.Config.preset("3b"), boxed=True)
    qkv = params["language_model"]["layers"]["layers_0"]["q_proj"]["kernel"]
    assert qkv.names == ("embed", "heads")
    assert params["language_model"]["embed_tokens"]["embedding"].names == ("vocab", "embed")


def test_hf_config_round_trip_and_released_flat_layout():
    config = q.Config.preset("3b")
    assert q.Config.from_hf_dict(config.to_hf_dict()).text == config.text
    released = {  # the layout of the released config.json (text fields at the top level)
        "model_type": "qwen2_5_vl", "hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36,
        "num_attention_heads": 16, "num_key_value_heads": 2, "rms_norm_eps": 1e-6, "rope_theta": 1000000.0,
        "vocab_size": 151936, "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]},
        "image_token_id": 151655, "vision_start_token_id": 151652, "vision_end_token_id": 151653,
        "vision_config": {"depth": 32, "hidden_size": 1280, "intermediate_size": 3420, "num_heads": 16, "in_chans": 3,
                          "out_hidden_size": 2048, "window_size": 112, "fullatt_block_indexes": [7, 15, 23, 31]},
    }
    parsed = q.Config.from_hf_dict(released)
    assert parsed.text == config.text and parsed.vision == config.vision and parsed.tokens == config.tokens


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown Qwen2.5-VL preset 'huge'"):
        q.Config.preset("huge")


def test_anchor_prompt_layout_with_real_ids():
    tok = q.ByteTokenizer(q.TokenIds())
    ids = q.anchor_prompt_ids(tok, "put carrot on plate", tokens_per_image=64)
    t = q.TokenIds()
    assert ids[0] == t.im_start and ids[-2:] == [151679, 151645]
    starts = [i for i, x in enumerate(ids) if x == t.vision_start]
    ends = [i for i, x in enumerate(ids) if x == t.vision_end]
    assert len(starts) == 2 and len(ends) == 2
    for s, e in zip(starts, ends):
        assert e - s - 1 == 64 and all(x == t.image_pad for x in ids[s + 1 : e])
    text = tok.decode(ids)
    assert text.startswith("<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
                           "<|im_start|>user\ngiving initial state <|vision_start|>")
    assert "<|vision_end|>, and current state <|vision_start|>" in text
    assert text.endswith("<|vision_end|>\nput carrot on plate<|im_end|>\n"
                         "<|im_start|>assistant\n<|id_151679|><|im_end|>")
    vanilla = q.vanilla_prompt_ids(tok, "put carrot on plate")
    assert vanilla.count(t.vision_start) == 1 and vanilla.count(t.image_pad) == 64


def test_pad_batch_right_pads_to_a_multiple_and_rejects_overflow():
    out = q.pad_batch([[5, 6, 7], [5]], pad_id=0)
    assert out["input_ids"].shape == (2, 8)
    np.testing.assert_array_equal(out["attention_mask"].sum(1), [3, 1])
    with pytest.raises(ValueError, match="more than the fixed length 2"):
        q.pad_batch([[1, 2, 3]], pad_id=0, length=2)


def test_image_processor_matches_transformers_exactly():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    rng = np.random.default_rng(0)
    ours, theirs = q.ImageProcessor(), Qwen2VLImageProcessorPil()
    for shape in [(224, 224, 3), (224, 280, 3), (100, 130, 3), (480, 640, 3)]:
        images = [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(2)]
        a, b = theirs(images=images, return_tensors="np"), ours(images)
        np.testing.assert_array_equal(b["image_grid_thw"], a["image_grid_thw"])
        np.testing.assert_allclose(b["pixel_values"], a["pixel_values"], rtol=0, atol=1e-6)
    assert ours.num_image_tokens(224, 224) == 64
    with pytest.raises(ValueError, match="uint8"):
        ours([np.zeros((28, 28, 3), np.float32)])


def test_on_device_patchify_equals_the_host_processor():
    import jax

    from anchorvla_jax.models.qwen2_5_vl.processing import pixel_values_from_uint8

    rng = np.random.default_rng(1)
    images = rng.integers(0, 256, (3, 56, 84, 3), dtype=np.uint8)
    host = q.ImageProcessor()(list(images))["pixel_values"]
    device = np.asarray(jax.jit(pixel_values_from_uint8)(images))
    np.testing.assert_allclose(device, host, rtol=0, atol=2e-6)
