"""Train an AnchorVLA4D policy (or any variant of the paper) from an experiment config.

    python train.py --config configs/sim_tiny.py                      # the embedded default, runs anywhere
    python train.py --config configs/bridge_anchor4d.py --config.train.workdir=runs/a4d --config.mesh.fsdp=8
    python train.py --keys [--config configs/sim_tiny.py]             # every config key: type, value, meaning

Re-running the same command resumes from the latest checkpoint in the work directory. Exit status: 0 finished,
143 / 130 stopped by SIGTERM / SIGINT after saving the current step (resume with the same command), 1 an error.
"""

from __future__ import annotations

import json

from absl import app, flags
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", None, "experiment config file (configs/*.py)", lock_config=True)
_KEYS = flags.DEFINE_bool("keys", False, "print every config key (--config.<key>=value) with its type, value and "
                          "meaning (the config file's values, or the defaults without --config), then exit")


def main(argv):
    del argv
    if _KEYS.value:
        from anchorvla_jax.training import config as config_lib

        print(config_lib.format_keys(_CONFIG.value if _CONFIG.value is not None else config_lib.base_config()))
        return 0
    if _CONFIG.value is None:
        raise app.UsageError("--config is required, e.g. python train.py --config configs/sim_tiny.py "
                             "(python train.py --keys lists every key)")
    from anchorvla_jax.training.run import exit_status, train  # train routes the logs: console, train.log

    summary = train(_CONFIG.value)
    if _CONFIG.value.train.eval_episodes:  # the final checkpoint closed-loop (the embedded default's table)
        from anchorvla_jax.evaluation.after_training import evaluate_run

        summary = evaluate_run(_CONFIG.value, summary)
    print(json.dumps(summary, indent=2))
    return exit_status(summary)  # app.run exits with it


if __name__ == "__main__":
    app.run(main)
