"""From a validated experiment config to a `TrainSetup`: mesh, policy, pretrained weights, optimizer,
data iterator and the host-to-device batch function."""

from __future__ import annotations

import logging
import pathlib
from typing import Any

import flax.linen as nn
import jax
import ml_collections
import numpy as np

from anchorvla_jax.data.pipeline import DatasetSpec, PipelineConfig, dataset_statistics, make_iterator
from anchorvla_jax.data.store import FrameStore
from anchorvla_jax.data.transforms import ImageAugmentConfig
from anchorvla_jax.models import policy as P
from anchorvla_jax.models.policy_inputs import PromptBuilder, model_batch
from anchorvla_jax.training import checkpoint as ckpt_lib
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import optimizer as opt
from anchorvla_jax.training import prompts as prompts_lib
from anchorvla_jax.training import sharding
from anchorvla_jax.training.loop import LoopConfig, TrainSetup
from anchorvla_jax.weights import any4d, scaledp
from anchorvla_jax.weights import qwen2_5_vl as qw

log = logging.getLogger(__name__)


def pipeline_config(c: ml_collections.ConfigDict, extra_datasets: list[dict] = (), batch_rows=None):
    """The data pipeline's config from `config.data` and `config.model` (image size, horizon, anchors);
    `batch_rows`: the rows of each global batch this process loads (`sharding.process_batch_rows`)."""

    d, m = c.data, c.model
    specs = [DatasetSpec(**dict(ds)) for ds in d.datasets if ds["store_dir"]]
    specs += [DatasetSpec(**ds) for ds in extra_datasets]
    flips = {"off": {}, "mirrored": dict(hflip_probability=0.5),
             "reference": dict(hflip_probability=0.5, flip_each_image=True)}[d.hflip]
    return PipelineConfig(
        datasets=tuple(specs), global_batch_size=c.train.global_batch_size, seed=d.seed,
        image_size=(m.image_size, m.image_width) if m.image_width else m.image_size, cameras=tuple(d.cameras),
        anchor_cameras=m.anchor_cameras, anchor_mode=m.anchor_format, action_horizon=m.action_horizon,
        action_normalization_mask=(True,) * m.action_dim, pad_mode=d.pad_mode, augment=d.augment,
        augmentation=ImageAugmentConfig(**flips),
        num_threads=d.num_threads, worker_count=d.worker_count, prefetch_batches=d.prefetch_batches,
        image_backend=d.image_backend, batch_rows=batch_rows,
    )


def load_pretrained_into(params: Any, c: ml_collections.ConfigDict, policy: P.PolicyConfig) -> Any:
    """Replaces the random initialisation by the checkpoints named in `config.init`."""
    if c.init.checkpoint_path:
        restored = ckpt_lib.restore_params(c.init.checkpoint_path, params, tuple(c.init.fresh_parameters))
        log.info("parameters from %s", ckpt_lib.resolve_checkpoint_dir(c.init.checkpoint_path))
        return restored
    params = dict(params)
    if c.init.vlm_path:

        params["vlm"] = qw.hf_to_flax(qw.read_safetensors(c.init.vlm_path), policy.vlm, where=c.init.vlm_path)
        log.info("loaded Qwen2.5-VL from %s", c.init.vlm_path)
    if c.init.scaledp_path:

        head, adapter, report = scaledp.convert_checkpoint(c.init.scaledp_path, policy.head, policy.fusion)
        params["head"] = head
        if adapter is not None:
            params["adapter"] = adapter
        log.info("ScaleDP from %s: %s", c.init.scaledp_path, report.summary())
    if "spatial_encoder" in params and (c.init.any4d_path or c.init.mapanything_path):

        if c.init.any4d_path:
            se, report = any4d.convert_any4d_checkpoint(c.init.any4d_path, policy.spatial_encoder)
        else:
            se, report = any4d.convert_mapanything_safetensors(c.init.mapanything_path, policy.spatial_encoder)
        params["spatial_encoder"] = se
        log.info("spatial encoder from %s: %s", c.init.any4d_path or c.init.mapanything_path, report.summary())
    return params


