"""AnchorVLA4D with the whole spatial encoder trainable (Paper Table 3, 'unfreeze SE').

`model.spatial_encoder.trainable='all'`: the 24 Any4D blocks and their norm train too (172.6M instead of 2.48M
trainable SE parameters).

Everything else is `configs/bridge_anchor4d.py` (AdamW 0.9/0.999, lr 2e-5 constant, weight decay 0.01, global batch
512, bf16, FSDP, same initialisation), for 10k steps: the paper states 4k steps for the anchor-format ablation
and 10k for the proprioception ablation (Paper §V), not this one's.
`--config.train.total_steps=30000` gives the full recipe.

Command (one host, 8 GPUs):

    python train.py --config configs/ablation_se_unfrozen.py \\
        --config.data.datasets[0].store_dir=/data/bridge_store \\
        --config.init.vlm_path=/weights/Qwen2.5-VL-3B-Instruct \\
        --config.init.scaledp_path=/weights/open_scale_dp_l_backbone.ckpt \\
        --config.init.any4d_path=/weights/any4d_4v_combined.pth

Hardware: 8 x H100 80GB. Run time (derived, at 40% MFU): about 2.8 hours (the SE's weight gradients add about
0.2 TFLOP per sample).

Expected outcome: the paper reports 59.4% average SimplerEnv WidowX success (Paper Table 3), against 64.6% with the
SE frozen. Not yet reproduced with this code.
"""

import pathlib

from anchorvla_jax.training.config import from_file


def get_config():
    c = from_file(pathlib.Path(__file__).with_name("bridge_anchor4d.py"))
    c.model.spatial_encoder.trainable = "all"
    c.train.total_steps = 10_000
    c.train.workdir = "runs/ablation_se_unfrozen"
    return c
