"""The registration map: per-voxel Gaussians at coarse-to-fine resolutions, one file on disk.

    vmap = voxel_map.build(points, resolutions=(2.0, 1.0, 0.5))   # host NumPy, once
    voxel_map.save("town.vmap.npz", vmap); vmap = voxel_map.load("town.vmap.npz")
    index, found = voxel_map.lookup(vmap.levels[-1], xyz_local)  # under jit

Each level holds the occupied voxels' sorted int32 keys and, per voxel, the point count, the
mean and a plane-regularized covariance (as VGICP and NDT keep them), so a lookup is one
``searchsorted`` with static shapes. Coordinates inside a map are *local*: the world minus
``origin`` (float64 on the host), which keeps float32 exact to well under a millimeter across
kilometers of map.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib
import zipfile
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

FORMAT = "slicetr_jax.voxel_map"
VERSION = 1
# Keys pack (ix, iy, iz) into one int32: the grid of a level may hold at most this many cells.
MAX_CELLS = 2**31 - 2
# small_gicp's and GICP's plane regularization: a voxel's covariance keeps its eigenvectors and
# gets the eigenvalues (EPS, 1, 1) m^2, so its smallest axis is the surface normal.
PLANE_EPS = 1e-3


@struct.dataclass
class Level:
  """One resolution of a :class:`VoxelMap` (a pytree; the grid geometry is static).

  Attributes:
    keys: (V,) int32 sorted voxel keys, ``(ix * ny + iy) * nz + iz``.
    means: (V, 3) float32 local means.
    covs: (V, 3, 3) float32 plane-regularized covariances.
    infos: (V, 3, 3) float32 their inverses.
    normals: (V, 3) float32 unit normals (the covariance's smallest axis).
    counts: (V,) int32 map points in the voxel.
    resolution: voxel edge, meters.
    dims: (nx, ny, nz), the grid's size in voxels.
  """

  keys: jax.Array
  means: jax.Array
  covs: jax.Array
  infos: jax.Array
  normals: jax.Array
  counts: jax.Array
  resolution: float = struct.field(pytree_node=False)
  dims: tuple[int, int, int] = struct.field(pytree_node=False)

  @property
  def size(self) -> int:
    return int(self.keys.shape[0])


@struct.dataclass
class VoxelMap:
  """A map for :func:`slicetr_jax.registration.register`: levels from coarse to fine.

  Attributes:
    levels: the :class:`Level` s, coarsest first.
    bev: (nx, ny) float32 bird's-eye occupancy of structure (1 where a column holds map points
      more than ``bev_height`` above its neighbourhood's lowest point: walls, poles, trees; 0
      on open ground), for the global search over x, y and yaw.
    origin: (3,) world position of the local frame's origin (the grid's lower corner), float64
      on the host, static so that it never rounds to float32.
    bev_resolution: the bird's-eye cell edge, meters.
    bev_height: meters above the local ground that count as structure.
  """

  levels: tuple[Level, ...]
  bev: jax.Array
  origin: tuple[float, float, float] = struct.field(pytree_node=False)
  bev_resolution: float = struct.field(pytree_node=False, default=1.0)
  bev_height: float = struct.field(pytree_node=False, default=0.5)

  @property
  def resolutions(self) -> tuple[float, ...]:
    return tuple(level.resolution for level in self.levels)


def _level_stats(
  local: np.ndarray, resolution: float, min_points: int
) -> dict[str, np.ndarray] | None:
  """The Gaussians of one resolution from (M, 3) float64 local points (all >= 0)."""
  cells = np.floor(local / resolution).astype(np.int64)
  dims = cells.max(axis=0) + 1
  if int(np.prod(dims)) > MAX_CELLS:
    raise ValueError(
      f"voxel map: at {resolution} m the map spans {dims.tolist()} voxels, more than the "
      f"{MAX_CELLS + 1:,} an int32 key holds; use a coarser resolution or a smaller region"
    )
  keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
  order = np.argsort(keys, kind="stable")
  keys, pts = keys[order], local[order]
  starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
  counts = np.diff(np.r_[starts, len(keys)])
  sums = np.add.reduceat(pts, starts, axis=0)
  outer = np.add.reduceat(pts[:, :, None] * pts[:, None, :], starts, axis=0)
  keep = counts >= min_points
  if not keep.any():
    return None
  counts, sums, outer, ukeys = counts[keep], sums[keep], outer[keep], keys[starts][keep]
  means = sums / counts[:, None]
  covs = outer / counts[:, None, None] - means[:, :, None] * means[:, None, :]
  _, vecs = np.linalg.eigh(covs)  # ascending eigenvalues: column 0 is the normal
  plane = vecs @ (np.array([PLANE_EPS, 1.0, 1.0])[:, None] * np.swapaxes(vecs, 1, 2))
  infos = vecs @ (np.array([1 / PLANE_EPS, 1.0, 1.0])[:, None] * np.swapaxes(vecs, 1, 2))
  return {
    "keys": ukeys.astype(np.int32),
    "means": means.astype(np.float32),
    "covs": plane.astype(np.float32),
    "infos": infos.astype(np.float32),
    "normals": vecs[:, :, 0].astype(np.float32),
    "counts": counts.astype(np.int32),
    "dims": dims.astype(np.int64),
  }


def min_filter3(grid: np.ndarray) -> np.ndarray:
  """The minimum over each cell's 3 x 3 neighbourhood of a 2-D grid (edges: what is there)."""
  padded = np.pad(grid, 1, constant_values=np.inf)
  out = np.full_like(grid, np.inf)
  for dx in range(3):
    for dy in range(3):
      out = np.minimum(out, padded[dx : dx + grid.shape[0], dy : dy + grid.shape[1]])
  return out


