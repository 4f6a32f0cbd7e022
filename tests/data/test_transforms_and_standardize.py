"""Standardisation, statistics, image transforms and augmentation, and the public config."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from anchorvla_jax.data import pipeline, stats, transforms
from anchorvla_jax.data.standardize import (StandardizeConfig, binarize_gripper_actions, standardize_episode,
                                            wrap_angles)


def test_wrap_angles_maps_into_half_open_interval():
    angles = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 2 * np.pi - 0.1, -6.28, 6.28, 0.2], np.float64)
    wrapped = wrap_angles(angles)
    np.testing.assert_allclose(wrapped, [0, np.pi, np.pi, np.pi, -0.1, -6.28 + 2 * np.pi, 6.28 - 2 * np.pi, 0.2],
                               atol=1e-9)
    assert (wrapped > -np.pi).all() and (wrapped <= np.pi).all()


def test_gripper_binarisation_follows_the_reverse_scan():
    raw = np.array([1.0, 0.98, 0.56, 0.16, 0.0, 0.02, 0.8, 1.0, 0.3, 0.6], np.float32)
    # intermediates take the next decided value; the trailing intermediates keep the raw last value
    expected = np.array([1, 1, 0, 0, 0, 0, 1, 1, 0.6, 0.6], np.float32)
    np.testing.assert_array_equal(binarize_gripper_actions(raw), expected)


def test_standardize_episode_defaults_and_options():
    state = np.zeros((4, 7), np.float32)
    state[:, 0] = [0.0, 0.1, 0.3, 0.6]
    state[:, 5] = [3.1, -3.1, -3.0, 3.1]
    raw = np.zeros((4, 7), np.float32)
    raw[:, 0] = [0.0, 9.0, 9.0, 0.0]  # recorded deltas are ignored when relabelling
    raw[:, 6] = [1.0, 0.5, 0.0, 0.0]
    out = standardize_episode(state, raw, ["go"] * 4, StandardizeConfig())
    np.testing.assert_allclose(out["action"][:3, 0], [0.1, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(out["action"][:3, 5], [2 * np.pi - 6.2, 0.1, 6.1 - 2 * np.pi], atol=1e-5)
    np.testing.assert_array_equal(out["action"][:, 6], [1, 0, 0, 0])
    np.testing.assert_array_equal(out["action_valid"], [False, True, True, False])
    np.testing.assert_array_equal(out["is_sample"], [False, True, True, False])

    recorded = standardize_episode(
        state, raw, ["go"] * 4,
        StandardizeConfig(relabel_actions_from_state=False, drop_first_step=False, drop_last_step=False),
    )
    np.testing.assert_array_equal(recorded["action"][:, 0], raw[:, 0])
    assert recorded["is_sample"].all()
    unlabeled = standardize_episode(state, raw, [""] * 4, StandardizeConfig())
    assert not unlabeled["labelled"] and not unlabeled["is_sample"].any()


def test_bounds_q99_normalisation_clips_and_round_trips():
    values = np.array([[-2.0, 0.0, 5.0], [0.5, 0.0, 7.0]], np.float32)
    table = {"q01": [-1.0, 0.0, 5.0], "q99": [1.0, 0.0, 9.0], "mean": [0, 0, 7], "std": [1, 1, 2]}
    normalized = stats.normalize(values, table)
    np.testing.assert_allclose(normalized, [[-1.0, 0.0, -1.0], [0.5, 0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(stats.unnormalize(normalized[1:], table)[:, [0, 2]], values[1:, [0, 2]], atol=1e-6)
    masked = stats.normalize(values, table, mask=[True, True, False])
    np.testing.assert_array_equal(masked[:, 2], values[:, 2])
    np.testing.assert_allclose(stats.normalize(values, table, stats.NORMAL)[:, 2], [-1.0, 0.0], atol=1e-6)
    computed = stats.compute_array_stats(np.arange(101, dtype=np.float64)[:, None])
    assert computed["q01"] == [1.0] and computed["q99"] == [99.0] and computed["count"] == 101


def _reference_jitter(pixels, op, factor):
    """torchvision's functional definitions of one jitter op on float pixels (no intermediate clamps)."""
    x = pixels.astype(np.float64)
    grey = x @ np.array([0.299, 0.587, 0.114])
    if op == "contrast":
        return factor * x + (1 - factor) * grey.mean()
    if op == "saturation":
        return factor * x + (1 - factor) * grey[..., None]
    raise ValueError(op)


