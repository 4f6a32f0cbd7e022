"""AnchorVLA4D with the spatial tokens injected by cross-attention inside the action head (Paper Table 4).

`model.injection='head_cross_attention'`, `model.head.cross_attention_layers=(7, 15, 23)`: ScaleDP-L blocks 7, 15
and 23 attend to the 1536 SE tokens, projected to the head's width 1024 (the reference's `spatial_attn` option,
`CrossAttention(n_emb)`) instead of the SE tokens being concatenated before the pool.

Everything else is `configs/bridge_anchor4d.py` (AdamW 0.9/0.999, lr 2e-5 constant, weight decay 0.01, global batch
512, bf16, FSDP, same initialisation), for 10k steps: the paper states 4k steps for the anchor-format ablation
and 10k for the proprioception ablation (Paper §V), not this one's.
`--config.train.total_steps=30000` gives the full recipe.

Command (one host, 8 GPUs):

    python train.py --config configs/ablation_head_cross_attention.py \\
        --config.data.datasets[0].store_dir=/data/bridge_store \\
        --config.init.vlm_path=/weights/Qwen2.5-VL-3B-Instruct \\
        --config.init.scaledp_path=/weights/open_scale_dp_l_backbone.ckpt \\
        --config.init.any4d_path=/weights/any4d_4v_combined.pth

Hardware: 8 x H100 80GB. Run time (derived, at 40% MFU): about 2.6 hours.

Expected outcome: the paper reports 46.9% average SimplerEnv WidowX success (Paper Table 4). Not yet reproduced
with this code.
"""

import pathlib

from anchorvla_jax.training.config import from_file


def get_config():
    c = from_file(pathlib.Path(__file__).with_name("bridge_anchor4d.py"))
    c.model.injection = "head_cross_attention"
    c.model.head.cross_attention_layers = (7, 15, 23)
    c.train.total_steps = 10_000
    c.train.workdir = "runs/ablation_head_cross_attention"
    return c
