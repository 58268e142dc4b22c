"""Builds the registration map of a localization dataset split from its ground-truth poses.

    python -m slicetr_jax.registration.build_map --dataset=synthetic_town/tiny --out=town.npz
    python -m slicetr_jax.registration.build_map --dataset=kitti_odometry/default \\
        --manual_dir=~/data/kitti/dataset --split=train --out=kitti_train.npz

Any dataset of ``slicetr_jax.data.datasets`` with poses works (KITTI, Apollo-SouthBay,
Perth-WA, the built-in town). Then ``eval.py --refine --map=FILE`` or
``registration.voxel_map.load(FILE)``.
"""

from __future__ import annotations

import argparse
import sys
import time

from slicetr_jax.data import datasets
from slicetr_jax.registration import refine, voxel_map


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(
    prog="python -m slicetr_jax.registration.build_map", description=__doc__.split("\n\n")[0]
  )
  parser.add_argument("--dataset", required=True, help="builder/config, e.g. synthetic_town/tiny")
  parser.add_argument("--split", default="train", help="the frames to map (default: train)")
  parser.add_argument("--out", required=True, help="the map file to write (.npz)")
  parser.add_argument("--data_dir", default=None, help="TFDS data_dir")
  parser.add_argument("--manual_dir", default=None, help="a real dataset's download")
  parser.add_argument(
    "--resolutions",
    default="4,2,1,0.5",
    help="voxel edges in meters, coarse to fine (default: 4,2,1,0.5)",
  )
  parser.add_argument(
    "--voxel",
    type=float,
    default=0.2,
    help="the point map's voxel before the Gaussians, meters (default: 0.2)",
  )
  args = parser.parse_args(argv)
  started = time.perf_counter()
  try:
    resolutions = tuple(float(r) for r in args.resolutions.split(","))
    builder = datasets.prepare(args.dataset, args.data_dir, args.manual_dir)
    vmap = refine.dataset_map(builder, args.split, resolutions=resolutions, voxel=args.voxel)
    path = voxel_map.save(
      args.out,
      vmap,
      dataset=args.dataset,
      split=args.split,
      resolutions=list(resolutions),
      voxel=args.voxel,
    )
  except (ValueError, FileNotFoundError, NotADirectoryError) as e:
    print(f"build_map: {e}", file=sys.stderr)
    return 2
  sizes = ", ".join(f"{l.resolution:g} m: {l.size:,}" for l in vmap.levels)
  print(f"{path}: voxels {sizes} ({time.perf_counter() - started:.1f} s)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
