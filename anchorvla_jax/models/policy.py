"""AnchorVLA4D and the variants the paper compares, as one Flax module plus pure loss / sampling functions.

    VLM(anchor, current, text) ---------------------------> hidden (B, S, D) --+
    SE(anchor, current) -> [final; block 11; block 17] x views (B, 3VN, D) ---+--> [SE ; VLM] -> pool 8 -> LN
                                                                                   (+) state -> MLP -> cond
    ScaleDP(noisy action chunk, t, cond) -> predicted noise

Variants (config switches): `variant` vanilla (current frame only, no SE), anchor (anchor + current, no SE),
anchor4d (+ SE); the SE frozen / unfrozen (`spatial_encoder.trainable`) or dropped at inference
(`spatial_encoder_at_inference=False`); injection of the SE tokens by concatenation before pooling
(default), by cross-attention inside the head, or by cross-attention on the decoder's input embeddings;
anchor formats first frame, previous 3 frames, frames i-60/i-40/i-20; proprioception on or off; any
number of cameras, with anchors for all or the first few; square or non-square images; any action dimension
and horizon.

Images arrive as uint8 (B, V, H, W, 3), H x W = `image_shape` (square or not), with the views ordered
[anchors (per anchor camera, that camera's frames oldest first), current (per camera)]; `anchor_cameras`
picks how many cameras (the first ones) have anchors. View 0 is the reference view of the SE. Patchifying
happens on device.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax import anchor_formats
from anchorvla_jax.models import diffusion as diff
from anchorvla_jax.models import layers
from anchorvla_jax.models import qwen2_5_vl as qwen
from anchorvla_jax.models.action_head import ScaleDP, ScaleDPConfig
from anchorvla_jax.models.fusion import ConditionAdapter, FusionConfig
from anchorvla_jax.models.qwen2_5_vl.processing import pixel_values_from_uint8
from anchorvla_jax.models.qwen2_5_vl.text import KV_CACHE, collect_kv
from anchorvla_jax.models.spatial_encoder import SpatialEncoder, SpatialEncoderConfig

VARIANTS = ("vanilla", "anchor", "anchor4d")
INJECTIONS = ("concat", "head_cross_attention", "decoder_cross_attention")


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    variant: str = "anchor4d"
    vlm: qwen.Config = qwen.Config()
    spatial_encoder: SpatialEncoderConfig = SpatialEncoderConfig()
    fusion: FusionConfig = FusionConfig()
    head: ScaleDPConfig = ScaleDPConfig()
    diffusion: diff.DiffusionConfig = diff.DiffusionConfig.reference()
    injection: str = "concat"
    spatial_encoder_at_inference: bool = True
    anchor_format: str = "first_frame"
    num_cameras: int = 1
    # How many cameras (the first ones) get anchor images; 0: every camera. xLerobot (paper IV-B): 3 cameras,
    # one anchor view.
    anchor_cameras: int = 0
    image_size: int = 224  # the images' height, and their width unless image_width is set
    image_width: int = 0  # 0: square images; the xLerobot recipe uses 252 x 308 (Qwen's smart_resize of 240 x 320)
    prompt_length: int = 256  # static decoder length: prompts are right-padded to it
    mask_padded_actions: bool = False  # the reference trains the zero rows past an episode's end
    action_dim_weights: tuple[float, ...] | None = None  # per-dimension loss weights (AV's `dim_weights`)

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"policy.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.injection not in INJECTIONS:
            raise ValueError(f"policy.injection must be one of {INJECTIONS}, got {self.injection!r}")
        anchor_formats.check(self.anchor_format, "policy.anchor_format")
        for name, value in (("image_size", self.image_size), ("image_width", self.image_width)):
            if value % 28 or value < 0:
                raise ValueError(f"policy.{name} must be a multiple of 28 (Qwen2.5-VL patches and merges), got {value}")
        if self.image_size == 0:
            raise ValueError("policy.image_size must be positive")
        if not 0 <= self.anchor_cameras <= self.num_cameras:
            raise ValueError(f"policy.anchor_cameras must be in [0, num_cameras = {self.num_cameras}] "
                             f"(0: every camera), got {self.anchor_cameras}")
        width = self.vlm.text.hidden_size
        if self.fusion.token_dim != width:
            raise ValueError(f"fusion.token_dim ({self.fusion.token_dim}) must equal the VLM width ({width})")
        if self.fusion.head_width != self.head.width:
            raise ValueError(
                f"fusion.head_width ({self.fusion.head_width}) must equal the head width ({self.head.width})"
            )
        if self.uses_spatial_encoder:
            # Read by the head's cross-attention alone, the spatial tokens have its context width; otherwise
            # they sit among (or attend from) the VLM's tokens.
            reader, expected = ("the head's context_dim", self.head.context_dim or self.head.width) \
                if self.injection == "head_cross_attention" else ("the VLM width", width)
            if self.spatial_encoder.out_dim != expected:
                raise ValueError(
                    f"spatial_encoder.out_dim ({self.spatial_encoder.out_dim}) must equal {reader} ({expected})"
                )
            if self.spatial_encoder.input_dim != self.vlm.vision.patch_dim:
                raise ValueError(f"spatial_encoder.input_dim must be the patch size {self.vlm.vision.patch_dim}")
        if self.injection != "concat" and not self.uses_spatial_encoder:
            raise ValueError(f"injection {self.injection!r} needs the spatial encoder (variant 'anchor4d')")
        if self.injection == "head_cross_attention" and not self.head.cross_attention_layers:
            raise ValueError(
                "injection 'head_cross_attention' needs head.cross_attention_layers (the reference uses 7, 15, 23)"
            )
        if self.action_dim_weights is not None and len(self.action_dim_weights) != self.head.action_dim:
            raise ValueError(
                f"action_dim_weights needs {self.head.action_dim} values, got {len(self.action_dim_weights)}"
            )

    @property
    def uses_spatial_encoder(self) -> bool:
        return self.variant == "anchor4d"

    @property
    def num_anchor_cameras(self) -> int:
        return 0 if self.variant == "vanilla" else (self.anchor_cameras or self.num_cameras)

    @property
    def num_anchor_images(self) -> int:
        return anchor_formats.frames_per_camera(self.anchor_format) * self.num_anchor_cameras

    @property
    def image_shape(self) -> tuple[int, int]:
        """(height, width) of every image the model sees."""
        return self.image_size, self.image_width or self.image_size

    @property
    def num_views(self) -> int:
        return self.num_anchor_images + self.num_cameras

    @property
    def patches_per_image(self) -> int:
        rows, cols = self.patch_grid
        return rows * cols

    @property
    def patch_grid(self) -> tuple[int, int]:
        """(rows, columns) of ViT patches of one image."""
        height, width = self.image_shape
        return height // self.vlm.vision.patch_size, width // self.vlm.vision.patch_size

    @property
    def tokens_per_image(self) -> int:
        return self.patches_per_image // self.vlm.vision.merge_unit

    @property
    def image_grid_thw(self) -> np.ndarray:
        """Static grid of one sample's images; the batch repeats it."""
        return np.array([[1, *self.patch_grid]] * self.num_views)

    def replace(self, **kw) -> "PolicyConfig":
        return dataclasses.replace(self, **kw)


