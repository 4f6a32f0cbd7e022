"""Which tokenizer a run's prompts go through, how long they are, and what stops a run that cuts instructions.

`tokenizer_for(config, checkpoint_dir=None)` is the one place a tokenizer is chosen; training, evaluation and
the benchmarks call it. `config.tokenizer` selects:

* `""` (default): the directory of `init.vlm_path` when pretrained Qwen weights are loaded; the tokenizer of
  `init.checkpoint_path`'s run when fine-tuning from one of our checkpoints; otherwise the byte tokenizer;
* `"byte"`: UTF-8 bytes plus the special tokens (`qwen2_5_vl.prompt.ByteTokenizer`), for randomly
  initialised models only: with `init.vlm_path` set it is an error;
* a directory: a Hugging Face tokenizer (tokenizer.json ...), loaded offline. Qwen's vocabulary alone
  becomes one with `python -m anchorvla_jax.weights.qwen_tokenizer --out DIR`.

Every checkpoint's `meta["tokenizer"]` records the identity (kind and a fingerprint of the vocabulary and of
the ids of a few probe texts) of the tokenizer that made its ids, and a Hugging Face tokenizer's files are
copied to `<workdir>/tokenizer/`. Evaluating, resuming or fine-tuning from a checkpoint loads that copy (or
the directory given instead) and refuses one with another fingerprint. Checkpoints from before this record
were all made with the byte tokenizer.
"""

from __future__ import annotations

import functools
import logging
import os
import pathlib
from typing import Iterable

import ml_collections

from anchorvla_jax.models.policy import PolicyConfig
from anchorvla_jax.models.policy_inputs import PromptBuilder, derive_prompt_length
from anchorvla_jax.models.qwen2_5_vl import prompt as qprompt
from anchorvla_jax.sim.tasks import INSTRUCTIONS
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training.checkpoint import read_meta, resolve_checkpoint_dir

log = logging.getLogger(__name__)

BYTE = "byte"
RUN_TOKENIZER_DIR = "tokenizer"  # <workdir>/tokenizer: the run's copy of a Hugging Face tokenizer
TOKENIZER_MARKERS = ("tokenizer.json", "tokenizer_config.json", "vocab.json")
BUILD_HINT = "python -m anchorvla_jax.weights.qwen_tokenizer --out DIR"


class TokenizerMismatchError(ValueError):
    """A checkpoint meets a tokenizer other than the one that produced its ids, or a tokenizer does not fit
    the model's vocabulary."""


def tokenizer_for(config: ml_collections.ConfigDict, checkpoint_dir: str | os.PathLike | None = None,
                  override: str | None = None) -> qprompt.Tokenizer:
    """The tokenizer of a run (see the module docstring). `checkpoint_dir` (a checkpoints/<step> directory):
    the tokenizer recorded by that checkpoint, checked. `override`: "byte" or a directory to use instead of
    the configured or recorded one (it is still checked against a checkpoint's record)."""

    policy = config_lib.policy_config(config.model)
    if checkpoint_dir is not None:
        return _checkpoint_tokenizer(pathlib.Path(checkpoint_dir), policy, override)
    choice = override or config.tokenizer
    where = "override" if override else "config.tokenizer"
    init = config.init
    if not choice:
        if init.vlm_path:
            choice, where = init.vlm_path, "init.vlm_path"
        elif init.checkpoint_path:
            return _checkpoint_tokenizer(_step_dir(init.checkpoint_path), policy, None)
        else:
            choice = BYTE
    if choice == BYTE:
        if init.vlm_path:
            raise TokenizerMismatchError(
                f"init.vlm_path {init.vlm_path!r} loads pretrained Qwen2.5-VL weights, but the tokenizer is the byte "
                "tokenizer: the model would read UTF-8 byte values as its token ids. Set --config.tokenizer= (the "
                f"weights' own tokenizer) or --config.tokenizer=/its/tokenizer_dir (build one with `{BUILD_HINT}`)")
        tokenizer = qprompt.ByteTokenizer(policy.vlm.tokens)
    else:
        tokenizer = load_tokenizer_directory(choice, policy, where)
    if init.checkpoint_path:  # fine-tuning continues the ids of the checkpoint's run
        step_dir = _step_dir(init.checkpoint_path)
        check_recorded(recorded_tokenizer(step_dir, policy), tokenizer, step_dir)
    return tokenizer


