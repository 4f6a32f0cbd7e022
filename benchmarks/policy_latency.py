"""Latency of one full-size policy call: batch 1, two 224x224 images, 10 DDIM steps, bf16, random weights.

    PYTHONPATH=. python benchmarks/policy_latency.py [--variants anchor4d,anchor4d:unscanned,anchor] [--breakdown]
        [--cached] [--batch 1] [--iters 30] [--out f.json]
    PYTHONPATH=. python benchmarks/policy_latency.py --flops --cached --batch 96    # FLOPs per call, on a CPU
    PYTHONPATH=. python benchmarks/policy_latency.py --variants anchor4d,anchor4d+flash+unscan+precast \
        --batch 96 --cached --param-dtype float32 --profile /tmp/prof    # the evaluation's call, profiled
    PYTHONPATH=. python benchmarks/policy_latency.py --tiny --variants anchor4d,anchor4d+flash+unscan --cached \
        --iters 2 --profile /tmp/prof --profile-calls 2    # smoke test on a CPU

The call is `sample_actions` jitted end to end (ViT, decoder, spatial encoder, fusion, the scanned DDIM
loop over the head). Reported: the median and p90 over `iters` calls after warm-up. `--cached` also times the
call that every step of an episode after its first makes in `eval.py`: the anchor's ViT embeddings and the
decoder's pass up to the anchor come from the first step (`PolicyRuntime`'s caches). Variants of one base share
its weights, and report how far their chunks are from the first one's for the same noise (`chunk_max_abs_diff`).
`--profile DIR` adds a device profile of each timed call, reduced to tables (`trace_summary.py`).
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.models import diffusion
from anchorvla_jax.models import policy as P
from anchorvla_jax.models import random_params
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import prompts as prompts_lib
from anchorvla_jax.training.metrics import xla_cost

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import trace_summary  # noqa: E402  (benchmarks/, beside this script)



INFERENCE_OPTIONS = config_lib.INFERENCE_LAYOUTS + ("unroll",)  # and the DDIM loop unrolled


def parse_spec(spec: str) -> tuple[str, str, tuple[str, ...]]:
    """`variant[:layout][+option...]` -> (variant, layout, options); see `time_variant`."""
    head, *options = spec.split("+")
    variant, _, layout = head.partition(":")
    if layout not in ("", "unscanned", "unrolled"):
        raise ValueError(f"unknown layout suffix {layout!r} in {spec!r}; the suffixes are ':unscanned' and ':unrolled'")
    unknown = [o for o in options if o not in INFERENCE_OPTIONS]
    if unknown:
        raise ValueError(f"unknown option(s) {unknown} in {spec!r}; the options are {', '.join(INFERENCE_OPTIONS)}")
    return variant, layout, tuple(options)


# The weights of the last base (variant, layout, dtype) made, so that the variants of one base share them: their
# chunks are then comparable, and the random init is paid once.
_BASE: dict = {}


def base_weights(model: P.AnchorVLA4D, key: tuple, flax_init: bool):
    if _BASE.get("key") != key:
        _BASE.clear()
        _BASE.update(key=key, params=random_params.benchmark_params(model, seed=0, flax_init=flax_init))
        jax.block_until_ready(_BASE["params"])
    return _BASE["params"]


def time_variant(spec: str, args, references: dict, result: dict, save=lambda: None) -> dict:
    """`spec` is a model variant, optionally suffixed `:unscanned` (the VLM and SE layer stacks Python-unrolled
    instead of `nn.scan`ned: the same weights in another layout, and no while loop per stack on the device) or
    `:unrolled` (that, and the DDIM loop unrolled too: the call is straight-line code, one graph of kernels), then
    any of the inference options `+flash` (attention 'flash': cuDNN's fused kernel on the ViT's windows as blocks,
    the spatial encoder and the decoder after a cached prefix), `+unscan` (the base's scanned weights converted
    to unscanned stacks, `policy.unscan_params`), `+precast` (Dense kernels cast to the compute dtype once,
    `policy.cast_kernels`) and `+unroll` (the DDIM loop unrolled). Variants with the same base (variant, layout)
    share its weights; each one's chunks are compared with the first one's (`references`) for the same noise.
    Figures go into `result` as they are measured, and `save()` writes them out after each, so a stage cut off
    by its time limit keeps what it measured."""
    variant, layout, options = parse_spec(spec)
    unroll = layout == "unrolled" or "unroll" in options
    c = config_lib.base_config()
    c.model.variant = variant
    c.model.param_dtype = args.param_dtype
    if layout in ("unscanned", "unrolled") or args.flops:
        # XLA's cost analysis counts a while loop's body once: the FLOP count needs the layers unrolled.
        c.model.vlm.scan = False
        c.model.spatial_encoder.scan = False
    if args.tiny:
        config_lib.use_tiny_sizes(c.model)
    c.tokenizer = args.tokenizer
    base_policy, prompts = prompts_lib.policy_and_prompts(c)
    c.model.prompt_length = base_policy.prompt_length  # the inference layouts below keep the resolved length
    layouts = [o for o in options if o in config_lib.INFERENCE_LAYOUTS]
    policy = config_lib.policy_config(config_lib.with_inference_layouts(c, layouts).model)
    model = P.AnchorVLA4D(policy)
    rng = np.random.default_rng(0)
    b = args.batch
    images = rng.integers(0, 256, (b, policy.num_views, policy.image_size, policy.image_size, 3), dtype=np.uint8)
    obs = {**prompts(["put the spoon on the towel"] * b), "images": images, "state": np.zeros((b, 7), np.float32)}
    steps = len(diffusion.inference_timesteps(policy.diffusion, None))
    anchors, prefix_length = policy.num_anchor_images, prompts.anchor_prefix_length

    def full(p, o, r):
        return P.sample_actions(model, p, o, r, unroll=unroll)

    def one_step(p, o, r):
        return P.sample_actions(model, p, o, r, num_inference_steps=1, unroll=unroll)

    def anchor_cache(p, o):
        """What an episode's first step leaves in the runtime's memory: the anchor's ViT embeddings, the decoder
        prefix."""
        embeds = model.apply({"params": p}, o["images"][:, :anchors], method=P.AnchorVLA4D.encode_images)
        return embeds, P.anchor_prefix_cache(model, p, o["input_ids"], embeds, prefix_length)

    def cached(p, o, r, anchor_embeds, prefix):
        current = model.apply({"params": p}, o["images"][:, anchors:], method=P.AnchorVLA4D.encode_images)
        embeds = jax.numpy.concatenate([anchor_embeds.astype(current.dtype), current], axis=1)
        return P.sample_actions(model, p, o, r, image_embeds=embeds, prefix=prefix, unroll=unroll)

    with_cache = args.cached and variant != "vanilla"
    result.update(batch=b, ddim_steps=steps, prompt_tokens=int(obs["attention_mask"].sum() // b),
                  prompt_length=policy.prompt_length, tokenizer=prompts.tokenizer.identity()["kind"])
    if args.flops:
        # XLA's FLOP estimate of each call, lowered on abstract parameters: nothing is allocated or run. The
        # DDIM loop stays a loop, so its head pass is counted once, not `steps` times.
        params = P.abstract_params(model, boxed=False)
        result["params"] = P.layers.count_params(params)
        key = jax.random.PRNGKey(0)
        result["full_tflop"] = _tflop(full, params, obs, key)
        if with_cache:
            cache = jax.eval_shape(anchor_cache, params, obs)
            result.update(cached_tflop=_tflop(cached, params, obs, key, *cache), prefix_tokens=prefix_length)
        print(f"{spec} at batch {b}: {json.dumps(result)}", flush=True)
        return result
    t0 = time.perf_counter()
    base_model = P.AnchorVLA4D(base_policy)
    base_key = (variant, layout, args.param_dtype, args.tiny)
    params = base_weights(base_model, base_key, args.flax_init)  # the timing does not depend on the values
    params = P.inference_params(params, policy, layouts)
    jax.block_until_ready(params)
    obs = jax.device_put(obs)
    result["init_s"] = time.perf_counter() - t0
    result["params"] = P.layers.count_params(params)
    slug = "".join(ch if ch.isalnum() else "_" for ch in spec) + f"_b{b}"
    if not (args.cached_only and with_cache):
        _time_whole_call(spec, result, references, base_key, jax.jit(full), jax.jit(one_step), params, obs, steps,
                         args, slug, save)
    if with_cache:
        cache = jax.jit(anchor_cache)(params, obs)
        act_cached = jax.jit(cached)
        medc, p90c, _, compile_c, chunk_c = _time_call(act_cached, (params, obs), args.iters, cache)
        result.update(cached_median_ms=medc, cached_p90_ms=p90c, cached_compile_s=compile_c,
                      prefix_tokens=prefix_length)
        result.update({f"cached_{k}": v
                       for k, v in _compare(references, (base_key, b, "cached"), spec, chunk_c).items()})
        print(f"{spec}: with the anchor's embeddings and decoder prefix cached ({prefix_length} of "
              f"{result['prompt_tokens']} prompt tokens): median {medc:.1f} ms, p90 {p90c:.1f} ms", flush=True)
        save()
        if args.profile:
            result["profile_cached"] = _profile(act_cached, (params, obs), cache, args, f"{slug}_cached",
                                                f"{spec}, batch {b}: the cached call (an episode's later steps)")
    return result


def _time_whole_call(spec, result, references, base_key, act, one_step, params, obs, steps, args, slug, save):
    """The whole call (an episode's first step, or every step without the caches): median, its split, a profile."""
    b = args.batch
    med, p90, times, compile_s, chunk = _time_call(act, (params, obs), args.iters)
    print(f"{spec}: {result['params'] / 1e9:.3f}B params, batch {b}, median {med:.1f} ms, p90 {p90:.1f} ms "
          f"(compile {compile_s:.0f}s)", flush=True)
    result.update(median_ms=med, p90_ms=p90, min_ms=float(np.min(times)), compile_s=compile_s)
    result.update(_compare(references, (base_key, b, "full"), spec, chunk))
    save()
    if args.breakdown and steps > 1:
        # One DDIM step against `steps`: the slope is the cost of one head pass, the rest is the conditioning
        # (ViT, decoder, SE, fusion) that runs once per call.
        med1, _, _, _, _ = _time_call(one_step, (params, obs), args.iters)
        per_step = (med - med1) / (steps - 1)
        result.update(one_step_median_ms=med1, per_ddim_step_ms=per_step, conditioning_ms=med1 - per_step)
        print(f"{spec}: 1 step {med1:.1f} ms -> {per_step:.2f} ms per DDIM step, conditioning {med1 - per_step:.1f} ms",
              flush=True)
    if args.profile:
        result["profile_full"] = _profile(act, (params, obs), (), args, f"{slug}_full",
                                          f"{spec}, batch {b}: the whole call")
        save()


def _compare(references: dict, key, spec: str, chunk) -> dict:
    """The chunk's distance from the first chunk of the same base weights, batch and call (the same noise)."""
    chunk = np.asarray(jax.device_get(chunk), np.float64)
    if key not in references:
        references[key] = (spec, chunk)
        # Samples are clipped to [-1, 1]: a reference pinned there would make every comparison read zero.
        return {"chunk_clipped_share": float(np.mean(np.abs(chunk) >= 0.999))}
    ref_spec, ref = references[key]
    return {"chunk_reference": ref_spec, "chunk_max_abs_diff": float(np.abs(chunk - ref).max()),
            "chunk_rel_fro_diff": float(np.linalg.norm(chunk - ref) / max(np.linalg.norm(ref), 1e-30))}


def _profile(act, args_, extra, cli, name: str, title: str) -> dict:
    """A few calls under the profiler, reduced to tables in --profile's directory; the headline figures back."""
    try:
        summary = trace_summary.profile_calls(lambda i: act(*args_, jax.random.PRNGKey(100 + i), *extra),
                                              cli.profile_calls, cli.profile, name, title,
                                              **trace_summary.backend_patterns())
    except Exception as e:  # noqa: BLE001 - the timing stands; a profiler that fails here is reported, not fatal
        print(f"profile {name}: FAILED {type(e).__name__}: {str(e)[:300]}", flush=True)
        return {"error": f"{type(e).__name__}: {str(e)[:300]}"}
    if "error" in summary:
        return {"error": summary["error"]}
    top = summary["top_kernels"][0]
    return {"idle_share": summary["idle"]["idle_share"], "wall_ms": summary["idle"]["wall_ms"],
            "kernels_per_call": summary["kernel_events"] / max(cli.profile_calls, 1),
            "top_kernel": top["name"][:120], "top_kernel_share": top["share"], "table": f"{name}.md"}


def _tflop(fn, params, obs, key, *extra) -> float:
    return xla_cost(jax.jit(fn).lower(params, obs, key, *extra))["flops"] / 1e12


def _time_call(act, args, iters, extra=()):
    """(median ms, p90 ms, all times, first-call seconds, the first call's output) of `act(*args, rng, *extra)` over
    `iters` calls; the first call (compilation included) uses PRNGKey(0)."""
    t0 = time.perf_counter()
    first = jax.block_until_ready(act(*args, jax.random.PRNGKey(0), *extra))
    compile_s = time.perf_counter() - t0
    for _ in range(3):
        jax.block_until_ready(act(*args, jax.random.PRNGKey(1), *extra))
    times = []
    for i in range(iters):
        t0 = time.perf_counter()
        jax.block_until_ready(act(*args, jax.random.PRNGKey(i), *extra))
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 90)), times, compile_s, first