class DecoderInputCrossAttention(nn.Module):
    """The Table 4 variant "SE cross-attention before the decoder": the decoder's input embeddings
    attend to the spatial tokens (pre-norm, residual)."""

    width: int
    num_heads: int
    dtype: Any = jnp.float32
    param_dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array) -> jax.Array:
        head_dim = self.width // self.num_heads
        dense = lambda n, name: layers.Dense(  # noqa: E731
            n, ("embed", "heads"), dtype=self.dtype, param_dtype=self.param_dtype, name=name
        )
        h = layers.RMSNorm(dtype=self.dtype, param_dtype=self.param_dtype, name="norm")(x)
        b, s, _ = x.shape
        q = dense(self.width, "q")(h).reshape(b, s, self.num_heads, head_dim)
        k = dense(self.width, "k")(context).reshape(b, context.shape[1], self.num_heads, head_dim)
        v = dense(self.width, "v")(context).reshape(b, context.shape[1], self.num_heads, head_dim)
        out = layers.attention(q, k, v).reshape(b, s, self.width)
        out = layers.Dense(self.width, ("heads", "embed"), dtype=self.dtype, param_dtype=self.param_dtype,
                           kernel_init=nn.initializers.zeros, name="out")(out)
        return x + out.astype(x.dtype)


