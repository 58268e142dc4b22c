"""Slicing throughput on the real KITTI scans: jitted JAX against the per-slice NumPy loop.

    python bench/slicing.py [--repeats 10] [--nmax 131072]

Every frame is padded to ``--nmax`` rows with a validity mask, as the input pipeline does.
All rows come from one run on one machine; the last column is the speed-up over the NumPy
loop in the same mode. Needs the KITTI fixtures (``$SLICETR_DATA_DIR``, default
``../shared/data``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from slicetr_jax import geometry, sort_kernel
from slicetr_jax.data.real import kitti
from slicetr_jax.slicing import SliceConfig, slice_frames, sort_keys

# The data-path helper and the NumPy slicer are test code in tests/, not in the package.
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

import data_paths  # noqa: E402
from _measure import cpu_name  # noqa: E402  (bench/ is on sys.path when a script of it runs)
from slicing_numpy import slice_frame_numpy  # noqa: E402


def median_seconds(fn, repeats: int) -> float:
  fn()  # compile / warm caches
  times = []
  for _ in range(repeats):
    start = time.perf_counter()
    fn()
    times.append(time.perf_counter() - start)
  return statistics.median(times)


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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

  rows = []
  numpy_fps = {}
  for mode in ("eval", "train"):

    def loop():
      for i in range(len(frames)):
        slice_frame_numpy(points[i], valid[i], config, u=u if mode == "train" else None)

    seconds = median_seconds(loop, max(3, args.repeats // 3)) / len(frames)
    numpy_fps[mode] = 1.0 / seconds
    rows.append(("NumPy loop (per slice)", mode, 1, seconds))

  device_points, device_valid = jax.device_put(points), jax.device_put(valid)
  labels = {
    "native": "JAX jit, sort=native (the FFI kernel, auto's choice on CPU)",
    "host": "JAX jit, sort=host (NumPy sort via pure_callback)",
    "xla": "JAX jit, sort=xla",
  }
  sorts = ("native", "host", "xla") if sort_kernel.available() else ("host", "xla")
  for sort in sorts:
    cfg = dataclasses.replace(config, sort=sort)
    fn = jax.jit(slice_frames, static_argnames="config")
    for mode in ("eval", "train"):
      for batch in (1, 8):
        p, v = device_points[:batch], device_valid[:batch]
        k = key if mode == "train" else None
        seconds = (
          median_seconds(lambda: jax.block_until_ready(fn(p, v, config=cfg, key=k)), args.repeats)
          / batch
        )
        rows.append((labels[sort], mode, batch, seconds))

  print(
    f"# Slicing: {len(frames)} KITTI scans ({', '.join(p.stem for p in scans)}), "
    f"padded to Nmax={args.nmax}, S={config.num_slices}, D={config.points_per_slice}"
  )
  print(
    f"# {cpu_name()}, {os.cpu_count()} cores; jax {jax.__version__} on "
    f"{jax.devices()[0].platform}; numpy {np.__version__}; median of {args.repeats}\n"
  )
  print("| implementation | mode | batch | ms/frame | frames/s | × NumPy |")
  print("| --- | --- | ---: | ---: | ---: | ---: |")
  for name, mode, batch, seconds in rows:
    fps = 1.0 / seconds
    print(
      f"| {name} | {mode} | {batch} | {seconds * 1e3:.2f} | {fps:.1f} | "
      f"{fps / numpy_fps[mode]:.1f} |"
    )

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
    seconds = median_seconds(lambda: jax.block_until_ready(fn(*inputs)), args.repeats)
    print(f"| {name} | {seconds * 1e3:.2f} |")
  return 0


if __name__ == "__main__":
  sys.exit(main())
