"""AnchorVLA4D in issue 19's three-variant comparison at a size the CPUs train (the GPU could not be had):
the embedded default's model (configs/sim_tiny.py: 56 x 56 images, the tiny Qwen2.5-VL preset, ScaleDP-Ti, x0
prediction) with the spatial encoder trained rather than frozen (no Any4D weights can be had here), on 64 scripted-
expert episodes per task (random layouts disjoint from the canonical ones, shared by the three variants through one
sim_demos directory) for 6000 steps at batch 16. sim_cpu_anchor.py and sim_cpu_vanilla.py differ only in
`model.variant`; configs/sim_small_*.py is the same comparison at the GPU size.

Command:   python train.py --config configs/sim_cpu_anchor4d.py   (or all three and their evaluations:
           FAMILY=sim_cpu NO_WHEELS=1 TRAIN_DEADLINE_S=100000 bash benchmarks/sim_small_gpu.sh variants 6000)
Hardware:  the 2-core CPU VM (any CPU host).
Run time:  collection about 4 minutes (once for the three); training about 8-10 minutes per variant on 2 free
           cores; the evaluation (4 tasks x 24 canonical episodes x 3 seeds) about 2 minutes.
Expected outcome: not known when written. The embedded default (8 demonstrations per task, 4000 steps) solves
           0/96; this size is there to test the variants' ordering, not to reach the issue's 70% (docs/results.md).
"""

import pathlib

from anchorvla_jax.training.config import from_file


def get_config():
    c = from_file(pathlib.Path(__file__).with_name("sim_tiny.py"))
    c.model.variant = "anchor4d"
    c.model.spatial_encoder.trainable = "all"
    c.data.sim_demos.update(out_dir="runs/sim_cpu/sim_demos", episodes_per_task=64)
    c.train.update(workdir="runs/sim_cpu_anchor4d", total_steps=6000, checkpoint_every=1000)
    c.train.update(eval_episodes=24, eval_seeds="0,1,2")
    return c