class AnchorVLA4D(nn.Module):
    config: PolicyConfig

    def setup(self):
        c = self.config
        self.vlm = qwen.Qwen2_5_VLModel(c.vlm)
        if c.uses_spatial_encoder:
            self.spatial_encoder = SpatialEncoder(c.spatial_encoder)
            if c.injection == "decoder_cross_attention":
                self.decoder_cross_attention = DecoderInputCrossAttention(
                    c.vlm.text.hidden_size, c.vlm.text.num_attention_heads,
                    layers.as_dtype(c.vlm.dtype), layers.as_dtype(c.vlm.param_dtype),
                )
        self.adapter = ConditionAdapter(c.fusion)
        self.head = ScaleDP(c.head)

    # ------------------------------------------------------------------ observation -> condition
    def pixel_values(self, images: jax.Array) -> jax.Array:
        """uint8 (B, V, H, W, 3) -> (B * V * patches, 1176), samples then views, as the HF processor orders them."""
        c = self.config
        b, v, h, w, _ = images.shape
        if v != c.num_views or (h, w) != c.image_shape:
            raise ValueError(
                f"the policy expects images (batch, {c.num_views}, {c.image_shape[0]}, {c.image_shape[1]}, 3) "
                f"[{c.num_anchor_images} anchor + {c.num_cameras} current], got {images.shape}"
            )
        vc = c.vlm.vision
        return pixel_values_from_uint8(
            images.reshape(b * v, h, w, 3), vc.patch_size, vc.spatial_merge_size, vc.temporal_patch_size
        )

    def encode_images(self, images: jax.Array) -> jax.Array:
        """ViT embeddings of (B, V', H, W, 3) images: (B, V', tokens_per_image, D). Images never attend to
        each other in the ViT, so an anchor's embeddings can be computed once per episode."""
        c = self.config
        b, v = images.shape[:2]
        vc = c.vlm.vision
        pix = pixel_values_from_uint8(
            images.reshape(b * v, *images.shape[2:]), vc.patch_size, vc.spatial_merge_size, vc.temporal_patch_size
        )
        grid = np.array([[1, *c.patch_grid]] * (b * v))
        return self.vlm.encode_images(pix, grid).reshape(b, v, c.tokens_per_image, -1)

    def condition(
        self,
        input_ids: jax.Array,
        attention_mask: jax.Array,
        images: jax.Array,
        state: jax.Array | None,
        image_embeds: jax.Array | None = None,
        use_spatial_encoder: bool = True,
        prefix: dict | None = None,
    ) -> tuple[jax.Array, jax.Array | None, jax.Array | None]:
        """(cond (B, head width), head context tokens or None, their mask or None).

        `image_embeds` (B, V, tokens, D) from `encode_images` replaces the ViT pass (the runtime caches the
        anchor's part). `prefix` (from `anchor_prefix_cache`) holds the decoder's keys, values and hidden
        states of the prompt up to the last anchor image: the decoder then runs on the rest of the prompt only.
        """
        c = self.config
        batch = input_ids.shape[0]
        pix = self.pixel_values(images)
        grid = np.tile(c.image_grid_thw, (batch, 1))
        flat_embeds = None if image_embeds is None else image_embeds.reshape(-1, image_embeds.shape[-1])
        embeds, rope, mask = self.vlm.prepare_inputs(
            input_ids, attention_mask, None if flat_embeds is not None else pix, grid, image_embeds=flat_embeds
        )
        spatial = None
        if c.uses_spatial_encoder and use_spatial_encoder:
            spatial = self.spatial_encoder(pix.reshape(batch, c.num_views, c.patches_per_image, -1))
            if c.injection == "decoder_cross_attention":
                embeds = self.decoder_cross_attention(embeds, spatial.astype(embeds.dtype))
        if prefix is None:
            hidden = self.vlm.decode(embeds, rope, mask)
        else:
            if c.injection == "decoder_cross_attention":
                raise ValueError("a cached prefix cannot be used when the spatial tokens change the decoder's inputs "
                                 "(injection 'decoder_cross_attention')")
            p = prefix["hidden"].shape[1]
            past = (jnp.swapaxes(prefix["key"], 0, 1), jnp.swapaxes(prefix["value"], 0, 1))
            rest = self.vlm.decode(embeds[:, p:], (rope[0][:, p:], rope[1][:, p:]), mask[:, p:], past_kv=past)
            hidden = jnp.concatenate([prefix["hidden"].astype(rest.dtype), rest], axis=1)
        tokens, token_mask = hidden, mask.astype(bool)
        context = context_mask = None
        if spatial is not None and c.injection == "concat":
            tokens = jnp.concatenate([spatial.astype(hidden.dtype), hidden], axis=1)  # SE first, as the reference
            token_mask = jnp.concatenate([jnp.ones(spatial.shape[:2], bool), token_mask], axis=1)
        elif spatial is not None and c.injection == "head_cross_attention":
            context, context_mask = spatial, None
        cond = self.adapter(tokens, token_mask, state if c.fusion.use_state else None)
        return cond, context, context_mask

    def prefix_hidden(self, input_ids: jax.Array, anchor_embeds: jax.Array, prefix_length: int) -> jax.Array:
        """Decoder hidden states (B, prefix_length, D) of the prompt's first `prefix_length` tokens (system
        prompt through the last anchor image, `PromptBuilder.anchor_prefix_length`), from the anchors' ViT
        embeddings (B, anchors, tokens, D). Causal attention makes them, and their keys and values, the same
        as in the whole prompt's pass, so they can be computed once per anchor."""
        c = self.config
        batch = input_ids.shape[0]
        grid = np.tile(c.image_grid_thw[: c.num_anchor_images], (batch, 1))
        flat = anchor_embeds.reshape(-1, anchor_embeds.shape[-1])
        embeds, rope, mask = self.vlm.prepare_inputs(input_ids[:, :prefix_length], None, None, grid, image_embeds=flat)
        return self.vlm.decode(embeds, rope, mask)

    # ------------------------------------------------------------------ head
    def predict(self, noisy_actions, timesteps, cond, context=None, context_mask=None):
        return self.head(noisy_actions, timesteps, cond, context, context_mask)

    def __call__(self, input_ids, attention_mask, images, state, noisy_actions, timesteps):
        """Full forward for initialisation: condition then one head call."""
        cond, context, context_mask = self.condition(input_ids, attention_mask, images, state)
        return self.predict(noisy_actions, timesteps, cond, context, context_mask)


