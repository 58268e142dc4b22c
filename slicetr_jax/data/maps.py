"""The point-cloud map: training frames registered by their ground-truth poses, voxel down-sampled.

Host-side NumPy. Later work (refinement, plots) reads the map saved beside a dataset.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np


def voxel_downsample(points: np.ndarray, voxel_size: float) -> np.ndarray:
  """One point per occupied voxel: the centroid of the points in it.

  Args:
    points: (N, C) float rows; the first 3 columns are x, y, z. Other columns are averaged too.
    voxel_size: the voxel edge, > 0, same units as the points.

  Returns:
    (M, C) float32 centroids, M <= N, sorted by voxel index (deterministic).
  """
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[1] < 3:
    raise ValueError(f"voxel_downsample expects points of shape (N, C>=3), got {points.shape}")
  if not voxel_size > 0:
    raise ValueError(f"voxel_downsample: voxel_size must be > 0, got {voxel_size!r}")
  if len(points) == 0:
    return np.zeros((0, points.shape[1]), np.float32)
  cells = np.floor(points[:, :3] / voxel_size).astype(np.int64)
  inverse, counts = _occupied(cells)
  # bincount adds each column's rows in order, in float64, as np.add.at does: the same sums,
  # 5-8x faster (4M rows into 1M voxels: 0.07-0.12 s against 0.56-0.61 s).
  sums = np.stack(
    [
      np.bincount(inverse, weights=np.asarray(points[:, j], np.float64), minlength=len(counts))
      for j in range(points.shape[1])
    ],
    axis=1,
  )
  return (sums / counts[:, None]).astype(np.float32)


def _occupied(cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """The occupied cells of (N, 3) int64 ``cells``, sorted by row (x, then y, then z): (N,)
  each row's cell index and (M,) the rows per cell. The rows are packed into one int64 key
  that sorts as they do, since np.unique sorts 1-D keys several times faster than rows
  (axis=0 views each row as a structured record); rows too wide to pack are sorted as rows."""
  low, high = cells.min(axis=0), cells.max(axis=0)
  # The span in float64: int64 would wrap for cells near its limits (a NaN's floor).
  if np.prod(high.astype(np.float64) - low + 1) >= 2.0**62:
    _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
  else:
    span = high - low + 1
    c = cells - low
    keys = (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
  return inverse.reshape(-1), counts


class MapBuilder:
  """Registers frames into the world one at a time, down-sampling as it goes.

  Memory holds at most ``chunk_frames`` raw frames plus the voxel centroids so far.
  """

  def __init__(self, voxel_size: float, chunk_frames: int = 64):
    if not voxel_size > 0:
      raise ValueError(f"MapBuilder: voxel_size must be > 0, got {voxel_size!r}")
    self.voxel_size, self.chunk_frames = voxel_size, chunk_frames
    self._chunks: list[np.ndarray] = []
    self._pending: list[np.ndarray] = []
    self._columns: int | None = None

  def add(self, points: np.ndarray, pose: np.ndarray) -> None:
    """Adds (N, C>=3) sensor-frame points seen from the (4, 4) sensor-to-world ``pose``."""
    points = np.asarray(points, np.float64)
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
      raise ValueError(f"build_map: a pose must be (4, 4), got {pose.shape}")
    self._columns = points.shape[1]
    world = points.copy()
    world[:, :3] = points[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    self._pending.append(world)
    if len(self._pending) >= self.chunk_frames:
      self._flush()

  def _flush(self) -> None:
    if self._pending:
      self._chunks.append(voxel_downsample(np.concatenate(self._pending), self.voxel_size))
      self._pending = []

  def result(self) -> np.ndarray:
    """(M, C) float32 map points in the world frame; (0, 4) when nothing was added."""
    self._flush()
    if not self._chunks:
      return np.zeros((0, self._columns or 4), np.float32)
    # Centroids of chunk centroids weight chunks unevenly inside a voxel; the shift is under a
    # voxel, which is the map's resolution anyway.
    return voxel_downsample(np.concatenate(self._chunks), self.voxel_size)


def build_map(
  frames: Iterable[np.ndarray],
  poses: Iterable[np.ndarray],
  voxel_size: float,
  chunk_frames: int = 64,
) -> np.ndarray:
  """Registers frames into the world and voxel down-samples the union.

  Args:
    frames: per frame, (N_i, C>=3) points in the sensor frame.
    poses: per frame, the (4, 4) sensor-to-world transform.
    voxel_size: voxel edge in meters.
    chunk_frames: frames merged per step; down-sampling each chunk first bounds memory.

  Returns:
    (M, C) float32 map points in the world frame.
  """
  builder = MapBuilder(voxel_size, chunk_frames)
  count = 0
  for points, pose in zip(frames, poses, strict=True):
    builder.add(points, pose)
    count += 1
  if not count:
    raise ValueError("build_map: no frames")
  return builder.result()
