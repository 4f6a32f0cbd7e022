"""What a person sees on the console (train.py, eval.py, the server, the exporter), and where the rest goes.

Console (stderr): the project's own messages (loggers under `anchorvla_jax`, and the entry scripts') at INFO and
above, everything else only from WARNING up (Python warnings included), beside the progress bars. The log file:
every record at INFO and above, libraries included, so orbax's lines about each checkpoint save, absl's and
JAX's stay available for debugging without burying the progress bar.
"""

from __future__ import annotations

import logging
import pathlib
import sys

PROJECT_LOGGERS = ("anchorvla_jax", "__main__")
CONSOLE_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
FILE_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(filename)s:%(lineno)d]: %(message)s"


# Library warnings that tell a user nothing (the log file keeps them): orbax looks for the step's metadata file
# inside the item directory when the project reads a checkpoint's parameters alone (`restore_params`).
FILE_ONLY_LIBRARY_WARNINGS = ("Metadata file does not exist",)


def _is_project(record: logging.LogRecord) -> bool:
    return any(record.name == name or record.name.startswith(name + ".") for name in PROJECT_LOGGERS)


class _ProjectOrWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        if _is_project(record):
            return True
        if record.levelno >= logging.WARNING:
            return not any(text in record.getMessage() for text in FILE_ONLY_LIBRARY_WARNINGS)
        return False


def quiet_library_logs(log_file: str | pathlib.Path | None, level: int = logging.INFO) -> pathlib.Path | None:
    """Routes logging as the module doc says; returns the log file's path. Call it once, early in a command
    (after absl's `app.run` has installed its own handler: that handler is removed here)."""
    root = logging.getLogger()
    for handler in list(root.handlers):  # absl's handler (which prints every INFO line) among them
        root.removeHandler(handler)
    try:  # absl's logger (orbax logs through it) keeps INFO records, for the file
        from absl import logging as absl_logging

        absl_logging.set_verbosity(absl_logging.INFO)
    except ImportError:
        pass
    console = logging.StreamHandler(sys.stderr)
    console.setFormatter(logging.Formatter(CONSOLE_FORMAT, datefmt="%H:%M:%S"))
    console.addFilter(_ProjectOrWarning())
    root.addHandler(console)
    path = None
    if log_file is not None:
        path = pathlib.Path(log_file).absolute()
        path.parent.mkdir(parents=True, exist_ok=True)
        file_handler = logging.FileHandler(path)
        file_handler.setFormatter(logging.Formatter(FILE_FORMAT))
        root.addHandler(file_handler)
    root.setLevel(level)
    logging.captureWarnings(True)
    return path