# ---------------------------------------------------------------------------------------------- pure functions


def dummy_batch(config: PolicyConfig, batch_size: int = 1) -> dict[str, np.ndarray]:
    c = config
    # The parameters do not depend on the prompt length: a length still to be derived from the data (0)
    # initialises with the image tokens alone.
    length = c.prompt_length or c.num_views * (c.tokens_per_image + 2)
    return {
        "input_ids": np.full((batch_size, length), c.vlm.tokens.pad, np.int32),
        "attention_mask": np.ones((batch_size, length), np.int32),
        "images": np.zeros((batch_size, c.num_views, *c.image_shape, 3), np.uint8),
        "state": np.zeros((batch_size, c.fusion.state_dim), np.float32),
        "action_chunk": np.zeros((batch_size, c.head.horizon, c.head.action_dim), np.float32),
        "action_chunk_mask": np.ones((batch_size, c.head.horizon), bool),
    }


def _with_image_tokens(config: PolicyConfig, batch: dict) -> dict:
    """Dummy prompts need the right number of image-pad tokens to initialise the VLM."""
    c = config
    ids = np.array(batch["input_ids"])
    n = c.num_views * c.tokens_per_image
    t = c.vlm.tokens
    per_image = [t.vision_start] + [t.image_pad] * c.tokens_per_image + [t.vision_end]
    seq = per_image * c.num_views
    if len(seq) > ids.shape[1]:
        raise ValueError(
            f"prompt_length {c.prompt_length} is shorter than the {len(seq)} image tokens of {c.num_views} views"
        )
    ids[:, : len(seq)] = seq
    assert (ids == t.image_pad).sum() == n * ids.shape[0]
    return {**batch, "input_ids": ids}


