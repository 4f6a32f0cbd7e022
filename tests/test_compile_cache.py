"""The commands' compilation cache: the user's directory wins, "off" turns it off, a directory a caller set is
kept, and an unwritable one leaves the run going without a cache."""

import jax
import pytest

from anchorvla_jax import compile_cache


@pytest.fixture
def restore_cache_dir():
    before = jax.config.jax_compilation_cache_dir
    threshold = jax.config.jax_persistent_cache_min_compile_time_secs
    yield
    jax.config.update("jax_compilation_cache_dir", before)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", threshold)


def test_the_cache_directory_follows_the_setting(tmp_path, monkeypatch, restore_cache_dir):
    monkeypatch.setenv(compile_cache.ENV, "off")
    assert compile_cache.enable_compile_cache() is None
    monkeypatch.setenv(compile_cache.ENV, str(tmp_path / "mine"))
    assert compile_cache.enable_compile_cache() == tmp_path / "mine"
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "mine") and (tmp_path / "mine").is_dir()
    # Fast compiles are kept too: on a CPU host they are most of eval.py's start-up (docs/benchmarks.md).
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
    monkeypatch.delenv(compile_cache.ENV)
    assert compile_cache.enable_compile_cache() == tmp_path / "mine"  # set earlier in this process: kept
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(compile_cache.ENV, str(blocker / "cache"))  # under a file: cannot be created
    assert compile_cache.enable_compile_cache() is None
