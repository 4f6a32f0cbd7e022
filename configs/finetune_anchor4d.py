"""AnchorVLA4D fine-tuning on the four SimplerEnv WidowX task subsets of BridgeData V2, from a pre-training run
(Paper §IV-A; REFERENCE 1.12): cosine schedule (10% warmup, as the reference scripts' cosine runs), lr 2e-5,
weight decay 0.01, global batch 256, 15k steps, initialised from the parameters of a `configs/bridge_anchor4d.py`
checkpoint (its optimizer and data state are not used).

Trainable subset: the paper "selectively freezes" without saying what (REFERENCE 1.12, unclear). Here the Qwen2.5-VL
vision tower is frozen (`optimizer.frozen=('^vlm/visual/',)`) on top of the spatial encoder's own freezing; the
language model, fusion adapter and action head train. Other subsets by override, e.g. only the head and adapter:
`--config.optimizer.frozen="('^vlm/',)"`; everything: `--config.optimizer.frozen="()"`.

Command (one host, 8 GPUs):

    python train.py --config configs/finetune_anchor4d.py \\
        --config.init.checkpoint_path=runs/bridge_anchor4d/checkpoints \\
        --config.data.datasets[0].store_dir=/data/bridge_simpler_tasks_store \\
        --config.train.workdir=runs/finetune_anchor4d

The store holds the BridgeData V2 episodes of the four tasks (spoon on towel, carrot on plate, stack blocks,
eggplant in basket), converted like the full set.

Hardware: 8 x H100 80GB. Run time (derived): 15k x 256 samples at about 5.3 TFLOP each (the frozen vision tower
needs no weight gradients), about 2 hours on 8 x H100 at 40% MFU.

Expected outcome: the paper's fine-tuned AnchorVLA4D reaches 64.6% average SimplerEnv WidowX success (the paper does
not separate pre-trained and fine-tuned numbers for every row; fine-tuned VanillaVLA: 61.5%, Paper Table 1). Not yet
reproduced with this code.
"""

import pathlib

from anchorvla_jax.training.config import from_file


def get_config():
    c = from_file(pathlib.Path(__file__).with_name("bridge_anchor4d.py"))
    for key in ("vlm_path", "scaledp_path", "any4d_path", "mapanything_path"):
        c.init[key] = ""
    c.init.checkpoint_path = "/path/to/pretrain_workdir/checkpoints"
    c.data.datasets = [
        dict(store_dir="/path/to/bridge_simpler_tasks_store", split="train", weight=1.0, name="bridge_tasks")
    ]
    o = c.optimizer
    o.schedule = "cosine"
    o.warmup_fraction = 0.1
    o.final_lr_fraction = 0.0
    o.learning_rate = 2e-5
    o.frozen = ("^vlm/visual/",)
    t = c.train
    t.total_steps = 15_000
    t.global_batch_size = 256
    t.checkpoint_every = 1000
    t.workdir = "runs/finetune_anchor4d"
    return c
