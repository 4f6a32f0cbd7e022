"""Image preprocessing of Qwen2-VL / Qwen2.5-VL in numpy (host side), matching Hugging Face's
`Qwen2VLImageProcessor`: smart resize to multiples of 28, bicubic resize, x/255, CLIP mean/std, and the
patch order (t, merge-block row, merge-block col, in-block row, in-block col), each patch flattened as
(channel, temporal, 14, 14)."""

from __future__ import annotations

import math

import numpy as np
from PIL import Image

CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], np.float32)
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], np.float32)


def smart_resize(
    height: int, width: int, factor: int = 28, min_pixels: int = 56 * 56, max_pixels: int = 14 * 14 * 4 * 1280
) -> tuple[int, int]:
    """Height and width rounded to multiples of `factor` with the area clamped to [min_pixels, max_pixels]."""
    if max(height, width) / min(height, width) > 200:
        raise ValueError(
            f"aspect ratio must be below 200, got {max(height, width) / min(height, width):.1f} for {height}x{width}"
        )
    h_bar = round(height / factor) * factor
    w_bar = round(width / factor) * factor
    if h_bar * w_bar > max_pixels:
        beta = math.sqrt(height * width / max_pixels)
        h_bar = max(factor, math.floor(height / beta / factor) * factor)
        w_bar = max(factor, math.floor(width / beta / factor) * factor)
    elif h_bar * w_bar < min_pixels:
        beta = math.sqrt(min_pixels / (height * width))
        h_bar = math.ceil(height * beta / factor) * factor
        w_bar = math.ceil(width * beta / factor) * factor
    return h_bar, w_bar


def patchify(
    image_chw: np.ndarray, patch_size: int = 14, merge_size: int = 2, temporal_patch_size: int = 2
) -> tuple[np.ndarray, tuple[int, int, int]]:
    """(C, H, W) float -> (grid_h * grid_w, C * T * p * p) in merge-block order, and the grid (1, gh, gw).

    A still image is repeated `temporal_patch_size` times along time.
    """
    channels, height, width = image_chw.shape
    gh, gw = height // patch_size, width // patch_size
    if gh % merge_size or gw % merge_size:
        raise ValueError(
            f"image of {height}x{width} does not tile into {merge_size}x{merge_size} blocks of "
            f"{patch_size}-pixel patches"
        )
    patches = image_chw.reshape(
        channels, gh // merge_size, merge_size, patch_size, gw // merge_size, merge_size, patch_size
    )
    patches = patches.transpose(1, 4, 2, 5, 0, 3, 6)  # (bh, bw, mh, mw, C, ph, pw)
    patches = np.broadcast_to(
        patches[:, :, :, :, :, None], (*patches.shape[:5], temporal_patch_size, patch_size, patch_size)
    )
    flat = patches.reshape(gh * gw, channels * temporal_patch_size * patch_size * patch_size)
    return np.ascontiguousarray(flat, dtype=np.float32), (1, gh, gw)


class ImageProcessor:
    """Images (H, W, 3) uint8 -> `pixel_values` (sum of patches, 1176) and `image_grid_thw` (n, 3).

    The defaults are those of the released preprocessor; the reference sets max_pixels 262144 and
    min_pixels 0 (`AnchorVLA4D` data configs), which leaves 224x224 inputs unchanged.
    """

    def __init__(
        self,
        min_pixels: int = 3136,
        max_pixels: int = 12845056,
        patch_size: int = 14,
        merge_size: int = 2,
        temporal_patch_size: int = 2,
    ):
        self.min_pixels = min_pixels
        self.max_pixels = max_pixels
        self.patch_size = patch_size
        self.merge_size = merge_size
        self.temporal_patch_size = temporal_patch_size

    @property
    def factor(self) -> int:
        return self.patch_size * self.merge_size

    def output_size(self, height: int, width: int) -> tuple[int, int]:
        return smart_resize(height, width, self.factor, self.min_pixels, self.max_pixels)

    def num_image_tokens(self, height: int, width: int) -> int:
        """Tokens in the decoder for one image of this size (patches / merge^2)."""
        h, w = self.output_size(height, width)
        return (h // self.patch_size) * (w // self.patch_size) // (self.merge_size**2)

    def normalize(self, image_hwc: np.ndarray) -> np.ndarray:
        """uint8 (H, W, 3) at the final size -> normalised float32 (3, H, W)."""
        x = image_hwc.astype(np.float64) * (1.0 / 255.0)
        x = x.astype(np.float32)
        x = (x - CLIP_MEAN) / CLIP_STD
        return x.transpose(2, 0, 1)

    def resize(self, image_hwc: np.ndarray) -> np.ndarray:
        image_hwc = np.asarray(image_hwc)
        if image_hwc.ndim != 3 or image_hwc.shape[-1] != 3:
            raise ValueError(f"expected an (H, W, 3) RGB image, got shape {image_hwc.shape}")
        if image_hwc.dtype != np.uint8:
            raise ValueError(f"expected uint8 pixels, got {image_hwc.dtype}")
        h, w = self.output_size(*image_hwc.shape[:2])
        if (h, w) == image_hwc.shape[:2]:
            return image_hwc
        return np.asarray(Image.fromarray(image_hwc).resize((w, h), resample=Image.BICUBIC))

    def __call__(self, images) -> dict[str, np.ndarray]:
        all_patches, grids = [], []
        for image in images:
            x = self.normalize(self.resize(image))
            patches, grid = patchify(x, self.patch_size, self.merge_size, self.temporal_patch_size)
            all_patches.append(patches)
            grids.append(grid)
        return {"pixel_values": np.concatenate(all_patches, 0), "image_grid_thw": np.asarray(grids, np.int64)}


def pixel_values_from_uint8(images, patch_size: int = 14, merge_size: int = 2, temporal_patch_size: int = 2):
    """On-device twin of `ImageProcessor` for images already at a multiple of 28 (no resize):
    uint8 (n, H, W, 3) -> float32 (n * gh * gw, 3 * T * p * p) in the same patch order, so that the
    host sends uint8 pixels (4x fewer bytes than the float patches) and jit does the rest."""
    import jax.numpy as jnp

    n, height, width, channels = images.shape
    if height % (patch_size * merge_size) or width % (patch_size * merge_size):
        raise ValueError(
            f"images of {height}x{width} must be multiples of {patch_size * merge_size}; resize them first"
        )
    x = images.astype(jnp.float32) * (1.0 / 255.0)
    x = (x - jnp.asarray(CLIP_MEAN)) / jnp.asarray(CLIP_STD)
    gh, gw = height // patch_size, width // patch_size
    x = x.reshape(n, gh // merge_size, merge_size, patch_size, gw // merge_size, merge_size, patch_size, channels)
    x = x.transpose(0, 1, 4, 2, 5, 7, 3, 6)  # (n, bh, bw, mh, mw, C, ph, pw)
    x = jnp.broadcast_to(x[:, :, :, :, :, :, None], (*x.shape[:6], temporal_patch_size, patch_size, patch_size))
    return x.reshape(n * gh * gw, channels * temporal_patch_size * patch_size * patch_size)
