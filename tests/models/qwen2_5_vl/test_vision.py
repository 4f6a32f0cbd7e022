"""The vision tower's attention layouts: window attention as unmasked blocks ('flash') against the masks, and
the named remat policies against no remat."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.models import layers
from anchorvla_jax.models.qwen2_5_vl import config as qconfig
from anchorvla_jax.models.qwen2_5_vl import vision

# 112 x 112 images (8 x 8 patches) with 56-pixel windows: four windows of 16 patches per frame, so the blocked
# layout differs from whole-frame attention; blocks 1 and 3 attend over the whole frame.
CONFIG = dataclasses.replace(
    qconfig.Config.preset("tiny").vision, window_size=56, depth=4, fullatt_block_indexes=(1, 3)
)
GRID = np.array([[1, 8, 8], [1, 8, 8]])


def test_windows_per_frame_only_where_the_windows_are_equal_contiguous_blocks():
    def blocks(size, window):
        side = size // 14
        return vision.windows_per_frame(vision.vision_layout(((1, side, side),) * 2, 2, window, 14))

    assert blocks(224, 112) == 4  # the policy's images: four windows of 64 patches
    assert blocks(112, 56) == 4
    assert blocks(56, 112) == 1  # one window: the frame
    assert blocks(168, 112) == 0  # windows of 64, 32, 32 and 16 patches: the masks are needed
    mixed = vision.vision_layout(((1, 16, 16), (1, 8, 8)), 2, 112, 14)  # the small frame is padded
    assert vision.windows_per_frame(mixed) == 0


def test_flash_layout_and_named_remat_give_the_masked_tower():
    """Scanned and rematerialised with a named policy: the layer kind is a traced flag (lax.cond between the two
    layouts) inside the remat; the unscanned layout (a Python branch) runs in test_policy's inference-layout test."""
    stack = layers.StackOptions(scan=True, remat="save_attn")
    pixels = np.random.default_rng(0).normal(size=(128, CONFIG.patch_dim)).astype(np.float32)
    reference = vision.VisionTower(CONFIG, "xla", dataclasses.replace(stack, remat="none"))
    params = reference.init(jax.random.PRNGKey(0), pixels, GRID)

    def run(tower):
        def loss(p):
            y = tower.apply(p, pixels, GRID)
            return jnp.sum(jnp.sin(3.0 * y)), y

        return jax.jit(jax.value_and_grad(loss, has_aux=True))(params)

    (_, y0), g0 = run(reference)
    (_, y1), g1 = run(vision.VisionTower(CONFIG, "flash", stack))
    np.testing.assert_allclose(y1, y0, rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g0)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    # The window blocks are what the masked layers compute: without the windows (all blocks full) it differs.
    everywhere = dataclasses.replace(CONFIG, fullatt_block_indexes=(0, 1, 2, 3))
    other = jax.jit(lambda p: vision.VisionTower(everywhere, "flash", stack).apply(p, pixels, GRID))(params)
    control = np.abs(np.asarray(other) - np.asarray(y0)).max()
    assert control > 1e-4 and control > 1000 * np.abs(np.asarray(y1) - np.asarray(y0)).max()
