"""A straightforward NumPy slicer: per slice, rotate, mask, pick.

It implements the same definition as :func:`slicetr_jax.slicing.slice_frame`
directly, one slice at a time, with no shared sort. Tests check the JAX version
against it, and ``bench/slicing.py`` times both. Not meant for training, so it lives in
tests/, outside the installed package.
"""

from __future__ import annotations

import numpy as np

from slicetr_jax.slicing import SliceConfig


def slice_frame_numpy(
  points: np.ndarray,
  valid: np.ndarray | None = None,
  config: SliceConfig = SliceConfig(),
  u: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
  """Slices one frame, one slice at a time.

  Args:
    points: (N, 3|4) float rows x, y, z[, intensity].
    valid: (N,) bool, or None for all rows.
    config: the slicing geometry.
    u: (S, D) stratum offsets in [0, 1) (training mode), or None for evaluation.

  Returns:
    slices (S, D, 3) float32 and counts (S,) int32.
  """
  points = np.asarray(points, np.float32)
  S, D = config.num_slices, config.points_per_slice
  finite = np.isfinite(points).all(axis=1)
  xyz = np.where(finite[:, None], points[:, :3], 0.0).astype(np.float32)
  r2 = (xyz**2).sum(axis=1)
  keep = (
    finite & (r2 >= np.float32(config.min_radius**2)) & (r2 <= np.float32(config.max_radius**2))
  )
  if valid is not None:
    keep &= np.asarray(valid, bool)
  cells_per_turn = config.num_azimuth_cells
  window_cells = config.slices_per_window * config.azimuth_bins_per_stride
  # One azimuth cell per point, from a float64 atan2, so that every kept point is in exactly
  # width/stride slices whatever the rounding of the per-slice rotation.
  az = np.arctan2(xyz[:, 1].astype(np.float64), xyz[:, 0].astype(np.float64))
  cell = np.mod(np.floor(az * (cells_per_turn / (2 * np.pi))), cells_per_turn).astype(np.int64)
  slices = np.zeros((S, D, 3), np.float32)
  counts = np.zeros((S,), np.int32)
  for k in range(S):
    angle = -np.deg2rad(config.stride * k)
    c, s = np.float32(np.cos(angle)), np.float32(np.sin(angle))
    local = np.stack([c * xyz[:, 0] - s * xyz[:, 1], s * xyz[:, 0] + c * xyz[:, 1], xyz[:, 2]], 1)
    local_cell = np.mod(cell - k * config.azimuth_bins_per_stride, cells_per_turn)
    members = np.flatnonzero(keep & (local_cell < window_cells))
    n = len(members)
    counts[k] = n
    if n == 0:
      continue
    members = members[np.lexsort((members, local_cell[members]))]  # by cell, then input order
    offset = np.full(D, n // 2) if u is None else np.minimum(np.floor(u[k] * n), n - 1)
    rank = (np.arange(D) * n + offset.astype(np.int64)) // D
    slices[k] = local[members[rank]]
  return slices, counts
