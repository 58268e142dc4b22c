"""Measuring helpers for ``bench/train_step.py``: timing, XLA's FLOP count, memory, the
machine, and the text of a failed run."""

from __future__ import annotations

import os
import platform
import resource
import statistics
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp

from slicetr_jax.training import host_memory

GIB = 2**30

# Substrings by which an out-of-memory failure shows, whichever layer reports it: XLA's
# status, Python's MemoryError, C++'s std::bad_alloc (the child then dies of SIGABRT), the
# CUDA allocator, or mmap/malloc/thread stacks under RLIMIT_AS.
OOM_MARKERS = (
  "RESOURCE_EXHAUSTED",
  "Out of memory",
  "out of memory",
  "MemoryError",
  "bad_alloc",
  "Cannot allocate memory",
  "failed to allocate",
  "Failed to allocate",
  "pthread_create failed",
)


def cpu_name() -> str:
  try:
    with open("/proc/cpuinfo") as f:
      for line in f:
        if line.startswith("model name"):
          return line.split(":", 1)[1].strip()
  except OSError:
    pass
  return platform.processor() or "unknown CPU"


def huge_pages() -> str:
  """glibc's huge-page tunable in this process's environment, which glibc read at start-up:
  ``hugetlb=1`` (what ``train.py`` and the step benchmarks re-execute themselves with,
  slicetr_jax/training/host_memory.py) or ``off``."""
  for item in os.environ.get("GLIBC_TUNABLES", "").split(":"):
    name, _, value = item.partition("=")
    if name == host_memory.TUNABLE:
      return "off" if value == "0" else f"hugetlb={value}"
  return "off"


def _cpu_jiffies(stat: str) -> tuple[int, int]:
  """(busy, total) jiffies of all CPUs from a /proc/stat file: idle and iowait are idle."""
  with open(stat) as f:
    fields = [int(v) for v in f.readline().split()[1:]]
  idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
  # guest and guest_nice (fields 8, 9) are already counted in user and nice.
  total = sum(fields[:8])
  return total - idle, total


def busy_cores(seconds: float = 1.0, stat: str = "/proc/stat") -> float | None:
  """How many cores' worth of CPU the machine used over the next ``seconds`` while this process
  sleeps: what else is running, now. The load average says what ran in the last minutes,
  so a benchmark started right after another one reads it as busy. None where ``stat`` is
  unreadable (not Linux)."""
  try:
    busy0, total0 = _cpu_jiffies(stat)
    time.sleep(seconds)
    busy1, total1 = _cpu_jiffies(stat)
  except (OSError, ValueError, IndexError):
    return None
  cores = os.cpu_count() or 1
  return cores * (busy1 - busy0) / max(total1 - total0, 1)


def physical_memory_bytes() -> int:
  return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def limit_address_space(gib: float) -> None:
  """Caps this process's virtual memory, so that a preset too big for the machine fails here
  with an allocation error instead of waking the kernel's OOM killer (which may pick another
  process). CPU only: the CUDA driver reserves far more address space than it uses."""
  _, hard = resource.getrlimit(resource.RLIMIT_AS)
  want = int(gib * GIB)
  if hard != resource.RLIM_INFINITY:
    want = min(want, hard)
  resource.setrlimit(resource.RLIMIT_AS, (want, hard))


def median_call_seconds(fn: Callable[[], Any], steps: int, warmup: int) -> float:
  """Median wall time of ``fn()`` over ``steps`` calls after ``warmup`` untimed ones; ``fn`` must
  block until its result is ready (``jax.block_until_ready``)."""
  for _ in range(warmup):
    fn()
  times = []
  for _ in range(max(1, steps)):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return statistics.median(times)


def xla_flops(compiled) -> float | None:
  """FLOPs of one call of a compiled executable, from XLA's cost analysis; None when the
  backend gives none. ``cost_analysis()`` is a dict in recent JAX, a list with one dict per
  executable in older ones."""
  try:
    cost = compiled.cost_analysis()
  except Exception:  # some backends raise instead of returning nothing
    return None
  if isinstance(cost, (list, tuple)):
    cost = cost[0] if cost else None
  if not cost:
    return None
  flops = cost.get("flops")
  return float(flops) if flops and flops > 0 else None


def planned_bytes(compiled) -> int | None:
  """Arguments + outputs + temporaries XLA planned for one call (aliased donations counted
  once); None when the backend does not say."""
  try:
    m = compiled.memory_analysis()
  except Exception:
    return None
  if m is None:
    return None
  total = (
    m.argument_size_in_bytes
    + m.output_size_in_bytes
    + m.temp_size_in_bytes
    - getattr(m, "alias_size_in_bytes", 0)
  )
  return int(total)


def peak_memory(device) -> tuple[int, str]:
  """(bytes, what was measured): the device allocator's peak where it keeps one (GPU/TPU),
  else this process's peak resident set (ru_maxrss is in kB on Linux)."""
  if device.platform != "cpu":
    try:
      stats = device.memory_stats() or {}
    except Exception:
      stats = {}
    if "peak_bytes_in_use" in stats:
      return int(stats["peak_bytes_in_use"]), "device peak_bytes_in_use"
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, "process peak RSS"


def best_seconds_per_call(
  call: Callable[[], Any], sync: Callable[[Any], Any], reps: int = 5
) -> float:
  """Best seconds per ``call()`` over ``reps`` timings, after one untimed call.

  Each timing runs enough calls back to back to last ~0.2 s and synchronizes (``sync``) once
  after the last, so that dispatch overhead does not hide a fast accelerator's rate.
  """
  sync(call())  # compile / warm up
  start = time.perf_counter()
  sync(call())
  repeat = max(1, min(200, int(0.2 / max(time.perf_counter() - start, 1e-6))))
  best = float("inf")
  for _ in range(reps):
    start = time.perf_counter()
    out = None
    for _ in range(repeat):
      out = call()
    sync(out)
    best = min(best, (time.perf_counter() - start) / repeat)
  return best


def matmul_rate(n: int, dtype: str, reps: int = 5) -> float:
  """Best FLOP/s of a jitted (n, n) @ (n, n) product in ``dtype``, 2n³ FLOPs each
  (:func:`best_seconds_per_call`)."""
  ka, kb = jax.random.split(jax.random.key(n))
  a = jax.random.normal(ka, (n, n), dtype)
  b = jax.random.normal(kb, (n, n), dtype)
  dot = jax.jit(jnp.dot)
  return 2.0 * n**3 / best_seconds_per_call(lambda: dot(a, b), jax.block_until_ready, reps)


def is_oom(text: str) -> bool:
  return any(marker in text for marker in OOM_MARKERS)


def first_line(text: str, limit: int = 160) -> str:
  line = next((l.strip() for l in text.splitlines() if l.strip()), "")
  return line if len(line) <= limit else line[: limit - 1] + "…"


def last_line(text: str, limit: int = 160) -> str:
  """The last non-empty line: where a Python traceback names its exception."""
  return first_line("\n".join(reversed(text.splitlines())), limit)


def fmt(value: float | None, spec: str) -> str:
  return "—" if value is None else format(value, spec)
