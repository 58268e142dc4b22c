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
  _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
  inverse = inverse.reshape(-1)
  sums = np.zeros((len(counts), points.shape[1]), np.float64)
  np.add.at(sums, inverse, points)
  return (sums / counts[:, None]).astype(np.float32)


def build_map(frames: Iterable[np.ndarray], poses: Iterable[np.ndarray], voxel_size: float,
              chunk_frames: int = 64) -> np.ndarray:
  """Registers frames into the world and voxel down-samples the union.

  Args:
    frames: per frame, (N_i, C>=3) points in the sensor frame.
    poses: per frame, the (4, 4) sensor-to-world transform.
    voxel_size: voxel edge in meters.
    chunk_frames: frames merged per step; down-sampling each chunk first bounds memory.

  Returns:
    (M, C) float32 map points in the world frame.
  """
  merged, chunk = [], []

  def flush():
    if chunk:
      merged.append(voxel_downsample(np.concatenate(chunk), voxel_size))
      chunk.clear()

  for points, pose in zip(frames, poses, strict=True):
    points = np.asarray(points, np.float64)
    pose = np.asarray(pose, np.float64)
    if pose.shape != (4, 4):
      raise ValueError(f"build_map: a pose must be (4, 4), got {pose.shape}")
    world = points.copy()
    world[:, :3] = points[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    chunk.append(world)
    if len(chunk) >= chunk_frames:
      flush()
  flush()
  if not merged:
    raise ValueError("build_map: no frames")
  # Centroids of chunk centroids weight chunks unevenly inside a voxel; the shift is under a
  # voxel, which is the map's resolution anyway.
  return voxel_downsample(np.concatenate(merged), voxel_size)
