"""PCD scans for the tests of the PCD localization builders (apollo_southbay, perth_wa): a
plain module the test files import, not a test file."""

import pathlib

import numpy as np
from pypcd4 import Encoding, PointCloud

ENCODINGS = (Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED)
# The bad-input kinds both builders report (slicetr_jax.data.real.pcd's and their pose files').
BAD_INPUT_KINDS = (
  "scan_without_pose",
  "pose_without_scan",
  "bad_pose_line",
  "duplicate_pose",
  "bad_frame_name",
  "unreadable_pcd",
  "nan_rows",
)


def random_scan(seed: int, n: int, extent: float, max_intensity: float) -> np.ndarray:
  """(n, 4) float32 points: x, y, z uniform in [-extent, extent], intensity in
  [0, max_intensity]; the same for the same seed."""
  rng = np.random.default_rng(seed)
  return np.concatenate(
    [rng.uniform(-extent, extent, (n, 3)), rng.uniform(0, max_intensity, (n, 1))], axis=1
  ).astype(np.float32)


def save_pcd(path: pathlib.Path, points: np.ndarray, encoding=Encoding.BINARY) -> None:
  """Writes (N, 4) x, y, z, intensity as a PCD file, making its folder."""
  path.parent.mkdir(parents=True, exist_ok=True)
  PointCloud.from_xyzi_points(points).save(path, encoding=encoding)


def write_scans(directory: pathlib.Path, frames: dict[int, np.ndarray], name: str) -> None:
  """Writes frame -> points as ``directory / name.format(frame)``, cycling through the three
  encodings so that every reader path is exercised."""
  for k, (frame, points) in enumerate(frames.items()):
    save_pcd(directory / name.format(frame), points, ENCODINGS[k % 3])