@pytest.mark.parametrize("op", ["contrast", "saturation"])
def test_each_linear_jitter_op_matches_its_torchvision_definition(op):
    rng = np.random.default_rng(0)
    pixels = rng.integers(40, 200, (16, 16, 3)).astype(np.uint8)
    factor = 1.15
    fields = dict(brightness=0.0, contrast=(1.0, 1.0), saturation=(1.0, 1.0), hue=0.0)
    fields[op] = (factor, factor)  # a degenerate range pins the drawn factor
    config = transforms.ImageAugmentConfig(**fields)
    matrix, offset = transforms.color_jitter_matrix(pixels.reshape(-1, 3).mean(0), config, rng)
    ours = pixels.astype(np.float64) @ matrix.T + offset
    np.testing.assert_allclose(ours, _reference_jitter(pixels, op, factor), atol=1e-6)


def test_hue_rotation_keeps_greys_and_luma_and_identity_at_zero():
    rng = np.random.default_rng(1)
    config = transforms.ImageAugmentConfig(brightness=0.0, contrast=(1, 1), saturation=(1, 1), hue=0.05)
    matrix, offset = transforms.color_jitter_matrix(np.array([100.0, 120.0, 90.0]), config, rng)
    np.testing.assert_allclose(matrix @ np.array([77.0, 77.0, 77.0]), [77.0] * 3, atol=1e-3)
    assert not np.allclose(matrix, np.eye(3))
    still = transforms.ImageAugmentConfig(brightness=0.0, contrast=(1, 1), saturation=(1, 1), hue=0.0)
    matrix, offset = transforms.color_jitter_matrix(np.array([1.0, 2.0, 3.0]), still, rng)
    np.testing.assert_allclose(matrix, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(offset, 0, atol=1e-12)


def test_reference_ranges_bound_the_jitter():
    rng = np.random.default_rng(2)
    config = transforms.ImageAugmentConfig()
    grey = np.full((32, 32, 3), 128, np.uint8)  # hue and saturation leave grey alone
    values = [transforms.color_jitter(Image.fromarray(grey), config, rng).getpixel((0, 0))[0] for _ in range(300)]
    # brightness x contrast in [0.8, 1.2]^2 about a grey mean: 128 * [0.8, 1.2] at most
    assert min(values) >= int(128 * 0.8) - 1 and max(values) <= int(np.ceil(128 * 1.2)) + 1
    assert max(values) - min(values) > 30


def _samples(store, **overrides):
    values = dict(datasets=(pipeline.DatasetSpec(str(store)),), image_size=None, num_epochs=1, process_index=0,
                  process_count=1)
    values.update(overrides)
    return list(pipeline.make_sample_dataset(pipeline.PipelineConfig(**values)))


def test_jitter_is_drawn_independently_for_anchor_and_current(fixture_store):
    plain = _samples(fixture_store, augment=False)[:20]
    jittered = _samples(fixture_store, augment=True)[:20]
    differences = []
    for a, b in zip(plain, jittered):
        assert a["frame_index"] == b["frame_index"]
        anchor_shift = b["anchor_image"].astype(float).mean() - a["anchor_image"].astype(float).mean()
        current_shift = b["current_image"].astype(float).mean() - a["current_image"].astype(float).mean()
        differences.append(abs(anchor_shift - current_shift))
        assert not np.array_equal(a["anchor_image"], b["anchor_image"])
    assert np.mean(differences) > 1.0  # not the same jitter applied to both images


def test_random_crop_changes_the_view_and_keeps_the_size(fixture_store):
    augmentation = transforms.ImageAugmentConfig(color_jitter=False, random_crop_scale=(0.5, 0.6))
    cropped = _samples(fixture_store, augmentation=augmentation, image_size=48)[:10]
    plain = _samples(fixture_store, augment=False, image_size=48)[:10]
    for a, b in zip(plain, cropped):
        assert b["current_image"].shape == (48, 48, 3)
        assert not np.array_equal(a["current_image"], b["current_image"])


def test_horizontal_flip_mirrors_images_state_and_actions_together(fixture_store):
    augmentation = transforms.ImageAugmentConfig(color_jitter=False, hflip_probability=1.0)
    flipped = _samples(fixture_store, augmentation=augmentation)[:20]
    plain = _samples(fixture_store, augment=False)[:20]
    store = pipeline.open_stores(pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec(str(fixture_store)),)))[0]
    for a, b in zip(plain, flipped):
        assert bool(b["flipped"]) and not bool(a["flipped"])
        np.testing.assert_array_equal(b["anchor_image"], a["anchor_image"][:, ::-1])
        np.testing.assert_array_equal(b["current_image"], a["current_image"][:, ::-1])
        raw_state = store.arrays["state"][int(a["frame_index"])]
        expected = stats.normalize(raw_state * np.array([1, -1, 1, -1, 1, -1, 1], np.float32), store.stats["state"])
        np.testing.assert_allclose(b["state"], expected, atol=1e-6)
    default = pipeline.PipelineConfig()
    assert default.augmentation.hflip_probability == 0.0 and default.augment