def init_params(model: AnchorVLA4D, rng: jax.Array, batch_size: int = 1) -> dict:
    c = model.config
    b = _with_image_tokens(c, dummy_batch(c, batch_size))
    variables = model.init(
        rng,
        b["input_ids"],
        b["attention_mask"],
        b["images"],
        b["state"],
        b["action_chunk"],
        np.zeros((batch_size,), np.int32),
    )
    return variables["params"]


def abstract_params(model: AnchorVLA4D, boxed: bool = True) -> Any:
    params = jax.eval_shape(lambda r: init_params(model, r), jax.random.PRNGKey(0))
    return params if boxed else nn.meta.unbox(params)


def loss_fn(model: AnchorVLA4D, params: Any, batch: dict, rng: jax.Array) -> tuple[jax.Array, dict]:
    """Diffusion loss: t ~ U{0..T-1}, eps ~ N(0, I), MSE(model(x_t, t), target) with the optional padding mask
    and per-dimension weights, mean over the weighted elements; the x0 error is returned for logging."""
    c = model.config
    schedule = diff.make_schedule(c.diffusion)
    actions = batch["action_chunk"].astype(jnp.float32)
    b = actions.shape[0]
    t_rng, n_rng = jax.random.split(rng)
    timesteps = diff.sample_training_timesteps(schedule, t_rng, b)
    noise = jax.random.normal(n_rng, actions.shape, jnp.float32)
    noisy = diff.add_noise(schedule, actions, noise, timesteps)

    def forward(module: AnchorVLA4D):
        cond, context, context_mask = module.condition(
            batch["input_ids"], batch["attention_mask"], batch["images"], batch.get("state")
        )
        return module.predict(noisy, timesteps, cond, context, context_mask)

    prediction = nn.apply(forward, model)({"params": params})
    target = diff.training_target(schedule, actions, noise, timesteps)
    weights = jnp.ones(actions.shape, jnp.float32)
    if c.action_dim_weights is not None:
        weights = weights * jnp.asarray(c.action_dim_weights, jnp.float32)
    if c.mask_padded_actions:
        weights = weights * batch["action_chunk_mask"].astype(jnp.float32)[..., None]
    squared = jnp.square(prediction - target)
    loss = jnp.sum(squared * weights) / jnp.maximum(jnp.sum(jnp.where(weights > 0, 1.0, 0.0)), 1.0)
    x0, _ = diff.predict_original_and_epsilon(schedule, prediction, timesteps, noisy)
    x0_error = jnp.mean(jnp.abs(x0 - actions))
    return loss, {"x0_error": x0_error}