def main(argv=None):
    parser = ArgumentParser()
    parser.add_argument("--variants", default="anchor4d,anchor",
                        help="comma-separated variants, each optionally ':unscanned' or ':unrolled' and '+' options "
                             f"({', '.join(INFERENCE_OPTIONS)}), for example anchor4d:unrolled or "
                             "anchor4d+flash+unscan")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--out", default=None)
    parser.add_argument("--flax-init", action="store_true",
                        help="initialise through the model's own init (compiles the forward pass; slow at full size)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also time one DDIM step, which splits the call into conditioning and per-step head cost")
    parser.add_argument("--cached", action="store_true",
                        help="also time the call with the anchor's ViT embeddings and decoder prefix cached "
                             "(eval steps after the first)")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes, to smoke-test on a CPU")
    parser.add_argument("--tokenizer", default="",
                        help="'byte' or a tokenizer directory (e.g. built by python -m "
                             "anchorvla_jax.weights.qwen_tokenizer); the prompt length is derived from it "
                             "(default: the byte tokenizer)")
    parser.add_argument("--batch", type=int, default=1, help="observations per call (the evaluation's is 96)")
    parser.add_argument("--flops", action="store_true",
                        help="print XLA's FLOP estimate of each call instead of timing it (abstract weights, layers "
                             "unrolled; the DDIM loop's head pass counted once; runs on a CPU)")
    parser.add_argument("--param-dtype", default="bfloat16", choices=("bfloat16", "float32"),
                        help="the weights' dtype (compute is bf16 either way); float32 is what a training checkpoint "
                             "restores, and what eval.py runs")
    parser.add_argument("--profile", default=None, metavar="DIR",
                        help="also profile --profile-calls calls of each timed call and write the reduced tables "
                             "(benchmarks/trace_summary.py) into DIR")
    parser.add_argument("--profile-calls", type=int, default=5)
    parser.add_argument("--cached-only", action="store_true",
                        help="with --cached, time only the cached call (what an evaluation makes at every step "
                             "but the first)")
    args = parser.parse_args(argv)
    results = {"device": jax.devices()[0].device_kind, "date": time.strftime("%Y-%m-%d"), "jax": jax.__version__,
               "batch": args.batch, "param_dtype": args.param_dtype}
    references: dict = {}

    def save():
        if args.out:
            with open(args.out, "w") as f:
                json.dump(results, f, indent=2)

    for variant in args.variants.split(","):
        results[variant] = {}
        try:
            time_variant(variant, args, references, results[variant], save)
        except Exception as e:  # one variant failing (say, a kernel the GPU refuses) still leaves the others
            results[variant]["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
            print(f"{variant}: FAILED {results[variant]['error']}", flush=True)
        save()
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
