"""JAX's persistent compilation cache for the commands (train.py, eval.py, the server): a second run of the same
configuration reads its compiled programs from disk instead of compiling them again (minutes at full size).

The directory is `$ANCHORVLA_COMPILE_CACHE` when set ("off" turns the cache off), else
`~/.cache/anchorvla_jax/xla`. A cache directory already set in this process (by a test or a caller's own
`jax.config.update`) is kept. Every program is written, however fast it compiles: on a CPU host the many small
programs (the simulator's bookkeeping, the renderer's pieces) are most of a start-up, and JAX's default threshold
(one second) kept them out.
"""

from __future__ import annotations

import logging
import os
import pathlib

import jax

ENV = "ANCHORVLA_COMPILE_CACHE"
DEFAULT_DIR = pathlib.Path("~/.cache/anchorvla_jax/xla")

log = logging.getLogger(__name__)


def enable_compile_cache() -> pathlib.Path | None:
    """Turns the cache on as the module doc says; returns its directory (None when off)."""
    setting = os.environ.get(ENV, "").strip()
    if setting.lower() == "off":
        return None
    current = jax.config.jax_compilation_cache_dir
    if current and not setting:
        return pathlib.Path(current)
    directory = pathlib.Path(setting or DEFAULT_DIR).expanduser()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:  # a read-only home still runs, only without the cache
        log.warning("compilation cache off: cannot create %s (%s); set %s to a writable directory", directory,
                    error, ENV)
        return None
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return directory