def build(c: ml_collections.ConfigDict, batches=None, stats: dict | None = None,
          extra_datasets: list[dict] = ()) -> tuple[TrainSetup, LoopConfig]:
    """Everything `loop.run` needs. A `model.prompt_length` of 0 is derived here (and written into `c`) from the
    instructions of the configured frame stores; a caller that brings its own `batches` brings its own data, so
    the length then holds the SimplerEnv instructions only (the truncation guard still counts any cut)."""
    policy = config_lib.validate(c)
    config_lib.check_paths(c)
    tokenizer = prompts_lib.tokenizer_for(c)
    _check_resumed_tokenizer(c, policy, tokenizer)
    instructions = _store_instructions(c, extra_datasets) if batches is None else ()
    policy = prompts_lib.resolve_prompt_length(c, policy, tokenizer, instructions)
    mesh = sharding.make_mesh(c.mesh.data, c.mesh.fsdp, c.mesh.tensor)
    if c.train.global_batch_size % (sharding.batch_divisor(mesh) * c.train.grad_accum_steps):
        raise ValueError(
            f"train.global_batch_size {c.train.global_batch_size} must divide into grad_accum_steps "
            f"{c.train.grad_accum_steps} x (mesh data x fsdp = {sharding.batch_divisor(mesh)})"
        )
    model = P.AnchorVLA4D(policy)
    boxed = P.abstract_params(model, boxed=True)
    plain = nn.meta.unbox(boxed)
    frozen, unfrozen = P.frozen_parameter_patterns(policy)
    labels = opt.trainable_labels(plain, frozen + tuple(c.optimizer.frozen), unfrozen + tuple(c.optimizer.unfrozen))
    tx = opt.make_optimizer(config_lib.optimizer_config(c), labels, decay=opt.decay_mask(boxed))

    if batches is None:

        pipe = pipeline_config(c, extra_datasets, sharding.process_batch_rows(mesh, c.train.global_batch_size))
        pipe.validate()
        batches = make_iterator(pipe)
        stats = dataset_statistics(pipe)
    prompts = PromptBuilder(policy, tokenizer)
    truncation = prompts_lib.TruncationGuard(prompts, c.train.max_truncated_fraction)

    def to_device(host_batch: dict) -> dict:
        before = prompts.truncated
        arrays = model_batch(policy, host_batch, prompts)
        truncation(len(arrays["input_ids"]), before)
        return sharding.put_batch(arrays, mesh)

    def init_params(rng):
        return nn.meta.unbox(P.init_params(model, rng))

    has_pretrained = any(c.init[k] for k in ("checkpoint_path",) + config_lib.COMPONENT_INIT_KEYS)
    # Pretrained tensors come from files on the host: the loop initialises randomly on device, then
    # this replaces the named components.
    post_init = (lambda params: load_pretrained_into(params, c, policy)) if has_pretrained else None

    model_config = config_lib.model_dict(c)
    meta = {
        "config": config_lib.to_jsonable(c),
        "model_fingerprint": ckpt_lib.fingerprint(model_config),
        "normalization_stats": _jsonable(stats or {}),
        "parameter_counts": {k: int(v) for k, v in opt.count_by_label(plain, labels).items()},
        "tokenizer": tokenizer.identity(),
    }
    if jax.process_index() == 0:
        prompts_lib.write_run_tokenizer(tokenizer, c.train.workdir)
    setup = TrainSetup(
        mesh=mesh, boxed_abstract_params=boxed, init_params=init_params,
        loss_fn=lambda p, b, r: P.loss_fn(model, p, b, r),
        labels=labels, tx=tx, batches=batches, to_device=to_device, global_batch_size=c.train.global_batch_size,
        meta=meta, flops_per_sample=P.training_flops_per_sample(policy, plain), post_init=post_init,
        host_metrics=truncation.pop_metrics,
    )
    return setup, config_lib.loop_config(c)


def _store_instructions(c: ml_collections.ConfigDict, extra_datasets: list[dict]) -> list[str]:
    """The distinct instructions of every frame store the run trains on."""

    specs = [ds for ds in c.data.datasets if ds["store_dir"]] + list(extra_datasets)
    return sorted({text for ds in specs
                   for text in FrameStore(ds["store_dir"], ds.get("split", "train")).sample_instructions()})


def _check_resumed_tokenizer(c: ml_collections.ConfigDict, policy: P.PolicyConfig, tokenizer) -> None:
    """A run that resumes keeps the ids of its checkpoints."""
    try:
        step_dir = ckpt_lib.resolve_checkpoint_dir(pathlib.Path(c.train.workdir) / "checkpoints")
    except FileNotFoundError:
        return
    prompts_lib.check_recorded(prompts_lib.recorded_tokenizer(step_dir, policy), tokenizer, step_dir)


def _jsonable(tree):
    if isinstance(tree, dict):
        return {str(k): _jsonable(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_jsonable(v) for v in tree]
    if isinstance(tree, np.ndarray):
        return tree.tolist()
    if isinstance(tree, (np.floating, np.integer)):
        return tree.item()
    return tree