def anchor_prefix_cache(model: AnchorVLA4D, params: Any, input_ids: jax.Array, anchor_embeds: jax.Array,
                        prefix_length: int) -> dict:
    """What `condition(prefix=...)` reuses across an episode's calls: the decoder's hidden states
    (B, prefix_length, D) and per-layer keys and values (B, layers, prefix_length, kv heads, head_dim) of the
    prompt up to the last anchor image. Everything batch-first, so it can live in a per-env memory."""
    def run(module: AnchorVLA4D):
        return module.prefix_hidden(input_ids, anchor_embeds, prefix_length)

    hidden, sown = nn.apply(run, model, mutable=[KV_CACHE])({"params": params})
    key, value = collect_kv(sown[KV_CACHE]["vlm"]["language_model"], model.config.vlm.text.num_hidden_layers)
    return {"hidden": hidden, "key": jnp.swapaxes(key, 0, 1), "value": jnp.swapaxes(value, 0, 1)}


def sample_actions(
    model: AnchorVLA4D,
    params: Any,
    observation: dict,
    rng: jax.Array,
    num_inference_steps: int | None = None,
    image_embeds: jax.Array | None = None,
    per_sample_rngs: jax.Array | None = None,
    prefix: dict | None = None,
    unroll: bool = False,
) -> jax.Array:
    """Denoised action chunks (B, horizon, action_dim) in normalised units, all inside one jit-able call.

    The VLM, SE and fusion run once; only the head runs inside the scanned DDIM/DDPM loop.
    `per_sample_rngs` (B keys) makes each sample's noise independent of the batch it is in; `image_embeds`
    and `prefix` (`anchor_prefix_cache`) are what a runtime cached of the anchor; `unroll` unrolls the
    denoising loop (`diffusion.sample_loop`).
    """
    c = model.config
    use_se = c.spatial_encoder_at_inference

    def conditioning(module: AnchorVLA4D):
        return module.condition(
            observation["input_ids"], observation["attention_mask"], observation["images"], observation.get("state"),
            image_embeds=image_embeds, use_spatial_encoder=use_se, prefix=prefix,
        )

    variables = {"params": params}
    cond, context, context_mask = nn.apply(conditioning, model)(variables)
    b = cond.shape[0]
    shape = (c.head.horizon, c.head.action_dim)
    steps = len(diff.inference_timesteps(c.diffusion, num_inference_steps))
    if per_sample_rngs is None:
        per_sample_rngs = jax.random.split(rng, b)
    initial = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 0), shape))(per_sample_rngs)
    step_noise = jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, 1), (steps, *shape)))(per_sample_rngs)
    step_noise = jnp.swapaxes(step_noise, 0, 1)
    if c.injection == "head_cross_attention" and context is None:
        raise ValueError(
            "spatial_encoder_at_inference=False cannot drop the SE when it feeds the head's cross-attention"
        )

    def denoise(x, t):
        return model.apply(variables, x, t, cond, context, context_mask, method=AnchorVLA4D.predict)

    schedule = diff.make_schedule(c.diffusion)
    return diff.sample_loop(
        schedule, denoise, initial, step_noise, num_inference_steps=num_inference_steps, unroll=unroll
    )


def frozen_parameter_patterns(config: PolicyConfig) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """(frozen, unfrozen) path regexes implied by the config: the SE's blocks and norm are frozen in the
    reference, its scale token and two new projections train."""
    if not config.uses_spatial_encoder or config.spatial_encoder.trainable == "all":
        return (), ()
    if config.spatial_encoder.trainable == "none":
        return ("^spatial_encoder/",), ()
    return ("^spatial_encoder/",), ("^spatial_encoder/(scale_token|proj_embed|final_projection)",)


