"""Host-side image and vector transforms (numpy + PIL): decode, crop/resize, colour jitter, flip.

One function per step so that training (`pipeline`) and evaluation (`preprocess_image_array`) share
the exact same resize.

Colour jitter follows the reference's torchvision `ColorJitter(brightness=0.2, contrast=(0.8, 1.2),
saturation=(0.8, 1.2), hue=0.05)` (AV; REFERENCE 1.13): four factors drawn uniformly, applied in a random
order, independently per image. For speed the four operations are composed into one 3x4 colour
matrix applied by PIL in C (about 0.15 ms per 224x224 image): brightness, contrast (blend with the
image's mean grey, tracked through the preceding operations) and saturation are exactly torchvision's
linear maps; hue is a rotation about the grey axis (the W3C `hueRotate` matrix) by 2 pi * hue_factor
instead of torchvision's HSV round trip, and values are clipped once at the end rather than after each
operation. docs/deviations.md records this.
"""

from __future__ import annotations

import dataclasses
import io
import math
from collections.abc import Sequence

import numpy as np
from PIL import Image

RESIZE_FILTERS = {"bilinear": Image.BILINEAR, "bicubic": Image.BICUBIC, "box": Image.BOX,
                  "lanczos": Image.LANCZOS, "nearest": Image.NEAREST}
# ITU-R 601 luma weights, as torchvision's rgb_to_grayscale
_LUMA_LIST = [0.299, 0.587, 0.114]


@dataclasses.dataclass(frozen=True)
class ImageAugmentConfig:
    """Per-image augmentation. Defaults = the reference (AV): colour jitter on, no crop, no flip."""

    color_jitter: bool = True
    brightness: float = 0.2  # factor ~ U[1 - b, 1 + b]
    contrast: tuple[float, float] = (0.8, 1.2)
    saturation: tuple[float, float] = (0.8, 1.2)
    hue: float = 0.05  # hue shift ~ U[-h, h] in turns
    # Random resized crop: area fraction range and aspect-ratio range (None: no crop; Octo uses (0.8, 1.0)).
    random_crop_scale: tuple[float, float] | None = None
    random_crop_ratio: tuple[float, float] = (1.0, 1.0)
    # Horizontal flip of every image of a sample, with the action/state dims below negated (mirror about
    # the robot's x-z plane: y, roll, yaw). Off by default; AV flips without mirroring (REFERENCE 1.15 #5).
    hflip_probability: float = 0.0
    flip_negated_dims: tuple[int, ...] = (1, 3, 5)
    # The reference's RandomHorizontalFlip: every image of a sample draws its own flip and nothing is mirrored
    # (REFERENCE 1.13); `flip_negated_dims` is then unused.
    flip_each_image: bool = False


# A target image size: one int for square images, or (height, width).
ImageSize = int | tuple[int, int]


def image_hw(size: ImageSize) -> tuple[int, int]:
    """(height, width) of a target size given as an int (square) or a (height, width) pair."""
    if isinstance(size, (int, np.integer)):
        return int(size), int(size)
    height, width = size
    return int(height), int(width)


def decode_jpeg(jpeg: bytes) -> Image.Image:
    image = Image.open(io.BytesIO(jpeg))
    if image.mode != "RGB":
        image = image.convert("RGB")
    return image


def random_crop_box(width: int, height: int, scale: Sequence[float], ratio: Sequence[float],
                    rng: np.random.Generator) -> tuple[float, float, float, float]:
    """A torchvision-style RandomResizedCrop box (x0, y0, x1, y1) in source pixels."""
    area = width * height
    for _ in range(10):
        target_area = area * rng.uniform(scale[0], scale[1])
        log_ratio = (math.log(ratio[0]), math.log(ratio[1]))
        aspect = math.exp(rng.uniform(*log_ratio))
        crop_w = math.sqrt(target_area * aspect)
        crop_h = math.sqrt(target_area / aspect)
        if crop_w <= width and crop_h <= height:
            x0 = rng.uniform(0, width - crop_w)
            y0 = rng.uniform(0, height - crop_h)
            return (x0, y0, x0 + crop_w, y0 + crop_h)
    return (0.0, 0.0, float(width), float(height))


