"""Parameter counts of a policy, per component, without allocating a single weight.

    python -m anchorvla_jax.training.summary --config configs/bridge_anchor4d.py [--config.model.head.size=H ...]
    python -m anchorvla_jax.training.summary --config configs/bridge_anchor4d.py --json

The parameter tree comes from `jax.eval_shape` of the policy's `init` (`policy.abstract_params`), so the full-size
model is counted on any laptop; trainable counts follow the config's freezing (the spatial encoder's own rule and
`optimizer.frozen` / `optimizer.unfrozen`). It reads an experiment config file and the optimizer's freezing rule,
so it lives in `training`, above the model code it counts.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from absl import app, flags
from ml_collections import config_flags

from anchorvla_jax.models import layers
from anchorvla_jax.models import policy as P
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import optimizer as opt

# (row name, path into the parameter tree)
COMPONENTS = (
    ("vlm.visual", ("vlm", "visual")),
    ("vlm.language_model", ("vlm", "language_model")),
    ("spatial_encoder", ("spatial_encoder",)),
    ("adapter", ("adapter",)),
    ("head", ("head",)),
)


def _subtree(tree: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def summarize(
    policy: P.PolicyConfig, frozen: tuple[str, ...] = (), unfrozen: tuple[str, ...] = ()
) -> dict[str, dict[str, int]]:
    """{component: {"total": n, "trainable": n}} plus "vlm", "head_with_adapter", "other" and "total" rows."""
    params = P.abstract_params(P.AnchorVLA4D(policy), boxed=False)
    base_frozen, base_unfrozen = P.frozen_parameter_patterns(policy)
    labels = opt.trainable_labels(params, base_frozen + tuple(frozen), base_unfrozen + tuple(unfrozen))

    def counts(path):
        sub, sub_labels = _subtree(params, path), _subtree(labels, path)
        if sub is None:
            return None
        by_label = opt.count_by_label(sub, sub_labels)
        return {"total": layers.count_params(sub), "trainable": by_label[opt.TRAIN]}

    rows = {name: c for name, path in COMPONENTS if (c := counts(path)) is not None}
    everything = counts(())

    def add(names):
        present = [rows[n] for n in names if n in rows]
        return {k: sum(r[k] for r in present) for k in ("total", "trainable")}

    listed = add([n for n, _ in COMPONENTS])
    other = {k: everything[k] - listed[k] for k in ("total", "trainable")}
    if other["total"]:
        rows["other"] = other  # e.g. the decoder-input cross-attention of that injection variant
    rows["vlm"] = add(["vlm.visual", "vlm.language_model"])
    rows["head_with_adapter"] = add(["head", "adapter"])
    rows["total"] = everything
    return rows


def format_table(rows: dict[str, dict[str, int]], title: str = "") -> str:
    def human(n):
        return f"{n / 1e9:.3f}B" if n >= 1e9 else f"{n / 1e6:.1f}M" if n >= 1e6 else f"{n / 1e3:.1f}K"

    lines = [title] if title else []
    lines.append(f"{'component':<22}{'parameters':>16}{'':>10}{'trainable':>16}{'':>10}")
    for name, r in rows.items():
        if name in ("vlm", "total"):
            lines.append("-" * 74)
        lines.append(f"{name:<22}{r['total']:>16,}{human(r['total']):>10}{r['trainable']:>16,}{human(r['trainable']):>10}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv if argv is None else argv
    flag_values = flags.FlagValues()
    config_flag = config_flags.DEFINE_config_file("config", None, "experiment config file (configs/*.py)",
                                                  flag_values=flag_values, lock_config=True, sys_argv=argv)
    flags.DEFINE_bool("json", False, "print JSON instead of a table", flag_values=flag_values)
    flag_values(argv)
    if config_flag.value is None:
        raise app.UsageError("--config is required, e.g. --config configs/bridge_anchor4d.py")
    c = config_flag.value
    policy = config_lib.validate(c)
    rows = summarize(policy, tuple(c.optimizer.frozen), tuple(c.optimizer.unfrozen))
    if flag_values.json:
        print(json.dumps(rows, indent=2))
    else:
        print(format_table(rows, f"{flag_values['config'].config_filename}: variant {policy.variant}, "
                                 f"injection {policy.injection}, {policy.num_views} views"))


if __name__ == "__main__":
    main()
