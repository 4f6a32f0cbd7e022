"""A portable policy directory: everything `Policy.from_pretrained` needs, and nothing of training.

    <directory>/
      policy.json           format name and version, cameras, image size, action and state sizes, where it came from
      config.json           the experiment config (model section: the architecture; data section: cameras, resize)
      normalization.json    the statistics that normalise the state and un-normalise the actions (one dataset)
      tokenizer/            the tokenizer files the config points at (the byte tokenizer needs none)
      params.safetensors    the parameters, one tensor per leaf named by its path ("vlm/visual/blocks/...")

No optimizer state, data-iterator state or orbax metadata: the directory is the parameters (about 8.8 GB in
float32 at full size, half that with `--dtype bfloat16`) plus a few kilobytes, and any safetensors reader can open
the weights. A bfloat16 export is read back into the model's parameter dtype (float32): exact for every weight that
the model casts to its bfloat16 compute dtype anyway (the matmuls'), rounded for the few it keeps in float32 (norm
scales, biases added in float32).
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil

import jax
import jax.numpy as jnp
import numpy as np

from anchorvla_jax.arguments import ArgumentParser
from anchorvla_jax.inference.checkpoints import PolicyBundle, load_training_checkpoint
from anchorvla_jax.logs import quiet_library_logs
from anchorvla_jax.models import policy as P
from anchorvla_jax.models.qwen2_5_vl.prompt import ByteTokenizer, HFTokenizer
from anchorvla_jax.training import config as config_lib
from anchorvla_jax.training import prompts as prompts_lib
from anchorvla_jax.training.checkpoint import fingerprint, param_name

FORMAT = "anchorvla_jax.policy"
FORMAT_VERSION = 1
FILES = {"meta": "policy.json", "config": "config.json", "statistics": "normalization.json",
         "params": "params.safetensors", "tokenizer": "tokenizer"}


class ExportFormatError(ValueError):
    """The directory is not a policy export (or one of another format version), or its files disagree."""


EXPORT_DTYPES = ("float32", "bfloat16")


def flatten_params(params, dtype: str | None = None) -> dict[str, np.ndarray]:
    """{"vlm/visual/...": host array} (the names checkpoints and converters use); floating leaves cast to `dtype`
    when given."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]

    def host(leaf):
        if dtype is not None and jnp.issubdtype(leaf.dtype, jnp.floating):
            leaf = jnp.asarray(leaf).astype(dtype)
        return np.asarray(jax.device_get(leaf))

    return {param_name(path): host(leaf) for path, leaf in leaves}


def export_policy(bundle: PolicyBundle, directory, dtype: str | None = None) -> pathlib.Path:
    """Writes `bundle` as a policy directory (into a temporary sibling first, renamed when complete); `dtype`
    ("float32" or "bfloat16") casts the floating parameters, None keeps the trained dtype."""
    if dtype is not None and dtype not in EXPORT_DTYPES:
        raise ValueError(f"export dtype {dtype!r}: one of {EXPORT_DTYPES} (or None, the parameters' own)")
    from safetensors.numpy import save_file

    directory = pathlib.Path(directory).absolute()
    if directory.exists() and any(directory.iterdir()):
        raise FileExistsError(f"{directory} exists and is not empty: export into a new directory")
    policy_config = bundle.policy_config
    partial = directory.with_name(f"{directory.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    height, width = policy_config.image_shape
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "source": bundle.source,
        "cameras": list(bundle.experiment_config.data.cameras), "image_size": {"height": height, "width": width},
        "action_dim": policy_config.head.action_dim, "action_horizon": policy_config.head.horizon,
        "state_dim": policy_config.fusion.state_dim, "model_fingerprint": _fingerprint(bundle.experiment_config),
        "tokenizer": _tokenizer(bundle).identity(), "param_dtype": dtype or "as trained",
    }
    (partial / FILES["meta"]).write_text(json.dumps(meta, indent=2))
    (partial / FILES["config"]).write_text(json.dumps(config_lib.to_jsonable(bundle.experiment_config), indent=2))
    (partial / FILES["statistics"]).write_text(json.dumps(bundle.statistics, indent=2))
    tokenizer_dir = partial / FILES["tokenizer"]
    tokenizer_dir.mkdir()
    if isinstance(bundle.tokenizer, HFTokenizer):
        bundle.tokenizer.save(tokenizer_dir)
    else:
        (tokenizer_dir / "byte_tokenizer.json").write_text(json.dumps({"kind": "byte", "special_tokens": "config.json "
                                                                       "model.vlm (the Qwen2.5-VL preset's ids)"}))
    save_file(flatten_params(bundle.params, dtype), str(partial / FILES["params"]), metadata={"format": FORMAT})
    if directory.exists():
        directory.rmdir()
    partial.rename(directory)
    return directory


def _tokenizer(bundle: PolicyBundle):
    return bundle.tokenizer or ByteTokenizer(bundle.policy_config.vlm.tokens)


