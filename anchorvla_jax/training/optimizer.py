"""AdamW with the paper's and the reference scripts' schedules, and freezing by parameter path."""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import linen as nn

from anchorvla_jax.models import layers

TRAIN, FROZEN = "train", "frozen"


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """AdamW and its schedule; also the declaration of the experiment config's `optimizer.*` keys (all fields but
    `total_steps`, which is `train.total_steps`): each field's default is the key's default, its comment the key's
    meaning in `train.py --keys`."""

    learning_rate: float = 2e-5  # peak learning rate (AdamW)
    schedule: str = "constant"  # constant (the paper) or cosine (the reference scripts), after the warm-up
    warmup_fraction: float = 0.0  # linear warm-up over this fraction of the steps; the reference scripts use 0.1
    total_steps: int = 30_000  # the schedule's length (train.total_steps)
    final_lr_fraction: float = 0.0  # cosine: the last step's rate as a fraction of the peak
    b1: float = 0.9  # Adam's first-moment decay
    b2: float = 0.999  # Adam's second-moment decay
    eps: float = 1e-8  # Adam's epsilon
    weight_decay: float = 0.01  # AdamW's decoupled weight decay
    grad_clip_norm: float | None = None  # global-norm gradient clip; None: no clip (the reference scripts: 0.01)
    # AdamW's first moment in bfloat16 halves its memory (7.9 GiB at full size) for one-card runs; the second
    # moment stays float32 (its square-root denominator is where precision matters).
    mu_dtype: str = "float32"
    frozen: tuple[str, ...] = ()  # extra regexes of frozen parameter paths (the SE follows its own `trainable`)
    unfrozen: tuple[str, ...] = ()  # regexes that win over frozen ones (e.g. the SE's new projections)

    def __post_init__(self):
        # Numbers that cannot train (a negative or non-finite rate climbs the loss; b >= 1 never forgets; eps <= 0
        # divides by zero where a gradient is zero) are refused here, before anything is compiled.
        def number(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"optimizer.{name} must be a finite number, got {value!r}")
            return float(value)

        if number("learning_rate") <= 0:
            raise ValueError(f"optimizer.learning_rate must be positive, got {self.learning_rate}")
        for name in ("b1", "b2"):
            if not 0.0 <= number(name) < 1.0:
                raise ValueError(f"optimizer.{name} must be in [0, 1), got {getattr(self, name)}")
        if number("eps") <= 0:
            raise ValueError(f"optimizer.eps must be positive, got {self.eps}")
        if number("weight_decay") < 0:
            raise ValueError(f"optimizer.weight_decay must be >= 0, got {self.weight_decay}")
        if not 0.0 <= number("final_lr_fraction") <= 1.0:
            raise ValueError(f"optimizer.final_lr_fraction must be in [0, 1], got {self.final_lr_fraction}")
        if self.grad_clip_norm is not None and number("grad_clip_norm") <= 0:
            raise ValueError(f"optimizer.grad_clip_norm must be positive (None: no clipping), got "
                             f"{self.grad_clip_norm}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"optimizer.schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        if not 0.0 <= number("warmup_fraction") < 1.0:
            raise ValueError(f"optimizer.warmup_fraction must be in [0, 1), got {self.warmup_fraction}")
        if self.mu_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"optimizer.mu_dtype must be 'float32' or 'bfloat16', got {self.mu_dtype!r}")


def learning_rate_schedule(cfg: OptimizerConfig) -> optax.Schedule:
    warmup = int(round(cfg.warmup_fraction * cfg.total_steps))
    if cfg.schedule == "constant":
        if warmup == 0:
            return optax.constant_schedule(cfg.learning_rate)
        return optax.join_schedules(
            [optax.linear_schedule(0.0, cfg.learning_rate, warmup), optax.constant_schedule(cfg.learning_rate)],
            [warmup],
        )
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=warmup,
        decay_steps=max(cfg.total_steps, warmup + 1),
        end_value=cfg.learning_rate * cfg.final_lr_fraction,
    )


def path_names(tree: Any) -> Any:
    """The tree with each leaf replaced by its 'a/b/c' path."""

    def name(path, _):
        return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)

    return jax.tree_util.tree_map_with_path(name, tree)


def trainable_labels(params: Any, frozen: Sequence[str] = (), unfrozen: Sequence[str] = ()) -> Any:
    """TRAIN or FROZEN per leaf: frozen when a `frozen` regex matches its path and no `unfrozen` one does."""
    frozen_re = [re.compile(p) for p in frozen]
    unfrozen_re = [re.compile(p) for p in unfrozen]

    def label(path: str) -> str:
        if any(r.search(path) for r in frozen_re) and not any(r.search(path) for r in unfrozen_re):
            return FROZEN
        return TRAIN

    return jax.tree_util.tree_map(label, path_names(params))


def decay_mask(params: Any) -> Any:
    """Weight decay on matrices only: biases, norm scales and 1-d tokens are not decayed.

    Given boxed parameters (`nn.Partitioned` leaves, as `policy.abstract_params(..., boxed=True)` gives),
    the rank counts the logical axes other than `layers.LAYER_AXIS`, so a stack decays the same tensors
    whether it is scanned (a leading layer axis on every leaf) or unrolled. Plain arrays fall back to
    their number of dimensions, which counts a scanned stack's layer axis as a matrix dimension.
    Returns a tree of bools shaped like the unboxed parameters."""

    def is_matrix(leaf) -> bool:
        names = getattr(leaf, "names", None)
        if names is None:
            return jnp.ndim(leaf) >= 2
        return sum(1 for name in names if name != layers.LAYER_AXIS) >= 2

    return jax.tree_util.tree_map(is_matrix, params, is_leaf=lambda x: isinstance(x, nn.meta.AxisMetadata))


def make_optimizer(cfg: OptimizerConfig, labels: Any, decay: Any = None) -> optax.GradientTransformation:
    """AdamW (optionally after gradient clipping) on the TRAIN leaves of `labels`. `decay`: which leaves
    weight decay reaches, from `decay_mask` of the boxed parameters; without it, by each array's rank."""
    parts = []
    if cfg.grad_clip_norm is not None:
        parts.append(optax.clip_by_global_norm(cfg.grad_clip_norm))
    parts.append(
        optax.adamw(learning_rate_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay,
                    mask=decay_mask if decay is None else decay,
                    mu_dtype=None if cfg.mu_dtype == "float32" else jnp.dtype(cfg.mu_dtype))
    )
    train = optax.chain(*parts)
    # Frozen parameters get neither moments (set_to_zero keeps no state) nor updates.
    return optax.multi_transform({TRAIN: train, FROZEN: optax.set_to_zero()}, labels)


def apply_updates(params: Any, updates: Any, labels: Any) -> Any:
    """params + updates for trainable leaves; frozen leaves are returned untouched (bitwise)."""
    return jax.tree_util.tree_map(
        lambda p, u, lbl: p if lbl == FROZEN else (p + u.astype(p.dtype)), params, updates, labels
    )


def count_by_label(params: Any, labels: Any) -> dict[str, int]:
    counts = {TRAIN: 0, FROZEN: 0}
    for p, lbl in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(labels)):
        counts[lbl] += int(jnp.size(p))
    return counts