def resize(image: Image.Image, size: ImageSize | None, filter_name: str = "box",
           box: tuple[float, float, float, float] | None = None) -> Image.Image:
    """Resizes (the `box` region of) `image` to `size` (int: square; or (height, width)); `size=None` keeps the
    image (no crop)."""
    if size is None:
        return image if box is None else image.crop(tuple(int(round(v)) for v in box))
    height, width = image_hw(size)
    if image.size == (width, height) and box is None:
        return image
    return image.resize((width, height), RESIZE_FILTERS[filter_name], box=box)


def _hue_rotation(theta: float) -> list[list[float]]:
    c, s = math.cos(theta), math.sin(theta)
    return [
        [0.213 + c * 0.787 - s * 0.213, 0.715 - c * 0.715 - s * 0.715, 0.072 - c * 0.072 + s * 0.928],
        [0.213 - c * 0.213 + s * 0.143, 0.715 + c * 0.285 + s * 0.140, 0.072 - c * 0.072 - s * 0.283],
        [0.213 - c * 0.213 - s * 0.787, 0.715 - c * 0.715 + s * 0.715, 0.072 + c * 0.928 + s * 0.072],
    ]


def _matmul3(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    return [[a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] for j in range(3)] for i in range(3)]


def _matvec3(a: list[list[float]], v: list[float]) -> list[float]:
    return [a[i][0] * v[0] + a[i][1] * v[1] + a[i][2] * v[2] for i in range(3)]


