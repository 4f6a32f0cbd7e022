"""The pretrained path as a user runs it: a (tiny) Qwen2.5-VL directory saved by `save_pretrained` plus the
tokenizer built from `qwen.tiktoken`, `configs/bridge_anchor4d.py` with tiny sizes, `init.vlm_path` on that
directory and the BridgeData V2 debug fixture as data, through train.py's config flags and `run.train`, then
eval.py's code path on the checkpoint: the prompts the policy reads are transformers' ids, nothing is cut, and
another tokenizer is refused."""

from __future__ import annotations

import io
import json
import pathlib

import jax
import numpy as np
import pytest
from absl import flags
from ml_collections import config_flags

from anchorvla_jax.evaluation import cli
from anchorvla_jax.sim import tasks

ROOT = pathlib.Path(__file__).resolve().parents[2]
# tiny sizes for configs/bridge_anchor4d.py, with the released vocabulary so that Qwen's tokenizer drives it
TINY = [
    "--config.model.vlm.preset=tiny_qwen_vocab", "--config.model.vlm.scan=False", "--config.model.vlm.remat=none",
    "--config.model.dtype=float32", "--config.model.attention_impl=xla", "--config.model.image_size=56",
    "--config.model.spatial_encoder.dim=32", "--config.model.spatial_encoder.depth=2",
    "--config.model.spatial_encoder.num_heads=2", "--config.model.spatial_encoder.intermediate_layers=(0, 1)",
    "--config.model.spatial_encoder.scan=False", "--config.model.spatial_encoder.remat=none",
    "--config.model.fusion.hidden_dim=64", "--config.model.fusion.combine_out_dim=64",
    "--config.model.head.size=Ti", "--config.model.head.depth=2", "--config.model.head.width=32",
    "--config.model.head.num_heads=2", "--config.model.diffusion.num_inference_steps=3",
    "--config.init.scaledp_path=", "--config.init.any4d_path=",
    "--config.data.augment=False", "--config.data.num_threads=1", "--config.data.prefetch_batches=1",
    "--config.train.total_steps=2", "--config.train.global_batch_size=2", "--config.train.log_every=1",
    "--config.train.checkpoint_every=2", "--config.train.async_checkpoints=False",
    "--config.train.progress_bar=False", "--config.train.tensorboard=False",
]


def train_py_config(argv: list[str]):
    """argv parsed exactly as train.py defines its config flag."""
    argv = ["train.py", *argv]
    values = flags.FlagValues()
    holder = config_flags.DEFINE_config_file("config", None, "experiment config", flag_values=values,
                                             lock_config=True, sys_argv=argv)
    values(argv)
    return holder.value


@pytest.fixture(scope="module")
def pretrained_run(tmp_path_factory, qwen_tokenizer_dir, bridge_debug_dir):
    from anchorvla_jax.data import convert
    from anchorvla_jax.models import qwen2_5_vl as qwen
    from anchorvla_jax.models.qwen2_5_vl.model import init_params
    from anchorvla_jax.training.run import train
    from anchorvla_jax.weights import qwen2_5_vl as qw
    from anchorvla_jax.weights import qwen_tokenizer

    root = tmp_path_factory.mktemp("pretrained_path")
    vlm_dir = root / "tiny-Qwen2.5-VL"
    config = qwen.Config.preset("tiny_qwen_vocab")
    qw.save_pretrained(init_params(config, jax.random.PRNGKey(0)), config, vlm_dir)
    qwen_tokenizer.build(vlm_dir, qwen_tokenizer.default_ranks_path())
    store = root / "bridge_store"
    convert.convert_dataset(bridge_debug_dir, store, convert.ConvertOptions(cameras=("image_0",)), progress=False)
    workdir = root / "workdir"
    c = train_py_config(["--config", str(ROOT / "configs/bridge_anchor4d.py"), *TINY,
                         f"--config.init.vlm_path={vlm_dir}", f"--config.data.datasets[0].store_dir={store}",
                         f"--config.train.workdir={workdir}"])
    summary = train(c)
    return {"vlm_dir": vlm_dir, "workdir": workdir, "summary": summary, "store": store}


