"""Primitives of the synthetic world and their exact ray intersections (NumPy, float64).

Every solid in the world is one of four kinds, each stored as a structure of arrays:

* :class:`Boxes`: boxes turned about the vertical axis only (buildings, cars, walls);
* :class:`Cylinders`: vertical cylinders with flat caps (poles, trunks, pedestrians);
* :class:`Ellipsoids`: axis-aligned ellipsoids (tree crowns, bushes);
* :class:`Ground`: the height field z = h(x, y), a gentle plane plus a few long sinusoids.

The ``ray_*`` functions intersect rays with primitives elementwise (leading dimensions
broadcast) and return the ray parameter ``t`` of the first entry into the solid (``inf`` for
no hit) and the outward unit surface normal there. Directions need not be unit vectors; ``t``
is in units of their length. A ray that starts inside a solid does not hit it: the sensor
never sees the inside of a surface.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np

# Hits closer than this (in ray units) are ignored, so a ray that starts on a surface
# does not hit it again.
T_MIN = 1e-9


class Material(enum.IntEnum):
  """Surface classes. The first four are the ground; the rest are solids."""

  ROAD = 0
  MARKING = 1
  SIDEWALK = 2
  TERRAIN = 3
  BUILDING = 4
  POLE = 5
  TRUNK = 6
  VEGETATION = 7
  CAR = 8
  PEDESTRIAN = 9
  WALL = 10
  SIGN = 11


NUM_MATERIALS = len(Material)
GROUND_MATERIALS = (Material.ROAD, Material.MARKING, Material.SIDEWALK, Material.TERRAIN)

# Diffuse reflectivity per material, the base of the intensity model. Asphalt is dark, paint
# and metal are bright, as in KITTI's remission channel; primitives jitter around these values.
REFLECTIVITY = np.array(
  [
    0.12,  # road: asphalt
    0.80,  # marking: retroreflective paint
    0.30,  # sidewalk: concrete
    0.22,  # terrain: grass, gravel
    0.45,  # building
    0.60,  # pole: painted metal
    0.28,  # trunk: bark
    0.38,  # vegetation: leaves
    0.55,  # car: paint, glass, plates
    0.30,  # pedestrian: clothing
    0.40,  # wall, fence
    0.85,  # traffic sign: retroreflective sheeting
  ]
)
assert REFLECTIVITY.shape == (NUM_MATERIALS,)


def _as(x, shape_tail: tuple[int, ...], name: str, dtype=np.float64) -> np.ndarray:
  """`x` as a contiguous (K, *shape_tail) array of `dtype`, else a ValueError naming `name`."""
  x = np.ascontiguousarray(x, dtype=dtype)
  if x.ndim != 1 + len(shape_tail) or x.shape[1:] != shape_tail:
    expected = "(" + ", ".join(["K", *map(str, shape_tail)]) + ")"
    raise ValueError(f"{name} must have shape {expected}, got {x.shape}")
  return x


class _SoA:
  """Shared behaviour of the primitive arrays: length, selection, concatenation."""

  def _fields(self) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(self))

  def __len__(self) -> int:
    return len(getattr(self, self._fields()[0]))

  def take(self, index: np.ndarray):
    """The primitives at `index` (an int or bool array), as a new instance."""
    return type(self)(**{f: getattr(self, f)[index] for f in self._fields()})

  def concat(self, other):
    """This set followed by `other`, as a new instance."""
    return type(self)(
      **{f: np.concatenate([getattr(self, f), getattr(other, f)]) for f in self._fields()}
    )

  @classmethod
  def empty(cls):
    return cls(
      **{
        f.name: np.zeros(
          (0,) + cls._TAIL.get(f.name, ()), np.int32 if f.name == "material" else np.float64
        )
        for f in dataclasses.fields(cls)
      }
    )

  def arrays(self, prefix: str) -> dict[str, np.ndarray]:
    return {f"{prefix}.{f}": getattr(self, f) for f in self._fields()}


@dataclasses.dataclass(frozen=True, eq=False)
class Boxes(_SoA):
  """K boxes turned by `yaw` about their vertical axis.

  Attributes:
    center: (K, 3) box centers, world frame.
    half_size: (K, 3) half extents along the box's own x, y, z axes.
    yaw: (K,) rotation about z, radians (box x axis = (cos yaw, sin yaw, 0)).
    material: (K,) int32 :class:`Material` ids.
    reflectivity: (K,) diffuse reflectivity in [0, 1].
  """

  center: np.ndarray
  half_size: np.ndarray
  yaw: np.ndarray
  material: np.ndarray
  reflectivity: np.ndarray
  _TAIL = {"center": (3,), "half_size": (3,)}

  def __post_init__(self):
    set_ = lambda k, v: object.__setattr__(self, k, v)
    set_("center", _as(self.center, (3,), "Boxes.center"))
    set_("half_size", _as(self.half_size, (3,), "Boxes.half_size"))
    set_("yaw", _as(self.yaw, (), "Boxes.yaw"))
    set_("material", _as(self.material, (), "Boxes.material", np.int32))
    set_("reflectivity", _as(self.reflectivity, (), "Boxes.reflectivity"))

  def bounding_cylinders(self) -> tuple[np.ndarray, ...]:
    """(xy (K, 2), radius (K,), z_min (K,), z_max (K,)) of vertical cylinders around each box."""
    radius = np.hypot(self.half_size[:, 0], self.half_size[:, 1])
    return (
      self.center[:, :2],
      radius,
      self.center[:, 2] - self.half_size[:, 2],
      self.center[:, 2] + self.half_size[:, 2],
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Cylinders(_SoA):
  """K vertical cylinders with flat caps.

  Attributes:
    center: (K, 2) axis position x, y.
    radius: (K,) radii.
    z_min, z_max: (K,) bottom and top heights.
    material: (K,) int32 :class:`Material` ids.
    reflectivity: (K,) diffuse reflectivity in [0, 1].
  """

  center: np.ndarray
  radius: np.ndarray
  z_min: np.ndarray
  z_max: np.ndarray
  material: np.ndarray
  reflectivity: np.ndarray
  _TAIL = {"center": (2,)}

  def __post_init__(self):
    set_ = lambda k, v: object.__setattr__(self, k, v)
    set_("center", _as(self.center, (2,), "Cylinders.center"))
    for name in ("radius", "z_min", "z_max", "reflectivity"):
      set_(name, _as(getattr(self, name), (), f"Cylinders.{name}"))
    set_("material", _as(self.material, (), "Cylinders.material", np.int32))

  def bounding_cylinders(self) -> tuple[np.ndarray, ...]:
    return self.center, self.radius, self.z_min, self.z_max


@dataclasses.dataclass(frozen=True, eq=False)
class Ellipsoids(_SoA):
  """K axis-aligned ellipsoids.

  Attributes:
    center: (K, 3) centers.
    radii: (K, 3) semi-axes along x, y, z.
    material: (K,) int32 :class:`Material` ids.
    reflectivity: (K,) diffuse reflectivity in [0, 1].
  """

  center: np.ndarray
  radii: np.ndarray
  material: np.ndarray
  reflectivity: np.ndarray
  _TAIL = {"center": (3,), "radii": (3,)}

  def __post_init__(self):
    set_ = lambda k, v: object.__setattr__(self, k, v)
    set_("center", _as(self.center, (3,), "Ellipsoids.center"))
    set_("radii", _as(self.radii, (3,), "Ellipsoids.radii"))
    set_("material", _as(self.material, (), "Ellipsoids.material", np.int32))
    set_("reflectivity", _as(self.reflectivity, (), "Ellipsoids.reflectivity"))

  def bounding_cylinders(self) -> tuple[np.ndarray, ...]:
    radius = np.maximum(self.radii[:, 0], self.radii[:, 1])
    return (
      self.center[:, :2],
      radius,
      self.center[:, 2] - self.radii[:, 2],
      self.center[:, 2] + self.radii[:, 2],
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Ground:
  """The height field h(p) = offset + tilt · p + Σ_m A_m sin(k_m · p + phase_m), p = (x, y).

  Long wavelengths and small amplitudes keep it smooth: its slope is at most
  :attr:`slope_bound`, and its curvature along a ray is bounded too, which :func:`ray_ground`
  relies on.

  Attributes:
    offset: () height at the origin of the plane part, meters.
    tilt: (2,) gradient of the plane part.
    wave_vectors: (M, 2) wave vectors k_m, radians per meter.
    amplitudes: (M,) amplitudes, meters.
    phases: (M,) phases, radians.
  """

  offset: float
  tilt: np.ndarray
  wave_vectors: np.ndarray
  amplitudes: np.ndarray
  phases: np.ndarray

  def __post_init__(self):
    set_ = lambda k, v: object.__setattr__(self, k, v)
    set_("offset", float(self.offset))
    tilt = np.asarray(self.tilt, np.float64)
    if tilt.shape != (2,):
      raise ValueError(f"Ground.tilt must have shape (2,), got {tilt.shape}")
    set_("tilt", tilt)
    set_("wave_vectors", _as(self.wave_vectors, (2,), "Ground.wave_vectors"))
    set_("amplitudes", _as(self.amplitudes, (), "Ground.amplitudes"))
    set_("phases", _as(self.phases, (), "Ground.phases"))

  @classmethod
  def flat(cls, height: float = 0.0, tilt=(0.0, 0.0)) -> Ground:
    """A plane z = height + tilt · (x, y), without waves."""
    return cls(height, np.asarray(tilt, np.float64), np.zeros((0, 2)), np.zeros(0), np.zeros(0))

  def _phase(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    # (..., M): the argument of every sine.
    k = self.wave_vectors
    return x[..., None] * k[:, 0] + y[..., None] * k[:, 1] + self.phases

  def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """h at (...) coordinates x, y."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    h = self.offset + self.tilt[0] * x + self.tilt[1] * y
    if len(self.amplitudes):
      h = h + np.sin(self._phase(x, y)) @ self.amplitudes
    return h

  def gradient_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(..., 2) gradient (dh/dx, dh/dy) at (...) coordinates x, y."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    g = np.broadcast_to(self.tilt, np.broadcast(x, y).shape + (2,)).copy()
    if len(self.amplitudes):
      g += (np.cos(self._phase(x, y)) * self.amplitudes) @ self.wave_vectors
    return g

  def height_and_gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both of the above with one evaluation of the phases."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    h = self.offset + self.tilt[0] * x + self.tilt[1] * y
    g = np.broadcast_to(self.tilt, h.shape + (2,)).copy()
    if len(self.amplitudes):
      phase = self._phase(x, y)
      h = h + np.sin(phase) @ self.amplitudes
      g += (np.cos(phase) * self.amplitudes) @ self.wave_vectors
    return h, g

  def height(self, xy: np.ndarray) -> np.ndarray:
    """(...) ground height under (..., 2+) points (extra columns are ignored)."""
    xy = np.asarray(xy, np.float64)
    return self.height_at(xy[..., 0], xy[..., 1])

  def gradient(self, xy: np.ndarray) -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    return self.gradient_at(xy[..., 0], xy[..., 1])

  def normal(self, xy: np.ndarray) -> np.ndarray:
    """(..., 3) upward unit normals of the ground under (..., 2+) points."""
    g = self.gradient(xy)
    n = np.concatenate([-g, np.ones(g.shape[:-1] + (1,))], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)

  @property
  def slope_bound(self) -> float:
    """An upper bound on |∇h| anywhere: |tilt| + Σ |amplitude_m| · |k_m|."""
    return float(
      np.hypot(*self.tilt) + np.abs(self.amplitudes) @ np.linalg.norm(self.wave_vectors, axis=1)
    )

  def arrays(self, prefix: str) -> dict[str, np.ndarray]:
    return {
      f"{prefix}.offset": np.float64(self.offset),
      f"{prefix}.tilt": self.tilt,
      f"{prefix}.wave_vectors": self.wave_vectors,
      f"{prefix}.amplitudes": self.amplitudes,
      f"{prefix}.phases": self.phases,
    }


