"""Prompts of the reference implementation and the tokenizers that encode them.

The anchor prompt (AnchorVLA4D's `qwen2vl_action` template with the default system prompt):

    <|im_start|>system\\nYou are a helpful assistant.<|im_end|>\\n<|im_start|>user\\n
    giving initial state <image>, and current state <image>\\n{instruction}<|im_end|>\\n
    <|im_start|>assistant\\n  + [action_start, im_end]

where each `<image>` becomes <|vision_start|>, N x <|image_pad|>, <|vision_end|>.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from typing import Protocol, Sequence

import numpy as np

from anchorvla_jax.models.qwen2_5_vl.config import TokenIds

SYSTEM_PROMPT = "You are a helpful assistant."
IMAGE_PLACEHOLDER = "<image>"
ANCHOR_USER_TEMPLATE = "giving initial state <image>, and current state <image>\n{instruction}"
# The reference publishes no single-image prompt; the vanilla variant keeps the anchor prompt's wording
# for the current frame (docs/deviations.md).
VANILLA_USER_TEMPLATE = "current state <image>\n{instruction}"

SPECIAL_TOKEN_NAMES = {
    "<|endoftext|>": "endoftext",
    "<|im_start|>": "im_start",
    "<|im_end|>": "im_end",
    "<|vision_start|>": "vision_start",
    "<|vision_end|>": "vision_end",
    "<|vision_pad|>": "vision_pad",
    "<|image_pad|>": "image_pad",
    "<|video_pad|>": "video_pad",
}


# What a tokenizer's fingerprint encodes besides its vocabulary: text through every pre-tokenizer rule
# (contractions, digits, punctuation runs, newlines, runs of spaces, non-Latin scripts), NFC-normalised
# characters and a special token, so two tokenizers with one fingerprint give the same ids in practice.
FINGERPRINT_PROBES = (
    "giving initial state <|vision_start|><|image_pad|><|vision_end|>, and current state\n",
    "Put the spoon on the towel. It's 12:30 -- don't   stop!\n\n\tx = [1, 22, 333]",
    "caf\u00e9 cafe\u0301 \u00fc\u00df \u6bd4\u8bb0\u672c \u043f\u0440\u0438\u0432\u0435\u0442 \U0001f600  \r\n end ",
)


class Tokenizer(Protocol):
    tokens: TokenIds

    def encode(self, text: str) -> list[int]: ...

    def identity(self) -> dict:
        """{"kind", "fingerprint", ...}: what a checkpoint records to refuse other ids later."""
        ...


def _digest(value) -> str:
    return hashlib.sha256(json.dumps(value, sort_keys=True, ensure_ascii=True).encode()).hexdigest()[:24]


class ByteTokenizer:
    """UTF-8 bytes as ids 0..255 plus Qwen's special tokens at the ids of `tokens`; needs no files.

    For randomly initialised models only: it shares nothing with Qwen's real vocabulary beyond the
    special tokens, which is all the prompt structure (image pads, M-RoPE positions) depends on.
    """

    def __init__(self, tokens: TokenIds = TokenIds()):
        self.tokens = tokens
        self._special = {text: getattr(tokens, name) for text, name in SPECIAL_TOKEN_NAMES.items()}
        self._pattern = re.compile("(" + "|".join(re.escape(s) for s in self._special) + ")")
        clash = [v for v in self._special.values() if v < 256]
        if clash:
            raise ValueError(f"special token ids {clash} collide with the byte ids 0..255")

    def encode(self, text: str) -> list[int]:
        ids: list[int] = []
        for piece in self._pattern.split(text):
            if not piece:
                continue
            if piece in self._special:
                ids.append(self._special[piece])
            else:
                ids.extend(piece.encode("utf-8"))
        return ids

    def identity(self) -> dict:
        return {"kind": "byte", "fingerprint": _digest(["utf-8 bytes", sorted(self._special.items())])}

    def decode(self, ids: Sequence[int]) -> str:
        inverse = {v: k for k, v in self._special.items()}
        out, buf = [], bytearray()
        for i in ids:
            if i < 256:
                buf.append(i)
                continue
            out.append(buf.decode("utf-8", errors="replace"))
            buf = bytearray()
            out.append(inverse.get(i, f"<|id_{i}|>"))
        out.append(buf.decode("utf-8", errors="replace"))
        return "".join(out)


class HFTokenizer:
    """The checkpoint's own tokenizer through transformers, from a local directory only."""

    def __init__(self, path: str | os.PathLike, tokens: TokenIds = TokenIds()):
        from transformers import AutoTokenizer  # imported lazily: only needed with real checkpoints

        if not os.path.isdir(path):
            raise FileNotFoundError(f"tokenizer directory {path} does not exist")
        self.path = str(path)
        self._tok = AutoTokenizer.from_pretrained(self.path, local_files_only=True)
        self.tokens = tokens
        self._identity = None

    def encode(self, text: str) -> list[int]:
        return list(self._tok(text, add_special_tokens=False)["input_ids"])

    @property
    def transformers_tokenizer(self):
        return self._tok

    def __len__(self) -> int:
        return len(self._tok)

    def token_id(self, text: str) -> int | None:
        """The id of one token of the vocabulary (added tokens included), None if it has none."""
        return self._tok.backend_tokenizer.token_to_id(text)

    def identity(self) -> dict:
        if self._identity is None:  # the tokenizer never changes once loaded
            vocab = sorted(self._tok.get_vocab().items(), key=lambda kv: kv[1])
            probes = [self.encode(text) for text in FINGERPRINT_PROBES]
            self._identity = {"kind": "huggingface", "fingerprint": _digest([vocab, probes]), "vocab_size": len(vocab),
                              "path": os.path.abspath(self.path)}
        return dict(self._identity)

    def save(self, directory: str | os.PathLike) -> None:
        """The tokenizer's files, loadable by transformers (what a checkpoint carries)."""
        self._tok.save_pretrained(str(directory))