def test_train_then_eval_feed_the_model_transformers_ids(pretrained_run, eval_env, tmp_path, transformers_prompt_ids):
    from transformers import AutoTokenizer

    from anchorvla_jax.data.store import FrameStore
    from anchorvla_jax.models.policy_inputs import PromptBuilder
    from anchorvla_jax.models.qwen2_5_vl.prompt import HFTokenizer

    workdir, vlm_dir = pretrained_run["workdir"], pretrained_run["vlm_dir"]
    assert pretrained_run["summary"]["end_step"] == 2
    saved = json.loads((workdir / "config.json").read_text())
    hf = AutoTokenizer.from_pretrained(str(vlm_dir), local_files_only=True)
    # the run copied its tokenizer next to its checkpoints, and every record has the cut count
    assert (workdir / "tokenizer" / "tokenizer.json").exists()
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert [r["prompt_truncated"] for r in records] == [0, 0] and records[-1]["prompt_truncated_total"] == 0
    # the derived prompt length holds the longest Bridge (and SimplerEnv) instruction, rounded up to 16
    args = cli.parse_args(["--checkpoint", str(workdir), "--tasks", "all", "--episodes", "1", "--seeds", "0",
                           "--no-progress", "--output", str(tmp_path / "results.json")])
    policy = cli.build_policy(args)
    config = policy.config
    texts = FrameStore(pretrained_run["store"]).sample_instructions() + list(tasks.INSTRUCTIONS)
    longest = max(len(hf(t, add_special_tokens=False)["input_ids"]) for t in texts)
    derived = -(-(policy.policy.prompts.template_length + longest) // 16) * 16
    assert config.prompt_length == saved["model"]["prompt_length"] == derived
    # training's prompts (a Bridge batch through the run's tokenizer) and evaluation's are transformers' ids
    train_prompts = PromptBuilder(config, HFTokenizer(vlm_dir, config.vlm.tokens))
    for name, prompts, instructions in (("train", train_prompts, texts), ("eval", None, list(tasks.INSTRUCTIONS))):
        if prompts is None:
            memory = policy.initial_memory(np.arange(tasks.NUM_TASKS), jax.random.split(jax.random.PRNGKey(0), 4))
            ids, mask = np.asarray(memory["input_ids"]), np.asarray(memory["attention_mask"])
        else:
            batch = prompts(instructions)
            ids, mask = batch["input_ids"], batch["attention_mask"]
        for row, instruction in enumerate(instructions):
            expected = transformers_prompt_ids(hf, config, instruction)
            assert ids[row][mask[row].astype(bool)].tolist() == expected, (name, instruction)
    results = cli.run_evaluation(args, out=io.StringIO(), env=eval_env, policy=policy)
    described = json.loads((tmp_path / "results.json").read_text())["settings"]["policy"]
    assert described["prompt_truncated"] == 0 and described["truncated_instructions"] == []
    assert described["tokenizer"]["kind"] == "huggingface"
    assert described["tokenizer"]["fingerprint"] == HFTokenizer(vlm_dir).identity()["fingerprint"]
    assert len(results["episodes"]) == tasks.NUM_TASKS


def test_the_checkpoint_refuses_another_tokenizer(pretrained_run, tiny_checkpoint, tmp_path):
    from anchorvla_jax.evaluation.model_runtime import PolicyRuntime
    from anchorvla_jax.training.prompts import TokenizerMismatchError

    with pytest.raises(TokenizerMismatchError, match="was trained with the tokenizer of"):
        PolicyRuntime.from_checkpoint(pretrained_run["workdir"], tokenizer="byte")
    # the byte-tokenizer checkpoint of the other tests, offered Qwen's tokenizer
    with pytest.raises(TokenizerMismatchError):
        qwen = str(pretrained_run["vlm_dir"])
        cli.build_policy(cli.parse_args(["--checkpoint", str(tiny_checkpoint), "--tokenizer", qwen]))
    # a copy of the run whose tokenizer was edited (two tokens' ids swapped) is refused
    import shutil

    moved = tmp_path / "workdir"
    shutil.copytree(pretrained_run["workdir"] / "checkpoints", moved / "checkpoints")
    shutil.copytree(pretrained_run["workdir"] / "tokenizer", moved / "tokenizer")
    tokenizer_file = moved / "tokenizer" / "tokenizer.json"
    edited = json.loads(tokenizer_file.read_text())
    vocab = edited["model"]["vocab"]
    vocab["\u0120spoon"], vocab["\u0120towel"] = vocab["\u0120towel"], vocab["\u0120spoon"]
    tokenizer_file.write_text(json.dumps(edited))
    with pytest.raises(TokenizerMismatchError, match="fingerprint"):
        PolicyRuntime.from_checkpoint(moved)


def test_an_export_carries_the_tokenizer(pretrained_run, tmp_path):
    from anchorvla_jax.inference.policy import Policy

    policy = Policy.from_checkpoint(pretrained_run["workdir"])
    exported = Policy.from_pretrained(policy.export(tmp_path / "export"))
    assert exported.prompts.tokenizer.identity()["fingerprint"] == policy.prompts.tokenizer.identity()["fingerprint"]
    np.testing.assert_array_equal(exported.prompts(tasks.INSTRUCTIONS)["input_ids"],
                                  policy.prompts(tasks.INSTRUCTIONS)["input_ids"])
