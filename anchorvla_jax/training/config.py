"""The experiment config: one `ml_collections.ConfigDict` with every key, and its translation into the
typed configs of the model, data pipeline, optimizer and loop.

Experiment files in `configs/` start from `base_config()` and change what they need; the dict is
locked, so a misspelt key (in a file or as `--config.a.b=value`) is an error. `validate` checks the
combination before anything is compiled.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import json
import os
import pathlib
import re
import typing
from typing import Any

import ml_collections

from anchorvla_jax import sim
from anchorvla_jax.data.standardize import StandardizeConfig
from anchorvla_jax.models import diffusion as diff
from anchorvla_jax.models import qwen2_5_vl as qwen
from anchorvla_jax.models.action_head import SIZES as HEAD_SIZES
from anchorvla_jax.models.action_head import ScaleDPConfig
from anchorvla_jax.models.fusion import FusionConfig
from anchorvla_jax.models.layers import StackOptions
from anchorvla_jax.models.policy import PolicyConfig
from anchorvla_jax.models.spatial_encoder import SpatialEncoderConfig
from anchorvla_jax.training.loop import LoopConfig
from anchorvla_jax.training.optimizer import OptimizerConfig


SIM_ACTION_LABELS = ("commanded", "relabelled")


def sim_demos_standardize(c: ml_collections.ConfigDict):
    """The `data.standardize.StandardizeConfig` the simulated demonstrations are converted with: "commanded" keeps
    every step's recorded action (the expert's command: no relabelling from states and no dropped first or last
    step, whose actions are real commands here); "relabelled" is BridgeData's (OpenVLA bridge_orig) handling."""
    if c.data.sim_demos.get("action_labels", "relabelled") == "commanded":
        return StandardizeConfig(relabel_actions_from_state=False, drop_first_step=False, drop_last_step=False)
    return StandardizeConfig()


