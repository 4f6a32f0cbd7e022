"""The AnchorVLA4D policy: overfitting, variant switches, sampling, freezing."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from anchorvla_jax.models import layers
from anchorvla_jax.models import policy as P
from anchorvla_jax.models import random_params
from anchorvla_jax.models import qwen2_5_vl as qwen
from anchorvla_jax.models.action_head import ScaleDPConfig
from anchorvla_jax.models.fusion import FusionConfig
from anchorvla_jax.models.policy_inputs import PromptBuilder, assemble_images, model_batch
from anchorvla_jax.models.spatial_encoder import SpatialEncoderConfig
from anchorvla_jax.training import optimizer as opt
from anchorvla_jax.training.train_step import init_train_state, make_train_step

IMAGE = 56  # 4x4 patches, 4 decoder tokens per image


def tiny_config(variant="anchor4d", **overrides) -> P.PolicyConfig:
    base = dict(
        variant=variant,
        vlm=qwen.Config.preset("tiny"),
        spatial_encoder=SpatialEncoderConfig(dim=32, depth=4, num_heads=2, out_dim=64, intermediate_layers=(1, 2)),
        fusion=FusionConfig(token_dim=64, hidden_dim=64, combine_out_dim=64, head_width=32),
        head=ScaleDPConfig(depth=2, width=32, num_heads=2),
        image_size=IMAGE,
        prompt_length=160,
    )
    base.update(overrides)
    return P.PolicyConfig(**base)


def data_batch(batch_size=2, seed=0, anchors=1):
    rng = np.random.default_rng(seed)
    anchor_shape = (batch_size, IMAGE, IMAGE, 3) if anchors == 1 else (batch_size, anchors, IMAGE, IMAGE, 3)
    return {
        "instruction": np.array(
            ["put the spoon on the towel", "put carrot on plate"][:batch_size] * (batch_size // 2 or 1)
        )[:batch_size],
        "anchor_image": rng.integers(0, 256, anchor_shape, dtype=np.uint8),
        "current_image": rng.integers(0, 256, (batch_size, IMAGE, IMAGE, 3), dtype=np.uint8),
        "state": rng.uniform(-1, 1, (batch_size, 7)).astype(np.float32),
        "action_chunk": rng.uniform(-0.9, 0.9, (batch_size, 5, 7)).astype(np.float32),
        "action_chunk_mask": np.ones((batch_size, 5), bool),
    }


@functools.lru_cache(maxsize=None)
def built(config: P.PolicyConfig):
    model = P.AnchorVLA4D(config)
    params = jax.jit(lambda r: nn.meta.unbox(P.init_params(model, r)))(jax.random.PRNGKey(0))
    sample = jax.jit(lambda p, o, r: P.sample_actions(model, p, o, r))
    return model, params, sample


def observation(batch):
    return {k: batch[k] for k in ("input_ids", "attention_mask", "images", "state")}


# "anchor" is "anchor4d" without the spatial encoder (the same head, sampler and VLM path): the two ends suffice.
@pytest.mark.parametrize("variant", ["anchor4d", "vanilla"])
def test_overfits_one_batch_and_samples_land_on_the_targets(variant):
    """The reference's diffusion setting (epsilon prediction, T = 10, DDIM 10 steps, clip): the loss falls
    10x, and the sampled chunks' mean absolute error to the target, averaged over four noise draws, is under
    0.1 (normalised units).

    One sample: with T = 10 the first DDIM steps divide the predicted noise by sqrt(abar_9) = 0.005, so
    sampling needs a very precise model; telling apart several samples through the random tiny VLM takes
    more steps than this suite can afford (two samples need about 3x as many)."""
    config = tiny_config(variant)
    model, params, sample = built(config)
    batch = model_batch(config, data_batch(batch_size=1), PromptBuilder(config))
    labels = opt.trainable_labels(params)
    steps = 800
    tx = opt.make_optimizer(
        opt.OptimizerConfig(
            learning_rate=3e-3, weight_decay=0.0, total_steps=steps, schedule="cosine", warmup_fraction=0.05
        ),
        labels,
    )
    step = jax.jit(make_train_step(lambda p, b, r: P.loss_fn(model, p, b, r), tx, labels), donate_argnums=0)
    # The cached params are shared with other tests; the donated train state gets its own copy.
    state = init_train_state(jax.tree_util.tree_map(jnp.copy, params), tx, jax.random.PRNGKey(1))
    losses = []
    for _ in range(steps):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
    first, last = np.mean(losses[:10]), np.mean(losses[-20:])
    assert last < first / 10, (first, last)
    draws = 4
    repeated = {k: np.repeat(v, draws, axis=0) for k, v in observation(batch).items()}
    actions = np.asarray(sample(state.params, repeated, jax.random.PRNGKey(7)))  # one noise draw per row
    errors = np.abs(actions - batch["action_chunk"]).mean(axis=(1, 2))
    assert errors.mean() < 0.1, errors


def test_vanilla_ignores_the_anchor_and_anchor_variant_uses_it():
    raw_a, raw_b = data_batch(seed=0), data_batch(seed=0)
    raw_b["anchor_image"] = data_batch(seed=5)["anchor_image"]
    outs = {}
    for variant in ("vanilla", "anchor"):
        config = tiny_config(variant)
        model, params, sample = built(config)
        prompts = PromptBuilder(config)
        a = sample(params, observation(model_batch(config, raw_a, prompts)), jax.random.PRNGKey(3))
        b = sample(params, observation(model_batch(config, raw_b, prompts)), jax.random.PRNGKey(3))
        outs[variant] = float(jnp.abs(a - b).max())
    assert outs["vanilla"] == 0.0
    assert outs["anchor"] > 1e-4


def test_spatial_encoder_removed_at_inference_does_not_depend_on_its_parameters():
    config = tiny_config("anchor4d", spatial_encoder_at_inference=False)
    model, params, sample = built(config)
    batch = observation(model_batch(config, data_batch(), PromptBuilder(config)))
    perturbed = dict(params)
    perturbed["spatial_encoder"] = jax.tree_util.tree_map(lambda x: x + 1.0, params["spatial_encoder"])
    a = sample(params, batch, jax.random.PRNGKey(0))
    b = sample(perturbed, batch, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # ...while the default variant does depend on them
    config_on = tiny_config("anchor4d")
    _, params_on, sample_on = built(config_on)
    perturbed_on = {
        **params_on, "spatial_encoder": jax.tree_util.tree_map(lambda x: x + 1.0, params_on["spatial_encoder"])
    }
    assert float(jnp.abs(
        sample_on(params_on, batch, jax.random.PRNGKey(0)) - sample_on(perturbed_on, batch, jax.random.PRNGKey(0))
    ).max()) > 1e-5


def test_frozen_spatial_encoder_receives_no_update_but_its_adapters_do():
    config = tiny_config("anchor4d")
    model, params, _ = built(config)
    frozen, unfrozen = P.frozen_parameter_patterns(config)
    labels = opt.trainable_labels(params, frozen, unfrozen)
    counts = opt.count_by_label(params, labels)
    assert counts["frozen"] > 0 and counts["train"] > 0
    tx = opt.make_optimizer(opt.OptimizerConfig(learning_rate=1e-2), labels)
    step = jax.jit(make_train_step(lambda p, b, r: P.loss_fn(model, p, b, r), tx, labels))
    batch = model_batch(config, data_batch(), PromptBuilder(config))
    before = jax.tree_util.tree_map(np.asarray, params)
    state, _ = step(init_train_state(params, tx, jax.random.PRNGKey(0)), batch)
    after = jax.tree_util.tree_map(np.asarray, state.params)
    flat_labels = opt.path_names(labels)
    for name, lbl, b, a in zip(jax.tree_util.tree_leaves(flat_labels), jax.tree_util.tree_leaves(labels),
                               jax.tree_util.tree_leaves(before), jax.tree_util.tree_leaves(after)):
        if lbl == opt.FROZEN:
            np.testing.assert_array_equal(a, b, err_msg=name)
    se = after["spatial_encoder"]
    assert not np.array_equal(se["proj_embed"]["kernel"], before["spatial_encoder"]["proj_embed"]["kernel"])
    assert not np.array_equal(se["final_projection"]["kernel"], before["spatial_encoder"]["final_projection"]["kernel"])


@pytest.mark.parametrize(
    "overrides",
    [
        dict(
            injection="head_cross_attention",
            head=ScaleDPConfig(depth=3, width=32, num_heads=2, cross_attention_layers=(0, 2), context_dim=64),
        ),
        dict(injection="decoder_cross_attention"),
        dict(
            anchor_format="stride_20", num_cameras=3, anchor_cameras=1, image_width=84, mask_padded_actions=True,
            head=ScaleDPConfig(depth=2, width=32, num_heads=2, action_dim=12, horizon=50),
            fusion=FusionConfig(
                token_dim=64, hidden_dim=64, combine_out_dim=64, head_width=32, state_dim=12, use_state=False
            ),
        ),
    ],
    ids=[
        "head_cross_attention",
        "decoder_cross_attention",
        "stride20_three_cameras_one_anchored_56x84_12d_horizon50_no_proprio",
    ],
)
def test_variants_build_train_and_sample(overrides):
    config = tiny_config("anchor4d", **overrides)
    if config.num_cameras == 3:  # 3 past frames of the one anchored camera + 3 current views; 4 x 6 patches each
        assert config.num_views == 6 and config.patch_grid == (4, 6) and config.tokens_per_image == 6
    model = P.AnchorVLA4D(config)
    params = jax.jit(lambda r: nn.meta.unbox(P.init_params(model, r)))(jax.random.PRNGKey(0))
    b = 2
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (b, config.num_views, *config.image_shape, 3), dtype=np.uint8)
    batch = {
        **PromptBuilder(config)(["pick up the cup"] * b),
        "images": images,
        "state": rng.normal(size=(b, config.fusion.state_dim)).astype(np.float32),
        "action_chunk": rng.uniform(-1, 1, (b, config.head.horizon, config.head.action_dim)).astype(np.float32),
        "action_chunk_mask": np.ones((b, config.head.horizon), bool),
    }
    loss, aux = jax.jit(lambda p, x, r: P.loss_fn(model, p, x, r))(params, batch, jax.random.PRNGKey(0))
    assert np.isfinite(float(loss)) and np.isfinite(float(aux["x0_error"]))
    actions = jax.jit(lambda p, o, r: P.sample_actions(model, p, o, r))(
        params, observation(batch), jax.random.PRNGKey(1)
    )
    assert actions.shape == (b, config.head.horizon, config.head.action_dim)
    assert np.all(np.abs(np.asarray(actions)) <= 1.0 + 1e-6)  # clip_sample keeps x0 in [-1, 1]


def test_config_errors_name_the_problem():
    with pytest.raises(ValueError, match="policy.variant"):
        tiny_config("anchorvla")
    with pytest.raises(ValueError, match="needs the spatial encoder"):
        tiny_config("anchor", injection="decoder_cross_attention")
    with pytest.raises(ValueError, match="multiple of 28"):
        tiny_config(image_size=50)
    with pytest.raises(ValueError, match="image_width must be a multiple of 28"):
        tiny_config(image_width=60)
    with pytest.raises(ValueError, match="anchor_cameras must be in"):
        tiny_config(num_cameras=2, anchor_cameras=3)
    config = tiny_config()
    with pytest.raises(ValueError, match="needs 1 anchor images"):
        assemble_images(config, np.zeros((1, IMAGE, IMAGE, 3), np.uint8), np.zeros((1, 2, IMAGE, IMAGE, 3), np.uint8))
    with pytest.raises(ValueError, match="no room for the instruction"):
        PromptBuilder(tiny_config(prompt_length=40))


def test_long_instructions_are_truncated_and_counted():
    config = tiny_config()
    prompts = PromptBuilder(config)
    out = prompts(["x" * 500, "short"])
    assert out["input_ids"].shape == (2, config.prompt_length)
    assert prompts.truncated == 1
    assert out["attention_mask"][0].sum() == config.prompt_length
    assert (out["input_ids"][0] == config.vlm.tokens.image_pad).sum() == config.num_views * config.tokens_per_image


def test_timing_params_have_the_init_layout_without_compiling_the_model():
    config = tiny_config("anchor4d")
    model, real, sample = built(config)
    fast = random_params.timing_params(model, seed=1, std=0.05)
    real_leaves, real_tree = jax.tree_util.tree_flatten_with_path(real)
    fast_leaves, fast_tree = jax.tree_util.tree_flatten_with_path(fast)
    assert real_tree == fast_tree
    kernels = []
    for (path, a), (_, b) in zip(real_leaves, fast_leaves):
        assert a.shape == b.shape and a.dtype == b.dtype, (
            jax.tree_util.keystr(path), a.shape, b.shape, a.dtype, b.dtype
        )
        name = path[-1].key
        values = np.asarray(b, np.float32)
        if name == "scale":
            assert np.all(values == 1.0), jax.tree_util.keystr(path)
        elif name == "bias":
            assert np.all(values == 0.0), jax.tree_util.keystr(path)
        elif values.size >= 1000:
            kernels.append(values.std())
            assert abs(values.mean()) < 0.005 and np.abs(values).max() <= 0.05 * 3 ** 0.5 * 1.01, (
                jax.tree_util.keystr(path)
            )
    assert kernels and all(0.048 < s < 0.052 for s in kernels), kernels
    assert not np.array_equal(np.asarray(random_params.timing_params(model, seed=2, std=0.05)["head"]["pos_embed"]),
                              np.asarray(fast["head"]["pos_embed"])), "the seed should change the values"
    # The same leaves placed by a given sharding tree, and the sampler runs on them.
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    placed = random_params.timing_params(model, seed=1, std=0.05,
                                         shardings=jax.tree_util.tree_map(lambda _: device, real))
    assert all(x.sharding == device for x in jax.tree_util.tree_leaves(placed))
    # Batch 4: the shapes the overfitting test sampled at, so the compiled sampler is shared.
    batch = model_batch(config, data_batch(4), PromptBuilder(config))
    actions = sample(fast, observation(batch), jax.random.PRNGKey(2))
    assert actions.shape == (4, 5, 7) and np.all(np.isfinite(np.asarray(actions, np.float32)))
    # benchmark_params picks between the two: the hash fill by default, the model's own init on request.
    def trees_equal(x, y):  # to float rounding: the init runs jitted in one and eagerly in the other
        return all(np.allclose(np.asarray(p), np.asarray(q), rtol=1e-5, atol=1e-7)
                   for p, q in zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y), strict=True))

    assert trees_equal(random_params.benchmark_params(model, seed=3), random_params.timing_params(model, seed=3))
    assert trees_equal(random_params.benchmark_params(model, seed=0, flax_init=True),
                      jax.tree_util.tree_map(np.asarray, nn.meta.unbox(P.init_params(model, jax.random.PRNGKey(0)))))


@pytest.mark.parametrize("scan", [False, True], ids=["layers_unscanned", "layers_scanned"])
def test_cached_anchor_prefix_gives_the_whole_prompt_pass(scan):
    """Decoding only the prompt after the anchor, on the cached keys, values and hidden states of the part up to
    it, gives the whole pass's condition (two instructions of different lengths: different right padding)."""
    config = tiny_config("anchor4d")  # the tiny preset's decoder layers are unscanned, without remat
    assert not config.vlm.text_stack.scan
    if scan:
        config = tiny_config(
            "anchor4d", vlm=config.vlm.replace(text_stack=layers.StackOptions(scan=True, remat="full"))
        )
    model, params, _ = built(config)
    prompts = PromptBuilder(config)
    batch = observation(model_batch(config, data_batch(), prompts))
    ids, p, tokens = np.asarray(batch["input_ids"]), prompts.anchor_prefix_length, config.vlm.tokens
    assert (ids[:, p - 1] == tokens.vision_end).all() and (ids[:, :p] == tokens.image_pad).sum(1).tolist() == [4, 4]
    assert len(set(np.asarray(batch["attention_mask"]).sum(1).tolist())) == 2
    variables = {"params": params}
    embeds = model.apply(variables, batch["images"], method=P.AnchorVLA4D.encode_images)
    prefix = jax.jit(P.anchor_prefix_cache, static_argnums=(0, 4))(model, params, ids, embeds[:, :1], p)
    text = config.vlm.text
    assert prefix["key"].shape == (2, text.num_hidden_layers, p, text.num_key_value_heads, text.head_dim)
    assert prefix["hidden"].shape == (2, p, text.hidden_size)

    def condition(prefix):
        cond, _, _ = model.apply(variables, batch["input_ids"], batch["attention_mask"], batch["images"],
                                 batch["state"], image_embeds=embeds, prefix=prefix,
                                 method=P.AnchorVLA4D.condition)
        return np.asarray(cond)

    whole, cached = condition(None), condition(prefix)
    np.testing.assert_allclose(cached, whole, rtol=1e-5, atol=1e-5)
    # The cache is what the call reads: other values, or other hidden states, give another condition.
    assert np.abs(condition({**prefix, "value": prefix["value"] + 1.0}) - whole).max() > 1e-3
    assert np.abs(condition({**prefix, "hidden": prefix["hidden"] + 1.0}) - whole).max() > 1e-3


