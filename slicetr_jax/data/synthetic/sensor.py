"""A spinning multi-beam LiDAR, ray cast exactly against the town (NumPy, float64 inside).

One scan fires ``beams × columns`` rays: beam elevations evenly spaced from ``elevation_max``
down to ``elevation_min``, columns evenly spaced in azimuth with a random phase per scan (a
real sensor's firings do not line up from turn to turn). Each ray returns its nearest hit
within ``max_range``, or nothing. Then:

* rays that hit the ego vehicle (``ego_box``, in the sensor frame) return nothing, as KITTI's
  self-returns are removed; the roof shadows the steepest beams and a wedge behind the sensor;
* the range gets Gaussian noise along the ray; returns outside [min_range, max_range] are
  dropped, and each survivor is dropped with probability ``dropout``;
* intensity = reflectivity · (a + (1 - a) |cos(incidence)|) + Gaussian noise, clipped to
  [0, 1], with a = ``_AMBIENT``: a softened Lambertian, since pure |cos| would make all far
  ground (seen at grazing incidence) black, which real remission values are not.

Culling keeps the cost proportional to what the sensor sees, not to the size of the town:
solids beyond ``max_range`` are skipped, and each remaining solid is tested only against the
rays inside its angular footprint (the azimuth/elevation box of a vertical cylinder around
it), found by binary search in rays sorted by (elevation band, azimuth). Work is chunked, so
memory stays bounded by ``_CHUNK`` ray-solid pairs whatever the scene. ``cull=False`` tests
every ray against every solid (the oracle the culled path is tested against).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from slicetr_jax.data.synthetic.dynamic import Dynamic
from slicetr_jax.data.synthetic.primitives import (
  REFLECTIVITY,
  pose_matrix,
  ray_box,
  ray_cylinder,
  ray_ellipsoid,
  ray_ground,
)
from slicetr_jax.data.synthetic.town import Town

_CHUNK = 1 << 20  # ray-solid pairs intersected at once (~100 MB of float64 temporaries)
_BAND = math.radians(0.5)  # elevation band of the ray index
_ANGLE_MARGIN = 1e-7  # rad, slack on angular footprints against rounding
_AMBIENT = 0.3  # share of the intensity that does not depend on the incidence angle


def _check(name: str, ok: bool, what: str, value) -> None:
  if not ok:
    raise ValueError(f"SensorConfig.{name} must be {what}, got {value!r}")


def _is_number(v) -> bool:
  return not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)


@dataclasses.dataclass(frozen=True)
class SensorConfig:
  """A spinning LiDAR. Angles in degrees, lengths in meters. Hashable. Defaults: HDL-64E.

  Attributes:
    beams: number of lasers (rows).
    elevation_max, elevation_min: elevation of the top and bottom beams.
    columns: firings per turn (azimuth resolution = 360° / columns).
    max_range, min_range: returns outside this range are dropped.
    mount_height: sensor height above the ground (trajectories put the sensor there).
    range_noise: standard deviation of the Gaussian range noise.
    dropout: probability that a return is lost.
    intensity_noise: standard deviation of the Gaussian intensity noise.
    ego_box: (x_min, x_max, y_min, y_max, z_min, z_max) of the ego vehicle in the sensor frame,
      or None. Rays that hit it return nothing.
  """

  beams: int = 64
  elevation_max: float = 2.0
  elevation_min: float = -24.8
  columns: int = 1800
  max_range: float = 120.0
  min_range: float = 1.0
  mount_height: float = 1.73
  range_noise: float = 0.02
  dropout: float = 0.02
  intensity_noise: float = 0.02
  ego_box: tuple[float, float, float, float, float, float] | None = (
    -1.4,
    0.3,
    -0.75,
    0.75,
    -2.0,
    -0.4,
  )

  def __post_init__(self):
    for name in ("beams", "columns"):
      v = getattr(self, name)
      _check(
        name,
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1,
        "an int >= 1",
        v,
      )
    for name in (
      "elevation_max",
      "elevation_min",
      "max_range",
      "min_range",
      "mount_height",
      "range_noise",
      "dropout",
      "intensity_noise",
    ):
      _check(name, _is_number(getattr(self, name)), "a finite number", getattr(self, name))
    _check("elevation_max", -90 < self.elevation_max < 90, "in (-90, 90)", self.elevation_max)
    _check(
      "elevation_min",
      -90 < self.elevation_min <= self.elevation_max,
      "in (-90, elevation_max]",
      self.elevation_min,
    )
    if self.beams > 1:
      _check(
        "elevation_min",
        self.elevation_min < self.elevation_max,
        "< elevation_max when beams > 1",
        self.elevation_min,
      )
    _check("max_range", self.max_range > 0, "> 0", self.max_range)
    _check("min_range", 0 <= self.min_range < self.max_range, "in [0, max_range)", self.min_range)
    _check("mount_height", self.mount_height > 0, "> 0", self.mount_height)
    _check("range_noise", self.range_noise >= 0, ">= 0", self.range_noise)
    _check("dropout", 0 <= self.dropout < 1, "in [0, 1)", self.dropout)
    _check("intensity_noise", self.intensity_noise >= 0, ">= 0", self.intensity_noise)
    if self.ego_box is not None:
      box = self.ego_box
      ok = (
        isinstance(box, (tuple, list))
        and len(box) == 6
        and all(map(_is_number, box))
        and all(box[2 * i] < box[2 * i + 1] for i in range(3))
      )
      _check(
        "ego_box", ok, "None or (x_min, x_max, y_min, y_max, z_min, z_max) with min < max", box
      )

  @property
  def num_rays(self) -> int:
    return self.beams * self.columns

  @property
  def azimuth_resolution(self) -> float:
    """Degrees between columns."""
    return 360.0 / self.columns

  def elevations(self) -> np.ndarray:
    """(beams,) beam elevations in radians, top beam first."""
    return np.radians(np.linspace(self.elevation_max, self.elevation_min, self.beams))

  def directions(self, phase: float = 0.0) -> np.ndarray:
    """(beams, columns, 3) unit ray directions in the sensor frame.

    Column c points at azimuth (c + phase) · 360° / columns, counter-clockwise from +x.
    """
    el = self.elevations()[:, None]
    az = (np.arange(self.columns) + phase) * (2 * np.pi / self.columns)
    return np.stack(
      np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), axis=-1
    )


HDL64 = SensorConfig()
LIGHT = SensorConfig(beams=32, columns=450, max_range=80.0)


@dataclasses.dataclass(frozen=True, eq=False)
class RayHits:
  """The nearest hit of each ray (R rays).

  Attributes:
    t: (R,) distance along the (unit) ray, inf where nothing was hit.
    normal: (R, 3) unit surface normal at the hit (zeros for misses).
    material: (R,) int32 :class:`Material` id, -1 for misses.
    reflectivity: (R,) reflectivity of the surface hit (0 for misses).
    dynamic: (R,) bool, the hit is a dynamic object.
  """

  t: np.ndarray
  normal: np.ndarray
  material: np.ndarray
  reflectivity: np.ndarray
  dynamic: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class ScanLabels:
  """Per-point ground truth of a scan (N points).

  Attributes:
    material: (N,) int32 :class:`Material` of the surface each point comes from.
    dynamic: (N,) bool, the point lies on a dynamic object (not in the map).
    range: (N,) float32 noise-free range.
    beam: (N,) int32 beam (row) index, 0 = top.
    column: (N,) int32 column index.
  """

  material: np.ndarray
  dynamic: np.ndarray
  range: np.ndarray
  beam: np.ndarray
  column: np.ndarray


class _Best:
  """Running nearest hit per ray."""

  def __init__(self, n: int):
    self.t = np.full(n, np.inf)
    self.normal = np.zeros((n, 3))
    self.material = np.full(n, -1, np.int32)
    self.reflectivity = np.zeros(n)
    self.dynamic = np.zeros(n, bool)

  def update(self, ray, t, normal, material, reflectivity, dynamic: bool) -> None:
    """Keeps, per ray, the nearest of the candidate hits if it beats the current one."""
    better = t < self.t[ray]
    if not better.any():
      return
    ray, t, normal = ray[better], t[better], normal[better]
    material, reflectivity = material[better], reflectivity[better]
    t_min = np.full(len(self.t), np.inf)
    np.minimum.at(t_min, ray, t)
    winners = np.flatnonzero(t == t_min[ray])
    # Ties (equal t on two solids): the first candidate wins, deterministically.
    rays, first = np.unique(ray[winners], return_index=True)
    w = winners[first]
    self.t[rays] = t[w]
    self.normal[rays] = normal[w]
    self.material[rays] = material[w]
    self.reflectivity[rays] = reflectivity[w]
    self.dynamic[rays] = dynamic

  def hits(self) -> RayHits:
    return RayHits(self.t, self.normal, self.material, self.reflectivity, self.dynamic)


class _RayIndex:
  """Rays sorted by (elevation band, azimuth), for finding the rays in an angular box."""

  def __init__(self, directions: np.ndarray):
    az = np.mod(np.arctan2(directions[:, 1], directions[:, 0]), 2 * np.pi)
    self.az = np.where(az >= 2 * np.pi, 0.0, az)
    self.el = np.arcsin(np.clip(directions[:, 2], -1, 1))
    self.el_lo = self.el.min() if len(self.el) else 0.0
    band = np.floor((self.el - self.el_lo) / _BAND).astype(np.int64)
    self.num_bands = int(band.max()) + 1 if len(band) else 1
    key = band * 8 + self.az  # 2π < 8: bands never overlap in key space
    self.order = np.argsort(key, kind="stable")
    self.keys = key[self.order]

  def intervals(self, az_c, half_width, el_lo, el_hi):
    """Sorted-ray ranges [lo, hi) per solid: (solid index, lo, hi) arrays."""
    b_lo = np.floor((el_lo - self.el_lo) / _BAND).astype(np.int64)
    b_hi = np.floor((el_hi - self.el_lo) / _BAND).astype(np.int64)
    b_lo, b_hi = np.maximum(b_lo, 0), np.minimum(b_hi, self.num_bands - 1)
    count = np.maximum(b_hi - b_lo + 1, 0)
    solid = np.repeat(np.arange(len(az_c)), count)
    band = b_lo[solid] + np.arange(len(solid)) - np.repeat(np.cumsum(count) - count, count)
    full = half_width[solid] >= np.pi
    a0, a1 = az_c[solid] - half_width[solid], az_c[solid] + half_width[solid]
    # Main interval, clipped to [0, 2π]; the part that wraps past 0 or 2π is a second one.
    s1 = np.where(full, 0.0, np.maximum(a0, 0.0))
    e1 = np.where(full, 2 * np.pi, np.minimum(a1, 2 * np.pi))
    s2 = np.where(a0 < 0, a0 + 2 * np.pi, 0.0)
    e2 = np.where(a0 < 0, 2 * np.pi, np.where(a1 > 2 * np.pi, a1 - 2 * np.pi, -1.0))
    e2 = np.where(full, -1.0, e2)
    starts = np.concatenate([s1, s2]) + np.tile(band, 2) * 8.0
    ends = np.concatenate([e1, e2]) + np.tile(band, 2) * 8.0
    lo = np.searchsorted(self.keys, starts, "left")
    hi = np.searchsorted(self.keys, ends, "right")
    hi = np.where(np.concatenate([e1, e2]) < 0, lo, hi)
    return np.tile(solid, 2), lo, np.maximum(hi, lo)


def _footprints(origin: np.ndarray, bounds) -> tuple[np.ndarray, ...]:
  """Distance, azimuth centre and half width, elevation range of bounding cylinders."""
  xy, radius, z_min, z_max = bounds
  dx, dy = xy[:, 0] - origin[0], xy[:, 1] - origin[1]
  dist_xy = np.hypot(dx, dy)
  r_min, r_max = np.maximum(dist_xy - radius, 0.0), dist_xy + radius
  dz0, dz1 = z_min - origin[2], z_max - origin[2]
  nearest = np.hypot(r_min, np.maximum(np.maximum(dz0, -dz1), 0.0))
  az_c = np.mod(np.arctan2(dy, dx), 2 * np.pi)
  with np.errstate(divide="ignore", invalid="ignore"):
    half = np.where(dist_xy > radius, np.arcsin(np.clip(radius / dist_xy, 0, 1)), np.pi)
    # Highest point seen at the smallest horizontal distance if above the sensor, else at the
    # largest; the other way round for the lowest.
    el_hi = np.where(
      dz1 >= 0, np.where(r_min > 0, np.arctan2(dz1, r_min), np.pi / 2), np.arctan2(dz1, r_max)
    )
    el_lo = np.where(
      dz0 <= 0, np.where(r_min > 0, np.arctan2(dz0, r_min), -np.pi / 2), np.arctan2(dz0, r_max)
    )
  return (nearest, az_c, half + _ANGLE_MARGIN, el_lo - _ANGLE_MARGIN, el_hi + _ANGLE_MARGIN)


def _intersect(kind: str, prims, origin: np.ndarray, d: np.ndarray, p: np.ndarray):
  if kind == "box":
    return ray_box(origin, d, prims.center[p], prims.half_size[p], prims.yaw[p])
  if kind == "cylinder":
    return ray_cylinder(origin, d, prims.center[p], prims.radius[p], prims.z_min[p], prims.z_max[p])
  return ray_ellipsoid(origin, d, prims.center[p], prims.radii[p])


def _solid_groups(town: Town, dynamic: Dynamic | None):
  groups = [
    ("box", town.boxes, False),
    ("cylinder", town.cylinders, False),
    ("ellipsoid", town.ellipsoids, False),
  ]
  if dynamic is not None:
    groups += [("box", dynamic.boxes, True), ("cylinder", dynamic.cylinders, True)]
  return [g for g in groups if len(g[1])]


def cast_rays(
  town: Town,
  origin: np.ndarray,
  directions: np.ndarray,
  max_range: float,
  dynamic: Dynamic | None = None,
  *,
  cull: bool = True,
) -> RayHits:
  """Nearest hit of each ray from one origin against the town (and the dynamic objects).

  Args:
    town: the world.
    origin: (3,) ray origin, world frame.
    directions: (R, 3) unit directions, world frame.
    max_range: hits farther than this are ignored.
    dynamic: moving objects to include, or None.
    cull: skip solids out of range and test each solid only against the rays in its angular
      footprint. False tests all pairs (slow; the same result).

  Returns:
    The :class:`RayHits`, ground hits included (material from :meth:`Town.ground_material`).
  """
  origin = np.asarray(origin, np.float64).reshape(3)
  d = np.asarray(directions, np.float64).reshape(-1, 3)
  n = len(d)
  best = _Best(n)
  index = _RayIndex(d) if cull else None
  for kind, prims, is_dynamic in _solid_groups(town, dynamic):
    if cull:
      nearest, az_c, half, el_lo, el_hi = _footprints(origin, prims.bounding_cylinders())
      near = np.flatnonzero(nearest <= max_range)
      solid, lo, hi = index.intervals(az_c[near], half[near], el_lo[near], el_hi[near])
      count = hi - lo
      solid, lo, count = solid[count > 0], lo[count > 0], count[count > 0]
      # Chunks of whole intervals, each about _CHUNK pairs (one interval may exceed it).
      cum = np.cumsum(count)
      cuts = np.searchsorted(cum, np.arange(_CHUNK, cum[-1] if len(cum) else 0, _CHUNK), "left")
      for part in np.split(np.arange(len(count)), np.unique(cuts) + 1):
        if not len(part):
          continue
        c = count[part]
        pos = np.repeat(lo[part] - (np.cumsum(c) - c), c) + np.arange(c.sum())
        ray = index.order[pos]
        sid = np.repeat(solid[part], c)
        # The exact elevation range prunes what the band granularity let through.
        keep = (index.el[ray] >= el_lo[near][sid]) & (index.el[ray] <= el_hi[near][sid])
        ray, p = ray[keep], near[sid[keep]]
        t, normal = _intersect(kind, prims, origin, d[ray], p)
        t = np.where(t <= max_range, t, np.inf)
        best.update(ray, t, normal, prims.material[p], prims.reflectivity[p], is_dynamic)
    else:
      rays_per_chunk = max(1, _CHUNK // len(prims))
      for start in range(0, n, rays_per_chunk):
        r = np.arange(start, min(n, start + rays_per_chunk))
        ray, p = np.repeat(r, len(prims)), np.tile(np.arange(len(prims)), len(r))
        t, normal = _intersect(kind, prims, origin, d[ray], p)
        t = np.where(t <= max_range, t, np.inf)
        best.update(ray, t, normal, prims.material[p], prims.reflectivity[p], is_dynamic)
  # The ground, searched only up to the nearest solid.
  t_g, n_g = ray_ground(origin[None], d, town.ground, np.minimum(best.t, max_range))
  g = np.flatnonzero(t_g < best.t)
  if len(g):
    material = town.ground_material(origin[:2] + t_g[g, None] * d[g, :2])
    best.update(g, t_g[g], n_g[g], material, REFLECTIVITY[material], False)
  return best.hits()


def ego_mask(sensor: SensorConfig, directions: np.ndarray) -> np.ndarray:
  """(...) bool: sensor-frame (..., 3) directions that hit the ego vehicle's box."""
  if sensor.ego_box is None:
    return np.zeros(directions.shape[:-1], bool)
  b = np.asarray(sensor.ego_box, np.float64).reshape(3, 2)
  t, _ = ray_box(np.zeros(3), directions, b.mean(axis=1), (b[:, 1] - b[:, 0]) / 2, 0.0)
  return np.isfinite(t)