def expand_images(text: str, tokens_per_image: Sequence[int]) -> str:
    """Replaces the i-th `<image>` with vision-start, tokens_per_image[i] image pads, vision-end."""
    parts = text.split(IMAGE_PLACEHOLDER)
    if len(parts) - 1 != len(tokens_per_image):
        raise ValueError(
            f"the prompt has {len(parts) - 1} <image> placeholders but {len(tokens_per_image)} images were given"
        )
    out = parts[0]
    for n, rest in zip(tokens_per_image, parts[1:]):
        out += "<|vision_start|>" + "<|image_pad|>" * n + "<|vision_end|>" + rest
    return out


def chat_prompt_ids(
    tokenizer: Tokenizer, user_text: str, tokens_per_image: Sequence[int], system_prompt: str = SYSTEM_PROMPT
) -> list[int]:
    """Token ids of the reference's chat template around `user_text`, with the action tail."""
    text = (
        f"<|im_start|>system\n{system_prompt}<|im_end|>\n<|im_start|>user\n"
        f"{expand_images(user_text, tokens_per_image)}<|im_end|>\n<|im_start|>assistant\n"
    )
    return tokenizer.encode(text) + [tokenizer.tokens.action_start, tokenizer.tokens.im_end]


def anchor_prompt_ids(tokenizer: Tokenizer, instruction: str, tokens_per_image: int = 64) -> list[int]:
    """The AnchorVLA prompt: the anchor (initial) image, then the current image, then the instruction."""
    return chat_prompt_ids(tokenizer, ANCHOR_USER_TEMPLATE.format(instruction=instruction), [tokens_per_image] * 2)


def vanilla_prompt_ids(tokenizer: Tokenizer, instruction: str, tokens_per_image: int = 64) -> list[int]:
    """The VanillaVLA prompt: the current image only."""
    return chat_prompt_ids(tokenizer, VANILLA_USER_TEMPLATE.format(instruction=instruction), [tokens_per_image])


def pad_batch(
    sequences: Sequence[Sequence[int]], pad_id: int, length: int | None = None, multiple_of: int = 8
) -> dict[str, np.ndarray]:
    """Right-pads to `length` (or the longest rounded up to `multiple_of`); returns input_ids and attention_mask."""
    longest = max(len(s) for s in sequences)
    if length is None:
        length = -(-longest // multiple_of) * multiple_of
    if longest > length:
        raise ValueError(f"a prompt has {longest} tokens, more than the fixed length {length}; raise the prompt length")
    ids = np.full((len(sequences), length), pad_id, np.int32)
    mask = np.zeros((len(sequences), length), np.int32)
    for i, s in enumerate(sequences):
        ids[i, : len(s)] = s
        mask[i, : len(s)] = 1
    return {"input_ids": ids, "attention_mask": mask}
