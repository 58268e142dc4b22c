"""train.py's and eval.py's persistent compilation cache (slicetr_jax/training/compile_cache.py)."""

import logging
import pathlib

import jax
import jax.numpy as jnp
import pytest
from jax.experimental.compilation_cache import compilation_cache as cc

from slicetr_jax.training import compile_cache

SETTINGS = (
  "jax_enable_compilation_cache",
  "jax_compilation_cache_dir",
  "jax_compilation_cache_max_size",
  "jax_persistent_cache_min_compile_time_secs",
)


@pytest.fixture
def settings():
  """JAX's cache settings, put back afterwards (the session's cache is tests/conftest.py's)."""
  saved = {name: getattr(jax.config, name) for name in SETTINGS}
  yield
  for name, value in saved.items():
    jax.config.update(name, value)
  cc.reset_cache()


def _written(folder: pathlib.Path, scale: float) -> list[str]:
  """Compiles a program of its own (``scale`` makes it new) and lists the folder."""
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
  jax.jit(lambda x: jnp.sin(x) * scale + jnp.cos(x * scale))(jnp.arange(7.0)).block_until_ready()
  return sorted(p.name for p in folder.iterdir())


def test_the_default_folder_is_made_capped_and_written(settings, monkeypatch, tmp_path):
  monkeypatch.setenv("HOME", str(tmp_path))
  jax.config.update("jax_compilation_cache_dir", None)  # a process JAX was given no folder
  folder = compile_cache.enable()
  assert folder == tmp_path / ".cache" / "slicetr_jax" / "jax" and folder.is_dir()
  assert jax.config.jax_compilation_cache_dir == str(folder)
  assert jax.config.jax_compilation_cache_max_size == compile_cache.MAX_BYTES
  # The cap makes JAX keep access times under a file lock (the filelock package).
  names = _written(folder, 1.25)
  assert any(n.endswith("-cache") for n in names) and any(n.endswith("-atime") for n in names)


def test_a_folder_jax_was_given_is_kept(settings, tmp_path):
  jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
  jax.config.update("jax_compilation_cache_max_size", -1)
  assert compile_cache.enable() == tmp_path / "mine"
  assert jax.config.jax_compilation_cache_max_size == -1  # the user's folder, the user's size


def test_a_cache_jax_was_told_to_leave_off_stays_off(settings, monkeypatch, tmp_path):
  monkeypatch.setenv("HOME", str(tmp_path))
  jax.config.update("jax_compilation_cache_dir", None)
  jax.config.update("jax_enable_compilation_cache", False)  # JAX_ENABLE_COMPILATION_CACHE=false
  assert compile_cache.enable() is None and not jax.config.jax_enable_compilation_cache
  assert not (tmp_path / ".cache").exists()


def test_an_explicit_folder_wins_and_an_empty_one_turns_the_cache_off(settings, tmp_path):
  jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
  folder = compile_cache.enable(str(tmp_path / "flag"))
  assert folder == tmp_path / "flag" and jax.config.jax_compilation_cache_dir == str(folder)
  assert any(n.endswith("-cache") for n in _written(folder, 2.5))
  assert compile_cache.enable("") is None and not jax.config.jax_enable_compilation_cache
  before = sorted(p.name for p in folder.iterdir())
  assert _written(folder, 3.75) == before  # off: nothing more is written


def test_a_folder_that_cannot_be_made_leaves_the_cache_off(settings, tmp_path, caplog):
  blocker = tmp_path / "file"
  blocker.write_text("")
  with caplog.at_level(logging.WARNING):
    assert compile_cache.enable(str(blocker / "cache")) is None
  assert not jax.config.jax_enable_compilation_cache
  assert "compilation cache off" in caplog.text and str(blocker / "cache") in caplog.text