def load_tokenizer_directory(path: str | os.PathLike, policy: PolicyConfig,
                             where: str = "tokenizer") -> qprompt.HFTokenizer:
    """A Hugging Face tokenizer directory, checked against the model: its special tokens at the model's ids,
    every id inside the embedding."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{where}: tokenizer directory {path} does not exist")
    if not any((path / name).exists() for name in TOKENIZER_MARKERS):
        raise FileNotFoundError(
            f"{where}: {path} holds no tokenizer ({' / '.join(TOKENIZER_MARKERS)}). A Qwen2.5-VL directory without "
            f"its tokenizer gets one with `{BUILD_HINT.replace('DIR', str(path))}`; or point --config.tokenizer at "
            "another directory")
    tokenizer = _load_hf(str(path.resolve()), _stamp(path), policy.vlm.tokens)
    tokens, vocab_size = policy.vlm.tokens, policy.vlm.text.vocab_size
    wrong = []
    for text, name in qprompt.SPECIAL_TOKEN_NAMES.items():
        found = tokenizer.token_id(text)
        if found != getattr(tokens, name):
            wrong.append(f"{text} is {found} (the model expects {getattr(tokens, name)})")
    if wrong:
        raise TokenizerMismatchError(
            f"{where}: the tokenizer in {path} does not fit the model (model.vlm.preset uses other special-token ids; "
            "a tiny preset with Qwen's vocabulary is 'tiny_qwen_vocab'): " + "; ".join(wrong))
    if len(tokenizer) > vocab_size or tokens.action_start >= vocab_size:
        raise TokenizerMismatchError(
            f"{where}: the tokenizer in {path} has {len(tokenizer)} tokens (and the action-start id "
            f"{tokens.action_start}), but the model's embedding has {vocab_size} rows")
    return tokenizer


@functools.lru_cache(maxsize=8)
def _load_hf(path: str, stamp: tuple, tokens) -> qprompt.HFTokenizer:
    """One load per directory and file state: training, evaluation and the benchmarks ask for it repeatedly."""
    del stamp  # part of the cache key only
    return qprompt.HFTokenizer(path, tokens)


def _stamp(path: pathlib.Path) -> tuple:
    return tuple(sorted((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in path.iterdir() if p.is_file()))


def recorded_tokenizer(step_dir: pathlib.Path, policy: PolicyConfig) -> dict:
    """The tokenizer identity a checkpoint recorded (the byte tokenizer's for checkpoints older than the record)."""

    meta, _ = read_meta(step_dir)
    return meta.get("tokenizer") or qprompt.ByteTokenizer(policy.vlm.tokens).identity()


def check_recorded(recorded: dict, tokenizer: qprompt.Tokenizer, step_dir: pathlib.Path) -> None:
    have = tokenizer.identity()
    if have["fingerprint"] != recorded.get("fingerprint"):
        raise TokenizerMismatchError(
            f"checkpoint {step_dir} was trained with the {_describe(recorded)}, not the {_describe(have)}: its "
            "policy would read other token ids. Use the checkpoint's tokenizer (its run copied it to "
            f"<workdir>/{RUN_TOKENIZER_DIR}; eval.py --tokenizer DIR, --config.tokenizer=DIR), or a new workdir")


def write_run_tokenizer(tokenizer: qprompt.Tokenizer, workdir: str | os.PathLike) -> None:
    """Copies a Hugging Face tokenizer's files to `<workdir>/tokenizer/` (the byte tokenizer needs none)."""
    if isinstance(tokenizer, qprompt.HFTokenizer):
        target = pathlib.Path(workdir) / RUN_TOKENIZER_DIR
        if target.resolve() != pathlib.Path(tokenizer.path).resolve():
            target.mkdir(parents=True, exist_ok=True)
            tokenizer.save(target)


def resolve_prompt_length(config: ml_collections.ConfigDict, policy: PolicyConfig, tokenizer: qprompt.Tokenizer,
                          instructions: Iterable[str]) -> PolicyConfig:
    """`model.prompt_length` 0 becomes the length that holds the template, the images and the longest of
    `instructions` (and of the four SimplerEnv tasks' instructions, which the policy is evaluated on), rounded
    up to a multiple of 16; it is written into `config` so that checkpoints carry it. A set length is kept."""
    if config.model.prompt_length:
        return policy

    texts = sorted(set(instructions) | set(INSTRUCTIONS))
    length = derive_prompt_length(policy, tokenizer, texts)
    longest = max(texts, key=lambda t: len(tokenizer.encode(t)))
    log.info("model.prompt_length derived: %d tokens (the longest of %d instructions, %r, has %d tokens)",
             length, len(texts), longest, len(tokenizer.encode(longest)))
    config.model.prompt_length = length
    return policy.replace(prompt_length=length)


def policy_and_prompts(config: ml_collections.ConfigDict,
                       instructions: Iterable[str] = ()) -> tuple[PolicyConfig, PromptBuilder]:
    """The model config (prompt length resolved) and its prompt builder through the configured tokenizer: what
    benchmarks and tools that build prompts outside training use."""

    tokenizer = tokenizer_for(config)
    policy = resolve_prompt_length(config, config_lib.policy_config(config.model), tokenizer, instructions)
    return policy, PromptBuilder(policy, tokenizer)


class TruncationGuard:
    """Counts the samples whose instruction was cut, per logging window and in total, and stops the run with
    an error naming the instructions and their lengths once more than `max_fraction` of the samples seen so
    far were cut."""

    def __init__(self, prompts: PromptBuilder, max_fraction: float):
        self.prompts, self.max_fraction = prompts, max_fraction
        self.samples = self.total = self.window = 0

    def __call__(self, batch_size: int, before: int) -> None:
        cut = self.prompts.truncated - before
        self.samples += batch_size
        self.total += cut
        self.window += cut
        if self.total > self.max_fraction * self.samples:
            raise PromptTruncationError(
                f"{self.total} of the {self.samples} samples so far had their instruction cut to fit "
                f"model.prompt_length {self.prompts.config.prompt_length} (more than train.max_truncated_fraction "
                f"{self.max_fraction}): {self.prompts.describe_truncation()}. Set model.prompt_length=0 to derive "
                "the length from the data, or a larger length")

    def pop_metrics(self) -> dict:
        """What metrics.jsonl gets at each logged step: samples cut since the previous record, and in total."""
        out = {"prompt_truncated": self.window, "prompt_truncated_total": self.total}
        self.window = 0
        return out


class PromptTruncationError(RuntimeError):
    pass


def _step_dir(path: str | os.PathLike) -> pathlib.Path:

    return resolve_checkpoint_dir(path)


def _checkpoint_tokenizer(step_dir: pathlib.Path, policy: PolicyConfig, override: str | None) -> qprompt.Tokenizer:
    recorded = recorded_tokenizer(step_dir, policy)
    if override == BYTE or (override is None and recorded.get("kind") == "byte"):
        tokenizer = qprompt.ByteTokenizer(policy.vlm.tokens)
    else:
        candidates = [override] if override else [step_dir.parent.parent / RUN_TOKENIZER_DIR, recorded.get("path")]
        found = [pathlib.Path(c) for c in candidates if c and pathlib.Path(c).is_dir()]
        if not found:
            raise FileNotFoundError(
                f"checkpoint {step_dir} was trained with the {_describe(recorded)}; neither its run's copy "
                f"({candidates[0]}) nor that directory exists here. Pass the tokenizer directory "
                "(eval.py --tokenizer DIR, or --config.tokenizer=DIR)")
        tokenizer = load_tokenizer_directory(found[0], policy, f"checkpoint {step_dir}")
    check_recorded(recorded, tokenizer, step_dir)
    return tokenizer


def _describe(identity: dict) -> str:
    if identity.get("kind") == "byte":
        return f"byte tokenizer (fingerprint {identity.get('fingerprint')})"
    return (f"tokenizer of {identity.get('path')} ({identity.get('vocab_size')} tokens, fingerprint "
            f"{identity.get('fingerprint')})")
