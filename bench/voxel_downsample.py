"""Voxel down-sampling (one centroid per occupied voxel), as maps are built: the project's
``data.maps.voxel_downsample`` against the NumPy a user would write first (``np.unique`` over
the cells as rows, ``np.add.at``: the project's own code until 2026-12-18), Open3D's
``voxel_down_sample`` and small_gicp's ``voxelgrid_sampling``.

    python bench/voxel_downsample.py [--rounds 5] [--voxel 0.2]

The rows are the real KITTI scans (``$SLICETR_DATA_DIR``, default ``../shared/data``), one
scan and the scans tiled, each copy shifted by 40 m, to the size of one chunk of the map
builder (32 frames of about 120,000 points). Each round times every method once on every
size, in turn. x, y, z only: the peers take no other columns. ``voxels`` counts each method's
output; Open3D aligns its grid to the cloud's lowest corner, not to the origin, so it counts
other voxels. Open3D and small_gicp are in the ``bench`` extra and are skipped when missing.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import time
from typing import Callable

import numpy as np

from slicetr_jax.data import maps
from slicetr_jax.data.real import kitti

sys.path.append(str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

import data_paths  # noqa: E402
from _measure import cpu_name  # noqa: E402
from maps_numpy import voxel_downsample_by_rows  # noqa: E402
from registration import import_open3d  # noqa: E402


def peers(voxel: float) -> tuple[dict[str, Callable[[np.ndarray], int]], list[str]]:
  """Each method: points (N, 3) float64 -> the number of voxels it kept; and notes."""
  methods = {
    "NumPy, unique rows + add.at": lambda p: len(voxel_downsample_by_rows(p, voxel)),
    "slicetr_jax maps.voxel_downsample": lambda p: len(maps.voxel_downsample(p, voxel)),
  }
  notes = []
  open3d, note = import_open3d()
  notes.append(note)
  if open3d is not None:

    def o3d(p):
      cloud = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(p))
      return len(cloud.voxel_down_sample(voxel).points)

    methods["Open3D voxel_down_sample"] = o3d
  try:
    import small_gicp
  except ImportError as e:
    notes.append(f"small_gicp not importable: {e}")
  else:
    methods["small_gicp voxelgrid_sampling (1 thread)"] = lambda p: small_gicp.voxelgrid_sampling(
      p, voxel, num_threads=1
    ).size()
    notes.append(f"small_gicp {getattr(small_gicp, '__version__', '')}".strip())
  return methods, notes


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--rounds", type=int, default=5)
  parser.add_argument("--voxel", type=float, default=0.2, help="meters (the map's default)")
  args = parser.parse_args()
  scans = data_paths.kitti_fixture_scans()
  if not scans:
    print(
      f"no KITTI scans under {data_paths.data_dir()}; set {data_paths.ENV_VAR}", file=sys.stderr
    )
    return 2
  frames = [kitti.read_velodyne_bin(p)[:, :3].astype(np.float64) for p in scans]
  one = frames[0]
  chunk = np.concatenate(
    [frames[i % len(frames)] + [40.0 * i, 0.0, 0.0] for i in range(32)]
  )  # 32 frames side by side
  sizes = {f"1 scan ({len(one):,} points)": one, f"32 scans ({len(chunk):,} points)": chunk}
  methods, notes = peers(args.voxel)
  times = {(m, s): [] for m in methods for s in sizes}
  voxels = {}
  for m in methods:  # untimed first calls: imports, allocations
    for s, p in sizes.items():
      voxels[m, s] = methods[m](p)
  for _ in range(args.rounds):
    for s, p in sizes.items():
      for m, fn in methods.items():
        start = time.perf_counter()
        fn(p)
        times[m, s].append(time.perf_counter() - start)

  print(
    f"# Voxel down-sampling of KITTI scans ({', '.join(p.stem for p in scans)}), voxel {args.voxel} m"
  )
  print(
    f"# {cpu_name()}, {os.cpu_count()} cores; numpy {np.__version__}; {'; '.join(notes)}; "
    f"median (min-max) of {args.rounds} interleaved rounds\n"
  )
  print("| method | rows | ms | voxels | × NumPy rows |")
  print("| --- | --- | ---: | ---: | ---: |")
  base = "NumPy, unique rows + add.at"
  for s in sizes:
    for m in methods:
      t = times[m, s]
      ratio = statistics.median(times[base, s]) / statistics.median(t)
      print(
        f"| {m} | {s} | {1e3 * statistics.median(t):.1f} ({1e3 * min(t):.1f}-{1e3 * max(t):.1f}) "
        f"| {voxels[m, s]:,} | {ratio:.1f}× |"
      )
  return 0


if __name__ == "__main__":
  sys.exit(main())