def _bev(local: np.ndarray, resolution: float, height: float) -> np.ndarray:
  """The structure occupancy grid of local points (see :class:`VoxelMap`)."""
  cells = np.floor(local[:, :2] / resolution).astype(np.int64)
  dims = cells.max(axis=0) + 1
  ground = np.full(dims, np.inf)
  np.minimum.at(ground, (cells[:, 0], cells[:, 1]), local[:, 2])
  ground = min_filter3(ground)
  tall = local[:, 2] > ground[cells[:, 0], cells[:, 1]] + height
  count = np.zeros(dims, np.int64)
  np.add.at(count, (cells[tall, 0], cells[tall, 1]), 1)
  return (count >= 2).astype(np.float32)


def build(
  points: np.ndarray,
  resolutions: Sequence[float] = (4.0, 2.0, 1.0, 0.5),
  min_points: int = 4,
  bev_resolution: float = 1.0,
  bev_height: float = 0.5,
) -> VoxelMap:
  """Builds the map from world points (host NumPy).

  Args:
    points: (M, C>=3) map points in the world frame (``map.npy``, or :func:`points_of_split`).
    resolutions: voxel edges in meters, coarse to fine (strictly decreasing).
    min_points: fewest points a voxel needs for a Gaussian (3 define a plane).
    bev_resolution, bev_height: the bird's-eye structure grid (:class:`VoxelMap`).

  Returns:
    The :class:`VoxelMap`. Non-finite rows are dropped.

  Raises:
    ValueError: for bad shapes or resolutions, or a level left with no voxel.
  """
  points = np.asarray(points)
  if points.ndim != 2 or points.shape[1] < 3:
    raise ValueError(f"voxel map: expected points of shape (M, C>=3), got {points.shape}")
  xyz = points[:, :3].astype(np.float64)
  xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
  resolutions = tuple(float(r) for r in resolutions)
  if (
    not resolutions
    or any(not r > 0 for r in resolutions)
    or any(a <= b for a, b in zip(resolutions, resolutions[1:]))
  ):
    raise ValueError(
      f"voxel map: resolutions must be > 0 and strictly decreasing (coarse to "
      f"fine), got {resolutions}"
    )
  if not bev_resolution > 0 or not bev_height >= 0:
    raise ValueError(
      f"voxel map: bev_resolution={bev_resolution} must be > 0 and bev_height={bev_height} >= 0"
    )
  if min_points < 3:
    raise ValueError(f"voxel map: min_points must be >= 3 (a plane), got {min_points}")
  if len(xyz) < min_points:
    raise ValueError(f"voxel map: {len(xyz)} finite points, fewer than min_points={min_points}")
  # The lower corner, padded by one coarse voxel, so every map point has nonnegative indices.
  origin = np.floor(xyz.min(axis=0) / resolutions[0]) * resolutions[0] - resolutions[0]
  local = xyz - origin
  levels = []
  for r in resolutions:
    stats = _level_stats(local, r, min_points)
    if stats is None:
      raise ValueError(
        f"voxel map: no voxel of {r} m holds {min_points} points; the map is "
        "too sparse for that resolution"
      )
    dims = tuple(int(d) for d in stats.pop("dims"))
    levels.append(Level(**{k: jnp.asarray(v) for k, v in stats.items()}, resolution=r, dims=dims))
  return VoxelMap(
    levels=tuple(levels),
    bev=jnp.asarray(_bev(local, bev_resolution, bev_height)),
    origin=tuple(float(o) for o in origin),
    bev_resolution=bev_resolution,
    bev_height=bev_height,
  )


def voxel_keys(level: Level, local: jax.Array) -> jax.Array:
  """(..., 3) local points to their voxel keys at ``level``; -1 outside the grid."""
  cell = jnp.floor(local / level.resolution)
  dims = jnp.asarray(level.dims, local.dtype)
  inside = jnp.all((cell >= 0) & (cell < dims), axis=-1) & jnp.all(jnp.isfinite(local), axis=-1)
  cell = jnp.where(inside[..., None], cell, 0).astype(jnp.int32)
  key = (cell[..., 0] * level.dims[1] + cell[..., 1]) * level.dims[2] + cell[..., 2]
  return jnp.where(inside, key, -1)


