"""`Policy`: a trained AnchorVLA4D as a callable object, for one robot or a batch of them.

    policy = Policy.from_checkpoint("runs/bridge_anchor4d")      # or Policy.from_pretrained("exported/")
    policy.reset("put the spoon on the towel", seed=0)
    out = policy.act({"images": {"image_0": frame_uint8_hxwx3}, "state": proprio})
    out["actions"]       # (execute_steps, action_dim): run these, then call act again
    out["action_chunk"]  # (horizon, action_dim): the whole un-normalised prediction

The batched form keeps one episode per row of an explicit `memory` (a pytree; `start_episodes`, `act_batch`,
`observe_batch`), which the simulator's runtime and the server use: every row carries its own rng key, so a
row's actions do not depend on the batch it is in.

Inside one jitted call per control step: the anchor bookkeeping (the episode's first frame of the anchor
cameras, replaced on request or when the scene drifts; or past frames for the `previous_3` / `stride_20`
formats), the ViT on the current views only (the anchor's embeddings are cached in the memory when the format
allows, and so are the decoder's keys, values and hidden states of the prompt up to the anchor: later calls
decode only the current images and the instruction), the spatial encoder, decoder, fusion and the whole DDIM
loop, un-normalisation, the first k actions or ACT-style temporal ensembling. Host side: the observation
checks (`frames.ObservationError`), training's resize, the prompt of a free-text instruction.

Actions come out in the training data's convention (for BridgeData: [dxyz, drpy, gripper 1 open / 0 closed]);
a robot's (or the simulator's) own convention is its caller's business.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax import anchor_formats
from anchorvla_jax.data import stats as stats_lib
from anchorvla_jax.inference import export
from anchorvla_jax.inference import frames as frames_lib
from anchorvla_jax.inference.checkpoints import PolicyBundle, load_training_checkpoint
from anchorvla_jax.inference.frames import ObservationError
from anchorvla_jax.models import layers
from anchorvla_jax.models import policy as P
from anchorvla_jax.models.policy_inputs import PromptBuilder
from anchorvla_jax.placement import committed_inputs


@dataclasses.dataclass(frozen=True)
class PolicyOptions:
    execute_steps: int = 1  # k: actions returned (and executed) per call; the paper: 1 in simulation, 5 on xLerobot
    temporal_ensemble: bool = False  # ACT-style average of every chunk's prediction for the current step (k = 1)
    ensemble_weight: float = 0.01  # ACT's m: weight exp(-m * i), i = 0 the oldest prediction
    # mean |current - anchor| (0..255) of the anchor cameras above which the anchor is replaced
    anchor_refresh_threshold: float | None = None
    num_inference_steps: int | None = None  # None: the config's
    dataset_name: str | None = None  # which dataset's statistics un-normalise the actions (loading only)
    cache_anchor_embeddings: bool = True
    # The decoder's pass over the prompt up to the anchor (about half the prompt), once per anchor; needs the
    # cached embeddings, and a policy whose spatial tokens do not change the decoder's inputs.
    cache_anchor_prefix: bool = True

    def __post_init__(self):
        if self.execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {self.execute_steps}")
        if self.temporal_ensemble and self.execute_steps != 1:
            raise ValueError("temporal ensembling averages predictions for every step: it needs execute_steps=1")


def camera_names(experiment_config, num_cameras: int) -> tuple[str, ...]:
    """The cameras the checkpoint was trained on (`data.cameras`), in the model's order."""
    names = tuple(experiment_config.data.cameras)
    if len(names) != num_cameras:
        raise ValueError(f"the config names cameras {names} but its model has {num_cameras} camera(s)")
    return names


