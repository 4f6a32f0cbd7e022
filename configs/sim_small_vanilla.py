"""VanillaVLA at a trainable size in the simulator: configs/sim_small_anchor4d.py with `model.variant='vanilla'`
and its own work directory, nothing else changed (the same demonstrations, steps, batch, seed and evaluation),
for issue 19's comparison.

Command:   python train.py --config configs/sim_small_vanilla.py
Hardware:  one GPU (H100 or H200); the collection runs on the host's CPU cores (MuJoCo's C engine).
Run time:  not yet measured (written 2026-12-24): about that of sim_small_anchor4d.py or less.
Expected outcome: not known yet (docs/results.md will hold the three variants side by side).
"""

import pathlib

from anchorvla_jax.training.config import from_file


def get_config():
    c = from_file(pathlib.Path(__file__).with_name("sim_small_anchor4d.py"))
    c.model.variant = "vanilla"
    c.train.workdir = "runs/sim_small_vanilla"
    return c