def base_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()

    c.model = m = ml_collections.ConfigDict()
    m.variant = "anchor4d"  # vanilla | anchor | anchor4d
    m.dtype = "bfloat16"  # compute dtype of every component
    m.param_dtype = "float32"  # master weights
    # xla | cudnn | auto | flash (cuDNN's fused kernel wherever an exact mask-free layout exists: the ViT's windows
    # as blocks, the spatial encoder, the decoder with a cached prefix; XLA on other backends)
    m.attention_impl = "auto"
    m.injection = "concat"  # concat | head_cross_attention | decoder_cross_attention
    m.spatial_encoder_at_inference = True  # anchor4d: run the spatial encoder at inference (the paper does)
    m.anchor_format = "first_frame"  # first_frame | previous_3 | stride_20
    m.num_cameras = 1  # camera views per time step
    m.anchor_cameras = 0  # cameras (the first ones) that get anchor images; 0: every camera
    m.image_size = 224  # image height, and width unless image_width > 0 (both multiples of 28)
    m.image_width = 0  # 0: square images
    # Decoder length (static for jit): 0 derives it from the data, the tokenizer and the template
    # (`training.prompts.resolve_prompt_length`: the longest instruction of the datasets and the SimplerEnv
    # tasks, rounded up to 16); a set length cuts longer instructions, which train.max_truncated_fraction bounds.
    m.prompt_length = 0
    m.action_dim = 7  # per-step action: xyz, roll pitch yaw, gripper (12 for xLerobot's joints)
    m.action_horizon = 5  # actions per chunk (the head denoises the chunk at once)
    m.state_dim = 7  # proprio state width
    m.mask_padded_actions = False  # leave chunk steps past an episode's end out of the loss
    m.action_dim_weights = ml_collections.FieldReference(None, field_type=tuple)  # loss weight per action dim

    m.vlm = v = ml_collections.ConfigDict()
    v.preset = "3b"  # Qwen2.5-VL size: 3b (the paper's), or tiny (tests and the embedded default)
    v.scan = True  # the layers as one lax.scan (one compiled layer) or unrolled
    v.remat = "full"  # rematerialisation policy (models.layers.REMAT_POLICIES): none, full, dots, save_mlp, ...

    m.spatial_encoder = se = ml_collections.ConfigDict()
    se.dim = 768  # width of the alternating-attention transformer (Any4D's)
    se.depth = 24  # its blocks
    se.num_heads = 12  # its attention heads
    se.intermediate_layers = (11, 17)  # blocks whose outputs join the last one's in the spatial tokens
    se.trainable = "adapters"  # adapters (AV: scale token + two projections), all, or none
    se.scan = True  # the blocks as one lax.scan or unrolled
    se.remat = "full"  # rematerialisation policy of its blocks

    m.fusion = f = ml_collections.ConfigDict()
    f.num_bins = 8  # pooled tokens per source (adaptive average pooling into this many bins)
    f.pool_mode = "masked"  # masked (padding left out of the bins) or reference (AV's, padding averaged in)
    f.use_state = True  # the proprio state joins the condition
    f.hidden_dim = 1024  # width of the fusion MLP
    f.combine_out_dim = 2048  # width of the combined condition before the head's projection

    m.head = h = ml_collections.ConfigDict()
    h.size = "L"  # ScaleDP size (models.action_head.SIZES: Ti, S, B, L, H): depth, width and heads
    h.depth = 0  # 0: the size's depth; else this many blocks
    h.width = 0  # 0: the size's width
    h.num_heads = 0  # 0: the size's heads
    h.init = "torch_default"  # torch_default (AV leaves DiT's init out) or adaln_zero (DiT's)
    h.faithful_bf16_timestep_freqs = True  # the timestep frequencies in bf16 as AV computes them
    h.cross_attention_layers = ()  # head blocks that cross-attend to the spatial tokens (injection ablation)
    h.scan = False  # the blocks as one lax.scan or unrolled
    h.remat = "none"  # rematerialisation policy of its blocks

    m.diffusion = df = ml_collections.ConfigDict()
    df.num_train_timesteps = 10  # diffusion steps in training (AV: 10)
    df.num_inference_steps = 10  # denoising steps of a policy call
    df.beta_schedule = "squaredcos_cap_v2"  # linear, scaled_linear or squaredcos_cap_v2
    df.clip_sample = True  # clip the denoised sample to [-1, 1]
    df.prediction_type = "epsilon"  # epsilon, sample or v_prediction
    df.sampler = "ddim"  # ddim or ddpm

    # Pretrained weights. `checkpoint_path` is one of our own checkpoints (a `<workdir>/checkpoints`
    # directory, its latest step, or one `<step>` directory): its parameters, and nothing else, start a
    # new run (fine-tuning from a pre-training run). The others are component checkpoints, converted.
    c.init = i = ml_collections.ConfigDict()
    i.checkpoint_path = ""  # one of our checkpoints: its parameters, and nothing else, start the run
    i.vlm_path = ""  # a Hugging Face Qwen2.5-VL directory (safetensors), converted
    i.scaledp_path = ""  # a ScaleDP torch checkpoint (DexVLA's), converted
    i.any4d_path = ""  # an Any4D torch checkpoint for the spatial encoder, converted
    i.mapanything_path = ""  # a MapAnything safetensors checkpoint for the spatial encoder, converted
    # With checkpoint_path: regexes of parameter paths that keep their fresh initialisation instead of being
    # read (those whose shapes changed, e.g. a new action head); each must match some parameter.
    c.init.fresh_parameters = ()
    # The tokenizer (`training.prompts.tokenizer_for`): "" = init.vlm_path's own (pretrained Qwen), else that of
    # init.checkpoint_path's run, else the byte tokenizer; "byte" (randomly initialised models only); or a
    # Hugging Face tokenizer directory. Checkpoints record it; evaluation refuses another.
    c.tokenizer = ""

    c.data = d = ml_collections.ConfigDict()
    # frame stores to train on: store_dir (data.convert's output), split, mixture weight, dataset name (statistics)
    d.datasets = [dict(store_dir="", split="train", weight=1.0, name="")]
    d.cameras = ("image_0",)  # stored cameras, in the model's camera order (model.num_cameras of them)
    d.seed = 42  # seed of the sample order and the augmentations
    d.augment = True  # colour jitter of the images (the reference's; no crop), and data.hflip
    # Horizontal flips (with data.augment): "off" (the default), "reference" (AV: each image flipped on its own
    # with p = 0.5, actions and state not mirrored) or "mirrored" (the whole sample with p = 0.5, the y, roll
    # and yaw of state and actions negated).
    d.hflip = "off"
    d.pad_mode = "zeros"  # action chunks past an episode's end: zeros or repeat_last
    d.num_threads = 8  # decode threads per loader process
    d.image_backend = "pil"  # pil, or opencv: about 1.8x the decode + resize throughput (docs/benchmarks.md)
    d.worker_count = 0  # grain worker processes; 0: load in the training process
    # Host batches prepared ahead of the train step; >= num_threads (grain keeps at most this many threads busy).
    d.prefetch_batches = 8
    # Simulated demonstrations made on the fly (the embedded default): collected with the scripted
    # expert into `out_dir` if absent, converted to a frame store, and added to the mixture. backend: the
    # simulator's physics, "auto" (MuJoCo's C engine on a CPU host, else MJX), "mujoco" or "mjx" (sim.env).
    d.sim_demos = sd = ml_collections.ConfigDict()
    sd.enabled = False  # collect simulated demonstrations and train on them
    sd.out_dir = ""  # where the episodes (RLDS) and their frame store go; reused when present
    sd.tasks = "all"  # all, or comma-separated task names
    sd.episodes_per_task = 4  # successful expert episodes per task (on random layouts, never the canonical ones)
    sd.image_size = 0  # camera size of the collected frames; 0: model.image_size
    sd.weight = 1.0  # sampling weight in the data mixture
    sd.backend = "auto"  # physics: auto (MuJoCo's C engine on a CPU host, else MJX), mujoco or mjx
    # action_labels: "commanded" trains on the actions the expert sent the env (what the env executes again at
    # evaluation); "relabelled" on BridgeData's s[t+1] - s[t] of the achieved states, which in the simulator are
    # 70-90% of the commands, a step late, and carry the controller's rotation jitter (issue 19's open-loop check).
    sd.action_labels = "commanded"
    sd.noise = 0.5  # the expert's noise scale (sim.collect --noise)

    # The optimizer's and the loop's keys are declared by their dataclasses (defaults, meanings).
    c.optimizer = dataclass_section(OptimizerConfig, exclude=("total_steps",))

    c.train = t = dataclass_section(LoopConfig)
    t.global_batch_size = 512  # samples per step over all devices and processes
    t.max_truncated_fraction = 0.01  # stop when more of the samples so far had their instruction cut
    # Closed-loop evaluation of the final checkpoint in the simulator when the run finishes (training.run):
    # canonical episodes 0..eval_episodes-1 of every task (0: off) x eval_seeds (comma-separated), executing
    # eval_execute_steps actions per policy call; the table is printed and summary.json gets "evaluation".
    t.eval_episodes = 0
    t.eval_seeds = "0"  # comma-separated seeds of the train-end evaluation
    t.eval_execute_steps = 1  # actions of each chunk run per policy call in the train-end evaluation
    t.eval_batch_size = 0  # envs per batch (0: all in one)
    # the tasks the train-end evaluation runs (sim.OCCLUSIONS, eval.py --occlusion): "none", SimplerEnv's; "target",
    # the occlusion stress, whose frames after the first (the anchor) lack the task's target
    t.eval_occlusion = "none"

    c.mesh = mesh = ml_collections.ConfigDict()
    mesh.data = -1  # data-parallel axis size; -1: the devices left over by the other axes
    mesh.fsdp = 1  # axis over which parameters and optimizer state are sharded (FSDP)
    mesh.tensor = 1  # tensor-parallel axis
    return c


