"""Transparent huge pages for XLA's host buffers: ``train.py`` and ``eval.py`` re-execute
themselves once with glibc's ``glibc.malloc.hugetlb=1`` tunable.

Why: on the CPU, XLA allocates each step's temporaries as one large block (about 70 MB for the
tiny pretext step at batch 8) from a worker thread. glibc serves a block that large with a
fresh ``mmap`` and unmaps it when the step frees it, so every step faults in every page again:
17,600 minor page faults and 61 ms of kernel time per tiny step on a 2-core EPYC. With the
tunable, glibc asks for transparent huge pages (``madvise``) for such blocks: 2 MB pages, 238
faults a step, and the step 1.42× faster (``bench/ab_env.py``, docs/performance.md).

glibc reads tunables when a process starts, so setting the variable later is too late: the entry
point sets it and re-executes itself before importing JAX. Nothing happens where it cannot
help: outside Linux with glibc >= 2.35, when the kernel's THP mode is ``never``, or when
``GLIBC_TUNABLES`` already names ``glibc.malloc.hugetlb`` (set ``glibc.malloc.hugetlb=0`` to
opt out). Imports nothing heavy, so that the first process is cheap.

The entry points and the test suite also call :func:`freeze_gc` once their imports are done.
"""

from __future__ import annotations

import gc
import os
import pathlib
import re
import sys
from typing import Mapping

TUNABLE = "glibc.malloc.hugetlb"
_THP_MODE = pathlib.Path("/sys/kernel/mm/transparent_hugepage/enabled")
_MIN_GLIBC = (2, 35)  # the first glibc with the hugetlb tunable


def glibc_version() -> tuple[int, int] | None:
  """(major, minor) of the C library when it is glibc, else None."""
  try:
    name = os.confstr("CS_GNU_LIBC_VERSION") or ""
  except (AttributeError, ValueError, OSError):
    return None
  match = re.fullmatch(r"glibc (\d+)\.(\d+).*", name)
  return (int(match[1]), int(match[2])) if match else None


def thp_mode(path: pathlib.Path = _THP_MODE) -> str | None:
  """The kernel's transparent-huge-page mode (``always``, ``madvise`` or ``never``), the one
  in brackets in ``path``; None where the file is missing or unreadable."""
  try:
    match = re.search(r"\[(\w+)\]", path.read_text())
  except OSError:
    return None
  return match[1] if match else None


def huge_page_environment(
  environ: Mapping[str, str], glibc: tuple[int, int] | None, thp: str | None
) -> dict[str, str] | None:
  """The environment to re-execute with, or None where the tunable cannot help or is set.

  Args:
    environ: the current environment.
    glibc: :func:`glibc_version`.
    thp: :func:`thp_mode`.
  """
  tunables = environ.get("GLIBC_TUNABLES", "")
  if glibc is None or glibc < _MIN_GLIBC or thp not in ("always", "madvise"):
    return None
  if TUNABLE in tunables:  # set already: by the user, or by this process before it re-executed
    return None
  return {**environ, "GLIBC_TUNABLES": ":".join(filter(None, (tunables, f"{TUNABLE}=1")))}


def reexec_with_huge_pages() -> None:
  """Re-executes this process with :data:`TUNABLE` set, where :func:`huge_page_environment`
  says it helps; returns without doing anything otherwise. Call it first in an entry point's
  ``__main__``, before JAX is imported: the process image is replaced, same PID, same argv."""
  if not sys.platform.startswith("linux") or not sys.executable:
    return
  env = huge_page_environment(os.environ, glibc_version(), thp_mode())
  if env is None:
    return
  argv = list(getattr(sys, "orig_argv", [])) or [sys.executable, *sys.argv]
  sys.stdout.flush()
  sys.stderr.flush()
  try:
    os.execve(sys.executable, [sys.executable, *argv[1:]], env)
  except OSError:  # an interpreter that cannot be re-executed: run on without huge pages
    return


def freeze_gc(young: int = 10_000) -> None:
  """Leaves every object alive now out of the cyclic GC's full collections, and collects its
  youngest generation every ``young`` allocations instead of Python's 700.

  Why: a full collection walks every object the process holds, over a million once JAX, Flax,
  TFDS and Orbax are imported, and tracing a step allocates enough to start one every few
  seconds. A 10-step ``train.py`` run spent 1.7-2.2 s of its 30 s of CPU in the GC with
  Python's defaults, 0.8-0.9 s with these; the test suite's two workers 31 s, then 13 s
  (docs/performance.md). Call it once the imports are done: what they made (modules, classes,
  functions) is never garbage. Frozen objects are still freed by reference counting; only
  cycles among them would be kept.
  """
  gc.collect()
  gc.freeze()
  gc.set_threshold(young, *gc.get_threshold()[1:])