def test_inference_layouts_give_the_training_layouts_chunks():
    """The evaluation's cached call (anchor embeddings and decoder prefix from the first step) in the inference
    layouts (`with_inference_layouts`: stacks unscanned, attention 'flash') gives the training layout's chunks for the
    same noise (float32 compute: to rounding)."""
    from anchorvla_jax.training import config as config_lib
    from anchorvla_jax.training import prompts as prompts_lib

    c = config_lib.base_config()
    config_lib.use_tiny_sizes(c.model)  # the training layout: scanned, rematerialised VLM and SE
    c.model.dtype = "float32"

    def cached_chunks(config, params, obs):
        model = P.AnchorVLA4D(config)
        prompts = PromptBuilder(config)

        def call(p, o):
            embeds = model.apply({"params": p}, o["images"], method=P.AnchorVLA4D.encode_images)
            prefix = P.anchor_prefix_cache(model, p, o["input_ids"], embeds[:, :1], prompts.anchor_prefix_length)
            return P.sample_actions(model, p, o, jax.random.PRNGKey(7), image_embeds=embeds, prefix=prefix)

        return np.asarray(jax.jit(call)(params, obs))

    base, prompts = prompts_lib.policy_and_prompts(c)  # prompt_length derived and written into c
    assert base.vlm.text_stack.scan and base.spatial_encoder.stack.scan
    obs = observation(model_batch(base, data_batch(), prompts))
    params = random_params.timing_params(P.AnchorVLA4D(base), seed=1, std=0.2)
    fast = config_lib.policy_config(config_lib.with_inference_layouts(c, ("flash", "unscan")).model)
    assert fast.vlm.attention_impl == fast.spatial_encoder.attention_impl == "flash" and not fast.vlm.text_stack.scan
    assert c.model.attention_impl == "auto" and c.model.vlm.scan  # the training config is left as it was
    fast_params = P.inference_params(params, fast, ("flash", "unscan"))
    assert "layers_1" in fast_params["vlm"]["language_model"]["layers"]
    reference = cached_chunks(base, params, obs)
    np.testing.assert_allclose(cached_chunks(fast, fast_params, obs), reference, rtol=1e-4, atol=1e-4)
    assert np.mean(np.abs(reference) < 0.99) > 0.5 and np.abs(reference).max() > 0.05  # not pinned at 0 or the clip


