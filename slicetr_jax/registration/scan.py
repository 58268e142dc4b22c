"""Scan preparation for registration: voxel down-sampling to a fixed number of points, with a
mask, and per-point covariances. Pure jnp, static shapes, so it sits under ``jit`` and ``vmap``
beside the solver.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from slicetr_jax._arrays import check_shape, shape_message

# Knuth's multiplicative hash: a fixed, spatially even order of the voxels, so that keeping the
# first N of them thins the scan evenly, and the same scan always gives the same points.
_HASH = 2654435761
# A point's covariance counts as a surface when its middle eigenvalue is at least this share of
# the largest; thinner (one ring of a sparse scan: a line) it has no normal, and gets none.
_PLANAR = 0.05


def _grid_keys(xyz: jax.Array, valid: jax.Array, voxel: float, max_range: float) -> jax.Array:
  """int32 keys of a cube of side 2 * max_range around the sensor; invalid points get the
  largest key, so they sort last."""
  half = int(max_range / voxel) + 1
  side = 2 * half + 1
  if side**3 >= 2**31 - 1:
    raise ValueError(
      f"prepare_scan: max_range={max_range} m at voxel={voxel} m needs more "
      "than 2^31 keys; raise voxel or lower max_range"
    )
  cell = jnp.floor(xyz / voxel).astype(jnp.int32) + half
  key = (cell[:, 0] * side + cell[:, 1]) * side + cell[:, 2]
  return jnp.where(valid, key, jnp.iinfo(jnp.int32).max)


def _segments(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
  """Sorts the keys: (order, sorted keys, segment id of each sorted point)."""
  order = jnp.argsort(key)
  sorted_key = key[order]
  start = jnp.concatenate([jnp.ones((1,), bool), sorted_key[1:] != sorted_key[:-1]])
  return order, sorted_key, jnp.cumsum(start) - 1


def _covariances(
  xyz: jax.Array, valid: jax.Array, voxel: float, max_range: float
) -> tuple[jax.Array, jax.Array]:
  """Per point, the plane-regularized covariance of the raw points in its voxel of edge
  ``voxel`` (zeros where they do not span a surface), and whether it has one."""
  n = xyz.shape[0]
  order, _, seg = _segments(_grid_keys(xyz, valid, voxel, max_range))
  p = jnp.where(valid[order, None], xyz[order], 0.0)
  w = valid[order].astype(xyz.dtype)
  count = jax.ops.segment_sum(w, seg, n)
  mean = jax.ops.segment_sum(p, seg, n) / jnp.maximum(count, 1)[:, None]
  d = p - mean[seg]
  cov = jax.ops.segment_sum(w[:, None, None] * d[:, :, None] * d[:, None, :], seg, n)
  cov = cov / jnp.maximum(count, 1)[:, None, None]
  vals, vecs = jnp.linalg.eigh(cov)
  planar = (count >= 5) & (vals[:, 1] >= _PLANAR * vals[:, 2])
  scale = jnp.asarray([1e-3, 1.0, 1.0], xyz.dtype)
  reg = jnp.einsum("sij,j,skj->sik", vecs, scale, vecs)
  reg = jnp.where(planar[:, None, None], reg, 0.0)
  # Back from sorted segments to the input points.
  inverse = jnp.zeros((n,), jnp.int32).at[order].set(seg.astype(jnp.int32))
  return reg[inverse], planar[inverse] & valid


def prepare_scan(
  points: jax.Array,
  valid: jax.Array | None = None,
  *,
  num_points: int = 2048,
  voxel: float = 0.5,
  covariance_voxel: float = 1.0,
  max_range: float = 120.0,
  min_range: float = 1.0,
  covariances: bool = True,
) -> dict[str, jax.Array]:
  """Voxel down-samples one scan to at most ``num_points`` centroids.

  Args:
    points: (P, C>=3) sensor-frame points (x, y, z first).
    valid: (P,) bool, which rows are real (padding is not); default all. Non-finite rows and
      rows outside [min_range, max_range] of the sensor are dropped too.
    num_points: N, the fixed number of output rows.
    voxel: down-sampling voxel edge, meters.
    covariance_voxel: edge of the voxel whose raw points give each centroid's covariance.
    max_range, min_range: kept distances from the sensor, meters (the ego vehicle's own
      returns lie inside min_range).
    covariances: compute ``covs``; without, they are zeros and ``has_cov`` is False.

  Returns:
    ``xyz`` (N, 3) float32 centroids, ``valid`` (N,) bool, ``covs`` (N, 3, 3) plane-regularized
    covariances (zeros where a point has none), ``has_cov`` (N,) bool. Where more than N voxels
    are occupied, a fixed hash of the voxel keys picks which N stay (evenly spread in space).
  """
  check_shape(points, (None, None), shape_message("prepare_scan", "points (P, C>=3)", points.shape))
  if points.shape[1] < 3:
    raise ValueError(shape_message("prepare_scan", "points (P, C>=3)", points.shape))
  xyz = points[:, :3].astype(jnp.float32)
  p = xyz.shape[0]
  ok = jnp.all(jnp.isfinite(xyz), axis=1)
  if valid is not None:
    check_shape(valid, (p,), shape_message("prepare_scan", f"valid ({p},)", valid.shape))
    ok &= valid.astype(bool)
  xyz = jnp.where(ok[:, None], xyz, 0.0)
  dist = jnp.linalg.norm(xyz, axis=1)
  ok &= (dist <= max_range) & (dist >= min_range)

  if covariances:
    covs, has_cov = _covariances(xyz, ok, covariance_voxel, max_range)
  else:
    covs, has_cov = jnp.zeros((p, 3, 3), jnp.float32), jnp.zeros((p,), bool)
  order, sorted_key, seg = _segments(_grid_keys(xyz, ok, voxel, max_range))
  w = ok[order].astype(jnp.float32)
  count = jax.ops.segment_sum(w, seg, p)
  centroid = jax.ops.segment_sum(xyz[order] * w[:, None], seg, p) / jnp.maximum(count, 1)[:, None]
  # A voxel's covariance: that of its first point (they share the covariance voxel mostly).
  first = jax.ops.segment_min(jnp.arange(p), seg, p)
  first = jnp.clip(first, 0, p - 1)
  seg_cov = covs[order][first]
  seg_has = has_cov[order][first]
  seg_key = jax.ops.segment_max(sorted_key, seg, p)
  occupied = count > 0
  rank = jnp.where(occupied, seg_key.astype(jnp.uint32) * jnp.uint32(_HASH), jnp.uint32(0xFFFFFFFF))
  keep = jnp.argsort(rank)[:num_points] if p >= num_points else jnp.argsort(rank)
  pad = max(0, num_points - p)
  out_valid = occupied[keep]
  out = {
    "xyz": jnp.where(out_valid[:, None], centroid[keep], 0.0),
    "valid": out_valid,
    "covs": seg_cov[keep],
    "has_cov": seg_has[keep] & out_valid,
  }
  if pad:
    out = {
      k: jnp.concatenate([v, jnp.zeros((pad,) + v.shape[1:], v.dtype)]) for k, v in out.items()
    }
  return out