def color_jitter_matrix(mean_rgb: np.ndarray, config: ImageAugmentConfig, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Draws jitter factors and returns the composed affine colour map (A (3, 3), b (3,)): x -> A x + b.

    3x3 algebra in plain Python floats: for matrices this small it is ~5x faster than numpy calls.
    """
    brightness, contrast, saturation, hue = rng.uniform(
        [max(0.0, 1 - config.brightness), config.contrast[0], config.saturation[0], -config.hue],
        [1 + config.brightness, config.contrast[1], config.saturation[1], config.hue]).tolist()
    luma = _LUMA_LIST
    matrix = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    offset = [0.0, 0.0, 0.0]
    mean = [float(v) for v in mean_rgb]
    for op in rng.permutation(4).tolist():
        if op == 0:  # brightness: x * f
            matrix = [[brightness * v for v in row] for row in matrix]
            offset = [brightness * v for v in offset]
        elif op == 1:  # contrast: blend with the mean grey of the image as it is now
            current_mean = [m + o for m, o in zip(_matvec3(matrix, mean), offset)]
            grey_mean = sum(weight * m for weight, m in zip(luma, current_mean))
            matrix = [[contrast * v for v in row] for row in matrix]
            offset = [contrast * v + (1 - contrast) * grey_mean for v in offset]
        elif op == 2:  # saturation: blend with the per-pixel grey
            blend = [[saturation * (i == j) + (1 - saturation) * luma[j] for j in range(3)] for i in range(3)]
            matrix, offset = _matmul3(blend, matrix), _matvec3(blend, offset)
        else:  # hue: rotate chroma about the grey axis
            rotation = _hue_rotation(2 * math.pi * hue)
            matrix, offset = _matmul3(rotation, matrix), _matvec3(rotation, offset)
    return np.asarray(matrix), np.asarray(offset)


def apply_color_matrix(image: Image.Image, matrix: np.ndarray, offset: np.ndarray) -> Image.Image:
    coefficients = np.concatenate([np.asarray(matrix), np.asarray(offset)[:, None]], axis=1).reshape(-1)
    return image.convert("RGB", tuple(coefficients.tolist()))


def color_jitter(image: Image.Image, config: ImageAugmentConfig, rng: np.random.Generator) -> Image.Image:
    # The mean colour of a 16x box-reduced copy equals the image mean up to edge rounding (C, ~20 us).
    factor = max(1, min(16, image.width // 4, image.height // 4))
    mean_rgb = np.asarray(image.reduce(factor), dtype=np.float64).reshape(-1, 3).mean(0)
    matrix, offset = color_jitter_matrix(mean_rgb, config, rng)
    return apply_color_matrix(image, matrix, offset)


IMAGE_BACKENDS = ("pil", "opencv")


def _opencv():
    try:
        import cv2
    except ImportError as error:
        raise ImportError("image_backend='opencv' needs OpenCV: pip install opencv-python-headless (or use "
                          "image_backend='pil').") from error
    # The loader parallelises over samples; OpenCV's own thread pool would oversubscribe the cores.
    if cv2.getNumThreads() != 1:
        cv2.setNumThreads(1)
    return cv2


def opencv_available() -> bool:
    try:
        import cv2  # noqa: F401
    except ImportError:
        return False
    return True


def _opencv_resize(image: np.ndarray, size: ImageSize) -> np.ndarray:
    """OpenCV resize to `size`. Linear interpolation is exact enough for mild down-scaling (256 -> 224 is
    8/7); area averaging avoids aliasing for stronger reductions (e.g. 640x480 camera frames)."""
    height, width = image_hw(size)
    if image.shape[:2] == (height, width):
        return image
    cv2 = _opencv()
    strong = image.shape[1] > 1.5 * width or image.shape[0] > 1.5 * height
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA if strong else cv2.INTER_LINEAR)


def _process_frame_opencv(jpeg: bytes, size: ImageSize | None, config: ImageAugmentConfig | None,
                          rng: np.random.Generator | None) -> np.ndarray:
    """OpenCV path (SIMD; ~2x faster than PIL): BGR decode, crop, resize, jitter that also swaps to RGB."""
    cv2 = _opencv()
    bgr = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("OpenCV cannot decode these JPEG bytes")
    height, width = bgr.shape[:2]
    if config is not None and config.random_crop_scale is not None:
        x0, y0, x1, y1 = random_crop_box(width, height, config.random_crop_scale, config.random_crop_ratio, rng)
        bgr = bgr[int(round(y0)):max(int(round(y1)), int(round(y0)) + 1),
                  int(round(x0)):max(int(round(x1)), int(round(x0)) + 1)]
    if size is not None:
        bgr = _opencv_resize(bgr, size)
    if config is not None and config.color_jitter:
        mean_bgr = cv2.mean(bgr)[:3]
        matrix, offset = color_jitter_matrix(np.asarray(mean_bgr[::-1]), config, rng)
        # input is BGR: reverse the matrix columns so that one transform jitters and converts to RGB
        affine = np.concatenate([matrix[:, ::-1], offset[:, None]], axis=1).astype(np.float32)
        return cv2.transform(bgr, affine)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def process_frame(jpeg: bytes, size: ImageSize | None, config: ImageAugmentConfig | None,
                  rng: np.random.Generator | None, filter_name: str = "box", backend: str = "pil") -> np.ndarray:
    """JPEG bytes -> uint8 (height, width, 3) of `size`: decode, (random crop +) resize, (colour jitter).

    `config=None` (evaluation / no augmentation) is decode + resize only. `backend="opencv"` ignores
    `filter_name` (see `_process_frame_opencv`).
    """
    if backend == "opencv":
        return _process_frame_opencv(jpeg, size, config, rng)
    if backend != "pil":
        raise ValueError(f"image backend {backend!r}: choose one of {IMAGE_BACKENDS}.")
    image = decode_jpeg(jpeg)
    box = None
    if config is not None and config.random_crop_scale is not None:
        box = random_crop_box(image.width, image.height, config.random_crop_scale, config.random_crop_ratio, rng)
    image = resize(image, size, filter_name, box)
    if config is not None and config.color_jitter:
        image = color_jitter(image, config, rng)
    return np.asarray(image)


def preprocess_image_array(image: np.ndarray, size: ImageSize = 224, filter_name: str = "box",
                           backend: str = "pil") -> np.ndarray:
    """Inference path for rendered / camera frames: uint8 (H, W, 3) -> uint8 (height, width, 3) of `size`, the
    same resize as training with the same `filter_name` / `backend`."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    if backend == "opencv":
        return _opencv_resize(image, size)
    return np.asarray(resize(Image.fromarray(image), size, filter_name))


def mirror(values: np.ndarray, negated_dims: Sequence[int]) -> np.ndarray:
    """Negates `negated_dims` along the last axis (the action/state half of a horizontal flip)."""
    out = np.array(values, dtype=np.float32, copy=True)
    out[..., list(negated_dims)] *= -1
    return out