def test_kernels_cast_once_are_what_each_dense_layer_computes():
    """`cast_kernels` casts the leaves that `layers.Dense` and the token embedding cast before every use (so a
    call on the cast weights computes the same bits), and leaves alone those used in float32 (LayerNorm)."""
    params = P.abstract_params(P.AnchorVLA4D(tiny_config("anchor4d")), boxed=False)
    cast = jax.eval_shape(lambda p: P.cast_kernels(p, "bfloat16"), params)
    flat, flat_cast = layers.flatten_names(params), layers.flatten_names(cast)
    changed = {name for name in flat if flat_cast[name].dtype != flat[name].dtype}
    assert changed == {name for name in flat if name.rsplit("/", 1)[-1] in ("kernel", "embedding")}
    assert all(flat_cast[name].dtype == jnp.bfloat16 for name in changed)
    x = np.random.default_rng(0).normal(size=(3, 64)).astype(np.float32)
    dense = layers.Dense(16, dtype=jnp.bfloat16)
    w = dense.init(jax.random.PRNGKey(0), x)
    w_cast = jax.tree_util.tree_map(lambda a: a.astype(jnp.bfloat16) if a.ndim == 2 else a, w)
    np.testing.assert_array_equal(
        np.asarray(dense.apply(w_cast, x), np.float32), np.asarray(dense.apply(w, x), np.float32)
    )
