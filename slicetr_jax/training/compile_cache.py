"""JAX's persistent compilation cache for ``train.py`` and ``eval.py``: a run started again (a
resume after an interrupt or a preemption, a second run of the same shapes) loads its
compiled programs from disk instead of compiling them again.

Measured on a 2-core EPYC (docs/training.md, "Start-up: the compilation cache"): the start-up
and 5 steps of ``train.py --config=pretext:tiny`` took 23-26 s with a warm cache against 36-42 s
without, on half the CPU. JAX's cache is off unless it is given a folder; the entry points give
it ``--compilation_cache`` (default :data:`DEFAULT`), and leave a folder JAX already has
(``JAX_COMPILATION_CACHE_DIR``) alone.
"""

from __future__ import annotations

import pathlib

import jax
from absl import logging
from jax.experimental.compilation_cache import compilation_cache

DEFAULT = "~/.cache/slicetr_jax/jax"
# The default folder's cap: JAX then drops the least recently used programs (a tiny step is
# about 1.5 MB, a paper step tens of MB).
MAX_BYTES = 4 << 30
# The help of the entry points' --compilation_cache flag.
FLAG_HELP = (
  "Compiled programs are kept here for the next run ('' turns it off; default: "
  "$JAX_COMPILATION_CACHE_DIR, else ~/.cache/slicetr_jax/jax)."
)


def enable(directory: str | None = None) -> pathlib.Path | None:
  """Turns on JAX's persistent compilation cache. Call it before anything compiles.

  Args:
    directory: the folder; None keeps JAX's own settings where they were given (the
      ``JAX_COMPILATION_CACHE_DIR`` variable's folder, or ``JAX_ENABLE_COMPILATION_CACHE=false``)
      and otherwise uses :data:`DEFAULT`, capped at :data:`MAX_BYTES`; ``''`` turns the cache
      off.

  Returns:
    The folder in use, or None when the cache is off (also when the folder cannot be made,
    which is logged: a read-only home must not stop a run).
  """
  # JAX reads these settings once, at its first compile: start it afresh with the new ones.
  compilation_cache.reset_cache()
  if directory == "":
    jax.config.update("jax_enable_compilation_cache", False)
    return None
  if directory is None and not jax.config.jax_enable_compilation_cache:
    return None  # JAX_ENABLE_COMPILATION_CACHE=false: the user turned it off
  if directory is None and jax.config.jax_compilation_cache_dir:
    return pathlib.Path(jax.config.jax_compilation_cache_dir)
  path = pathlib.Path(directory or DEFAULT).expanduser()
  try:
    path.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    logging.warning("compilation cache off: cannot make %s (%s)", path, e)
    jax.config.update("jax_enable_compilation_cache", False)
    return None
  jax.config.update("jax_enable_compilation_cache", True)
  jax.config.update("jax_compilation_cache_dir", str(path))
  if directory is None:
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
  return path
