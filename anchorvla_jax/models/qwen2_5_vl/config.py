"""Qwen2.5-VL configuration: presets, conversion from and to a Hugging Face `config.json`."""

from __future__ import annotations

import dataclasses
from typing import Any

from anchorvla_jax.models.layers import StackOptions


@dataclasses.dataclass(frozen=True)
class VisionConfig:
    depth: int = 32
    hidden_size: int = 1280
    intermediate_size: int = 3420
    num_heads: int = 16
    in_channels: int = 3
    patch_size: int = 14
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    window_size: int = 112
    fullatt_block_indexes: tuple[int, ...] = (7, 15, 23, 31)
    out_hidden_size: int = 2048
    tokens_per_second: int = 2
    rope_theta: float = 10000.0
    rms_norm_eps: float = 1e-6

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def patch_dim(self) -> int:
        """Values per flattened patch: channels x temporal x patch x patch (1176 for the released model)."""
        return self.in_channels * self.temporal_patch_size * self.patch_size * self.patch_size

    @property
    def merge_unit(self) -> int:
        return self.spatial_merge_size**2


@dataclasses.dataclass(frozen=True)
class TextConfig:
    vocab_size: int = 151936
    hidden_size: int = 2048
    intermediate_size: int = 11008
    num_hidden_layers: int = 36
    num_attention_heads: int = 16
    num_key_value_heads: int = 2
    rms_norm_eps: float = 1e-6
    rope_theta: float = 1_000_000.0
    mrope_section: tuple[int, int, int] = (16, 24, 24)
    max_position_embeddings: int = 128000

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_attention_heads


@dataclasses.dataclass(frozen=True)
class TokenIds:
    """Special token ids. The released model's values are the defaults; tiny test models remap them."""

    endoftext: int = 151643  # also the pad id
    im_start: int = 151644
    im_end: int = 151645
    vision_start: int = 151652
    vision_end: int = 151653
    vision_pad: int = 151654
    image_pad: int = 151655
    video_pad: int = 151656
    action_start: int = 151679  # an unused embedding row the reference appends after the assistant header

    @property
    def pad(self) -> int:
        return self.endoftext


@dataclasses.dataclass(frozen=True)
class Config:
    vision: VisionConfig = VisionConfig()
    text: TextConfig = TextConfig()
    tokens: TokenIds = TokenIds()
    tie_word_embeddings: bool = True
    dtype: str = "float32"  # compute dtype
    param_dtype: str = "float32"
    attention_impl: str = "xla"  # 'xla', 'cudnn', 'auto' or 'flash' (layers.attention)
    vision_stack: StackOptions = StackOptions()
    text_stack: StackOptions = StackOptions()

    def replace(self, **kwargs) -> "Config":
        return dataclasses.replace(self, **kwargs)

    # ---------------------------------------------------------------- presets
    @classmethod
    def preset(cls, name: str, **overrides) -> "Config":
        if name not in PRESETS:
            raise ValueError(f"unknown Qwen2.5-VL preset {name!r}; known: {sorted(PRESETS)}")
        return PRESETS[name]().replace(**overrides)

    # ---------------------------------------------------------------- dicts
    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Config":
        """From our own nested dict (as produced by `to_dict`) or a Hugging Face config.json dict."""
        if "model_type" in d or "vision_config" in d:
            return cls.from_hf_dict(d)
        vision = VisionConfig(**_tuples(d.get("vision", {})))
        text = TextConfig(**_tuples(d.get("text", {})))
        tokens = TokenIds(**d.get("tokens", {}))
        rest = {k: v for k, v in d.items() if k not in ("vision", "text", "tokens")}
        for key in ("vision_stack", "text_stack"):
            if key in rest and isinstance(rest[key], dict):
                rest[key] = StackOptions(**rest[key])
        return cls(vision=vision, text=text, tokens=tokens, **rest)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_hf_dict(cls, d: dict[str, Any]) -> "Config":
        """Reads both the released flat layout (text fields at top level, `rope_scaling`) and the
        nested layout written by transformers 5 (`text_config`, `rope_parameters`)."""
        text_d = dict(d.get("text_config") or {})
        for key in TextConfig.__dataclass_fields__:
            if key not in text_d and key in d:
                text_d[key] = d[key]
        rope = text_d.get("rope_parameters") or text_d.get("rope_scaling") or d.get("rope_scaling") or {}
        if "mrope_section" in rope:
            text_d["mrope_section"] = tuple(rope["mrope_section"])
        if "rope_theta" in rope:
            text_d["rope_theta"] = rope["rope_theta"]
        elif "rope_theta" in d:
            text_d["rope_theta"] = d["rope_theta"]
        text = TextConfig(**{k: _tuple(v) for k, v in text_d.items() if k in TextConfig.__dataclass_fields__})

        vis_d = dict(d.get("vision_config") or {})
        if "in_chans" in vis_d and "in_channels" not in vis_d:
            vis_d["in_channels"] = vis_d["in_chans"]
        vrope = vis_d.get("rope_parameters") or {}
        if "rope_theta" in vrope:
            vis_d["rope_theta"] = vrope["rope_theta"]
        vision = VisionConfig(**{k: _tuple(v) for k, v in vis_d.items() if k in VisionConfig.__dataclass_fields__})

        defaults = TokenIds()
        tokens = TokenIds(
            endoftext=_first_int(d.get("bos_token_id"), text_d.get("bos_token_id"), default=defaults.endoftext),
            im_end=_first_int(d.get("eos_token_id"), text_d.get("eos_token_id"), default=defaults.im_end),
            vision_start=d.get("vision_start_token_id", defaults.vision_start),
            vision_end=d.get("vision_end_token_id", defaults.vision_end),
            vision_pad=d.get("vision_token_id", defaults.vision_pad),
            image_pad=d.get("image_token_id", defaults.image_pad),
            video_pad=d.get("video_token_id", defaults.video_pad),
            im_start=d.get("im_start_token_id", defaults.im_start),
            action_start=d.get("action_start_token_id", defaults.action_start),
        )
        return cls(vision=vision, text=text, tokens=tokens, tie_word_embeddings=d.get("tie_word_embeddings", True))

    def to_hf_dict(self) -> dict[str, Any]:
        """A config.json that transformers' `Qwen2_5_VLConfig` reads (nested transformers-5 layout)."""
        t, v, k = self.text, self.vision, self.tokens
        return {
            "architectures": ["Qwen2_5_VLForConditionalGeneration"],
            "model_type": "qwen2_5_vl",
            "tie_word_embeddings": self.tie_word_embeddings,
            "image_token_id": k.image_pad,
            "video_token_id": k.video_pad,
            "vision_start_token_id": k.vision_start,
            "vision_end_token_id": k.vision_end,
            "vision_token_id": k.vision_pad,
            # Not part of transformers' schema (it keeps them): the chat-template ids our prompts use.
            "im_start_token_id": k.im_start,
            "action_start_token_id": k.action_start,
            "bos_token_id": k.endoftext,
            "eos_token_id": k.im_end,
            "text_config": {
                "model_type": "qwen2_5_vl_text",
                "vocab_size": t.vocab_size,
                "hidden_size": t.hidden_size,
                "intermediate_size": t.intermediate_size,
                "num_hidden_layers": t.num_hidden_layers,
                "num_attention_heads": t.num_attention_heads,
                "num_key_value_heads": t.num_key_value_heads,
                "rms_norm_eps": t.rms_norm_eps,
                "hidden_act": "silu",
                "max_position_embeddings": t.max_position_embeddings,
                "rope_parameters": {
                    "rope_type": "default",
                    "rope_theta": t.rope_theta,
                    "mrope_section": list(t.mrope_section),
                },
                "use_sliding_window": False,
                "tie_word_embeddings": self.tie_word_embeddings,
                "bos_token_id": k.endoftext,
                "eos_token_id": k.im_end,
            },
            "vision_config": {
                "model_type": "qwen2_5_vl_vision",
                "depth": v.depth,
                "hidden_size": v.hidden_size,
                "intermediate_size": v.intermediate_size,
                "num_heads": v.num_heads,
                "in_channels": v.in_channels,
                "in_chans": v.in_channels,
                "patch_size": v.patch_size,
                "temporal_patch_size": v.temporal_patch_size,
                "spatial_merge_size": v.spatial_merge_size,
                "window_size": v.window_size,
                "fullatt_block_indexes": list(v.fullatt_block_indexes),
                "out_hidden_size": v.out_hidden_size,
                "tokens_per_second": v.tokens_per_second,
                "hidden_act": "silu",
                "rope_parameters": {"rope_type": "axial", "rope_theta": v.rope_theta},
            },
        }


