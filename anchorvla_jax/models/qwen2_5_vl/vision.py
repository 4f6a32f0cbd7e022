"""The Qwen2.5-VL vision tower: patch embedding, 2D rotary embedding, windowed and full attention, merger.

Hugging Face runs the tower on one packed sequence of all patches with variable-length attention
(`cu_seqlens`). Here everything that depends on the image grids (the window permutation, rotary
positions, which tokens share a window or a frame) is computed once on the host in numpy
(`VisionLayout`), and the blocks run on a padded (frames, tokens_per_frame, width) array: full
attention is attention within a frame, window attention the same with a block mask. There is no
Python loop over images or windows inside jit, and for the common case of equal image sizes there is
no padding at all.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.models import layers
from anchorvla_jax.models.qwen2_5_vl.config import VisionConfig
from anchorvla_jax.models.qwen2_5_vl.rope import apply_rotary


@dataclasses.dataclass(frozen=True)
class VisionLayout:
    """Static, host-computed index arrays for one tuple of image grids."""

    num_patches: int
    window_index: np.ndarray  # (num_patches / merge_unit,) merged-group order used inside the tower
    reverse_index: np.ndarray  # inverse permutation, applied to the merger output
    rotary_positions: np.ndarray  # (num_patches, 2) [row, col] of each patch, in window order
    frame_gather: np.ndarray  # (frames, frame_len) index into the window-ordered patch sequence
    frame_valid: np.ndarray  # (frames, frame_len) bool, False on padding
    window_id: np.ndarray  # (frames, frame_len) window of each slot (-1 on padding)
    scatter_back: np.ndarray  # (num_patches,) flat index into (frames * frame_len) of each patch

    @property
    def num_frames(self) -> int:
        return self.frame_gather.shape[0]

    @property
    def frame_len(self) -> int:
        return self.frame_gather.shape[1]


@functools.lru_cache(maxsize=64)
def vision_layout(
    grids: tuple[tuple[int, int, int], ...], spatial_merge_size: int, window_size: int, patch_size: int
) -> VisionLayout:
    """Window permutation, rotary positions and frame/window segments for `grids` ((t, h, w) per image).

    Mirrors transformers' `get_window_index`: the merged grid is padded up to whole windows (by a whole
    window when already divisible) and empty windows vanish.
    """
    merge = spatial_merge_size
    merge_unit = merge * merge
    merged_window = window_size // merge // patch_size
    window_index, window_of_group, frame_of_group, positions = [], [], [], []
    group_offset = 0
    window_counter = 0
    frame_counter = 0
    for t, h, w in grids:
        if h % merge or w % merge:
            raise ValueError(f"image grid {(t, h, w)} is not divisible by the spatial merge size {merge}")
        gh, gw = h // merge, w // merge
        index = np.arange(t * gh * gw).reshape(t, gh, gw)
        pad_h = merged_window - gh % merged_window
        pad_w = merged_window - gw % merged_window
        nwh, nww = (gh + pad_h) // merged_window, (gw + pad_w) // merged_window
        padded = np.full((t, gh + pad_h, gw + pad_w), -1, np.int64)
        padded[:, :gh, :gw] = index
        padded = padded.reshape(t, nwh, merged_window, nww, merged_window).transpose(0, 1, 3, 2, 4)
        padded = padded.reshape(t, nwh * nww, merged_window * merged_window)
        for frame in range(t):
            for win in range(nwh * nww):
                members = padded[frame, win][padded[frame, win] >= 0]
                if members.size == 0:
                    continue
                window_index.append(members + group_offset)
                window_of_group.append(np.full(members.size, window_counter))
                frame_of_group.append(np.full(members.size, frame_counter))
                window_counter += 1
            frame_counter += 1
        # Patch positions in merge-block order: (gh, merge, gw, merge) -> (gh, gw, merge, merge).
        rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        rows = rows.reshape(gh, merge, gw, merge).transpose(0, 2, 1, 3).reshape(-1)
        cols = cols.reshape(gh, merge, gw, merge).transpose(0, 2, 1, 3).reshape(-1)
        positions.append(np.tile(np.stack([rows, cols], -1), (t, 1)))
        group_offset += t * gh * gw

    window_index = np.concatenate(window_index)
    window_of_group = np.concatenate(window_of_group)
    frame_of_group = np.concatenate(frame_of_group)
    positions = np.concatenate(positions)
    num_groups = window_index.size
    num_patches = num_groups * merge_unit

    patch_order = (window_index[:, None] * merge_unit + np.arange(merge_unit)[None, :]).reshape(-1)
    rotary_positions = positions[patch_order]
    patch_window = np.repeat(window_of_group, merge_unit)
    patch_frame = np.repeat(frame_of_group, merge_unit)

    frame_sizes = np.bincount(patch_frame)
    frames, frame_len = frame_sizes.size, int(frame_sizes.max())
    frame_gather = np.zeros((frames, frame_len), np.int32)
    frame_valid = np.zeros((frames, frame_len), bool)
    window_id = np.full((frames, frame_len), -1, np.int32)
    scatter_back = np.zeros(num_patches, np.int32)
    starts = np.concatenate([[0], np.cumsum(frame_sizes)[:-1]])
    for f in range(frames):
        n = frame_sizes[f]
        frame_gather[f, :n] = np.arange(starts[f], starts[f] + n)
        frame_valid[f, :n] = True
        window_id[f, :n] = patch_window[starts[f] : starts[f] + n]
        scatter_back[starts[f] : starts[f] + n] = f * frame_len + np.arange(n)

    return VisionLayout(
        num_patches=num_patches,
        window_index=window_index.astype(np.int32),
        reverse_index=np.argsort(window_index).astype(np.int32),
        rotary_positions=rotary_positions.astype(np.int32),
        frame_gather=frame_gather,
        frame_valid=frame_valid,
        window_id=window_id,
        scatter_back=scatter_back,
    )


def as_grid_tuple(image_grid_thw) -> tuple[tuple[int, int, int], ...]:
    """image_grid_thw must be concrete: it fixes the number of image tokens, so it is static under jit."""
    if isinstance(image_grid_thw, jax.core.Tracer):
        raise TypeError(
            "image_grid_thw must be a concrete numpy array or tuple, not a traced value: it fixes the token "
            "counts. Close over it (or mark it static) when you jit a function that calls the model."
        )
    grid = np.asarray(image_grid_thw).reshape(-1, 3)
    return tuple(tuple(int(v) for v in row) for row in grid)


def vision_rotary_cos_sin(positions: np.ndarray, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """2D rotary table: head_dim/4 frequencies for rows, the same for columns, concatenated and doubled."""
    quarter = head_dim // 2
    inv_freq = 1.0 / (theta ** (np.arange(0, quarter, 2, dtype=np.float64) / quarter))
    inv_freq = jnp.asarray(inv_freq, jnp.float32)
    freqs = jnp.asarray(positions, jnp.float32)[..., None] * inv_freq  # (N, 2, quarter/2)
    freqs = freqs.reshape(positions.shape[0], -1)
    freqs = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(freqs), jnp.sin(freqs)


def windows_per_frame(layout: VisionLayout) -> int:
    """n when every frame is unpadded and its window-ordered tokens fall into n contiguous windows of one size
    (224 x 224 images: 4 windows of 64 patches), so window attention is attention over (frames * n) blocks
    without a mask; 0 otherwise (unequal windows, padded frames: the masks are needed)."""
    if not layout.frame_valid.all():
        return 0
    counts = set()
    for row in layout.window_id:
        starts = np.flatnonzero(np.diff(row, prepend=row[0] - 1))  # where a new window begins
        sizes = np.diff(np.append(starts, row.size))
        if len(set(row[starts].tolist())) != starts.size or len(set(sizes.tolist())) != 1:
            return 0  # a window split in two runs, or windows of different sizes
        counts.add(starts.size)
    return counts.pop() if len(counts) == 1 else 0


class VisionBlock(nn.Module):
    """Pre-norm block; attends within a frame, optionally restricted to the token's window.

    `window_blocks` > 0 (attention 'flash' on a layout where `windows_per_frame` allows it): the window and
    full attention run unmasked, on the frame split into that many blocks or whole, so cuDNN's fused kernel
    takes them; the masks are not used."""

    config: VisionConfig
    attention_impl: str = "xla"
    dtype: layers.Dtype = jnp.float32
    param_dtype: layers.Dtype = jnp.float32
    window_blocks: int = 0

    @nn.compact
    def __call__(self, x, cos, sin, full_mask, window_mask, use_full_attention):
        c = self.config
        frames, length, _ = x.shape
        norm = functools.partial(layers.RMSNorm, eps=c.rms_norm_eps, dtype=self.dtype, param_dtype=self.param_dtype)
        h = norm(name="norm1")(x)
        qkv = layers.Dense(
            3 * c.hidden_size, ("embed", "heads"), dtype=self.dtype, param_dtype=self.param_dtype, name="qkv"
        )(h)
        qkv = layers.checkpoint_name(qkv, layers.QKV_PROJ).reshape(frames, length, 3, c.num_heads, c.head_dim)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        q = apply_rotary(q, cos, sin)
        k = apply_rotary(k, cos, sin)
        if self.window_blocks:
            out = self._unmasked_attention(q, k, v, use_full_attention)
        else:
            mask = jnp.where(use_full_attention, full_mask, window_mask)
            impl = "xla" if self.attention_impl == "flash" else self.attention_impl  # a layout that needs the masks
            out = layers.attention(q, k, v, mask=mask, implementation=impl)
        out = layers.checkpoint_name(out.reshape(frames, length, c.hidden_size), layers.ATTN_OUT)
        out = layers.Dense(c.hidden_size, ("heads", "embed"), dtype=self.dtype, param_dtype=self.param_dtype,
                           name="proj")(out)
        x = x + layers.checkpoint_name(out, layers.OUT_PROJ)
        mlp = layers.GatedMLP(
            c.hidden_size,
            c.intermediate_size,
            use_bias=True,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            name="mlp",
        )
        x = x + mlp(norm(name="norm2")(x))
        return x

    def _unmasked_attention(self, q, k, v, use_full_attention):
        frames, length = q.shape[:2]
        blocks = self.window_blocks

        def full(q, k, v):
            return layers.attention(q, k, v, implementation=self.attention_impl)

        def windowed(q, k, v):
            split = lambda a: a.reshape(frames * blocks, length // blocks, *a.shape[2:])  # noqa: E731
            return layers.attention(split(q), split(k), split(v), implementation=self.attention_impl).reshape(q.shape)

        if isinstance(use_full_attention, jax.core.Tracer):  # a scanned stack: the layer's kind is a traced flag
            return jax.lax.cond(use_full_attention, full, windowed, q, k, v)
        return full(q, k, v) if bool(use_full_attention) else windowed(q, k, v)


class PatchMerger(nn.Module):
    config: VisionConfig
    dtype: layers.Dtype = jnp.float32
    param_dtype: layers.Dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = self.config
        width = c.hidden_size * c.merge_unit
        x = layers.RMSNorm(eps=1e-6, dtype=self.dtype, param_dtype=self.param_dtype, name="ln_q")(x)
        x = x.reshape(-1, width)
        x = layers.Dense(width, ("embed", "mlp"), dtype=self.dtype, param_dtype=self.param_dtype, name="mlp_0")(x)
        x = nn.gelu(x, approximate=False)
        return layers.Dense(
            c.out_hidden_size, ("mlp", "embed"), dtype=self.dtype, param_dtype=self.param_dtype, name="mlp_2"
        )(x)


class VisionTower(nn.Module):
    """pixel_values (num_patches, patch_dim) + static grids -> merged image embeddings (num_patches/4, out)."""

    config: VisionConfig
    attention_impl: str = "xla"
    stack: layers.StackOptions = layers.StackOptions()
    dtype: layers.Dtype = jnp.float32
    param_dtype: layers.Dtype = jnp.float32

    @nn.compact
    def __call__(self, pixel_values: jax.Array, image_grid_thw) -> jax.Array:
        c = self.config
        grids = as_grid_tuple(image_grid_thw)
        layout = vision_layout(grids, c.spatial_merge_size, c.window_size, c.patch_size)
        if pixel_values.shape != (layout.num_patches, c.patch_dim):
            raise ValueError(
                f"pixel_values has shape {pixel_values.shape}, but image_grid_thw {grids} needs "
                f"({layout.num_patches}, {c.patch_dim})"
            )
        x = layers.Dense(
            c.hidden_size,
            ("patch", "embed"),
            use_bias=False,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
            name="patch_embed",
        )(pixel_values).astype(jnp.float32)  # float32 residual stream, as in the decoder
        mu = c.merge_unit
        x = x.reshape(-1, mu, c.hidden_size)[layout.window_index].reshape(-1, c.hidden_size)
        cos, sin = vision_rotary_cos_sin(layout.rotary_positions, c.head_dim, c.rope_theta)

        # Padded per-frame layout; padding slots read patch 0 and are masked out as keys.
        gather = layout.frame_gather
        x = x[gather]
        cos, sin = cos[gather], sin[gather]
        valid = jnp.asarray(layout.frame_valid)
        window_id = jnp.asarray(layout.window_id)
        full_mask = (valid[:, None, :] & valid[:, :, None])[:, None]  # (frames, 1, L, L)
        window_mask = (window_id[:, None, :] == window_id[:, :, None])[:, None] & full_mask
        # Padded query rows would otherwise see no key at all; let them see themselves.
        eye = jnp.eye(layout.frame_len, dtype=bool)[None, None]
        full_mask = full_mask | eye
        window_mask = window_mask | eye
        use_full = np.array([i in c.fullatt_block_indexes for i in range(c.depth)])

        blocks = windows_per_frame(layout) if self.attention_impl == "flash" else 0
        x = layers.BlockStack(
            VisionBlock,
            {"config": c, "attention_impl": self.attention_impl, "dtype": self.dtype, "param_dtype": self.param_dtype,
             "window_blocks": blocks},
            c.depth,
            self.stack,
            per_layer_args=(4,),
            name="blocks",
        )(x, cos, sin, full_mask, window_mask, jnp.asarray(use_full))

        x = x.reshape(-1, c.hidden_size)[layout.scatter_back]
        merged = PatchMerger(c, self.dtype, self.param_dtype, name="merger")(x)
        return merged[layout.reverse_index]
