"""Qwen2.5-VL as one Flax module with the input names of transformers' `Qwen2_5_VLModel`."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.models import layers
from anchorvla_jax.models.qwen2_5_vl.config import Config
from anchorvla_jax.models.qwen2_5_vl.rope import get_rope_index, mrope_cos_sin
from anchorvla_jax.models.qwen2_5_vl.text import TextDecoder
from anchorvla_jax.models.qwen2_5_vl.vision import VisionTower, as_grid_tuple


class Qwen2_5_VLModel(nn.Module):
    """Returns the decoder's last hidden states (batch, length, hidden), after the final RMSNorm.

    `model.apply({"params": params}, input_ids=..., attention_mask=..., pixel_values=...,
    image_grid_thw=...)`. `image_grid_thw` must be concrete (numpy): it fixes the token counts.
    `image_embeds` (the output of `encode_images`) may be passed instead of `pixel_values`, so that an
    anchor image's features can be computed once per episode.
    """

    config: Config

    def setup(self):
        c = self.config
        dtype, param_dtype = layers.as_dtype(c.dtype), layers.as_dtype(c.param_dtype)
        self.visual = VisionTower(c.vision, c.attention_impl, c.vision_stack, dtype, param_dtype)
        self.language_model = TextDecoder(c.text, c.attention_impl, c.text_stack, dtype, param_dtype)

    def encode_images(self, pixel_values: jax.Array, image_grid_thw) -> jax.Array:
        """pixel_values (num_patches, 1176) -> image embeddings (num_patches / 4, hidden)."""
        return self.visual(pixel_values, image_grid_thw)

    def position_ids(self, input_ids, image_grid_thw, attention_mask=None):
        grids = None if image_grid_thw is None else np.asarray(as_grid_tuple(image_grid_thw))
        return get_rope_index(
            input_ids,
            grids,
            image_token_id=self.config.tokens.image_pad,
            spatial_merge_size=self.config.vision.spatial_merge_size,
            attention_mask=attention_mask,
        )

    def prepare_inputs(
        self,
        input_ids: jax.Array,
        attention_mask: jax.Array | None = None,
        pixel_values: jax.Array | None = None,
        image_grid_thw=None,
        image_embeds: jax.Array | None = None,
        position_ids: jax.Array | None = None,
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array], jax.Array]:
        """(inputs_embeds with the image embeddings in place, (cos, sin) of M-RoPE, attention_mask).

        Split from `decode` so that a caller can act on the embeddings before the decoder (the policy's
        "spatial tokens cross-attended before the decoder" variant)."""
        c = self.config
        input_ids = jnp.asarray(input_ids)
        if attention_mask is None:
            attention_mask = jnp.ones(input_ids.shape, jnp.int32)
        embeds = self.language_model.embed(input_ids)
        if pixel_values is not None and image_embeds is not None:
            raise ValueError("pass either pixel_values or image_embeds, not both")
        if pixel_values is not None:
            if image_grid_thw is None:
                raise ValueError("pixel_values needs image_grid_thw")
            image_embeds = self.encode_images(jnp.asarray(pixel_values), image_grid_thw)
        if image_embeds is not None:
            embeds = scatter_image_embeds(embeds, input_ids, image_embeds.astype(embeds.dtype), c.tokens.image_pad)
        if position_ids is None:
            position_ids, _ = self.position_ids(input_ids, image_grid_thw, attention_mask)
        rope = mrope_cos_sin(position_ids, c.text.head_dim, c.text.rope_theta, c.text.mrope_section)
        return embeds, rope, attention_mask

    def decode(self, inputs_embeds: jax.Array, rope: tuple[jax.Array, jax.Array], attention_mask: jax.Array,
               past_kv: tuple[jax.Array, jax.Array] | None = None) -> jax.Array:
        """`past_kv`: a cached prefix's keys and values (`text.collect_kv`), which these tokens follow."""
        return self.language_model(inputs_embeds, rope[0], rope[1], attention_mask, past_kv)

    def __call__(
        self,
        input_ids: jax.Array,
        attention_mask: jax.Array | None = None,
        pixel_values: jax.Array | None = None,
        image_grid_thw=None,
        image_embeds: jax.Array | None = None,
        position_ids: jax.Array | None = None,
    ) -> jax.Array:
        return self.decode(
            *self.prepare_inputs(input_ids, attention_mask, pixel_values, image_grid_thw, image_embeds, position_ids)
        )


def scatter_image_embeds(
    embeds: jax.Array, input_ids: jax.Array, image_embeds: jax.Array, image_token_id: int
) -> jax.Array:
    """Puts the i-th image embedding at the i-th image-pad token (row-major over the batch), as
    transformers' `masked_scatter` does."""
    is_image = input_ids == image_token_id
    if not isinstance(is_image, jax.core.Tracer):
        count = int(np.asarray(is_image).sum())
        if count != image_embeds.shape[0]:
            raise ValueError(
                f"the prompt holds {count} image-pad tokens but the images give {image_embeds.shape[0]} embeddings; "
                "check that each image was expanded to (h/28)*(w/28) pad tokens"
            )
    flat = is_image.reshape(-1)
    index = jnp.clip(jnp.cumsum(flat) - 1, 0, image_embeds.shape[0] - 1)
    gathered = image_embeds[index].reshape(embeds.shape)
    return jnp.where(is_image[..., None], gathered, embeds)


def dummy_inputs(config: Config) -> dict:
    """The smallest input that touches every parameter (one 2x2-patch image and its pad tokens)."""
    merge = config.vision.spatial_merge_size
    tokens = config.tokens
    ids = np.array([[tokens.vision_start, tokens.image_pad, tokens.vision_end, tokens.im_end]], np.int32)
    return {
        "input_ids": ids,
        "attention_mask": np.ones_like(ids),
        "pixel_values": np.zeros((merge * merge, config.vision.patch_dim), np.float32),
        "image_grid_thw": np.array([[1, merge, merge]]),
    }


def init_params(config: Config, rng: jax.Array) -> dict:
    """Randomly initialised parameters (a plain tree without partitioning boxes)."""
    model = Qwen2_5_VLModel(config)
    return nn.meta.unbox(model.init(rng, **dummy_inputs(config))["params"])


def abstract_params(config: Config, boxed: bool = False) -> dict:
    """ShapeDtypeStructs of every parameter, via `jax.eval_shape`: nothing is allocated.

    With `boxed`, the leaves keep their `nn.LogicallyPartitioned` boxes (logical axis names).
    """
    model = Qwen2_5_VLModel(config)
    inputs = dummy_inputs(config)
    variables = jax.eval_shape(lambda r: model.init(r, **inputs), jax.random.PRNGKey(0))
    return variables["params"] if boxed else nn.meta.unbox(variables["params"])
