"""Full-size Qwen2.5-VL-3B parity with transformers and forward latency, on one GPU.

    PYTHONPATH=. python benchmarks/qwen_3b_gpu.py [--out results.json]

Random weights with the released shapes (transformers' own init), two 224x224 images (anchor and
current) plus the anchor prompt. Reports, against transformers in float32:
  * the relative error (max |ours - theirs| / max |theirs|, and the relative Frobenius norm) of the final
    hidden states in float32, with bfloat16 compute on float32 weights (the setting of the CPU parity test
    and of training), and with bfloat16 weights (inference);
  * the same errors for transformers' own bfloat16 forward, the yardstick for what bfloat16 costs at this
    depth;
  * the median latency of our jitted bf16 forward at batch 1 and of transformers' bf16 forward
    (PyTorch eager, SDPA attention) on the same input, in the same process, on the same GPU.

`--text-layers N` keeps the 3B widths with N decoder layers (the error-versus-depth study; on a CPU the
full model and its float32 reference do not fit 24 GB together).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import os
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # torch shares the GPU

import jax
import jax.numpy as jnp
import numpy as np
import torch
import transformers

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.models import qwen2_5_vl as q
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import prompts as prompts_lib
from anchorvla_jax.weights import qwen2_5_vl as qw


def median_ms(fn, warmup=3, iters=20):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times)), float(np.percentile(times, 90))


def errors(ours, theirs, valid) -> dict:
    """max |ours - theirs| / max |theirs| and ||ours - theirs|| / ||theirs|| over the valid tokens."""
    a, b = np.asarray(ours, np.float64)[valid], np.asarray(theirs, np.float64)[valid]
    return {"max": float(np.abs(a - b).max() / np.abs(b).max()),
            "fro": float(np.linalg.norm(a - b) / np.linalg.norm(b))}


def bf16_forward(config, impl, param_dtype, grid):
    model16 = q.Qwen2_5_VLModel(config.replace(dtype="bfloat16", param_dtype=param_dtype, attention_impl=impl))
    return jax.jit(lambda p, i, m, pv: model16.apply({"params": p}, input_ids=i, attention_mask=m, pixel_values=pv,
                                                     image_grid_thw=grid))


def time_bf16(config, impl, params16, dev_inputs, grid, theirs, valid, iters, warmup):
    """(errors vs the float32 reference, median ms, p90 ms) of our jitted forward with bf16 weights."""
    fwd16 = bf16_forward(config, impl, "bfloat16", grid)
    err16 = errors(fwd16(params16, *dev_inputs).astype(jnp.float32), theirs, valid)
    med, p90 = median_ms(lambda: fwd16(params16, *dev_inputs).block_until_ready(), warmup=warmup, iters=iters)
    return err16, med, p90


def main():
    parser = ArgumentParser()
    parser.add_argument("--out", default=None)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--preset", default="3b", help="a smaller preset smoke-tests this script on a CPU")
    parser.add_argument("--impls", default="xla,cudnn", help="attention implementations to time on a GPU")
    parser.add_argument("--text-layers", type=int, default=None, help="decoder layers (default: the preset's)")
    parser.add_argument("--tokenizer", default="", help="a tokenizer directory (python -m anchorvla_jax.weights."
                        "qwen_tokenizer --out DIR) for Qwen's prompt length; default: the byte tokenizer")
    args = parser.parse_args()
    device = "cuda" if torch.cuda.is_available() else "cpu"

    config = q.Config.preset(args.preset)
    if args.text_layers:
        config = config.replace(text=dataclasses.replace(config.text, num_hidden_layers=args.text_layers))
    rng = np.random.default_rng(0)
    experiment = config_lib.base_config()  # only to choose the tokenizer the way training and evaluation do
    experiment.model.vlm.preset, experiment.tokenizer = args.preset, args.tokenizer or "byte"
    tok = prompts_lib.tokenizer_for(experiment)
    proc = q.ImageProcessor()
    images = [rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(2)]
    pix = proc(images)
    prompt = q.anchor_prompt_ids(tok, "put the spoon on the towel", proc.num_image_tokens(224, 224))
    batch = q.pad_batch([prompt], config.tokens.pad)
    inputs = {**batch, **pix}
    print(f"sequence length {batch['input_ids'].shape[1]}, pixel_values {pix['pixel_values'].shape}", flush=True)

    # ---------------- transformers reference, float32, no TF32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.manual_seed(0)
    hf_config = transformers.Qwen2_5_VLConfig(**config.to_hf_dict())
    t0 = time.time()
    with torch.device(device):
        hf = transformers.Qwen2_5_VLForConditionalGeneration(hf_config).eval()
    print(f"transformers model built in {time.time() - t0:.1f}s", flush=True)
    ids = torch.as_tensor(batch["input_ids"], dtype=torch.long, device=device)
    hf_kwargs = dict(
        input_ids=ids,
        attention_mask=torch.as_tensor(batch["attention_mask"], device=device),
        pixel_values=torch.as_tensor(pix["pixel_values"], device=device),
        image_grid_thw=torch.as_tensor(pix["image_grid_thw"], device=device),
    )
    if "mm_token_type_ids" in inspect.signature(hf.model.forward).parameters:
        hf_kwargs["mm_token_type_ids"] = (ids == config.tokens.image_pad).int()
    with torch.no_grad():
        theirs = hf.model(**hf_kwargs).last_hidden_state.float().cpu().numpy()

    valid = batch["attention_mask"].astype(bool)
    state = {k: v.detach().cpu().numpy() for k, v in hf.state_dict().items()}
    results = {"device": torch.cuda.get_device_name() if device == "cuda" else "cpu", "date": time.strftime("%Y-%m-%d"),
               "seq_len": int(batch["input_ids"].shape[1]), "text_layers": config.text.num_hidden_layers,
               "jax": jax.__version__, "transformers": transformers.__version__, "torch": torch.__version__}

    def save():  # after every section, so a stage that runs out of time still leaves what it measured
        if args.out:
            with open(args.out, "w") as f:
                json.dump(results, f, indent=2)

    # Transformers' own bf16 pass comes first: it is the cheapest section (eager, no compile) and the yardstick
    # the others are read against, and its weights leave the GPU before JAX needs the memory.
    # ---------------- transformers bf16 error and latency, SDPA attention, same GPU, same process
    hf = hf.to(torch.bfloat16)
    hf.config._attn_implementation = "sdpa"
    for sub in (hf.model.visual.config, hf.model.language_model.config):
        sub._attn_implementation = "sdpa"
    hf_kwargs["pixel_values"] = hf_kwargs["pixel_values"].to(torch.bfloat16)

    def hf_call(model=hf):
        with torch.no_grad():
            out = model.model(**hf_kwargs)
        if device == "cuda":
            torch.cuda.synchronize()
        return out

    err = errors(hf_call().last_hidden_state.float().cpu().numpy(), theirs, valid)
    results["torch_bf16_rel_err"], results["torch_bf16_rel_err_fro"] = err["max"], err["fro"]
    print(f"transformers bf16 weights: rel err {err['max']:.3e} (Frobenius {err['fro']:.3e})", flush=True)

    med, p90 = median_ms(hf_call, warmup=args.warmup, iters=args.iters)
    results["torch_bf16_sdpa_ms_median"] = med
    results["torch_bf16_sdpa_ms_p90"] = p90
    print(f"transformers bf16 sdpa: latency median {med:.2f} ms (p90 {p90:.2f})", flush=True)
    del hf, hf_call
    if device == "cuda":
        torch.cuda.empty_cache()
    save()

    # ---------------- ours, float32 at full matmul precision
    jax.config.update("jax_default_matmul_precision", "highest")
    params32 = qw.hf_to_flax(state, config, where="transformers state_dict", param_dtype="float32")
    del state
    model32 = q.Qwen2_5_VLModel(config)
    grid = inputs["image_grid_thw"]
    fwd32 = jax.jit(lambda p, i, m, pv: model32.apply({"params": p}, input_ids=i, attention_mask=m, pixel_values=pv,
                                                      image_grid_thw=grid))
    ours32 = np.asarray(fwd32(params32, batch["input_ids"], batch["attention_mask"], pix["pixel_values"]))
    err32 = errors(ours32, theirs, valid)
    print(f"float32 relative error {err32['max']:.3e} (Frobenius {err32['fro']:.3e})", flush=True)
    results.update(jax_device=jax.devices()[0].device_kind, fp32_rel_err=err32["max"], fp32_rel_err_fro=err32["fro"])
    save()

    # ---------------- ours, bf16 compute on float32 weights (the parity test's and training's setting)
    jax.config.update("jax_default_matmul_precision", "default")
    dev_inputs = [jax.device_put(x) for x in (batch["input_ids"], batch["attention_mask"], pix["pixel_values"])]
    err = errors(bf16_forward(config, "xla", "float32", grid)(params32, *dev_inputs).astype(jnp.float32), theirs, valid)
    results["bf16_compute_fp32_weights_rel_err"], results["bf16_compute_fp32_weights_rel_err_fro"] = (
        err["max"], err["fro"])
    print(f"ours bf16 compute, float32 weights: rel err {err['max']:.3e} (Frobenius {err['fro']:.3e})", flush=True)
    save()

    # ---------------- ours, bf16 compute with bf16 weights (inference setting)
    params16 = jax.tree_util.tree_map(lambda x: x.astype(jnp.bfloat16), params32)
    del params32
    for impl in args.impls.split(",") if jax.default_backend() == "gpu" else ("xla",):
        try:
            err16, med, p90 = time_bf16(config, impl, params16, dev_inputs, grid, theirs, valid, args.iters,
                                        args.warmup)
        except Exception as e:  # one attention implementation failing still leaves the other's figures
            results[f"bf16_{impl}_error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
            print(f"ours bf16 attention={impl}: FAILED {results[f'bf16_{impl}_error']}", flush=True)
            continue
        results[f"bf16_{impl}_rel_err"], results[f"bf16_{impl}_rel_err_fro"] = err16["max"], err16["fro"]
        results[f"jax_bf16_{impl}_ms_median"] = med
        results[f"jax_bf16_{impl}_ms_p90"] = p90
        print(f"ours bf16 weights, attention={impl}: rel err {err16['max']:.3e} (Frobenius {err16['fro']:.3e}), "
              f"latency median {med:.2f} ms (p90 {p90:.2f})", flush=True)
        save()
    del params16

    print(json.dumps(results, indent=2))
    save()


if __name__ == "__main__":
    main()