def training_flops_per_sample(config: PolicyConfig, params: Any) -> float:
    """Model FLOPs of one training sample (forward + backward), for the MFU estimate.

    Dense layers cost 2 FLOPs per weight per token forward and 4 backward (weights and activations);
    the frozen SE needs only the activation half backward. Attention scores add 4 * L^2 * width per
    layer forward. Embedding lookups are free.
    """
    c = config
    count = lambda tree: layers.count_params(tree)  # noqa: E731
    vit = count(params["vlm"]["visual"])
    lm = count(params["vlm"]["language_model"]) - c.vlm.text.vocab_size * c.vlm.text.hidden_size
    patches = c.num_views * c.patches_per_image
    seq = c.prompt_length
    flops = 6 * vit * patches + 6 * lm * seq
    flops += 3 * 4 * c.vlm.text.num_hidden_layers * seq * seq * c.vlm.text.hidden_size
    flops += (
        3 * 4 * c.vlm.vision.depth * c.patches_per_image * c.patches_per_image * c.vlm.vision.hidden_size * c.num_views
    )
    if c.uses_spatial_encoder and "spatial_encoder" in params:
        se = count(params["spatial_encoder"])
        tokens = patches + 1
        factor = 6 if c.spatial_encoder.trainable == "all" else 4
        flops += factor * se * tokens + 3 * 4 * c.spatial_encoder.depth * tokens * tokens * c.spatial_encoder.dim / 2
    flops += 6 * count(params["head"]) * c.head.horizon + 6 * count(params["adapter"])
    return float(flops)


# ---------------------------------------------------------------------------------------------- inference layouts


def inference_params(params: Any, config: PolicyConfig, layouts=()) -> Any:
    """The training layout's `params` for `config`, the policy of `training.config.with_inference_layouts(...,
    layouts)`: the stacks unscanned ('unscan') and the kernels cast to the compute dtype ('precast') as named."""
    if "unscan" in layouts:
        params = unscan_params(params, AnchorVLA4D(config))
    return cast_kernels(params, config.vlm.dtype) if "precast" in layouts else params


def cast_kernels(params: Any, dtype: Any) -> Any:
    """Every Dense kernel (and the token embedding) in `dtype`, other leaves untouched: what each call would
    otherwise do per use (`layers.Dense` and the embedding cast to the compute dtype before use, so the result is
    the same bit for bit), done once. For inference from float32 weights: a call then reads 2 bytes per weight
    instead of reading 4 and writing 2 before the matrix product reads them."""
    target = jnp.dtype(layers.as_dtype(dtype))

    def cast(path, leaf):
        name = str(getattr(path[-1], "key", path[-1]))
        wider = jnp.dtype(leaf.dtype).itemsize > target.itemsize and jnp.issubdtype(leaf.dtype, jnp.floating)
        return leaf.astype(target) if name in ("kernel", "embedding") and wider else leaf

    return jax.tree_util.tree_map_with_path(cast, params)


def unscan_params(params: Any, target: AnchorVLA4D) -> Any:
    """`params` of a policy with scanned stacks (leaves under `.../layers/...` with a leading layer axis) laid out
    for `target`, the same policy unscanned (`.../layers_<i>/...`): the same weights, nothing recomputed."""
    flat = layers.flatten_names(params)
    out = {}
    for name in layers.flatten_names(abstract_params(target, boxed=False)):
        if name in flat:
            out[name] = flat[name]
            continue
        parts = name.split("/")
        for i, part in enumerate(parts):
            index = part[len("layers_"):] if part.startswith("layers_") else ""
            source = "/".join(parts[:i] + ["layers"] + parts[i + 1:])
            if index.isdigit() and source in flat:
                out[name] = flat[source][int(index)]
                break
        else:
            raise KeyError(f"unscan_params: no parameter for {name!r} in the scanned tree (neither the name nor a "
                           "'layers' stack in its place); are both policies the same apart from their stacks?")
    return layers.unflatten_names(out)
