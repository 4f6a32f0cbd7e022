"""`inference.Policy` with the xLerobot layout (three cameras, the first anchored, non-square images, 12-d
chunks of which 5 run): raw camera frames of any size, the anchor's bookkeeping, the batched form, the checks."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from anchorvla_jax.data import transforms
from anchorvla_jax.inference.frames import ObservationError

CAMERAS = ("head", "left_wrist", "right_wrist")


def camera_frames(seed: int, height: int = 48, width: int = 64) -> dict:
    rng = np.random.default_rng(seed)
    return {camera: rng.integers(0, 256, (height, width, 3), dtype=np.uint8) for camera in CAMERAS}


def observation(seed: int) -> dict:
    return {"images": camera_frames(seed), "state": np.random.default_rng(seed).normal(0, 0.1, 12).astype(np.float32)}


def test_metadata_says_what_to_send(robot_policy):
    m = robot_policy.metadata()
    assert m["cameras"] == list(CAMERAS) and m["anchor_cameras"] == ["head"]
    assert m["image_size"] == {"height": 56, "width": 84}
    assert (m["action_dim"], m["action_horizon"], m["execute_steps"], m["state_used"]) == (12, 10, 5, False)


def test_one_robot_frames_of_any_size_anchor_and_refresh(robot_policy):
    """A 48 x 64 camera frame is resized with training's filter to 56 x 84; the anchor is the head camera's
    first frame until a refresh is requested; the answer is the first 5 actions of a 12-d chunk of 10; the
    batched form gives the same rows as the one-robot form."""
    p = robot_policy
    p.reset("open the drawer", seed=1)
    first = observation(0)
    out = p.act(first)
    assert out["actions"].shape == (5, 12) and out["action_chunk"].shape == (10, 12)
    np.testing.assert_array_equal(out["actions"], out["action_chunk"][:5])
    resized_head = transforms.preprocess_image_array(first["images"]["head"], (56, 84), p.resize.filter_name,
                                                     p.resize.backend)
    np.testing.assert_array_equal(np.asarray(p.episode["anchor"][0, 0]), resized_head)
    assert p.episode["anchor"].shape == (1, 1, 56, 84, 3)  # one anchored camera
    second = p.act(observation(1))
    np.testing.assert_array_equal(np.asarray(p.episode["anchor"][0, 0]), resized_head)
    refreshed = observation(2)
    p.act(refreshed, refresh_anchor=True)
    np.testing.assert_array_equal(
        np.asarray(p.episode["anchor"][0, 0]),
        transforms.preprocess_image_array(refreshed["images"]["head"], (56, 84), p.resize.filter_name,
                                          p.resize.backend))
    assert int(p.episode["anchor_refreshes"][0]) == 1
    # The batched form: rows are episodes; row 1 repeats the one-robot episode above for two calls.
    memory = p.start_episodes(["lift the box", "open the drawer"], jax.numpy.stack([jax.random.PRNGKey(9),
                                                                                    jax.random.PRNGKey(1)]))
    for seed, expected in ((0, out), (1, second)):
        other = observation(10 + seed)
        batch = {"images": {c: np.stack([other["images"][c], observation(seed)["images"][c]]) for c in CAMERAS},
                 "state": np.stack([other["state"], observation(seed)["state"]])}
        answer, memory = p.act_batch(batch, memory)
        np.testing.assert_allclose(np.asarray(answer["action_chunk"][1]), expected["action_chunk"],
                                   rtol=1e-4, atol=1e-5)
        assert np.abs(np.asarray(answer["action_chunk"][0]) - expected["action_chunk"]).max() > 1e-3


def test_observations_it_cannot_use_are_clear_errors(robot_policy):
    p = robot_policy
    p.reset("open the drawer")
    good = observation(3)
    cases = [
        ({**good, "images": {k: v for k, v in good["images"].items() if k != "left_wrist"}},
         "missing \\['left_wrist'\\]"),
        ({**good, "images": {**good["images"], "wrist": good["images"]["head"]}}, "unexpected \\['wrist'\\]"),
        ({**good, "images": {**good["images"], "head": good["images"]["head"].astype(np.float32)}}, "must be uint8"),
        ({**good, "images": {**good["images"], "head": good["images"]["head"][..., :1]}}, "RGB frames"),
        ({**good, "images": {**good["images"], "head": good["images"]["head"][0]}}, "is \\(height, width, 3\\)"),
        ({**good, "state": np.zeros(7, np.float32)}, "'state' must have shape \\(1, 12\\)"),
        ({**good, "state": np.full(12, np.nan, np.float32)}, "NaN"),
    ]
    for bad, message in cases:
        with pytest.raises(ObservationError, match=message):
            p.act(bad)
    assert int(p.episode["step"][0]) == 0  # nothing was consumed by the refused observations


def test_random_weights_of_a_config_with_a_derived_prompt_length_make_a_policy():
    """benchmarks/serving_latency.py at full size stopped here on the GPU (2026-12-24): a config whose
    `model.prompt_length` is 0 (derived) gave the policy no room for the instruction."""
    from anchorvla_jax.inference.checkpoints import random_bundle
    from anchorvla_jax.inference.policy import Policy
    from anchorvla_jax.training import config as config_lib

    c = config_lib.base_config()
    config_lib.use_tiny_sizes(c.model)
    assert c.model.prompt_length == 0
    bundle = random_bundle(c)
    assert c.model.prompt_length == 0  # the caller's config is left as it was
    assert bundle.experiment_config.model.prompt_length >= 16
    policy = Policy(bundle)
    policy.prompts.ids("stack the green block on the yellow block")
    assert policy.prompts.truncated == 0  # the longest SimplerEnv instruction fits whole