def dataclass_section(cls: type, exclude: tuple[str, ...] = ()) -> ml_collections.ConfigDict:
    """A config section with one key per field of the dataclass `cls` (but `exclude`), holding the field's default:
    the dataclass declares those keys once. A field whose default is None keeps its type (a typed reference), so an
    override is checked like any other key."""
    hints = typing.get_type_hints(cls)
    section = ml_collections.ConfigDict()
    for field in dataclasses.fields(cls):
        if field.name in exclude:
            continue
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        if default is None:
            kinds = [k for k in typing.get_args(hints[field.name]) if k is not type(None)]
            default = ml_collections.FieldReference(None, field_type=kinds[0])
        section[field.name] = default
    return section


def from_section(cls: type, section: ml_collections.ConfigDict, **extra):
    """The dataclass `cls` from the section's keys that are its fields (lists as tuples) and `extra`."""
    names = {field.name for field in dataclasses.fields(cls)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in section.items() if k in names}
    return cls(**values, **extra)


def _field_meanings(cls: type) -> dict[str, str]:
    """{field: the comment beside or above it in the class's source}."""
    meanings, above = {}, []
    for line in inspect.getsource(cls).splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped.lstrip("# ").strip())
            continue
        field = re.match(r"^    (\w+): [^=]+=", line)
        if field:
            comment = line.partition("  # ")[2].strip()
            meanings[field.group(1)] = " ".join(above + [comment]).strip()
        above = []
    return meanings


