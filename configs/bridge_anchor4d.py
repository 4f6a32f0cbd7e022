"""AnchorVLA4D pre-training on BridgeData V2: the paper's recipe (Paper §IV-A; REFERENCE 1.12).

Full size: Qwen2.5-VL-3B (initialised from Qwen2.5-VL-3B-Instruct), the 24x768 Any4D spatial encoder (frozen except
its scale token and two new projections, initialised from the Any4D checkpoint), fusion and ScaleDP-L (initialised
from DexVLA's ScaleDP-L); 4.41B parameters
(`python -m anchorvla_jax.training.summary --config configs/bridge_anchor4d.py`).
AdamW (0.9, 0.999), lr 2e-5 constant, weight decay 0.01, no gradient clipping, global batch 512, 30k steps, bf16
compute with fp32 master weights, parameters and optimizer state sharded FSDP over every device.

Command (one host, 8 GPUs; re-running the same command resumes from the latest checkpoint):

    python train.py --config configs/bridge_anchor4d.py \\
        --config.data.datasets[0].store_dir=/data/bridge_store \\
        --config.init.vlm_path=/weights/Qwen2.5-VL-3B-Instruct \\
        --config.init.scaledp_path=/weights/open_scale_dp_l_backbone.ckpt \\
        --config.init.any4d_path=/weights/any4d_4v_combined.pth \\
        --config.train.workdir=runs/bridge_anchor4d

The store is BridgeData V2 (`bridge_dataset` 1.0.0) converted once with
`python -m anchorvla_jax.data.convert --src .../bridge_dataset/1.0.0 --dst /data/bridge_store`. Every `/path/to/`
placeholder left in place is reported, with its override, before anything starts. Fewer devices: keep the global
batch and add `--config.train.grad_accum_steps=k`. The reference scripts' schedule (cosine, 10% warmup, clip 0.01,
60k iterations) is `configs/bridge_anchor4d_reference_scripts.py`.

Hardware: 8 x H100 80GB (the paper: 8 x Ascend 910B 64GB). Run time (derived, not yet measured end to end): about
5.5 TFLOP per training sample, 30k x 512 samples = 8.4e19 FLOP, so about 59 H100-hours at 40% MFU, i.e. about 7.5
hours on 8 x H100.

Expected outcome: a falling diffusion loss; the paper reports 64.6% average success on the four SimplerEnv WidowX
visual-matching tasks (spoon 79.2, carrot 37.5, stack 50.0, eggplant 91.7; Paper Table 1/3). Not yet reproduced
with this code.
"""

from anchorvla_jax.training.config import base_config


def get_config():
    c = base_config()
    m = c.model
    m.variant = "anchor4d"
    m.dtype, m.param_dtype = "bfloat16", "float32"
    m.vlm.preset = "3b"
    m.spatial_encoder.trainable = "adapters"  # the reference: only the scale token and the two projections train
    m.injection = "concat"
    m.anchor_format = "first_frame"

    c.init.vlm_path = "/path/to/Qwen2.5-VL-3B-Instruct"
    c.init.scaledp_path = "/path/to/open_scale_dp_l_backbone.ckpt"
    c.init.any4d_path = "/path/to/any4d_4v_combined.pth"

    c.data.datasets = [dict(store_dir="/path/to/bridge_store", split="train", weight=1.0, name="bridge")]
    c.data.augment = True

    o = c.optimizer
    o.learning_rate = 2e-5
    o.schedule = "constant"
    o.warmup_fraction = 0.0
    o.weight_decay = 0.01
    o.b1, o.b2 = 0.9, 0.999
    o.grad_clip_norm = None

    t = c.train
    t.workdir = "runs/bridge_anchor4d"
    t.total_steps = 30_000
    t.global_batch_size = 512
    t.grad_accum_steps = 1
    t.checkpoint_every = 1000
    t.keep_checkpoints = 3
    t.seed = 42

    # FSDP over all devices: 4.4B params + Adam do not fit replicated
    c.mesh.data, c.mesh.fsdp, c.mesh.tensor = 1, -1, 1
    return c