def test_reference_flip_draws_per_image_and_mirrors_nothing(fixture_store):
    """AV's RandomHorizontalFlip (REFERENCE 1.13): anchor and current flip independently, state and actions as
    they are; the experiment config's `data.hflip="reference"` selects it."""
    from anchorvla_jax.training import config as config_lib
    from anchorvla_jax.training.setup import pipeline_config

    augmentation = transforms.ImageAugmentConfig(color_jitter=False, hflip_probability=0.5, flip_each_image=True)
    flipped = _samples(fixture_store, augmentation=augmentation)[:40]
    plain = _samples(fixture_store, augment=False)[:40]
    kinds = set()
    for a, b in zip(plain, flipped):
        anchor = np.array_equal(b["anchor_image"], a["anchor_image"][:, ::-1])
        current = np.array_equal(b["current_image"], a["current_image"][:, ::-1])
        assert anchor or np.array_equal(b["anchor_image"], a["anchor_image"])
        assert current == bool(b["flipped"]) and (current or np.array_equal(b["current_image"], a["current_image"]))
        kinds.add((anchor, current))
        np.testing.assert_array_equal(b["state"], a["state"])
        np.testing.assert_array_equal(b["action_chunk"], a["action_chunk"])
    assert kinds == {(False, False), (False, True), (True, False), (True, True)}
    c = config_lib.base_config()
    c.data.datasets = [dict(store_dir=str(fixture_store), split="train", weight=1.0, name="")]
    c.data.hflip = "reference"
    assert pipeline_config(c).augmentation == transforms.ImageAugmentConfig(hflip_probability=0.5, flip_each_image=True)
    c.data.hflip = "mirrored"
    assert pipeline_config(c).augmentation == transforms.ImageAugmentConfig(hflip_probability=0.5)


def test_config_round_trips_and_rejects_unknown_fields():
    config = pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec("/a", weight=2.0), pipeline.DatasetSpec("/b")),
                                     augmentation=transforms.ImageAugmentConfig(random_crop_scale=(0.8, 1.0)))
    assert pipeline.PipelineConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown field"):
        pipeline.PipelineConfig.from_dict({"batch": 3})
    with pytest.raises(ValueError, match="anchor_mode"):
        pipeline.PipelineConfig(datasets=(pipeline.DatasetSpec("/a"),), anchor_mode="nope").validate()


def test_opencv_backend_matches_pil_closely_and_jitters_in_rgb():
    pytest.importorskip("cv2")  # optional backend: runs only where opencv-python-headless is installed
    rng = np.random.default_rng(3)
    coarse = rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)
    image = np.asarray(Image.fromarray(coarse).resize((256, 256), Image.BILINEAR))
    import io

    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="JPEG", quality=95)
    jpeg = buffer.getvalue()
    pil = transforms.process_frame(jpeg, 224, None, None, backend="pil")
    cv = transforms.process_frame(jpeg, 224, None, None, backend="opencv")
    assert cv.shape == pil.shape == (224, 224, 3)
    assert np.abs(cv.astype(int) - pil.astype(int)).mean() < 2.0
    red_boost = transforms.ImageAugmentConfig(brightness=0.0, contrast=(1, 1), saturation=(1.2, 1.2), hue=0.0)
    jittered = transforms.process_frame(jpeg, 224, red_boost, np.random.default_rng(0), backend="opencv")
    reference = transforms.process_frame(jpeg, 224, red_boost, np.random.default_rng(0), backend="pil")
    assert np.abs(jittered.astype(int) - reference.astype(int)).mean() < 2.5
