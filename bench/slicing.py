"""Slicing throughput on the real KITTI scans: jitted JAX against the per-slice NumPy loop.

    python bench/slicing.py [--rounds 7] [--repeats 10] [--nmax 131072]

Every frame is padded to ``--nmax`` rows with a validity mask, as the input pipeline does.
Batch-1 rows slice the 4 scans one call each, batch-8 rows the 4 scans twice in one call.
Both sides are timed interleaved, in one process: each round times the NumPy loop once per mode
(all 4 scans) and every JAX row (the median of ``--repeats`` calls), in an order that reverses
from one round to the next, so that a steady drift of the machine's speed hits both sides alike
over each pair of rounds (every row's mean place in the order is the same). The
speed-up over the NumPy loop is taken per round, against the NumPy loop of the same mode and
round; the table gives the median over rounds and its range, and the ms/frame medians.
Like ``train.py``, the script re-executes itself with glibc's huge-page tunable
(``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` opts out; the header says which). Needs the KITTI
fixtures (``$SLICETR_DATA_DIR``, default ``../shared/data``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import statistics
import sys
from typing import Callable, Hashable

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE), str(HERE.parent / "tests")]

from slicetr_jax.training import host_memory  # noqa: E402 (imports nothing heavy)

if __name__ == "__main__":
  # Slicing in train.py's memory setup, before anything allocates.
  host_memory.reexec_with_huge_pages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

# The data-path helper and the NumPy slicer are test code in tests/, not in the package.
import data_paths  # noqa: E402
import _measure as m  # noqa: E402
from slicing_numpy import slice_frame_numpy  # noqa: E402

from slicetr_jax import geometry, sort_kernel  # noqa: E402
from slicetr_jax.data.real import kitti  # noqa: E402
from slicetr_jax.slicing import SliceConfig, slice_frame, slice_frames, sort_keys  # noqa: E402


def interleaved_rounds(
  timers: dict[Hashable, Callable[[], float]], rounds: int
) -> dict[Hashable, list[float]]:
  """{name: [seconds of each round]}: every timer once a round, the order reversed every round."""
  names = list(timers)
  out: dict[Hashable, list[float]] = {name: [] for name in names}
  for r in range(rounds):
    for name in names if r % 2 == 0 else names[::-1]:
      out[name].append(timers[name]())
    print(f"round {r + 1}/{rounds} done", file=sys.stderr)
  return out


def speedups(numpy_seconds: list[float], seconds: list[float]) -> tuple[float, float, float]:
  """(median, min, max) over rounds of the NumPy loop's time over the row's, round by round."""
  if len(numpy_seconds) != len(seconds) or not seconds:
    raise ValueError(
      f"need one time a round on both sides, got {len(numpy_seconds)} and {len(seconds)}"
    )
  ratios = [a / b for a, b in zip(numpy_seconds, seconds)]
  return statistics.median(ratios), min(ratios), max(ratios)


def table(
  rows: list[tuple[str, str, int]], seconds: dict[tuple[str, str, int], list[float]]
) -> str:
  """The markdown table. ``rows``: (implementation, mode, batch), the NumPy loop's rows named
  ``NUMPY``; ``seconds``: per row, seconds a frame in each round."""
  lines = [
    "| implementation | mode | batch | ms/frame | frames/s | × NumPy (range over rounds) |",
    "| --- | --- | ---: | ---: | ---: | ---: |",
  ]
  for row in rows:
    name, mode, batch = row
    ms = statistics.median(seconds[row]) * 1e3
    mid, lo, hi = speedups(seconds[NUMPY, mode, 1], seconds[row])
    lines.append(
      f"| {name} | {mode} | {batch} | {ms:.2f} | {1e3 / ms:.1f} | {mid:.1f} ({lo:.1f}-{hi:.1f}) |"
    )
  return "\n".join(lines)


NUMPY = "NumPy loop (per slice)"
LABELS = {
  "native": "JAX jit, sort=native (the FFI kernel, auto's choice on CPU)",
  "host": "JAX jit, sort=host (NumPy sort via pure_callback)",
  "xla": "JAX jit, sort=xla",
}
ONE_FRAME = "JAX jit, slice_frame (one unbatched frame), sort=auto"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--rounds", type=int, default=7)
  parser.add_argument("--repeats", type=int, default=10)
  parser.add_argument("--nmax", type=int, default=131072)
  args = parser.parse_args()

  scans = data_paths.kitti_fixture_scans()
  if not scans:
    print(
      f"no KITTI scans under {data_paths.data_dir()}/kitti/sequences/00/velodyne; "
      f"set {data_paths.ENV_VAR}",
      file=sys.stderr,
    )
    return 2
  frames = [kitti.read_velodyne_bin(p) for p in scans]
  points = np.zeros((8, args.nmax, 4), np.float32)
  valid = np.zeros((8, args.nmax), bool)
  for i in range(8):
    f = frames[i % len(frames)]
    points[i, : len(f)], valid[i, : len(f)] = f, True
  config = SliceConfig()
  key = jax.random.key(0)
  u = np.asarray(jax.random.uniform(key, (config.num_slices, config.points_per_slice)))

  rows: list[tuple[str, str, int]] = []
  timers: dict[tuple[str, str, int], Callable[[], float]] = {}
  for mode in ("eval", "train"):

    def loop(mode=mode):
      for i in range(len(frames)):
        slice_frame_numpy(points[i], valid[i], config, u=u if mode == "train" else None)

    loop()  # warm, as the JAX rows' first call is
    rows.append((NUMPY, mode, 1))
    timers[rows[-1]] = lambda loop=loop: m.median_call_seconds(loop, 1, warmup=0) / len(frames)

  def add_row(label, mode, batch, fn, groups, cfg, frames_a_call):
    k = key if mode == "train" else None
    call = lambda: [jax.block_until_ready(fn(p, v, config=cfg, key=k)) for p, v in groups]
    call()  # compile before the rounds
    rows.append((label, mode, batch))
    timers[rows[-1]] = lambda: m.median_call_seconds(call, args.repeats, warmup=1) / frames_a_call

  device_points, device_valid = jax.device_put(points), jax.device_put(valid)
  # Batch 1 slices the 4 scans one call each, so that both sides slice the same frames.
  singles = [
    (jax.device_put(points[i : i + 1]), jax.device_put(valid[i : i + 1]))
    for i in range(len(frames))
  ]
  sorts = ("native", "host", "xla") if sort_kernel.available() else ("host", "xla")
  for sort in sorts:
    cfg = dataclasses.replace(config, sort=sort)
    fn = jax.jit(slice_frames, static_argnames="config")
    for mode in ("eval", "train"):
      add_row(LABELS[sort], mode, 1, fn, singles, cfg, len(frames))
      add_row(LABELS[sort], mode, 8, fn, [(device_points, device_valid)], cfg, 8)

  # The one-frame API (a notebook's call), with the default sort, on each of the 4 scans.
  unbatched = [(jax.device_put(points[i]), jax.device_put(valid[i])) for i in range(len(frames))]
  for mode in ("eval", "train"):
    add_row(ONE_FRAME, mode, 1, slice_frame, unbatched, config, len(frames))

  seconds = interleaved_rounds(timers, args.rounds)
  print(
    f"# Slicing: {len(frames)} KITTI scans ({', '.join(p.stem for p in scans)}), "
    f"padded to Nmax={args.nmax}, S={config.num_slices}, D={config.points_per_slice}"
  )
  print(
    f"# {m.cpu_name()}, {os.cpu_count()} cores; jax {jax.__version__} on "
    f"{jax.devices()[0].platform}; numpy {np.__version__}; huge pages {m.huge_pages()}; "
    f"{args.rounds} interleaved rounds (NumPy: the {len(frames)} scans once a round; JAX: the "
    f"median of {args.repeats} calls a round)\n"
  )
  print(table(rows, seconds))

  # Why this algorithm: the pieces it replaced, timed on frame 0 in the same run.
  x, y, z = (device_points[0, :, c] for c in range(3))
  cell_key = jax.jit(
    lambda x, y: (
      (
        jnp.floor(geometry.azimuth(x, y) * (config.num_azimuth_cells / (2 * np.pi))).astype(
          jnp.uint32
        )
        << 17
      )
      | jnp.arange(args.nmax, dtype=jnp.uint32)
    )
  )(x, y)
  elevation = jnp.arctan2(z, jnp.hypot(x, y))
  azimuth = geometry.azimuth(x, y)
  pieces = [
    (
      "sort: argsort by (azimuth, elevation), float32 keys (DESIGN.md's one sort)",
      jax.jit(lambda a, e: jax.lax.sort((a, e, jnp.arange(a.shape[0])), num_keys=2)[2]),
      (azimuth, elevation),
    ),
    ("sort: jnp.argsort of float32 azimuth", jax.jit(jnp.argsort), (azimuth,)),
    (
      "sort: packed uint32 (cell, row) keys, lax.sort",
      jax.jit(lambda k: sort_keys(k, "xla")),
      (cell_key,),
    ),
    (
      "sort: packed uint32 keys, NumPy sort via pure_callback",
      jax.jit(lambda k: sort_keys(k, "host")),
      (cell_key,),
    ),
    *(
      [
        (
          "sort: packed uint32 keys, the FFI kernel (sort=native)",
          jax.jit(lambda k: sort_keys(k, "native")),
          (cell_key,),
        )
      ]
      if sort_kernel.available()
      else []
    ),
    ("azimuth: jnp.arctan2", jax.jit(lambda x, y: jnp.arctan2(y, x)), (x, y)),
    ("azimuth: geometry.azimuth (polynomial)", jax.jit(geometry.azimuth), (x, y)),
  ]
  print(f"\n| piece (one frame, N={args.nmax}) | ms |")
  print("| --- | ---: |")
  for name, fn, inputs in pieces:
    seconds = m.median_call_seconds(
      lambda: jax.block_until_ready(fn(*inputs)), args.repeats, warmup=1
    )
    print(f"| {name} | {seconds * 1e3:.2f} |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