def _tuple(v):
    return tuple(v) if isinstance(v, list) else v


def _tuples(d: dict) -> dict:
    return {k: _tuple(v) for k, v in d.items()}


def _first_int(*values, default: int) -> int:
    for v in values:
        if isinstance(v, int):
            return v
        if isinstance(v, list) and v and isinstance(v[0], int):
            return v[0]
    return default


# Tiny models keep the special tokens inside a small vocabulary, just above the 256 byte ids that
# the built-in byte-level tokenizer uses.
_TINY_TOKENS = TokenIds(
    endoftext=256, im_start=257, im_end=258, vision_start=259, vision_end=260, vision_pad=261, image_pad=262,
    video_pad=263, action_start=264,
)


def _preset_3b() -> Config:
    return Config()


def _preset_tiny() -> Config:
    """A few-layer model with the released model's structure (GQA, M-RoPE sections, windows, merger)."""
    return Config(
        vision=VisionConfig(
            depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64, fullatt_block_indexes=(1,)
        ),
        text=TextConfig(
            vocab_size=320, hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=4,
            num_key_value_heads=2, mrope_section=(2, 3, 3), max_position_embeddings=4096,
        ),
        tokens=_TINY_TOKENS,
    )


def _preset_tiny_qwen_vocab() -> Config:
    """The tiny model with the released vocabulary (151,936 rows) and special-token ids: a tiny Qwen that a
    real Qwen2.5 tokenizer can drive (saved with `weights.qwen2_5_vl.save_pretrained` for end-to-end tests)."""
    tiny = _preset_tiny()
    return tiny.replace(text=dataclasses.replace(tiny.text, vocab_size=TextConfig().vocab_size), tokens=TokenIds())


def _preset_tiny_3b_pattern() -> Config:
    """Tiny widths, but the released model's depth pattern: 32 vision blocks with full attention at
    7/15/23/31, window 112, 36 decoder layers, 16 query / 2 key-value heads."""
    return Config(
        vision=VisionConfig(depth=32, hidden_size=32, intermediate_size=48, num_heads=2, out_hidden_size=128),
        text=TextConfig(
            vocab_size=320, hidden_size=128, intermediate_size=96, num_hidden_layers=36, num_attention_heads=16,
            num_key_value_heads=2, mrope_section=(2, 1, 1), max_position_embeddings=4096,
        ),
        tokens=_TINY_TOKENS,
    )


PRESETS = {"3b": _preset_3b, "tiny": _preset_tiny, "tiny_qwen_vocab": _preset_tiny_qwen_vocab,
           "tiny_3b_pattern": _preset_tiny_3b_pattern}