def _fingerprint(experiment_config) -> str:
    return fingerprint(config_lib.model_dict(experiment_config))


def load_exported(directory) -> PolicyBundle:
    """The bundle of an export, its parameters checked name by name and shape by shape against the model."""
    from safetensors.numpy import load_file

    directory = pathlib.Path(directory).absolute()
    missing = [name for name in FILES.values() if not (directory / name).exists()]
    if missing:
        raise ExportFormatError(f"{directory} is not a policy export: it lacks {missing} (write one with "
                                "Policy.export(directory) or `python -m anchorvla_jax.inference.export`)")
    meta = json.loads((directory / FILES["meta"]).read_text())
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ExportFormatError(f"{directory / FILES['meta']}: format {meta.get('format')!r} version "
                                f"{meta.get('format_version')!r}; this code reads {FORMAT!r} version {FORMAT_VERSION}")
    experiment_config = config_lib.from_jsonable(json.loads((directory / FILES["config"]).read_text()))
    if _fingerprint(experiment_config) != meta["model_fingerprint"]:
        raise ExportFormatError(f"{directory}: config.json does not match the model policy.json was written for")
    statistics = json.loads((directory / FILES["statistics"]).read_text())
    model = P.AnchorVLA4D(config_lib.policy_config(experiment_config.model))
    abstract = P.abstract_params(model, boxed=False)
    leaves, treedef = jax.tree_util.tree_flatten_with_path(abstract)
    tensors = load_file(str(directory / FILES["params"]))
    names = [param_name(path) for path, _ in leaves]
    absent = [n for n in names if n not in tensors]
    unexpected = sorted(set(tensors) - set(names))
    cast = meta.get("param_dtype", "as trained") != "as trained"  # floating leaves written in another dtype

    def fits(tensor, leaf) -> bool:
        if tensor.shape != leaf.shape:
            return False
        if cast and jnp.issubdtype(leaf.dtype, jnp.floating):
            return str(tensor.dtype) == meta["param_dtype"]
        return tensor.dtype == leaf.dtype

    shaped = [f"{n}: {tensors[n].shape} {tensors[n].dtype} != {leaf.shape} {leaf.dtype}"
              for n, (_, leaf) in zip(names, leaves) if n in tensors and not fits(tensors[n], leaf)]
    if absent or unexpected or shaped:
        lines = [f"missing: {n}" for n in absent[:10]] + [f"unexpected: {n}" for n in unexpected[:10]] + shaped[:10]
        raise ExportFormatError(f"{directory / FILES['params']} does not fit the model of config.json "
                                f"({len(absent)} missing, {len(unexpected)} unexpected, {len(shaped)} mis-shaped):\n  "
                                + "\n  ".join(lines))
    # On the default device, uncommitted (as freshly computed parameters are): the same executable serves both.
    params = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(tensors[n]).astype(leaf.dtype) for n, (_, leaf) in zip(names, leaves)])
    return PolicyBundle(experiment_config, params, statistics, str(directory),
                        _exported_tokenizer(directory, experiment_config, meta))


def _exported_tokenizer(directory: pathlib.Path, experiment_config, meta: dict):
    """The export's own tokenizer (None for the byte tokenizer), checked against the identity it recorded."""

    policy_config = config_lib.policy_config(experiment_config.model)
    recorded = meta.get("tokenizer") or ByteTokenizer(policy_config.vlm.tokens).identity()
    if recorded.get("kind") == "byte":
        tokenizer = None
        have = ByteTokenizer(policy_config.vlm.tokens).identity()
    else:
        tokenizer = prompts_lib.load_tokenizer_directory(directory / FILES["tokenizer"], policy_config, str(directory))
        have = tokenizer.identity()
    if have["fingerprint"] != recorded.get("fingerprint"):
        raise ExportFormatError(f"{directory / FILES['tokenizer']} is not the tokenizer the export was written with "
                                f"(fingerprint {have['fingerprint']} != {recorded.get('fingerprint')})")
    return tokenizer


def main(argv=None) -> int:
    parser = ArgumentParser(description="Export a training checkpoint as a portable policy directory "
                            "(config, statistics, tokenizer, safetensors parameters).")
    parser.add_argument("--checkpoint", required=True, help="a training workdir, checkpoints/ or checkpoints/<step>/")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    parser.add_argument("--dataset-name", default=None, help="whose normalisation statistics the policy keeps")
    parser.add_argument("--out", required=True, help="the new policy directory")
    parser.add_argument("--dtype", choices=EXPORT_DTYPES, default=None,
                        help="write the floating parameters in this dtype (default: as trained, float32); "
                             "bfloat16 halves the directory")
    args = parser.parse_args(argv)
    quiet_library_logs(pathlib.Path(args.out).absolute().parent / f"{pathlib.Path(args.out).name}.export.log")
    bundle = load_training_checkpoint(args.checkpoint, args.step, args.dataset_name)
    path = export_policy(bundle, args.out, args.dtype)
    print(f"exported {bundle.source} to {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
