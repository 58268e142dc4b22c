"""How close is the built-in world to a real scan? Simulated HDL-64 against KITTI 000000.

    python bench/realism.py [--out docs/images]

Prints a markdown table (points per scan, points per slice, range histogram, ground share) and
the simulator's speed, and writes two pictures: the town with its drives, and a simulated and a
real scan side by side (bird's-eye view). Needs the KITTI fixtures for the real column.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from slicetr_jax.data import synthetic  # noqa: E402
from slicetr_jax.data.real import kitti  # noqa: E402
from slicetr_jax.data.synthetic.synthetic_town import CONFIGS  # noqa: E402
from slicetr_jax.slicing import SliceConfig, slice_frame  # noqa: E402

# The data-path helper is test code in tests/, not in the package.
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
import data_paths  # noqa: E402

RANGE_BINS = (0, 10, 20, 40, 70, 120)


def ground_share(points: np.ndarray, mount_height: float) -> float:
  """Rows within 0.3 m of the ground plane under the sensor: one rule for both scans."""
  return float(np.mean(points[:, 2] < -mount_height + 0.3))


def stats(points: np.ndarray, mount_height: float) -> dict:
  counts = np.asarray(slice_frame(points, None, SliceConfig())[1])
  r = np.linalg.norm(points[:, :3], axis=1)
  hist = np.histogram(r, RANGE_BINS)[0] / len(r)
  return {
    "points": len(points),
    "slice": (counts.min(), int(np.median(counts)), counts.max()),
    "ranges": hist,
    "ground": ground_share(points, mount_height),
  }


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", default="docs/images")
  args = parser.parse_args()
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)

  spec = CONFIGS["default"].spec
  town = synthetic.make_town(synthetic.TownConfig(), seed=spec.town_seed)
  poses = synthetic.drive(town, seed=1000, num_frames=50, mount_height=synthetic.HDL64.mount_height)
  pose = poses[20]
  clutter = synthetic.sample_dynamic(town, t=2.0, seed=1000, avoid=pose[:2])
  sim, labels = synthetic.scan(
    town, pose, synthetic.HDL64, rng=0, dynamic=clutter, return_labels=True
  )
  columns = {"simulated HDL64": stats(sim, synthetic.HDL64.mount_height)}
  scans = data_paths.kitti_fixture_scans()
  real = kitti.read_velodyne_bin(scans[0]) if scans else None
  if real is not None:
    columns[f"KITTI {scans[0].stem}"] = stats(real, 1.73)

  names = list(columns)
  print("| quantity | " + " | ".join(names) + " |")
  print("| --- |" + " ---: |" * len(names))
  print("| points per scan | " + " | ".join(f"{c['points']:,}" for c in columns.values()) + " |")
  print(
    "| points per slice (min / median / max) | "
    + " | ".join("{} / {} / {}".format(*c["slice"]) for c in columns.values())
    + " |"
  )
  for i in range(len(RANGE_BINS) - 1):
    print(
      f"| range {RANGE_BINS[i]}-{RANGE_BINS[i + 1]} m | "
      + " | ".join(f"{100 * c['ranges'][i]:.1f} %" for c in columns.values())
      + " |"
    )
  print(
    "| ground returns (z within 0.3 m of the ground under the sensor) | "
    + " | ".join(f"{100 * c['ground']:.1f} %" for c in columns.values())
    + " |"
  )
  ground_label = np.isin(labels.material, [int(m) for m in synthetic.GROUND_MATERIALS]).mean()
  print(
    f"\nsimulated scan, ground by label: {100 * ground_label:.1f} %; dynamic clutter points: "
    f"{100 * labels.dynamic.mean():.1f} %"
  )

  # Speed of the simulator, on this machine.
  print("\n| sensor | frames/s | points/frame |")
  print("| --- | ---: | ---: |")
  for name in ("LIGHT", "HDL64"):
    sensor = getattr(synthetic, name)
    start, n = time.perf_counter(), 0
    for k, p in enumerate(poses[:10]):
      n += len(synthetic.scan(town, p, sensor, rng=k, dynamic=clutter))
    seconds = time.perf_counter() - start
    print(f"| {name} | {10 / seconds:.1f} | {n // 10:,} |")

  # Pictures.
  fig, ax = plt.subplots(figsize=(8, 8))
  b = town.boxes
  for (cx, cy, _), (hx, hy, _), yaw in zip(b.center, b.half_size, b.yaw):
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    c, s = np.cos(yaw), np.sin(yaw)
    corners = corners @ np.array([[c, s], [-s, c]]) + [cx, cy]
    ax.fill(corners[:, 0], corners[:, 1], color="0.6", lw=0)
  ax.scatter(town.cylinders.center[:, 0], town.cylinders.center[:, 1], s=1, c="green")
  x_min, y_min, x_max, y_max = town.bounds
  split_x = x_max - spec.far_fraction * (x_max - x_min)
  for s in range(spec.train_sessions):
    d = synthetic.drive(
      town,
      seed=1000 + s,
      num_frames=spec.frames_per_session,
      mount_height=1.73,
      region=(x_min, y_min, split_x, y_max),
    )
    ax.plot(d[:, 0], d[:, 1], c="tab:blue", lw=1.2, label="train / test drives" if s == 0 else None)
  for s in range(spec.far_sessions):
    d = synthetic.drive(
      town,
      seed=2000 + s,
      num_frames=spec.far_frames,
      mount_height=1.73,
      region=(split_x, y_min, x_max, y_max),
    )
    ax.plot(d[:, 0], d[:, 1], c="tab:red", lw=1.2, label="test_far drives" if s == 0 else None)
  ax.axvline(split_x, c="tab:red", ls="--", lw=0.8)
  ax.set_aspect("equal")
  ax.set_title("synthetic_town/default: buildings, poles and trunks, drives")
  ax.legend(loc="upper left")
  fig.savefig(out / "town.png", dpi=110, bbox_inches="tight")

  fig, axes = plt.subplots(1, 2 if real is not None else 1, figsize=(14, 7), squeeze=False)
  for ax, (name, points) in zip(axes[0], [("simulated HDL64", sim), ("KITTI 000000", real)]):
    keep = np.linalg.norm(points[:, :2], axis=1) < 50
    ax.scatter(
      points[keep, 0], points[keep, 1], s=0.05, c=points[keep, 2], cmap="viridis", vmin=-2.5, vmax=3
    )
    ax.set_aspect("equal")
    ax.set_title(f"{name}: {len(points):,} points (bird's-eye view, 50 m, colour = z)")
  fig.savefig(out / "scans.png", dpi=110, bbox_inches="tight")
  print(f"\nwrote {out / 'town.png'} and {out / 'scans.png'}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
