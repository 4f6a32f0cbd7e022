"""Which tokenizer a run uses (`training.prompts.tokenizer_for`), the derived prompt length of every full-size
config, and the truncation guard of training."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest

from anchorvla_jax.models.policy_inputs import PromptBuilder
from anchorvla_jax.models.qwen2_5_vl import prompt as qprompt
from anchorvla_jax.sim.tasks import INSTRUCTIONS
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import prompts as prompts_lib

ROOT = pathlib.Path(__file__).resolve().parents[2]
FULL_SIZE = sorted(p for p in (ROOT / "configs").glob("*.py") if not p.name.startswith(("sim_", "_")))  # Qwen-sized


def _config(**values):
    c = config_lib.base_config()
    for key, value in values.items():
        target = c
        *parents, leaf = key.split(".")
        for p in parents:
            target = target[p]
        target[leaf] = value
    return c


def test_the_config_chooses_the_tokenizer_and_pretrained_weights_refuse_bytes(qwen_tokenizer_dir, tmp_path):
    qwen = str(qwen_tokenizer_dir)
    assert isinstance(prompts_lib.tokenizer_for(_config()), qprompt.ByteTokenizer)  # random initialisation
    for values in ({"init.vlm_path": qwen}, {"tokenizer": qwen}):  # the weights' own directory, or one named
        tokenizer = prompts_lib.tokenizer_for(_config(**values))
        assert isinstance(tokenizer, qprompt.HFTokenizer) and tokenizer.encode("system") == [8948]
    with pytest.raises(prompts_lib.TokenizerMismatchError, match="byte tokenizer"):
        prompts_lib.tokenizer_for(_config(**{"init.vlm_path": qwen, "tokenizer": "byte"}))
    weights_only = tmp_path / "Qwen2.5-VL-weights-only"
    weights_only.mkdir()
    hint = r"python -m anchorvla_jax\.weights\.qwen_tokenizer --out .*weights-only"
    with pytest.raises(FileNotFoundError, match=hint):
        prompts_lib.tokenizer_for(_config(**{"init.vlm_path": str(weights_only)}))
    # Qwen's ids do not fit the tiny preset's 320-row embedding with its remapped special tokens
    expected = r"<\|image_pad\|> is 151655 \(the model expects 262\)"
    with pytest.raises(prompts_lib.TokenizerMismatchError, match=expected):
        prompts_lib.tokenizer_for(_config(**{"tokenizer": qwen, "model.vlm.preset": "tiny"}))


@pytest.mark.parametrize("tokenizer", ["qwen", "byte"])
def test_full_size_configs_cut_no_bridge_or_simplerenv_instruction(qwen_tokenizer_dir, bridge_debug_instructions,
                                                                    tokenizer):
    """Every full-size config, with Qwen's tokenizer (pretrained) or the byte tokenizer (random init): the derived
    prompt length holds every instruction whole, and the 4-view anchor formats start (they needed 365 of 256)."""
    lengths = {}
    for path in FULL_SIZE:
        c = config_lib.from_file(path)
        for key in ("checkpoint_path",) + config_lib.COMPONENT_INIT_KEYS:
            c.init[key] = ""
        c.tokenizer = str(qwen_tokenizer_dir) if tokenizer == "qwen" else "byte"
        derived = c.model.prompt_length == 0  # a recipe may fix its length (xLerobot: long free-text instructions)
        policy = prompts_lib.resolve_prompt_length(c, config_lib.validate(c), text := prompts_lib.tokenizer_for(c),
                                                   bridge_debug_instructions)
        prompts = PromptBuilder(policy, text)
        prompts(bridge_debug_instructions + list(INSTRUCTIONS))
        assert prompts.truncated == 0, (path.name, prompts.describe_truncation())
        assert c.model.prompt_length == policy.prompt_length and policy.prompt_length % 16 == 0
        longest = max(len(text.encode(t)) for t in bridge_debug_instructions + list(INSTRUCTIONS))
        assert not derived or policy.prompt_length - 16 < prompts.template_length + longest
        lengths[path.stem] = policy.prompt_length
    if tokenizer == "qwen":  # 2 images: 164 template and image tokens + 9 for the longest instruction; 4: 296 + 9
        assert lengths["bridge_anchor4d"] == 176 and lengths["bridge_vanilla"] == 112
        assert lengths["ablation_anchor_previous_3"] == lengths["ablation_anchor_stride_20"] == 320


def test_training_reads_the_directory_tokenizer_and_records_it(qwen_tokenizer_dir, store_dir, tmp_root,
                                                                transformers_prompt_ids):
    """`setup.build` on the pretrained path (nothing compiled): the batches' ids are transformers' ids, the
    checkpoint meta records the tokenizer, the run keeps a copy of it, and the prompt length is derived."""
    import _tiny

    from anchorvla_jax.training import setup

    workdir = tmp_root / "pretrained_prompts"
    c = _tiny.tiny_config(str(workdir), store_dir, **{"model.vlm.preset": "tiny_qwen_vocab", "model.prompt_length": 0,
                                                      "init.vlm_path": str(qwen_tokenizer_dir)})
    train_setup, _ = setup.build(c)
    host = next(train_setup.batches)
    device = train_setup.to_device(host)
    hf = qprompt.HFTokenizer(qwen_tokenizer_dir).transformers_tokenizer
    policy = config_lib.policy_config(c.model)
    for row, instruction in enumerate(host["instruction"]):
        ids = np.asarray(device["input_ids"][row])[np.asarray(device["attention_mask"][row]).astype(bool)]
        assert ids.tolist() == transformers_prompt_ids(hf, policy, str(instruction))
    assert train_setup.meta["tokenizer"] == prompts_lib.tokenizer_for(c).identity()
    # 32 template + 2 x 6 image tokens + 5 for "synthetic task k", rounded up to 16
    assert train_setup.meta["config"]["model"]["prompt_length"] == c.model.prompt_length == 64
    assert prompts_lib.load_tokenizer_directory(workdir / "tokenizer", policy).identity()["fingerprint"] == \
        train_setup.meta["tokenizer"]["fingerprint"]
    assert train_setup.host_metrics() == {"prompt_truncated": 0, "prompt_truncated_total": 0}


def test_cut_instructions_are_counted_and_stop_training(store_dir, tmp_root):
    import _tiny

    from anchorvla_jax.training import setup

    template = PromptBuilder(config_lib.policy_config(_tiny.tiny_config("w", store_dir).model)).template_length
    tight = {"model.prompt_length": template + 4}  # "synthetic task k" is 16 bytes
    lenient, _ = setup.build(_tiny.tiny_config(str(tmp_root / "cut_ok"), store_dir, **tight,
                                               **{"train.max_truncated_fraction": 1.0}))
    lenient.to_device(next(lenient.batches))
    assert lenient.host_metrics() == {"prompt_truncated": 8, "prompt_truncated_total": 8}
    assert lenient.host_metrics()["prompt_truncated"] == 0  # per record: since the previous one
    strict, _ = setup.build(_tiny.tiny_config(str(tmp_root / "cut_stop"), store_dir, **tight))
    expected = r"8 of the 8 samples .*'synthetic task \d': 16 tokens, room for 4"
    with pytest.raises(prompts_lib.PromptTruncationError, match=expected):
        strict.to_device(next(strict.batches))


def test_every_logged_step_records_the_cut_count(reference_run):
    records = [json.loads(line) for line in (reference_run["workdir"] / "metrics.jsonl").read_text().splitlines()]
    assert records and all(r["prompt_truncated"] == 0 and r["prompt_truncated_total"] == 0 for r in records)