_ALIAS = re.compile(r"^\s*(\w+(?:\.\w+)*) = (\w+) = (?:ml_collections\.ConfigDict|dataclass_section)\(")
_ASSIGN = re.compile(r"^\s*(\w+(?:\.\w+)+(?:, \w+(?:\.\w+)+)*) = ")


def key_meanings() -> dict[str, str]:
    """{dotted key: its meaning}: the comment beside or above each key's line in `base_config`, or, for the sections
    made from a dataclass (`optimizer`, `train`), beside or above its field: where the key is declared, once."""
    lines = inspect.getsource(base_config).splitlines()
    aliases = {"c": ""}
    meanings = {f"optimizer.{k}": v for k, v in _field_meanings(OptimizerConfig).items()}
    meanings.update({f"train.{k}": v for k, v in _field_meanings(LoopConfig).items()})
    above = []
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped.lstrip("# ").strip())
            continue
        code, _, comment = line.partition("  # ")
        alias = _ALIAS.match(code)
        if alias:
            target, name = alias.groups()
            head, _, attr = target.partition(".")
            aliases[name] = ".".join(p for p in (aliases.get(head, head), attr) if p)
        assign = _ASSIGN.match(code)
        if assign and not alias:
            for target in assign.group(1).split(", "):
                head, _, attr = target.partition(".")
                if head in aliases:
                    key = ".".join(p for p in (aliases[head], attr) if p)
                    meanings[key] = " ".join(above + [comment.strip()]).strip()
        above = []
    return meanings


def describe_keys(c: ml_collections.ConfigDict) -> list[tuple[str, str, str, str]]:
    """(key, type, value, meaning) for every leaf of `c`, sorted: what `train.py --keys` prints."""
    meanings = key_meanings()
    rows = []

    def walk(d, prefix):
        for name in d.keys():
            key = f"{prefix}{name}"
            value = d[name]
            if isinstance(value, ml_collections.ConfigDict):
                walk(value, key + ".")
                continue
            field = d.get_ref(name) if hasattr(d, "get_ref") else None
            kind = getattr(field, "get_type", lambda: type(value))() if field is not None else type(value)
            rows.append((key, getattr(kind, "__name__", str(kind)), repr(value), meanings.get(key, "")))

    walk(c, "")
    return rows


def format_keys(c: ml_collections.ConfigDict) -> str:
    rows = describe_keys(c)
    width = max(len(r[0]) for r in rows)
    kind_width = max(len(r[1]) for r in rows)
    out = []
    for key, kind, value, meaning in rows:
        out.append(f"{key:<{width}}  {kind:<{kind_width}}  {value}")
        if meaning:
            out.append(f"{'':<{width}}  {'':<{kind_width}}  {meaning}")
    return "\n".join(out)


