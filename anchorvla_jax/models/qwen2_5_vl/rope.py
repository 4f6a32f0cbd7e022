"""Rotary position embeddings of Qwen2.5-VL: M-RoPE position ids for the decoder and cos/sin tables.

`get_rope_index` runs inside `jit` (input ids and mask are traced; the image grids are static, since
they fix the number of image tokens anyway) and reproduces transformers' `get_rope_index` exactly:
text tokens advance all three axes together; the tokens of an image with merged grid (t, h, w) get
(start + t_i, start + row, start + col); the text after it resumes at start + max(t, h, w); padded
positions (attention_mask 0) get 0 and are skipped when counting.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def get_rope_index(
    input_ids: jax.Array,
    image_grid_thw: np.ndarray | None,
    *,
    image_token_id: int,
    spatial_merge_size: int,
    attention_mask: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Returns (position_ids (3, batch, length) int32, rope_deltas (batch, 1) int32).

    `image_grid_thw` lists the (t, h, w) patch grid of every image in order of appearance over the
    whole batch (sample 0's images first), as the Hugging Face processor produces it.
    """
    input_ids = jnp.asarray(input_ids)
    batch, length = input_ids.shape
    if attention_mask is None:
        mask = jnp.ones((batch, length), bool)
    else:
        mask = jnp.asarray(attention_mask).astype(bool)

    # Work on each sample's valid tokens moved to the front (stable), so that any mask works, then
    # scatter the positions back.
    order = jnp.argsort(~mask, axis=1, stable=True)
    ids = jnp.take_along_axis(input_ids, order, axis=1)
    num_valid = mask.sum(axis=1)
    position = jnp.arange(length)[None, :]
    valid = position < num_valid[:, None]

    is_image = (ids == image_token_id) & valid
    if image_grid_thw is None or len(image_grid_thw) == 0:
        grids = np.ones((1, 3), np.int64)
    else:
        grids = np.asarray(image_grid_thw, np.int64).reshape(-1, 3)
    merged_t = grids[:, 0]
    merged_h = grids[:, 1] // spatial_merge_size
    merged_w = grids[:, 2] // spatial_merge_size
    advance = np.maximum(np.maximum(merged_t, merged_h), merged_w)

    previous_is_image = jnp.pad(is_image[:, :-1], ((0, 0), (1, 0)))
    run_start = is_image & ~previous_is_image
    runs_per_sample = run_start.sum(axis=1)
    images_before_sample = jnp.cumsum(runs_per_sample) - runs_per_sample
    local_image_index = jnp.cumsum(run_start, axis=1) - 1
    image_index = jnp.clip(local_image_index + images_before_sample[:, None], 0, len(grids) - 1)

    adv = jnp.asarray(advance, jnp.int32)[image_index]
    is_text = valid & ~is_image
    text_before = jnp.cumsum(is_text, axis=1) - is_text
    advance_so_far = jnp.cumsum(jnp.where(run_start, adv, 0), axis=1)

    text_position = text_before + advance_so_far
    run_start_index = jax.lax.cummax(jnp.where(run_start, position, 0), axis=1)
    offset = position - run_start_index
    h = jnp.asarray(merged_h, jnp.int32)[image_index]
    w = jnp.asarray(merged_w, jnp.int32)[image_index]
    image_start = text_before + advance_so_far - adv
    image_t = image_start + offset // (h * w)
    image_h = image_start + (offset // w) % h
    image_w = image_start + offset % w

    compact = jnp.stack(
        [
            jnp.where(is_image, image_t, text_position),
            jnp.where(is_image, image_h, text_position),
            jnp.where(is_image, image_w, text_position),
        ]
    )
    compact = jnp.where(valid[None], compact, 0).astype(jnp.int32)
    rows = jnp.arange(batch)[:, None]
    position_ids = jnp.zeros((3, batch, length), jnp.int32).at[:, rows, order].set(compact)
    deltas = compact.max(axis=(0, 2)) + 1 - num_valid
    return position_ids, deltas[:, None].astype(jnp.int32)


def text_inv_freq(head_dim: int, theta: float) -> np.ndarray:
    return 1.0 / (theta ** (np.arange(0, head_dim, 2, dtype=np.float64) / head_dim))


def mrope_cos_sin(
    position_ids: jax.Array, head_dim: int, theta: float, sections: tuple[int, ...]
) -> tuple[jax.Array, jax.Array]:
    """cos/sin of shape (batch, length, head_dim) in float32 for M-RoPE.

    The head_dim/2 frequency slots are split by `sections` into the temporal, height and width axes
    (16/24/24 in the released model) and the same split is used for both rotate-half halves.
    """
    if sum(sections) != head_dim // 2:
        raise ValueError(f"mrope_section {sections} must sum to head_dim/2 = {head_dim // 2}")
    inv_freq = jnp.asarray(text_inv_freq(head_dim, theta), jnp.float32)
    axis_of_slot = np.concatenate([np.full(n, i % 3) for i, n in enumerate(sections)]).astype(np.int32)
    # Pick for each frequency slot the position of its axis: (batch, length, head_dim/2).
    pos = position_ids.astype(jnp.float32)  # (3, B, S)
    pos_per_slot = jnp.take(pos, jnp.asarray(axis_of_slot), axis=0)  # (half, B, S)
    freqs = jnp.moveaxis(pos_per_slot, 0, -1) * inv_freq
    freqs = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(freqs), jnp.sin(freqs)


def rotate_half(x: jax.Array) -> jax.Array:
    half = x.shape[-1] // 2
    return jnp.concatenate([-x[..., half:], x[..., :half]], axis=-1)


def apply_rotary(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """x (..., length, heads, head_dim); cos/sin (..., length, head_dim). Rotation in float32."""
    x32 = x.astype(jnp.float32)
    cos = cos[..., None, :]
    sin = sin[..., None, :]
    return (x32 * cos + rotate_half(x32) * sin).astype(x.dtype)
