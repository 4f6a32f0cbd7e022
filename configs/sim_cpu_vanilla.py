"""The VanillaVLA variant of configs/sim_cpu_anchor4d.py (issue 19's comparison at the CPU size): the same data,
steps, batch and seed; only `model.variant` differs.

Command:   python train.py --config configs/sim_cpu_vanilla.py
Hardware:  the 2-core CPU VM (any CPU host).
Run time:  about that of sim_cpu_anchor4d.py or less.
Expected outcome: not known when written (docs/results.md holds the three side by side).
"""

import pathlib

from anchorvla_jax.training.config import from_file


def get_config():
    c = from_file(pathlib.Path(__file__).with_name("sim_cpu_anchor4d.py"))
    c.model.variant = "vanilla"
    c.train.workdir = "runs/sim_cpu_vanilla"
    return c