def use_tiny_sizes(m: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Shrinks a model section in place to CPU smoke-test sizes (the tiny Qwen2.5-VL preset, a 4-block
    32-wide spatial encoder, a 2-block 32-wide head, 56x56 images), keeping every switch as it is: the
    `--tiny` mode of the benchmarks, which then run the same code path as at full size."""
    m.vlm.preset = "tiny"
    m.spatial_encoder.update(dim=32, depth=4, num_heads=2, intermediate_layers=(1, 2))
    m.head.update(size="Ti", depth=2, width=32, num_heads=2)
    m.fusion.update(hidden_dim=64, combine_out_dim=64)
    m.image_size = 56
    return m


def _stack(d) -> StackOptions:
    return StackOptions(scan=bool(d.scan), remat=str(d.remat))


def policy_config(m: ml_collections.ConfigDict) -> PolicyConfig:
    """The typed model config of `config.model`."""
    vlm = qwen.Config.preset(m.vlm.preset).replace(
        dtype=m.dtype, param_dtype=m.param_dtype, attention_impl=m.attention_impl,
        vision_stack=_stack(m.vlm), text_stack=_stack(m.vlm),
    )
    width = vlm.text.hidden_size
    se = m.spatial_encoder
    h = m.head
    if h.size not in HEAD_SIZES:
        raise ValueError(f"model.head.size must be one of {sorted(HEAD_SIZES)}, got {h.size!r}")
    depth, head_width, heads = HEAD_SIZES[h.size]
    head_width = h.width or head_width
    # Spatial tokens join the VLM's (concat, decoder cross-attention) at its width; read by the head's
    # cross-attention alone they are projected to the head's width, as the reference's CrossAttention(n_emb).
    spatial_width = head_width if m.injection == "head_cross_attention" else width
    spatial = SpatialEncoderConfig(
        input_dim=vlm.vision.patch_dim, dim=se.dim, depth=se.depth, num_heads=se.num_heads, out_dim=spatial_width,
        intermediate_layers=tuple(se.intermediate_layers), trainable=se.trainable, stack=_stack(se),
        attention_impl="xla" if m.attention_impl == "auto" else m.attention_impl, dtype=m.dtype,
        param_dtype=m.param_dtype,
    )
    head = ScaleDPConfig(
        action_dim=m.action_dim, horizon=m.action_horizon, depth=h.depth or depth, width=head_width,
        num_heads=h.num_heads or heads, init=h.init, faithful_bf16_timestep_freqs=h.faithful_bf16_timestep_freqs,
        cross_attention_layers=tuple(h.cross_attention_layers),
        context_dim=None,  # the head's width: the spatial tokens are projected to it
        stack=_stack(h), dtype=m.dtype, param_dtype=m.param_dtype,
    )
    f = m.fusion
    fusion = FusionConfig(
        token_dim=width, num_bins=f.num_bins, use_state=f.use_state, state_dim=m.state_dim, state_embed_dim=m.state_dim,
        hidden_dim=f.hidden_dim, combine_out_dim=f.combine_out_dim, head_width=head.width, pool_mode=f.pool_mode,
        dtype=m.dtype, param_dtype=m.param_dtype,
    )
    dcfg = m.diffusion
    diffusion = diff.DiffusionConfig.reference(
        num_train_timesteps=dcfg.num_train_timesteps, num_inference_steps=dcfg.num_inference_steps,
        beta_schedule=dcfg.beta_schedule, clip_sample=dcfg.clip_sample, prediction_type=dcfg.prediction_type,
        sampler=dcfg.sampler,
    )
    weights = m.action_dim_weights
    return PolicyConfig(
        variant=m.variant, vlm=vlm, spatial_encoder=spatial, fusion=fusion, head=head, diffusion=diffusion,
        injection=m.injection, spatial_encoder_at_inference=m.spatial_encoder_at_inference,
        anchor_format=m.anchor_format, num_cameras=m.num_cameras, anchor_cameras=m.anchor_cameras,
        image_size=m.image_size, image_width=m.image_width,
        prompt_length=m.prompt_length, mask_padded_actions=m.mask_padded_actions,
        action_dim_weights=None if weights is None else tuple(float(w) for w in weights),
    )


# The layouts an inference call can run in, all computing the training layout's function: 'flash' (attention
# through cuDNN's fused kernel wherever an exact mask-free layout exists), 'unscan' (layer stacks unrolled and not
# rematerialised; the weights converted by `policy.unscan_params`), 'precast' (Dense kernels in the compute dtype,
# `policy.cast_kernels`; the config is unchanged). `policy.inference_params` converts the weights to match.
INFERENCE_LAYOUTS = ("flash", "unscan", "precast")


def with_inference_layouts(c: ml_collections.ConfigDict, layouts=()) -> ml_collections.ConfigDict:
    """A copy of the experiment config `c` whose model runs in `layouts` (a subset of INFERENCE_LAYOUTS)."""
    unknown = [name for name in layouts if name not in INFERENCE_LAYOUTS]
    if unknown:
        raise ValueError(f"unknown inference layout(s) {unknown}; the layouts are {', '.join(INFERENCE_LAYOUTS)}")
    c = copy.deepcopy(c)
    if "flash" in layouts:
        c.model.attention_impl = "flash"
    if "unscan" in layouts:
        for stack in (c.model.vlm, c.model.spatial_encoder, c.model.head):
            stack.scan, stack.remat = False, "none"
    return c


def optimizer_config(c: ml_collections.ConfigDict) -> OptimizerConfig:
    return from_section(OptimizerConfig, c.optimizer, total_steps=c.train.total_steps)


def loop_config(c: ml_collections.ConfigDict) -> LoopConfig:
    return from_section(LoopConfig, c.train)


def model_dict(c: ml_collections.ConfigDict) -> dict:
    """The model section as plain JSON (what a checkpoint's fingerprint is computed from)."""
    return json.loads(c.model.to_json_best_effort())


def validate(c: ml_collections.ConfigDict) -> PolicyConfig:
    """Every cross-field check, before any compilation; returns the typed model config."""
    policy = policy_config(c.model)
    optimizer_config(c)  # each typed config checks its own fields (e.g. train.nan_policy in LoopConfig)
    loop_config(c)
    t = c.train
    if t.global_batch_size < 1 or t.total_steps < 1:
        raise ValueError("train.global_batch_size and train.total_steps must be positive")
    if t.global_batch_size % t.grad_accum_steps:
        raise ValueError(f"train.global_batch_size {t.global_batch_size} is not divisible by "
                         f"train.grad_accum_steps {t.grad_accum_steps}")
    if not 0.0 <= t.max_truncated_fraction <= 1.0:
        raise ValueError(f"train.max_truncated_fraction must be in [0, 1], got {t.max_truncated_fraction}")
    if c.data.hflip not in HFLIP_MODES:
        raise ValueError(f"data.hflip must be one of {HFLIP_MODES}, got {c.data.hflip!r}")
    if len(c.data.cameras) != c.model.num_cameras:
        raise ValueError(f"data.cameras {tuple(c.data.cameras)} names {len(c.data.cameras)} camera(s), but "
                         f"model.num_cameras is {c.model.num_cameras}: name one stored camera per model camera")
    if c.model.anchor_format != "first_frame" and c.model.variant == "vanilla":
        raise ValueError("model.anchor_format is meaningless for the vanilla variant (it sees no anchor)")
    if not c.data.sim_demos.enabled and not any(ds["store_dir"] for ds in c.data.datasets):
        raise ValueError("data.datasets names no frame store (store_dir) and data.sim_demos is off: "
                         "nothing to train on")
    if c.data.sim_demos.action_labels not in SIM_ACTION_LABELS:
        raise ValueError(f"data.sim_demos.action_labels must be one of {SIM_ACTION_LABELS}, "
                         f"got {c.data.sim_demos.action_labels!r}")
    if t.eval_occlusion not in sim.OCCLUSIONS:
        raise ValueError(f"train.eval_occlusion must be one of {sim.OCCLUSIONS}, got {t.eval_occlusion!r}")
    if c.data.sim_demos.backend not in ("auto",) + sim.BACKENDS:
        raise ValueError(f"data.sim_demos.backend must be one of {('auto',) + sim.BACKENDS}, "
                         f"got {c.data.sim_demos.backend!r}")
    if c.init.checkpoint_path and any(c.init[k] for k in COMPONENT_INIT_KEYS):
        raise ValueError("init.checkpoint_path (a whole policy) and init.vlm_path / scaledp_path / any4d_path / "
                         "mapanything_path (components) exclude each other; set one of them")
    for key in ("frozen", "unfrozen"):
        for pattern in c.optimizer[key]:
            try:
                re.compile(pattern)
            except re.error as e:
                raise ValueError(f"optimizer.{key} pattern {pattern!r} is not a regular expression: {e}") from None
    if c.init.any4d_path and c.init.mapanything_path:
        raise ValueError("init.any4d_path and init.mapanything_path both initialise the spatial encoder; set one")
    return policy


HFLIP_MODES = ("off", "reference", "mirrored")

# Experiment files mark the paths a user must supply with this prefix; `check_paths` names each one.
PLACEHOLDER_PREFIX = "/path/to/"
COMPONENT_INIT_KEYS = ("vlm_path", "scaledp_path", "any4d_path", "mapanything_path")


def check_paths(c: ml_collections.ConfigDict) -> None:
    """Every frame store and pretrained-weight path of the config exists (run before any work starts).

    Experiment configs ship placeholders (`/path/to/...`): each one left in place is reported with the
    override that sets it."""
    problems = []
    for i, ds in enumerate(c.data.datasets):
        store = ds["store_dir"]
        flag = f"--config.data.datasets[{i}].store_dir=/your/frame_store"
        if store.startswith(PLACEHOLDER_PREFIX):
            problems.append(f"data.datasets[{i}].store_dir is the placeholder {store!r}: make a frame store with "
                            f"`python -m anchorvla_jax.data.convert` and pass {flag}")
        elif store and not os.path.isdir(store):
            problems.append(f"data.datasets[{i}].store_dir {store!r} is not a directory ({flag})")
    if c.tokenizer.startswith(PLACEHOLDER_PREFIX):
        problems.append(f"tokenizer is the placeholder {c.tokenizer!r}: pass --config.tokenizer=/your/tokenizer_dir")
    elif c.tokenizer not in ("", "byte") and not os.path.isdir(c.tokenizer):
        problems.append(f"tokenizer {c.tokenizer!r} is not a directory")
    for key in ("checkpoint_path",) + COMPONENT_INIT_KEYS:
        path = c.init[key]
        if path.startswith(PLACEHOLDER_PREFIX):
            problems.append(f"init.{key} is the placeholder {path!r}: pass --config.init.{key}=/your/path "
                            f"(or --config.init.{key}= to start from random weights)")
        elif path and not os.path.exists(path):
            problems.append(f"init.{key} {path!r} does not exist")
    if problems:
        import jax

        where = ""
        if jax.process_count() > 1:  # each host checks its own view of the paths
            import socket

            where = (f" on host {socket.gethostname()} (process {jax.process_index()} of {jax.process_count()}; "
                     "every host must see them at the same paths)")
        raise FileNotFoundError(f"the config names paths that do not exist{where}:\n  " + "\n  ".join(problems))


def from_file(path: str | os.PathLike) -> ml_collections.ConfigDict:
    """`get_config()` of an experiment file (lets one config file start from another)."""
    import importlib.util

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist (configs/*.py hold the experiments)")
    spec = importlib.util.spec_from_file_location(f"_experiment_config_{path.stem}", path)
    if spec is None or spec.loader is None:
        raise ValueError(f"cannot load {path} as a Python config file (it must define get_config())")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.get_config()


def to_jsonable(c: ml_collections.ConfigDict) -> dict[str, Any]:
    return json.loads(c.to_json_best_effort())


def from_jsonable(d: dict) -> ml_collections.ConfigDict:
    """Rebuilds a locked config from a checkpoint's saved dict, onto today's defaults."""
    c = base_config()
    _update(c, d)
    c.lock()
    return c


def _update(target: ml_collections.ConfigDict, values: dict) -> None:
    for key, value in values.items():
        if isinstance(value, dict) and isinstance(target.get(key), ml_collections.ConfigDict):
            _update(target[key], value)
        else:
            current = target.get(key)
            target[key] = tuple(value) if isinstance(value, list) and isinstance(current, tuple) else value

