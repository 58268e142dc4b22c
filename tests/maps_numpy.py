"""Test helper: voxel down-sampling as the first NumPy one would write (and as
``slicetr_jax.data.maps`` wrote it until 2026-12-18). The oracle of tests/test_maps.py and the
baseline of bench/voxel_downsample.py."""

import numpy as np


def voxel_downsample_by_rows(points: np.ndarray, voxel: float) -> np.ndarray:
  """(M, C) float32 centroids of (N, C) ``points``: np.unique over the (N, 3) cells as rows
  (axis=0), the sums by np.add.at."""
  cells = np.floor(points[:, :3] / voxel).astype(np.int64)
  _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
  sums = np.zeros((len(counts), points.shape[1]), np.float64)
  np.add.at(sums, inverse.reshape(-1), points)
  return (sums / counts[:, None]).astype(np.float32)