def lookup(level: Level, local: jax.Array) -> tuple[jax.Array, jax.Array]:
  """The voxel of each point: ``searchsorted`` over the sorted keys.

  Args:
    level: a map level.
    local: (..., 3) local points.

  Returns:
    index (...,) int32 into the level's arrays (0 where not found) and found (...,) bool.
  """
  key = voxel_keys(level, local)
  index = jnp.clip(jnp.searchsorted(level.keys, key), 0, level.size - 1).astype(jnp.int32)
  found = (key >= 0) & (level.keys[index] == key)
  return jnp.where(found, index, 0), found


# ---- the file ----

_ARRAYS = ("keys", "means", "covs", "infos", "normals", "counts")


def _digest(arrays: dict[str, np.ndarray]) -> str:
  h = hashlib.sha256()
  for name in sorted(arrays):
    a = np.ascontiguousarray(arrays[name])
    h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
    h.update(a.tobytes())
  return h.hexdigest()


def save(path: str | os.PathLike, vmap: VoxelMap, **metadata) -> pathlib.Path:
  """Writes the map as one ``.npz``: the arrays, and a header with the format, version, grid
  geometry, ``metadata`` (what it was built from) and a SHA-256 of the arrays. Written to a
  temporary name and renamed, so a crash never leaves half a map under ``path``."""
  path = pathlib.Path(path)
  arrays = {}
  for i, level in enumerate(vmap.levels):
    for name in _ARRAYS:
      arrays[f"level{i}_{name}"] = np.asarray(getattr(level, name))
  arrays["bev"] = np.asarray(vmap.bev)
  header = {
    "format": FORMAT,
    "version": VERSION,
    "origin": list(vmap.origin),
    "bev_resolution": vmap.bev_resolution,
    "bev_height": vmap.bev_height,
    "levels": [{"resolution": l.resolution, "dims": list(l.dims)} for l in vmap.levels],
    "metadata": metadata,
    "sha256": _digest(arrays),
  }
  path.parent.mkdir(parents=True, exist_ok=True)
  tmp = path.with_name(path.name + ".tmp")
  with open(tmp, "wb") as f:
    np.savez(f, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
  os.replace(tmp, path)
  return path


def read_header(path: str | os.PathLike) -> dict:
  """The header of a saved map (format, version, levels, metadata), checked like :func:`load`."""
  return _read(path)[0]


def _read(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(
      f"voxel map {path}: no such file (build one with python -m "
      "slicetr_jax.registration.build_map)"
    )
  try:
    with np.load(path, allow_pickle=False) as data:
      arrays = {name: data[name] for name in data.files}
    header = json.loads(arrays.pop("header").tobytes().decode())
  except (zipfile.BadZipFile, ValueError, KeyError, OSError, EOFError) as e:
    raise ValueError(
      f"voxel map {path}: not a readable map file ({type(e).__name__}: {e})"
    ) from None
  if header.get("format") != FORMAT:
    raise ValueError(f"voxel map {path}: format {header.get('format')!r}, expected {FORMAT!r}")
  if header.get("version") != VERSION:
    raise ValueError(
      f"voxel map {path}: version {header.get('version')!r}; this slicetr_jax "
      f"reads version {VERSION}; rebuild the map"
    )
  expected = {f"level{i}_{n}" for i in range(len(header["levels"])) for n in _ARRAYS} | {"bev"}
  if set(arrays) != expected:
    raise ValueError(
      f"voxel map {path}: arrays {sorted(set(arrays) ^ expected)} missing or unexpected"
    )
  if _digest(arrays) != header["sha256"]:
    raise ValueError(f"voxel map {path}: checksum mismatch, the file is corrupt; rebuild it")
  return header, arrays


def load_with_header(path: str | os.PathLike) -> tuple[VoxelMap, dict]:
  """:func:`load`, and the file's header (:func:`read_header`), from one read."""
  header, arrays = _read(path)
  levels = []
  for i, spec in enumerate(header["levels"]):
    levels.append(
      Level(
        **{n: jnp.asarray(arrays[f"level{i}_{n}"]) for n in _ARRAYS},
        resolution=float(spec["resolution"]),
        dims=tuple(int(d) for d in spec["dims"]),
      )
    )
  vmap = VoxelMap(
    levels=tuple(levels),
    bev=jnp.asarray(arrays["bev"]),
    origin=tuple(float(o) for o in header["origin"]),
    bev_resolution=float(header["bev_resolution"]),
    bev_height=float(header["bev_height"]),
  )
  return vmap, header


def load(path: str | os.PathLike) -> VoxelMap:
  """Reads a map written by :func:`save`.

  Raises:
    FileNotFoundError: no file at ``path``.
    ValueError: naming ``path``, for a file that is not a map, of another version, or whose
      arrays do not match their checksum.
  """
  return load_with_header(path)[0]
