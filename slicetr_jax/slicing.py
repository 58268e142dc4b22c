"""Axial slicing of 360° LiDAR frames into fixed (S, D, 3) tensors.

Slice k covers azimuth [k·stride, k·stride + width) modulo 360°. Its members are
rotated by -k·stride about z, so every slice lies in the same window [0°, width)
and carries no absolute azimuth (the pretext task would be trivial otherwise).
Each slice holds exactly D points, stratified along ascending local azimuth.

Algorithm (one key-only sort per frame, O(N log N + S·D)):

1. Drop invalid rows: masked, non-finite, or outside [min_radius, max_radius].
2. Quantize azimuth into ``S · azimuth_bins_per_stride`` equal cells and pack
   ``(cell, row index)`` into one uint32 key; dropped rows get the largest key.
3. Sort the keys once. The kept points are now in ascending azimuth, ties within
   a cell in input (scan) order, and every slice is a contiguous, possibly
   cyclic, range of that order whose bounds come from ``searchsorted``.
4. Gather the D stratified picks of each slice and rotate them.

Why a packed uint32 key and not ``argsort`` of float azimuths: on XLA's CPU
backend a key-only sort of uint32 is several times faster than a float argsort
(see ``docs/slicing.md`` for the figures). The price is that order inside one
cell (10°/256 ≈ 0.04° by default, finer than a Velodyne HDL-64E's 0.08° to
0.17° azimuth step) follows the input order, which for sensor data is the
scan order, instead of elevation.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from slicetr_jax import geometry, sort_kernel
from slicetr_jax._arrays import check_shape

_KEY_BITS = 32
# SliceConfig.sort's choices.
SORTS = ("auto", "xla", "host", "native")


# Without the kernel, "auto" sorts on the host only above this many rows: the callback's round
# trip costs more than XLA's sort below it (the tiny train step, 8 frames, took as long at 65,536
# rows, 17% longer at 32,768 and 23% longer at 16,384; docs/performance.md).
HOST_SORT_ABOVE = 65_536


def _xla_sort(keys: jax.Array) -> jax.Array:
  return jax.lax.sort(keys, is_stable=False)


def _host_sort(keys: jax.Array) -> jax.Array:
  # expand_dims: a vmapped call reaches NumPy once, as one (B, N) array.
  return jax.pure_callback(
    lambda k: np.sort(k, axis=-1),
    jax.ShapeDtypeStruct(keys.shape, keys.dtype),
    keys,
    vmap_method="expand_dims",
  )


def sort_keys(keys: jax.Array, how: str = "auto") -> jax.Array:
  """Sorts a (N,) uint32 array ascending; ``how`` as in :attr:`SliceConfig.sort`."""
  # No bounds: the search is empty, and jit drops it with the unused output.
  return sort_and_search(keys, jnp.zeros((0,), jnp.uint32), how)[0]


def _sort_then_search(sort, keys: jax.Array, bounds: jax.Array) -> tuple[jax.Array, jax.Array]:
  order = sort(keys)
  return order, jnp.searchsorted(order, bounds, side="left", method="scan").astype(jnp.int32)


def sort_and_search(
  keys: jax.Array, bounds: jax.Array, how: str = "auto"
) -> tuple[jax.Array, jax.Array]:
  """Sorts keys and finds where bounds fall in them; ``how`` as in :attr:`SliceConfig.sort`.

  Args:
    keys: (N,) uint32.
    bounds: (M,) uint32, ascending.

  Returns:
    The (N,) sorted keys and (M,) int32 ``searchsorted(sorted, bounds, side="left")``.
  """
  xla = functools.partial(_sort_then_search, _xla_sort)
  host = functools.partial(_sort_then_search, _host_sort)
  native = sort_kernel.sort_and_search
  if how == "auto":
    if sort_kernel.available():
      cpu = native
    else:
      cpu = host if keys.shape[-1] > HOST_SORT_ABOVE else xla
    return jax.lax.platform_dependent(keys, bounds, cpu=cpu, default=xla)
  return {"xla": xla, "host": host, "native": native}[how](keys, bounds)


@dataclasses.dataclass(frozen=True)
class SliceConfig:
  """Slicing geometry. Angles in degrees, radii in meters. Hashable, so it can be static under jit.

  Attributes:
    num_slices: S, the number of slices (tokens). Divisible by 4 (quadrants).
    width: angular width of one slice.
    stride: angular step between slice starts; ``stride · S`` must be 360.
    points_per_slice: D, the points each slice holds.
    max_radius: points farther than this are dropped.
    min_radius: points nearer than this are dropped.
    azimuth_bins_per_stride: resolution of the azimuth order, in cells per
      stride. Bounds the frame size to ``max_points`` =
      ``2**(32 - bit_length(S · bins))`` rows (262,144 by default).
    sort: how the one sort runs. ``"xla"``: ``lax.sort`` on the device.
      ``"host"``: NumPy's vectorized sort through ``jax.pure_callback``.
      ``"native"``: the package's CPU kernel (:mod:`slicetr_jax.sort_kernel`), a
      counting sort inside the compiled program; CPU only.
      ``"auto"`` (default): on the CPU backend, where XLA's comparator sort is
      about 10x slower than NumPy's, native where it was built; otherwise host
      for frames of more than ``HOST_SORT_ABOVE`` rows and XLA for smaller ones.
      XLA on every other backend. The keys are unique, so every choice gives
      bit-identical slices.
  """

  num_slices: int = 36
  width: float = 30.0
  stride: float = 10.0
  points_per_slice: int = 2048
  max_radius: float = 70.0
  min_radius: float = 0.0
  azimuth_bins_per_stride: int = 256
  sort: str = "auto"

  def __post_init__(self):
    def fail(field, expected, got):
      raise ValueError(f"SliceConfig.{field}: expected {expected}, got {got!r}")

    for field in ("num_slices", "points_per_slice", "azimuth_bins_per_stride"):
      value = getattr(self, field)
      if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        fail(field, "a positive integer", value)
    for field in ("width", "stride", "max_radius", "min_radius"):
      value = getattr(self, field)
      if not isinstance(value, (int, float, np.integer, np.floating)) or not math.isfinite(value):
        fail(field, "a finite number", value)
    if self.num_slices % 4:
      fail("num_slices", "a multiple of 4 (the pretext task shuffles 4 quadrants)", self.num_slices)
    if self.stride <= 0 or not math.isclose(self.stride * self.num_slices, 360.0, abs_tol=1e-9):
      fail(
        "stride", f"360 / num_slices = {360.0 / self.num_slices:g} (stride · S = 360°)", self.stride
      )
    ratio = self.width / self.stride
    if self.width <= 0 or not math.isclose(ratio, round(ratio), abs_tol=1e-9):
      fail("width", f"a positive multiple of stride = {self.stride:g}", self.width)
    if round(ratio) > self.num_slices:
      fail("width", "at most 360", self.width)
    if self.min_radius < 0:
      fail("min_radius", ">= 0", self.min_radius)
    if self.max_radius <= self.min_radius:
      fail("max_radius", f"> min_radius = {self.min_radius:g}", self.max_radius)
    if self.sort not in SORTS:
      fail("sort", f"one of {SORTS}", self.sort)
    if self.num_azimuth_cells >= 2**_KEY_BITS - 1:
      fail(
        "azimuth_bins_per_stride",
        "fewer cells in all than fit a 32-bit key",
        self.azimuth_bins_per_stride,
      )

  @property
  def slices_per_window(self) -> int:
    """How many stride bins one slice spans (``width / stride``): each point lies in this many slices."""
    return round(self.width / self.stride)

  @property
  def num_azimuth_cells(self) -> int:
    return self.num_slices * self.azimuth_bins_per_stride

  @property
  def max_points(self) -> int:
    """The largest frame (rows, padding included) that the packed sort key can index."""
    cell_bits = max(1, (self.num_azimuth_cells).bit_length())
    return 2 ** (_KEY_BITS - cell_bits)


def _check_points(points: jax.Array, valid: jax.Array | None, batched: bool, name: str):
  """Checks points (N, 3|4), or (B, N, 3|4) when ``batched``, and valid (N,) / (B, N)."""
  lead = "B, N" if batched else "N"
  check_shape(
    points,
    (None,) * (2 if batched else 1) + ({3, 4},),
    f"{name}: points must have shape ({lead}, 3) or ({lead}, 4) "
    f"(x, y, z[, intensity]); got {tuple(points.shape)}",
  )
  if valid is not None:
    check_shape(
      valid,
      points.shape[:-1],
      f"{name}: valid must have shape ({lead},) = {tuple(points.shape[:-1])}, "
      f"got {tuple(valid.shape)}",
    )


@functools.partial(jax.jit, static_argnames="config")
def keep_mask(points: jax.Array, valid: jax.Array | None, config: SliceConfig) -> jax.Array:
  """Rows that slicing keeps: valid, finite in every column, min_radius <= |xyz| <= max_radius.

  Args:
    points: (..., N, 3|4) float.
    valid: (..., N) bool, or None for all rows.
  Returns:
    (..., N) bool.
  """
  points = jnp.asarray(points, jnp.float32)
  cols = [points[..., c] for c in range(points.shape[-1])]
  finite = functools.reduce(jnp.logical_and, [jnp.isfinite(c) for c in cols])
  # NaN compares False, so non-finite rows fail both radius tests too.
  r2 = cols[0] * cols[0] + cols[1] * cols[1] + cols[2] * cols[2]
  keep = finite & (r2 >= config.min_radius**2) & (r2 <= config.max_radius**2)
  if valid is not None:
    keep &= jnp.asarray(valid, bool)
  return keep


@functools.partial(jax.jit, static_argnames="config")
def slice_frame(
  points: jax.Array,
  valid: jax.Array | None = None,
  config: SliceConfig = SliceConfig(),
  key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
  """Slices one frame.

  Args:
    points: (N, 3) or (N, 4) float, rows x, y, z[, intensity] in the sensor frame.
      float64 is cast to float32. Rows with NaN or Inf in any column are dropped.
    valid: (N,) bool mask of real rows (False for padding), or None for all rows.
    config: the slicing geometry (static).
    key: PRNG key for training-mode jitter of the stratified picks; None means
      evaluation mode (the middle of each stratum), which is deterministic.

  Returns:
    slices: (S, D, 3) float32. Slice k holds D points of azimuth window k, rotated
      by -k·stride about z, in ascending local azimuth. Empty slices are zeros.
    counts: (S,) int32, the members n_k of each slice before sampling.
  """
  points = jnp.asarray(points)
  if valid is not None:
    valid = jnp.asarray(valid)
  _check_points(points, valid, batched=False, name="slice_frame")
  # As a batch of one: unbatched, XLA's CPU backend fuses the picks' row lookup into the final
  # gather and computes it again for every coordinate; batched it is a loop of its own, and a
  # KITTI frame slices 2-3× faster (docs/slicing.md). The same bits either way.
  one = lambda a: None if a is None else a[None]
  slices, counts = jax.vmap(functools.partial(_slice_one, config=config))(
    points[None], one(valid), one(key)
  )
  return slices[0], counts[0]


def _slice_one(
  points: jax.Array, valid: jax.Array | None, key: jax.Array | None, config: SliceConfig
) -> tuple[jax.Array, jax.Array]:
  """:func:`slice_frame`'s computation on checked inputs, to be vmapped."""
  points = points.astype(jnp.float32)
  n = points.shape[0]
  S, D = config.num_slices, config.points_per_slice
  if n == 0:
    return jnp.zeros((S, D, 3), jnp.float32), jnp.zeros((S,), jnp.int32)
  if n > config.max_points:
    raise ValueError(
      f"slice_frame: a frame has {n} rows, but the packed sort key indexes at most "
      f"{config.max_points} with azimuth_bins_per_stride="
      f"{config.azimuth_bins_per_stride}; pad/subsample to fewer rows or lower it"
    )

  keep = keep_mask(points, valid, config)
  # Columns, not rows: XLA's CPU backend vectorizes (N,) arrays far better than (N, 3).
  x, y, z = (jnp.where(keep, points[:, c], 0.0) for c in range(3))

  # 1. Azimuth cell of every row, in [0, Q).
  bins = config.azimuth_bins_per_stride
  num_cells = config.num_azimuth_cells
  turns = geometry.azimuth(x, y) * np.float32(num_cells / (2 * np.pi))
  cell = jnp.clip(jnp.floor(turns).astype(jnp.int32), 0, num_cells - 1)

  # 2. Pack (cell, row) into one key; dropped rows sort last.
  idx_bits = max(1, (n - 1).bit_length())
  row = jnp.arange(n, dtype=jnp.uint32)
  packed = (cell.astype(jnp.uint32) << idx_bits) | row
  packed = jnp.where(keep, packed, jnp.uint32(2**_KEY_BITS - 1))

  # 3. One sort; the row index is the low bits of the sorted key. The start of every stride
  # bin in the sorted order comes with it; entry S is the number kept.
  bounds = jnp.arange(S + 1, dtype=jnp.uint32) * jnp.uint32(bins) << idx_bits
  order, starts = sort_and_search(packed, bounds, config.sort)
  perm = (order & jnp.uint32((1 << idx_bits) - 1)).astype(jnp.int32)
  n_kept = starts[S]
  per_bin = jnp.diff(starts)
  w = config.slices_per_window
  counts = sum(jnp.roll(per_bin, -j) for j in range(w))  # (S,) members of window k

  # 4. Stratified picks: member floor((i + u)·n_k / D), in integers to stay exact.
  if key is None:
    offset = jnp.broadcast_to((counts // 2)[:, None], (S, D))
  else:
    u = jax.random.uniform(key, (S, D), jnp.float32)
    offset = jnp.minimum(jnp.floor(u * counts[:, None]).astype(jnp.int32), counts[:, None] - 1)
    offset = jnp.maximum(offset, 0)
  i = jnp.arange(D, dtype=jnp.int32)[None, :]
  quot, rem = (counts // D)[:, None], (counts % D)[:, None]
  rank = i * quot + (i * rem + offset) // D  # (S, D), in [0, n_k)
  pos = starts[:S, None] + rank
  pos = jnp.where(pos >= n_kept, pos - n_kept, pos)  # slices that cross 360° wrap around
  member = perm[pos]  # (S, D) rows
  px, py, pz = x[member], y[member], z[member]

  # Rotate slice k by -k·stride into the shared window [0, width).
  angle = -np.deg2rad(config.stride) * np.arange(S)
  cos = jnp.asarray(np.cos(angle), jnp.float32)[:, None]
  sin = jnp.asarray(np.sin(angle), jnp.float32)[:, None]
  local = jnp.stack([cos * px - sin * py, sin * px + cos * py, pz], axis=-1)
  slices = jnp.where((counts > 0)[:, None, None], local, 0.0)
  return slices, counts.astype(jnp.int32)


@functools.partial(jax.jit, static_argnames="config")
def slice_frames(
  points: jax.Array,
  valid: jax.Array | None = None,
  config: SliceConfig = SliceConfig(),
  key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
  """Slices a batch of padded frames: :func:`slice_frame`'s computation, vmapped.

  Args:
    points: (B, N, 3|4) float, frames padded to a common N.
    valid: (B, N) bool, False on padding rows; None for all rows.
    config: the slicing geometry (static).
    key: PRNG key (split into one key per frame), or None for evaluation mode.

  Returns:
    slices (B, S, D, 3) float32 and counts (B, S) int32.
  """
  points = jnp.asarray(points)
  if valid is None:
    valid = jnp.ones(points.shape[:-1], bool)
  valid = jnp.asarray(valid)
  _check_points(points, valid, batched=True, name="slice_frames")
  keys = None if key is None else jax.random.split(key, points.shape[0])
  return jax.vmap(functools.partial(_slice_one, config=config))(points, valid, keys)


# The network's input channels: an interpretation (docs/results.md measures them). The paper
# feeds "the x, y, z values of the spherical transform"; today's default is the rotated
# Cartesian xyz, the alternative the spherical (azimuth, elevation, range) values.
INPUT_CHANNELS = ("xyz", "spherical")


@functools.partial(jax.jit, static_argnames=("channels", "scale"))
def input_channels(slices: jax.Array, channels: str = "xyz", scale: float = 1.0) -> jax.Array:
  """The network's input from sliced points.

  Args:
    slices: (..., S, D, 3) float32 points of :func:`slice_frame`, each slice in its own
      rotated window; all-zero rows are empty slots.
    channels: 'xyz' (the points as they are) or 'spherical': (azimuth in the slice's window,
      [0, width), elevation, range), radians and meters.
    scale: meters per unit: xyz, or the range, are divided by it (1.0: meters).

  Returns:
    (..., S, D, 3) float32; empty slots stay zeros.
  """
  slices = jnp.asarray(slices, jnp.float32)
  check_shape(
    slices,
    (..., 3),
    f"input_channels expects (..., S, D, 3) slices, got shape {tuple(slices.shape)}",
  )
  if channels not in INPUT_CHANNELS:
    raise ValueError(f"input_channels: channels must be one of {INPUT_CHANNELS}, got {channels!r}")
  if not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
    raise ValueError(f"input_channels: scale must be meters > 0, got {scale!r}")
  if channels == "xyz":
    return slices if scale == 1.0 else slices / np.float32(scale)
  azimuth, elevation, radius = geometry.cartesian_to_spherical(slices)
  # A point on the window's start edge can rotate a hair below 0, which the [0, 2π) azimuth
  # reads as ~2π; windows are narrower than π, so anything above π is that wrap.
  azimuth = jnp.maximum(jnp.where(azimuth > np.pi, azimuth - np.float32(2 * np.pi), azimuth), 0.0)
  empty = radius == 0  # padding: no direction to speak of
  out = jnp.stack([azimuth, elevation, radius / np.float32(scale)], -1)
  return jnp.where(empty[..., None], 0.0, out)


# Objects are sliced about their up axis after this, so the whole object fits the slicer's
# radius window: with max_radius = OBJECT_MAX_RADIUS nothing real is ever cut off.
OBJECT_MAX_RADIUS = 1.5


@jax.jit
def normalize_objects(points: jax.Array, valid: jax.Array | None = None) -> jax.Array:
  """Centres every object on its centroid and scales it into the unit ball.

  The classification recipes slice objects, like frames, about z (their up axis), with
  ``SliceConfig(max_radius=OBJECT_MAX_RADIUS)``, which keeps every normalized point.

  Args:
    points: (B, N, 3|4) float objects, padded; extra columns (intensity) pass through.
    valid: (B, N) bool, False on padding and ignored rows; None for all rows.

  Returns:
    (B, N, 3|4) float32: xyz - centroid, divided by the largest |xyz - centroid| of the
    object's valid, finite rows. Other rows (padding, NaN) pass through unchanged, so slicing
    still drops them.
  """
  points = jnp.asarray(points, jnp.float32)
  if valid is None:
    valid = jnp.ones(points.shape[:-1], bool)
  valid = jnp.asarray(valid)
  _check_points(points, valid, batched=True, name="normalize_objects")
  xyz = points[..., :3]
  finite = jnp.all(jnp.isfinite(points), axis=-1)
  w = (valid & finite)[..., None]
  n = jnp.maximum(jnp.sum(w, axis=1, keepdims=True), 1)
  centre = jnp.sum(jnp.where(w, xyz, 0.0), axis=1, keepdims=True) / n
  centred = jnp.where(w, xyz - centre, 0.0)
  radius = jnp.max(jnp.linalg.norm(centred, axis=-1), axis=1)[:, None, None]
  scaled = jnp.where(w, centred / jnp.where(radius > 0, radius, 1.0), xyz)
  return jnp.concatenate([scaled, points[..., 3:]], axis=-1)
