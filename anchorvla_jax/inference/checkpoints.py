"""A training checkpoint -> what a `Policy` needs: the experiment config, the model's parameters (no optimizer
state) and one dataset's normalisation statistics, all from `checkpoints/<step>/` (its `meta` and `state`)."""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import jax
import ml_collections

from anchorvla_jax.models import policy as P
from anchorvla_jax.models import random_params
from anchorvla_jax.training import checkpoint as ckpt_lib
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training.prompts import policy_and_prompts, tokenizer_for


@dataclasses.dataclass
class PolicyBundle:
    """Everything a policy is made of; `source` says where it came from (a step directory, an export)."""

    experiment_config: ml_collections.ConfigDict
    params: Any
    statistics: dict
    source: str
    # What turns instructions into the model's ids (`training.prompts.tokenizer_for`); None: the byte tokenizer.
    tokenizer: Any = None

    @property
    def policy_config(self) -> P.PolicyConfig:
        return config_lib.policy_config(self.experiment_config.model)


def pick_statistics(all_stats: dict, dataset_name: str | None) -> dict:
    """The statistics of `dataset_name`, or of the only dataset, or of `sim_demos` (evaluation runs in the
    simulator its demonstrations came from)."""
    if not all_stats:
        raise ValueError("the checkpoint's meta holds no normalization_stats: its actions cannot be un-normalised "
                         "(it was trained without the data pipeline's statistics)")
    if dataset_name is not None:
        if dataset_name not in all_stats:
            raise ValueError(f"no statistics for dataset {dataset_name!r} in the checkpoint; it has "
                             f"{sorted(all_stats)}")
        return all_stats[dataset_name]
    if len(all_stats) == 1:
        return next(iter(all_stats.values()))
    if "sim_demos" in all_stats:
        return all_stats["sim_demos"]
    raise ValueError(f"the checkpoint holds statistics of several datasets {sorted(all_stats)}: name one "
                     "(dataset_name)")


def with_overrides(config: ml_collections.ConfigDict, overrides: dict | None) -> ml_collections.ConfigDict:
    """`overrides` (dotted model keys, e.g. {"spatial_encoder_at_inference": False}) change inference-only
    switches of a saved config."""
    if not overrides:
        return config
    config.unlock()
    for key, value in overrides.items():
        target = config.model
        *parents, leaf = key.split(".")
        for parent in parents:
            target = target[parent]
        if leaf not in target:
            raise KeyError(f"override {key!r}: model.{key} is not a key of the experiment config")
        target[leaf] = value
    config.lock()
    return config


def single_device_abstract(model: P.AnchorVLA4D) -> Any:
    """The model's parameter shapes and dtypes, placed on the default device (the restore target)."""
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding),
                                  P.abstract_params(model, boxed=False))


def load_training_checkpoint(path, step: int | None = None, dataset_name: str | None = None,
                             overrides: dict | None = None, tokenizer: str | None = None) -> PolicyBundle:
    """A workdir, its checkpoints/ directory or one checkpoints/<step>/ directory (latest step by default).
    The tokenizer is the one the checkpoint recorded (its run's copy, or the directory `tokenizer` names
    instead); another one is refused."""

    meta, step_dir = ckpt_lib.read_meta(path, step)
    if "config" not in meta:
        raise ValueError(f"{step_dir}/meta has no 'config': not a checkpoint written by anchorvla_jax.training")
    config = with_overrides(config_lib.from_jsonable(meta["config"]), overrides)
    text_tokenizer = tokenizer_for(config, step_dir, override=tokenizer)
    model = P.AnchorVLA4D(config_lib.policy_config(config.model))
    params = ckpt_lib.restore_params(step_dir, single_device_abstract(model))
    statistics = pick_statistics(meta.get("normalization_stats") or {}, dataset_name)
    return PolicyBundle(config, params, statistics, str(step_dir), text_tokenizer)


def random_bundle(experiment_config: ml_collections.ConfigDict, seed: int = 0,
                  source: str = "random weights (timing and tests only)") -> PolicyBundle:
    """Random weights (`models.random_params.timing_params`: no init compile) and made-up statistics in which every
    dimension spans [-0.5, 0.5]: the shapes and costs of a trained policy for timings and tests, not its actions.
    A derived prompt length (`model.prompt_length = 0`) is resolved as training would without data: from the
    SimplerEnv instructions and the configured tokenizer."""
    if not experiment_config.model.prompt_length:
        experiment_config = copy.deepcopy(experiment_config)
        experiment_config.model.prompt_length = policy_and_prompts(experiment_config)[0].prompt_length
    policy_config = config_lib.policy_config(experiment_config.model)
    params = random_params.timing_params(P.AnchorVLA4D(policy_config), seed=seed)

    def spread(n: int) -> dict:
        return {"q01": [-0.5] * n, "q99": [0.5] * n, "mean": [0.0] * n, "std": [0.3] * n}

    statistics = {"action": spread(policy_config.head.action_dim), "state": spread(policy_config.fusion.state_dim),
                  "action_normalization_mask": [True] * policy_config.head.action_dim}
    return PolicyBundle(experiment_config, params, statistics, source)