def scan(
  town: Town,
  pose: np.ndarray,
  sensor: SensorConfig = HDL64,
  rng: int | np.random.Generator = 0,
  dynamic: Dynamic | None = None,
  *,
  return_labels: bool = False,
  cull: bool = True,
) -> np.ndarray | tuple[np.ndarray, ScanLabels]:
  """One LiDAR frame of the town seen from `pose`.

  Args:
    town: the world.
    pose: (6,) sensor pose in the world [x, y, z, roll, pitch, yaw] (sensor-to-world).
    sensor: the LiDAR.
    rng: seed or generator for the column phase, range and intensity noise, dropout. The same
      seed gives the same bytes.
    dynamic: moving objects to include (see :func:`sample_dynamic`), or None.
    return_labels: also return per-point :class:`ScanLabels`.
    cull: see :func:`cast_rays` (False only for testing).

  Returns:
    points: (N, 4) float32 rows x, y, z, intensity in the sensor frame (x forward, y left,
      z up), beam-major (top beam first), columns in ascending azimuth.
    labels: only with `return_labels`.
  """
  pose = np.asarray(pose, np.float64)
  if pose.shape != (6,) or not np.isfinite(pose).all():
    raise ValueError(f"scan expects a finite pose of shape (6,), got {pose.shape}")
  if not isinstance(sensor, SensorConfig):
    raise ValueError(f"scan expects a SensorConfig, got {type(sensor).__name__}")
  gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
  phase = gen.uniform()
  d_sensor = sensor.directions(phase).reshape(-1, 3)
  n = len(d_sensor)
  # Every draw is made for all rays, so the stream does not depend on what was hit.
  noise = gen.normal(0.0, sensor.range_noise, n)
  lost = gen.random(n) < sensor.dropout
  i_noise = gen.normal(0.0, sensor.intensity_noise, n)

  rays = np.flatnonzero(~ego_mask(sensor, d_sensor))
  transform = pose_matrix(pose)
  # Written out, not `@`: a multi-threaded BLAS call here is ~50x slower on a busy CPU.
  d = d_sensor[rays]
  rot = transform[:3, :3]
  d_world = d[:, :1] * rot[:, 0] + d[:, 1:2] * rot[:, 1] + d[:, 2:3] * rot[:, 2]
  hits = cast_rays(town, transform[:3, 3], d_world, sensor.max_range, dynamic, cull=cull)
  r = hits.t + noise[rays]
  ok = np.isfinite(hits.t) & ~lost[rays] & (r >= sensor.min_range) & (r <= sensor.max_range)
  cos = np.abs(np.einsum("ij,ij->i", d_world[ok], hits.normal[ok]))
  shading = _AMBIENT + (1 - _AMBIENT) * cos
  intensity = np.clip(hits.reflectivity[ok] * shading + i_noise[rays][ok], 0.0, 1.0)
  kept = rays[ok]
  points = np.concatenate([d_sensor[kept] * r[ok, None], intensity[:, None]], axis=1)
  points = points.astype(np.float32)
  if not return_labels:
    return points
  labels = ScanLabels(
    hits.material[ok],
    hits.dynamic[ok],
    hits.t[ok].astype(np.float32),
    (kept // sensor.columns).astype(np.int32),
    (kept % sensor.columns).astype(np.int32),
  )
  return points, labels