class Policy:
    def __init__(self, bundle: PolicyBundle, options: PolicyOptions = PolicyOptions()):
        self.bundle = bundle
        self.config = c = bundle.policy_config
        self.experiment_config = bundle.experiment_config
        self.params = bundle.params
        self.options = options
        if options.execute_steps > c.head.horizon:
            raise ValueError(f"execute_steps {options.execute_steps} exceeds the action horizon {c.head.horizon}")
        self.cameras = camera_names(bundle.experiment_config, c.num_cameras)
        self.model = P.AnchorVLA4D(c)
        # The one place a prompt is made from an instruction, through the bundle's tokenizer (None: bytes).
        self.prompts = PromptBuilder(c, bundle.tokenizer)
        statistics = bundle.statistics
        self.action_stats = stats_lib.as_array_stats(statistics["action"])
        self.state_stats = stats_lib.as_array_stats(statistics["state"])
        self.action_mode = statistics.get("action_normalization", stats_lib.BOUNDS_Q99)
        self.state_mode = statistics.get("state_normalization", stats_lib.BOUNDS_Q99)
        self.action_mask = statistics.get("action_normalization_mask")
        self.resize = frames_lib.Resize.of_training(bundle.experiment_config)
        self.past_offsets = None if c.variant == "vanilla" else anchor_formats.past_frame_offsets(c.anchor_format)
        self.history_length = 0 if self.past_offsets is None else max(self.past_offsets)
        self.anchor_camera_count = c.num_anchor_cameras
        # Anchor embeddings can be cached when the anchor is one fixed (or refreshed) frame per anchor camera.
        self.caches_anchor = (c.variant != "vanilla" and self.past_offsets is None and options.cache_anchor_embeddings)
        self.caches_prefix = (self.caches_anchor and options.cache_anchor_prefix
                              and c.injection != "decoder_cross_attention")
        self.prefix_length = self.prompts.anchor_prefix_length
        self.refreshable = c.variant != "vanilla" and self.past_offsets is None
        if options.anchor_refresh_threshold is not None and not self.refreshable:
            raise ValueError("anchor refresh applies to the first-frame anchor (variant anchor/anchor4d, "
                             f"anchor_format first_frame); this policy is {c.variant}/{c.anchor_format}")
        # Arguments committed (`placement`): the memory of `start_episodes` and the one a call returns meet the same
        # executable (else the second call compiled the policy again).
        self._act = committed_inputs(jax.jit(self._act_core))
        self._observe = committed_inputs(jax.jit(self._record_and_advance))
        self._episode: dict | None = None  # the single-robot form's memory (batch of one)

    # -- construction -------------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path, options: PolicyOptions = PolicyOptions(), step: int | None = None,
                        overrides: dict | None = None, tokenizer: str | None = None) -> "Policy":
        """A training workdir, its checkpoints/ directory or one checkpoints/<step>/ directory (latest step by
        default). `overrides` (dotted model keys, e.g. {"spatial_encoder_at_inference": False}) change
        inference-only switches of the saved config; `tokenizer` is the checkpoint's tokenizer directory when
        its run's copy is gone (checked against the checkpoint's record)."""
        return cls(load_training_checkpoint(path, step, options.dataset_name, overrides, tokenizer), options)

    @classmethod
    def from_pretrained(cls, directory, options: PolicyOptions = PolicyOptions()) -> "Policy":
        """A directory written by `export` (config, statistics, tokenizer, safetensors parameters)."""

        return cls(export.load_exported(directory), options)

    def export(self, directory, dtype: str | None = None) -> Any:
        """Writes the portable policy directory that `from_pretrained` reads (floating parameters in `dtype`,
        "bfloat16" for half the size; default: as trained); returns its path."""

        return export.export_policy(self.bundle, directory, dtype)

    # -- what the policy expects --------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        return self.config.head.action_dim

    @property
    def state_dim(self) -> int:
        return self.config.fusion.state_dim

    @property
    def execute_steps(self) -> int:
        return self.options.execute_steps

    def metadata(self) -> dict:
        """What a caller must send and will get back (the server's metadata message)."""
        c, o = self.config, self.options
        height, width = c.image_shape
        return {
            "cameras": list(self.cameras),
            "anchor_cameras": list(self.cameras[: self.anchor_camera_count]),
            "image_size": {"height": height, "width": width},
            "frames": "uint8 RGB (height, width, 3) per camera, any size (resized with training's filter)",
            "state_dim": self.state_dim,
            "state_used": bool(c.fusion.use_state),
            "action_dim": self.action_dim,
            "action_horizon": c.head.horizon,
            "execute_steps": o.execute_steps,
            "temporal_ensemble": o.temporal_ensemble,
            "variant": c.variant,
            "anchor_format": c.anchor_format,
            "anchor_refresh": self.refreshable,
            "anchor_refresh_threshold": o.anchor_refresh_threshold,
            "num_inference_steps": o.num_inference_steps or c.diffusion.num_inference_steps,
            "anchor_embeddings_cached": self.caches_anchor,
            "anchor_prefix_cached": self.caches_prefix,
            "source": self.bundle.source,
            "tokenizer": self.prompts.tokenizer.identity(), "prompt_length": c.prompt_length,
            # Episodes whose instruction was cut to fit prompt_length, and those instructions.
            "prompt_truncated": self.prompts.truncated,
            "truncated_instructions": sorted(self.prompts.truncated_instructions),
        }

    # -- batched form ---------------------------------------------------------------------------------
    def start_episodes(self, instructions: Sequence[str], rngs) -> dict:
        """Memory of new episodes, one per instruction (free text), each with its rng key ((B, 2) keys)."""
        c = self.config
        instructions = [str(s) for s in instructions]
        b = len(instructions)
        rngs = jnp.asarray(rngs)
        if rngs.shape[0] != b:
            raise ValueError(f"{b} instructions but {rngs.shape[0]} rng keys")
        prompts = self.prompts(instructions)
        shape = c.image_shape
        k = self.anchor_camera_count
        memory = {
            "input_ids": jnp.asarray(prompts["input_ids"]),
            "attention_mask": jnp.asarray(prompts["attention_mask"]),
            "rng": rngs,
            "step": jnp.zeros((b,), jnp.int32),
            "calls": jnp.zeros((b,), jnp.int32),
            "anchor_refreshes": jnp.zeros((b,), jnp.int32),
        }
        if c.variant != "vanilla":
            if self.past_offsets is None:
                memory["anchor"] = jnp.zeros((b, k, *shape, 3), jnp.uint8)
            else:
                memory["first_frame"] = jnp.zeros((b, k, *shape, 3), jnp.uint8)
                memory["history"] = jnp.zeros((b, self.history_length, k, *shape, 3), jnp.uint8)
        if self.caches_anchor:
            memory["anchor_embeds"] = jnp.zeros((b, k, c.tokens_per_image, c.vlm.text.hidden_size), jnp.float32)
        if self.caches_prefix:
            t = c.vlm.text
            kv = jnp.zeros((b, t.num_hidden_layers, self.prefix_length, t.num_key_value_heads, t.head_dim),
                           layers.as_dtype(c.vlm.dtype))
            memory["anchor_prefix"] = {"hidden": jnp.zeros((b, self.prefix_length, t.hidden_size), jnp.float32),
                                       "key": kv, "value": kv}
        if self.options.temporal_ensemble:
            h = c.head.horizon
            memory["ensemble"] = jnp.zeros((b, h, h, c.head.action_dim), jnp.float32)
        return memory

    def act_batch(self, observation: Mapping, memory: dict, refresh_anchor=None) -> tuple[dict, dict]:
        """({"actions": (B, k, action_dim), "action_chunk": (B, horizon, action_dim)}, memory) for observation
        {"images": {camera: uint8 (B, H, W, 3)}, "state": (B, state_dim)}; `refresh_anchor` (B,) bool makes
        those rows take their current frames as the new anchor."""
        return self.act_prepared(*self.model_inputs(observation, memory, refresh_anchor), memory)

    def act_prepared(self, images, state, refresh, memory: dict) -> tuple[dict, dict]:
        """`act_batch` on inputs that `model_inputs` already checked and resized (the server batches these)."""
        actions, chunk, memory = self._act(self.params, images, state, refresh, memory)
        return {"actions": actions, "action_chunk": chunk}, memory

    def observe_batch(self, observation: Mapping, memory: dict) -> dict:
        """A step without a policy call (between two `act_batch` calls when k > 1): past-frame formats keep
        the frame."""
        if self.past_offsets is None:
            return {**memory, "step": memory["step"] + 1}
        frames_lib.check_frames(observation.get("images"), self.cameras, int(memory["step"].shape[0]))
        images = frames_lib.to_model_images(observation["images"], self.cameras, self.config.image_shape, self.resize)
        return self._observe(images, memory)

    def model_inputs(self, observation: Mapping, memory: dict, refresh_anchor=None):
        """Checked, resized (images, state, refresh) arrays of a batched observation."""
        if not isinstance(observation, Mapping):
            raise ObservationError(f"an observation is a dict with 'images' and 'state', "
                                   f"got {type(observation).__name__}")
        rows = int(memory["step"].shape[0])
        frames_lib.check_frames(observation.get("images"), self.cameras, rows)
        images = frames_lib.to_model_images(observation["images"], self.cameras, self.config.image_shape, self.resize)
        state = observation.get("state")
        if state is None:
            if self.config.fusion.use_state:
                raise ObservationError(f"this policy reads the proprio state: send 'state' of shape "
                                       f"({rows}, {self.state_dim})")
            state = np.zeros((rows, self.state_dim), np.float32)
        if not isinstance(state, jax.Array):  # host values are checked; device arrays stay where they are
            state = np.asarray(state)
            if not (np.issubdtype(state.dtype, np.floating) or np.issubdtype(state.dtype, np.integer)):
                raise ObservationError(f"'state' must be numbers (float32), got dtype {state.dtype}")
            if not np.all(np.isfinite(state)):
                raise ObservationError("'state' holds NaN or infinite values")
        if tuple(state.shape) != (rows, self.state_dim):
            raise ObservationError(f"'state' must have shape ({rows}, {self.state_dim}), got {tuple(state.shape)}")
        if refresh_anchor is None:
            refresh = np.zeros((rows,), bool)
        else:
            refresh = np.broadcast_to(np.asarray(refresh_anchor, bool), (rows,))
            if refresh.any() and not self.refreshable:
                raise ObservationError(f"anchor refresh needs the first-frame anchor; this policy is "
                                       f"{self.config.variant}/{self.config.anchor_format}")
        return images, jnp.asarray(state, jnp.float32), refresh

    # -- single-robot form ----------------------------------------------------------------------------
    def reset(self, instruction: str, seed: int = 0, rng=None) -> None:
        """Starts an episode with a free-text instruction; `seed` (or an rng key) fixes its sampling noise."""
        key = jax.random.PRNGKey(seed) if rng is None else jnp.asarray(rng)
        self._episode = self.start_episodes([instruction], key[None])

    @property
    def episode(self) -> dict | None:
        """The one-robot form's episode memory (a batch of one; None before `reset`)."""
        return self._episode

    def act(self, observation: Mapping, refresh_anchor: bool = False) -> dict[str, np.ndarray]:
        """{"actions": (k, action_dim), "action_chunk": (horizon, action_dim)} for one robot's observation
        {"images": {camera: uint8 (H, W, 3)}, "state": (state_dim,)}."""
        if self._episode is None:
            raise RuntimeError("call reset(instruction) before act(): the policy needs the episode's instruction")
        out, self._episode = self.act_batch(batch_of_one(observation), self._episode, [refresh_anchor])
        return {key: np.asarray(value[0]) for key, value in out.items()}

    def observe(self, observation: Mapping) -> None:
        """One robot's frame between two `act` calls (k > 1)."""
        if self._episode is None:
            raise RuntimeError("call reset(instruction) before observe()")
        self._episode = self.observe_batch(batch_of_one(observation), self._episode)

    # -- jitted core ----------------------------------------------------------------------------------
    def _anchors(self, current, memory, refresh):
        """(anchor views (B, A, H, W, 3), which rows took a new anchor (B,), memory with the anchor bookkeeping)."""
        step = memory["step"]
        new = dict(memory)
        own = current[:, : self.anchor_camera_count]  # the anchor cameras' current frames (B, K, H, W, 3)
        if self.past_offsets is None:
            first = step == 0
            take = first | refresh
            if self.options.anchor_refresh_threshold is not None:
                drift = jnp.mean(jnp.abs(own.astype(jnp.float32) - memory["anchor"].astype(jnp.float32)),
                                 axis=(1, 2, 3, 4))
                take = take | (drift > self.options.anchor_refresh_threshold)
            new["anchor_refreshes"] = memory["anchor_refreshes"] + (take & ~first).astype(jnp.int32)
            anchor = jnp.where(take[:, None, None, None, None], own, memory["anchor"])
            new["anchor"] = anchor
            return anchor, take, new
        first_frame = jnp.where((step == 0)[:, None, None, None, None], own, memory["first_frame"])
        new["first_frame"] = first_frame
        views = []
        m = self.history_length
        for offset in self.past_offsets:
            index = step - offset
            ring = jnp.take_along_axis(memory["history"], (index % m)[:, None, None, None, None, None], axis=1)[:, 0]
            views.append(jnp.where((index >= 0)[:, None, None, None, None], ring, first_frame))
        # (B, K, offsets, H, W, 3) -> per anchor camera, that camera's frames oldest first
        stacked = jnp.stack(views, axis=2)
        return stacked.reshape(stacked.shape[0], -1, *stacked.shape[3:]), step == 0, new

    def _record_frame(self, current, memory):
        if self.past_offsets is None:
            return memory
        m = self.history_length
        slot = memory["step"] % m
        onehot = (jnp.arange(m)[None, :] == slot[:, None])[:, :, None, None, None, None]
        own = current[:, None, : self.anchor_camera_count]
        return {**memory, "history": jnp.where(onehot, own, memory["history"])}

    def _record_and_advance(self, images, memory):
        memory = self._record_frame(images.astype(jnp.uint8), memory)
        return {**memory, "step": memory["step"] + 1}

    def _act_core(self, params, images, state, refresh, memory):
        c, o = self.config, self.options
        current = images.astype(jnp.uint8)  # (B, cameras, H, W, 3)
        if c.variant == "vanilla":
            views, new = current, dict(memory)
            took = jnp.zeros(current.shape[:1], bool)
        else:
            anchors, took, new = self._anchors(current, memory, refresh)
            views = jnp.concatenate([anchors, current], axis=1)
        image_embeds = None
        if self.caches_anchor:
            current_embeds = self.model.apply({"params": params}, current, method=P.AnchorVLA4D.encode_images)
            own = current_embeds[:, : self.anchor_camera_count].astype(memory["anchor_embeds"].dtype)
            anchor_embeds = jnp.where(took[:, None, None, None], own, memory["anchor_embeds"])
            new["anchor_embeds"] = anchor_embeds
            image_embeds = jnp.concatenate([anchor_embeds.astype(current_embeds.dtype), current_embeds], axis=1)
        prefix = None
        if self.caches_prefix:
            new["anchor_prefix"] = prefix = self._anchor_prefix(params, memory, anchor_embeds, took)
        keys = jax.vmap(jax.random.split)(memory["rng"])
        new["rng"], sample_keys = keys[:, 0], keys[:, 1]
        observation = {
            "input_ids": memory["input_ids"], "attention_mask": memory["attention_mask"], "images": views,
            "state": stats_lib.normalize(state, self.state_stats, self.state_mode, xp=jnp),
        }
        chunk = P.sample_actions(self.model, params, observation, None, o.num_inference_steps,
                                 image_embeds=image_embeds, per_sample_rngs=sample_keys, prefix=prefix)
        chunk = stats_lib.unnormalize(chunk, self.action_stats, self.action_mode, self.action_mask, xp=jnp)
        if o.temporal_ensemble:
            h = c.head.horizon
            old = memory["ensemble"]
            # age j holds the chunk predicted j calls ago, shifted so that index 0 is its action for now
            shifted = jnp.concatenate([old[:, :, 1:], jnp.zeros_like(old[:, :, :1])], axis=2)
            buffer = jnp.concatenate([chunk[:, None], shifted[:, :-1]], axis=1)
            ages = jnp.arange(h)
            valid = ages[None, :] <= jnp.minimum(memory["calls"], h - 1)[:, None]
            weights = jnp.where(valid, jnp.exp(o.ensemble_weight * ages)[None, :], 0.0)  # older = larger (ACT)
            weights = weights / jnp.sum(weights, axis=1, keepdims=True)
            executed = jnp.einsum("bj,bja->ba", weights, buffer[:, :, 0])[:, None]
            new["ensemble"] = buffer
        else:
            executed = chunk[:, : o.execute_steps]
        new = self._record_frame(current, new)
        new["step"] = memory["step"] + 1
        new["calls"] = memory["calls"] + 1
        return executed, chunk, new

    def _anchor_prefix(self, params, memory, anchor_embeds, took):
        """The cached prefix, recomputed (for every row, kept where a row took no new anchor) only on calls
        where some row took a new anchor: the first call of an episode, or a refresh."""
        old = memory["anchor_prefix"]

        def recompute():
            fresh = P.anchor_prefix_cache(self.model, params, memory["input_ids"], anchor_embeds, self.prefix_length)
            return jax.tree_util.tree_map(
                lambda f, o: jnp.where(took.reshape((-1,) + (1,) * (o.ndim - 1)), f.astype(o.dtype), o), fresh, old)

        return jax.lax.cond(jnp.any(took), recompute, lambda: old)


def batch_of_one(observation: Mapping) -> dict:
    """One robot's {"images": {camera: (H, W, 3)}, "state": (state_dim,)} as a batch of one."""
    if not isinstance(observation, Mapping) or not isinstance(observation.get("images"), Mapping):
        raise ObservationError("an observation is {'images': {camera: uint8 (height, width, 3)}, "
                               "'state': (state_dim,)}")
    out = {"images": {}}
    for camera, frame in observation["images"].items():
        shape = tuple(np.shape(frame))
        if len(shape) != 3:
            raise ObservationError(f"camera {camera!r}: one robot's frame is (height, width, 3), got shape {shape}")
        out["images"][camera] = np.asarray(frame)[None]
    if observation.get("state") is not None:
        state = np.asarray(observation["state"])
        if state.ndim != 1:
            raise ObservationError(f"one robot's 'state' is a vector (state_dim,), got shape {state.shape}")
        out["state"] = state[None]
    return out
