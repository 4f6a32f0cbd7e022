"""Shared pieces of the torch -> Flax converters: reading checkpoints, layout changes, name/shape checking.

A converter maps each checkpoint tensor to a Flax parameter path ('a/b/kernel') and hands the result to
`assemble`, which compares it with the module's expected shapes (from `jax.eval_shape`) and either fills the
tree or raises a `ConversionError` that names every missing and mis-shaped parameter. Parameters the reference
re-initialises (its loader skips them) are taken from a fresh init and listed in the `ConversionReport`.
torch is imported only inside the functions that read torch files.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from anchorvla_jax.models.layers import flatten_names, unflatten_names

logger = logging.getLogger(__name__)


class ConversionError(ValueError):
    """A checkpoint does not fit the model: the message lists every offending parameter."""


@dataclasses.dataclass
class ConversionReport:
    """What a conversion did, by Flax parameter path (and checkpoint key where one exists)."""

    source: str
    loaded: list[str] = dataclasses.field(default_factory=list)
    reinitialised: dict[str, str] = dataclasses.field(default_factory=dict)  # path -> why
    ignored: list[str] = dataclasses.field(default_factory=list)  # checkpoint keys not used

    def summary(self) -> str:
        lines = [f"{self.source}: loaded {len(self.loaded)} tensors, re-initialised {len(self.reinitialised)}, "
                 f"ignored {len(self.ignored)} checkpoint keys"]
        lines += [f"  re-initialised {path}: {why}" for path, why in sorted(self.reinitialised.items())]
        if self.ignored:
            shown = ", ".join(sorted(self.ignored)[:20])
            more = f" (+{len(self.ignored) - 20} more)" if len(self.ignored) > 20 else ""
            lines.append(f"  ignored: {shown}{more}")
        return "\n".join(lines)

    def log(self) -> None:
        logger.info("%s", self.summary())


def load_torch_checkpoint(path: str | os.PathLike, trust_pickle: bool = False) -> Any:
    """torch.load on CPU. Only tensors and plain containers unless `trust_pickle` (a pickle can run code)."""
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("reading torch checkpoints needs torch: pip install 'anchorvla_jax[convert]'") from e
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=not trust_pickle)
    except Exception as e:  # weights_only refuses arbitrary objects
        if trust_pickle:
            raise
        raise ConversionError(
            f"{path} holds objects besides tensors ({type(e).__name__}: {e}); if you trust the file, pass "
            "trust_pickle=True"
        ) from e


def tensor_to_numpy(value: Any) -> np.ndarray:
    """A torch tensor (any float dtype, bf16 included) or array -> numpy; bf16 widens to float32."""
    if hasattr(value, "detach"):
        import torch

        value = value.detach().cpu()
        if value.dtype in (torch.bfloat16, torch.float16):
            value = value.float()
        return value.numpy()
    return np.asarray(value)


def linear_kernel(weight: np.ndarray) -> np.ndarray:
    """torch Linear weight (out, in) -> Flax kernel (in, out)."""
    if weight.ndim != 2:
        raise ConversionError(f"expected a 2-d Linear weight, got shape {weight.shape}")
    return np.ascontiguousarray(weight.T)


RenameRule = Callable[[str], "tuple[str, Callable[[np.ndarray], np.ndarray]] | None"]


def linear_and_norm_rules(module_map: Mapping[str, str]) -> RenameRule:
    """Maps '<torch module>.weight/bias' to '<flax module>/kernel|scale / bias' for the modules in `module_map`.

    `module_map` values ending in '#norm' are LayerNorms (weight -> scale), others Linears (weight -> kernel.T).
    """

    def rule(key: str):
        module, _, leaf = key.rpartition(".")
        if module not in module_map or leaf not in ("weight", "bias"):
            return None
        target = module_map[module]
        is_norm = target.endswith("#norm")
        target = target.removesuffix("#norm")
        if leaf == "bias":
            return f"{target}/bias", lambda a: a
        if is_norm:
            return f"{target}/scale", lambda a: a
        return f"{target}/kernel", linear_kernel

    return rule


def assemble(
    source: str,
    converted: Mapping[str, tuple[str, np.ndarray]],
    expected: Mapping[str, tuple[int, ...]],
    init_params: Any | None,
    *,
    skip_if_mismatched: Iterable[str] = (),
    optional: Iterable[str] = (),
    ignored: Iterable[str] = (),
    dtype=np.float32,
) -> tuple[dict, ConversionReport]:
    """Fills the Flax tree `expected` (path -> shape) from `converted` (path -> (checkpoint key, array)).

    * path in `converted` with the right shape: loaded;
    * mis-shaped: re-initialised when its path matches `skip_if_mismatched` (regexes; the reference loader
      drops those), else an error;
    * absent: re-initialised when it matches `optional` or `skip_if_mismatched`, else an error;
    * converted paths the model lacks are errors (a converter bug or a config mismatch).
    Re-initialised values come from `init_params` (a real init of the same module).
    """
    skip = [re.compile(p) for p in skip_if_mismatched]
    opt = [re.compile(p) for p in optional] + skip
    matches = lambda path, pats: any(p.fullmatch(path) for p in pats)  # noqa: E731
    init_flat = flatten_names(init_params) if init_params is not None else {}
    report = ConversionReport(source=source, ignored=sorted(ignored))
    out: dict[str, np.ndarray] = {}
    missing, misshaped = [], []
    for path, shape in expected.items():
        if path in converted:
            key, array = converted[path]
            if tuple(array.shape) == tuple(shape):
                out[path] = np.asarray(array, dtype)
                report.loaded.append(path)
                continue
            if not matches(path, skip):
                misshaped.append(f"{key} -> {path}: checkpoint {tuple(array.shape)}, model {tuple(shape)}")
                continue
            why = f"checkpoint {key} has shape {tuple(array.shape)}, model needs {tuple(shape)}"
        elif matches(path, opt):
            why = "not in the checkpoint"
        else:
            missing.append(path)
            continue
        if path not in init_flat:
            raise ConversionError(f"{source}: {path} must be re-initialised but no init_params were given")
        out[path] = np.asarray(init_flat[path], dtype)
        report.reinitialised[path] = why
    unexpected = sorted(set(converted) - set(expected))
    problems = []
    if missing:
        problems.append("missing from the checkpoint: " + ", ".join(missing))
    if misshaped:
        problems.append("mis-shaped: " + "; ".join(misshaped))
    if unexpected:
        problems.append(
            "checkpoint tensors with no place in the model (config mismatch?): "
            + ", ".join(f"{converted[p][0]} -> {p}" for p in unexpected)
        )
    if problems:
        raise ConversionError(f"{source} does not fit the model:\n  " + "\n  ".join(problems))
    report.log()
    return unflatten_names(out), report


def stack_scanned_layers(flat: dict[str, Any], prefix: str, num_layers: int) -> dict[str, Any]:
    """'prefix/layers_{i}/rest' entries -> one 'prefix/layers/rest' entry stacked on a leading layer axis.

    Converters emit the unscanned layout; this turns it into what `BlockStack(scan=True)` expects.
    """
    pattern = re.compile(re.escape(prefix) + r"/layers_(\d+)/(.+)")
    per_rest: dict[str, dict[int, Any]] = {}
    out = {}
    for path, value in flat.items():
        m = pattern.fullmatch(path)
        if m:
            per_rest.setdefault(m.group(2), {})[int(m.group(1))] = value
        else:
            out[path] = value
    for rest, by_layer in per_rest.items():
        if sorted(by_layer) != list(range(num_layers)):
            absent = sorted(set(range(num_layers)) - set(by_layer))
            raise ConversionError(f"{prefix}: layers {absent} missing for {rest}")
        out[f"{prefix}/layers/{rest}"] = np.stack([by_layer[i] for i in range(num_layers)])
    return out


def unstack_scanned_layers(flat: dict[str, Any], prefix: str, num_layers: int) -> dict[str, Any]:
    """The inverse of `stack_scanned_layers`: 'prefix/layers/rest' -> 'prefix/layers_{i}/rest'."""
    head = f"{prefix}/layers/"
    out = {}
    for path, value in flat.items():
        if path.startswith(head):
            rest = path[len(head):]
            for i in range(num_layers):
                out[f"{prefix}/layers_{i}/{rest}"] = value[i]
        else:
            out[path] = value
    return out


def expected_shapes(abstract_params: Any) -> dict[str, tuple[int, ...]]:
    """{path: shape} of an abstract (eval_shape) or concrete parameter tree."""
    return {k: tuple(v.shape) for k, v in flatten_names(abstract_params).items()}
