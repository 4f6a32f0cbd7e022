"""AnchorVLA4D in issue 19's three-variant comparison at a size the CPUs train (the GPU could not be had):
the embedded default's model (configs/sim_tiny.py: 56 x 56 images, the tiny Qwen2.5-VL preset, ScaleDP-Ti, x0
prediction) with the spatial encoder trained rather than frozen (no Any4D weights can be had here), on 64 scripted-
expert episodes per task (random layouts disjoint from the canonical ones, shared by the three variants through one
sim_demos directory) for 6000 steps at batch 16. sim_cpu_anchor.py and sim_cpu_vanilla.py differ only in
`model.variant`; configs/sim_small_*.py is the same comparison at the GPU size.

Command:   python train.py --config configs/sim_cpu_anchor4d.py   (or all three and their evaluations:
           FAMILY=sim_cpu NO_WHEELS=1 TRAIN_DEADLINE_S=100000 bash benchmarks/sim_small_gpu.sh variants 6000)
Hardware:  the 2-core CPU VM (any CPU host).
Run time:  measured 2026-12-24 on the 2-core VM (load 3.5-7.5): collection 187 s (once for the three); the three
           trained side by side 23 min (4-5 steps/s each; alone about 10 steps/s); each evaluation (4 tasks x 24
           canonical episodes x 3 seeds) 100-170 s.
Expected outcome: measured: 0/288 [0, 1.3%] on the canonical episodes (vanilla 1/288, anchor 0/288), 0-3/288 on
           the occlusion-stress tasks, loss 0.76 -> 0.055; no ordering of the variants at this size (docs/results.md,
           "Table 3 in the simulator, at the CPU size").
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