def _bcast(vectors: tuple, scalars: tuple = ()) -> list[np.ndarray]:
  """Broadcasts (..., k) `vectors` and (...) `scalars` to one leading shape, as float64."""
  vectors = [np.asarray(a, np.float64) for a in vectors]
  scalars = [np.asarray(a, np.float64) for a in scalars]
  lead = np.broadcast_shapes(*(v.shape[:-1] for v in vectors), *(s.shape for s in scalars))
  return [np.broadcast_to(v, lead + v.shape[-1:]) for v in vectors] + [
    np.broadcast_to(s, lead) for s in scalars
  ]


def ray_box(
  origins: np.ndarray,
  directions: np.ndarray,
  center: np.ndarray,
  half_size: np.ndarray,
  yaw: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
  """Rays against boxes turned about z, by the slab method in each box's frame.

  Args:
    origins, directions: (..., 3) rays.
    center, half_size: (..., 3) boxes; yaw: (...) their rotation about z.

  Returns:
    t: (...) ray parameter of the entry point, inf where the ray misses (or starts inside).
    normal: (..., 3) outward unit normal of the entered face (undefined where t is inf).
  """
  o, d, c, h, yaw = _bcast((origins, directions, center, half_size), (yaw,))
  cos, sin = np.cos(yaw), np.sin(yaw)
  rel = o - c
  # Into the box frame: rotate by -yaw about z.
  ol = np.stack(
    [cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1], rel[..., 2]],
    axis=-1,
  )
  dl = np.stack(
    [cos * d[..., 0] + sin * d[..., 1], -sin * d[..., 0] + cos * d[..., 1], d[..., 2]], axis=-1
  )
  with np.errstate(divide="ignore", invalid="ignore"):
    t1 = (-h - ol) / dl
    t2 = (h - ol) / dl
  lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
  # A direction parallel to a slab: inside it for all t, or never (0 * inf would be NaN).
  parallel = dl == 0
  if parallel.any():
    inside = np.abs(ol) <= h
    lo = np.where(parallel, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(parallel, np.where(inside, np.inf, -np.inf), hi)
  axis = np.argmax(lo, axis=-1)
  t_near = np.take_along_axis(lo, axis[..., None], -1)[..., 0]
  t_far = hi.min(axis=-1)
  hit = (t_near <= t_far) & (t_near > T_MIN)
  t = np.where(hit, t_near, np.inf)
  # The entered face faces against the ray along the axis whose slab was entered last.
  d_axis = np.take_along_axis(dl, axis[..., None], -1)[..., 0]
  sign = -np.sign(d_axis)
  nl = np.zeros(lo.shape)
  np.put_along_axis(nl, axis[..., None], sign[..., None], -1)
  normal = np.stack(
    [cos * nl[..., 0] - sin * nl[..., 1], sin * nl[..., 0] + cos * nl[..., 1], nl[..., 2]], axis=-1
  )
  return t, normal


def ray_cylinder(
  origins: np.ndarray,
  directions: np.ndarray,
  center: np.ndarray,
  radius: np.ndarray,
  z_min: np.ndarray,
  z_max: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
  """Rays against vertical cylinders with flat caps.

  Args:
    origins, directions: (..., 3) rays.
    center: (..., 2) axis positions; radius, z_min, z_max: (...).

  Returns:
    t: (...) entry parameter (inf: miss); normal: (..., 3) outward unit normals.
  """
  o, d, c, r, z0, z1 = _bcast((origins, directions, center), (radius, z_min, z_max))
  ox, oy = o[..., 0] - c[..., 0], o[..., 1] - c[..., 1]
  dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
  a = dx * dx + dy * dy
  b = ox * dx + oy * dy  # half the linear coefficient
  # The discriminant as a·r² - (o × d)_z², which has no cancellation for far origins.
  cross = ox * dy - oy * dx
  disc = a * r * r - cross * cross
  with np.errstate(divide="ignore", invalid="ignore"):
    t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    z_side = o[..., 2] + t_side * dz
    side = (a > 0) & (disc >= 0) & (t_side > T_MIN) & (z_side >= z0) & (z_side <= z1)
    t_side = np.where(side, t_side, np.inf)
    # Caps: only from outside the slab, moving towards it.
    cap_z = np.where(o[..., 2] > z1, z1, z0)
    t_cap = (cap_z - o[..., 2]) / dz
    px, py = ox + t_cap * dx, oy + t_cap * dy
    outside = (o[..., 2] > z1) | (o[..., 2] < z0)
    cap = outside & (t_cap > T_MIN) & (px * px + py * py <= r * r)
    t_cap = np.where(cap, t_cap, np.inf)
    use_cap = t_cap < t_side
    t = np.minimum(t_side, t_cap)
    hx, hy = ox + t_side * dx, oy + t_side * dy
    inv_r = 1.0 / r
  cap_normal = np.where(o[..., 2] > z1, 1.0, -1.0)
  normal = np.stack(
    [
      np.where(use_cap, 0.0, hx * inv_r),
      np.where(use_cap, 0.0, hy * inv_r),
      np.where(use_cap, cap_normal, 0.0),
    ],
    axis=-1,
  )
  return t, normal


def ray_ellipsoid(
  origins: np.ndarray, directions: np.ndarray, center: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
  """Rays against axis-aligned ellipsoids, solved as the unit sphere in scaled coordinates.

  Args:
    origins, directions: (..., 3) rays; center, radii: (..., 3) ellipsoids.

  Returns:
    t: (...) entry parameter (inf: miss); normal: (..., 3) outward unit normals.
  """
  o, d, c, radii = _bcast((origins, directions, center, radii))
  os_ = (o - c) / radii
  ds = d / radii
  a = np.einsum("...i,...i->...", ds, ds)
  b = np.einsum("...i,...i->...", os_, ds)
  # (o·d)² - |d|²(|o|² - 1) = |d|² - |o × d|²: no cancellation for far origins.
  cross = np.cross(os_, ds)
  disc = a - np.einsum("...i,...i->...", cross, cross)
  with np.errstate(divide="ignore", invalid="ignore"):
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
  t = np.where((disc >= 0) & (t > T_MIN), t, np.inf)
  with np.errstate(invalid="ignore"):
    grad = (os_ + t[..., None] * ds) / radii
    normal = grad / np.linalg.norm(grad, axis=-1, keepdims=True)
  return t, normal


def ray_ground(
  origins: np.ndarray,
  directions: np.ndarray,
  ground: Ground,
  t_max: np.ndarray | float,
  tol: float = 1e-6,
  max_steps: int = 64,
) -> tuple[np.ndarray, np.ndarray]:
  """Rays against the ground height field: first root of f(t) = z(t) - h(x(t), y(t)).

  Method: safe curvature-bounded Newton steps. Along a ray, |d²h/dt²| <= c_2 = Σ_m |A_m|
  (k_m · d_xy)², so f(t + s) >= f(t) + s f'(t) - c_2 s² / 2; each step goes to the first root
  of that lower bound, which cannot lie beyond the first root of f. Steps therefore never skip
  a hit (not even past a crest), and near a transversal root they become Newton steps and
  converge quadratically (3-6 steps for most rays).

  Accuracy: a returned hit is within `tol` meters of the surface, measured vertically (so at
  most that in any direction). Rays still above `tol` after `max_steps` (rays that graze a
  crest almost tangentially) are reported as misses. Rays starting below the ground miss.

  Args:
    origins, directions: (N, 3) rays (or broadcastable to that).
    ground: the height field.
    t_max: (N,) or scalar: hits beyond it are not searched for (a nearer object's hit, or the
      sensor's range).
    tol: vertical accuracy of the returned hit, meters.
    max_steps: cap on steps per ray.

  Returns:
    t: (N,) entry parameter (inf: miss); normal: (N, 3) upward unit normals.
  """
  o, d = np.broadcast_arrays(np.asarray(origins, np.float64), np.asarray(directions, np.float64))
  n = o.shape[0]
  t_max = np.broadcast_to(np.asarray(t_max, np.float64), (n,))
  t_out = np.full(n, np.inf)
  h, g = ground.height_and_gradient(o[:, 0], o[:, 1])
  f = o[:, 2] - h
  # A ray climbing faster than the steepest possible slope never meets the ground.
  can_fall = ground.slope_bound * np.hypot(d[:, 0], d[:, 1]) - d[:, 2] > 0
  ids = np.flatnonzero((f > 0) & can_fall & (t_max > 0))
  # The active rays' state, compacted as rays finish (gathers from full arrays would cost more
  # than the arithmetic).
  ox, oy, oz, dx, dy, dz = (a[ids] for a in (*o.T, *d.T))
  # Half the bound on f'' along each ray.
  c = 0.5 * (np.abs(ground.amplitudes) * (d[ids, :2] @ ground.wave_vectors.T) ** 2).sum(axis=1)
  limit, f, g = t_max[ids], f[ids], g[ids]
  fp = dz - g[:, 0] * dx - g[:, 1] * dy
  t = np.zeros(len(ids))
  with np.errstate(divide="ignore", invalid="ignore"):
    for _ in range(max_steps + 1):
      done = f <= tol
      hit = done & (t > T_MIN) & (t <= limit)
      t_out[ids[hit]] = t[hit]
      go = ~done & (t <= limit)  # beyond the range (or inf: moving away): a miss
      if not go.all():
        ids, ox, oy, oz, dx, dy, dz, c, limit, t, f, fp = (
          a[go] for a in (ids, ox, oy, oz, dx, dy, dz, c, limit, t, f, fp)
        )
      if not len(ids) or _ == max_steps:
        break
      # To the first positive root of f + s f' - c s² (stable form of the quadratic formula).
      t = t + 2 * f / (np.sqrt(fp * fp + 4 * c * f) - fp)
      x, y = ox + t * dx, oy + t * dy
      h, g = ground.height_and_gradient(x, y)
      f = oz + t * dz - h
      fp = dz - g[:, 0] * dx - g[:, 1] * dy
  normal = np.zeros((n, 3))
  hit = np.flatnonzero(np.isfinite(t_out))
  normal[hit] = ground.normal(o[hit, :2] + t_out[hit, None] * d[hit, :2])
  return t_out, normal


def euler_matrix(rpy: np.ndarray) -> np.ndarray:
  """(..., 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll) from (..., 3) [roll, pitch, yaw], in float64.

  The NumPy twin of :func:`slicetr_jax.geometry.euler_to_matrix` (same convention), kept in
  float64 because world coordinates of hundreds of meters need sub-millimetre precision.
  """
  rpy = np.asarray(rpy, np.float64)
  cr, sr = np.cos(rpy[..., 0]), np.sin(rpy[..., 0])
  cp, sp = np.cos(rpy[..., 1]), np.sin(rpy[..., 1])
  cy, sy = np.cos(rpy[..., 2]), np.sin(rpy[..., 2])
  rows = [
    [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
    [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
    [-sp, cp * sr, cp * cr],
  ]
  return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def pose_matrix(pose: np.ndarray) -> np.ndarray:
  """(..., 4, 4) sensor-to-world transforms from (..., 6) poses [x, y, z, roll, pitch, yaw]."""
  pose = np.asarray(pose, np.float64)
  out = np.zeros(pose.shape[:-1] + (4, 4))
  out[..., :3, :3] = euler_matrix(pose[..., 3:])
  out[..., :3, 3] = pose[..., :3]
  out[..., 3, 3] = 1.0
  return out
