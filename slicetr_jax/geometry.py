"""Rigid-body geometry for LiDAR frames, as pure jnp functions.

Conventions (design contract):
  * A pose vector is [x, y, z, roll, pitch, yaw], meters and radians.
  * R = Rz(yaw) @ Ry(pitch) @ Rx(roll) (intrinsic z-y'-x'', i.e. rotate about
    x first, then y, then z, all about fixed axes).
  * A 4x4 transform T maps points of a child frame into its parent frame:
    p_parent = R @ p_child + t.
  * Point clouds are (..., N, C) with C >= 3; columns 0..2 are x, y, z and any
    further columns (intensity, ...) are carried through untouched.

Every function is batched over leading dimensions, works under `jax.vmap`, and
checks trailing dimensions at trace time (chex shape checks; a wrong shape
raises `ValueError` naming the expected one). Every function but `wrap_angle`
is jitted: called outside `jit` (a notebook, a dataset builder) it compiles one
program per input shape instead of one per primitive (docs/performance.md),
and inside `jit` it is traced into the caller's program as before. Integer or
low-precision inputs are cast to float32; float32 stays float32 and float64
stays float64 (the latter only exists when x64 is enabled; otherwise JAX
already turns it into float32). `wrap_angle` alone also runs on the host:
NumPy in, NumPy out.
"""

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np

from slicetr_jax._arrays import as_float, check_shape, shape_error, shape_message

Array = jax.Array

# Geometry is precision sensitive: on GPU/TPU the default matmul precision may
# round through bf16/TF32, which costs millimetres on translations of ~100 m.
_HIGHEST = jax.lax.Precision.HIGHEST


def _check_trailing(fn: str, x: Array, trailing: tuple[int, ...]) -> None:
  """Checks that `x` ends with exactly the dimensions `trailing`."""
  expected = "(..., " + ", ".join(str(d) for d in trailing) + ")"
  check_shape(x, (..., *trailing), shape_message(fn, expected, x.shape))


def _check_points(fn: str, points: Array) -> None:
  """Checks a point cloud of shape (..., N, C>=3)."""
  # By hand: chex's shapes can list allowed sizes but not bound one (C >= 3).
  if points.ndim < 2 or points.shape[-1] < 3:
    raise shape_error(fn, "points of shape (..., N, C>=3)", points.shape)


def _matmul(a: Array, b: Array) -> Array:
  return jnp.matmul(a, b, precision=_HIGHEST)


def _replace_xyz(points: Array, xyz: Array) -> Array:
  """Puts new xyz columns back in front of the untouched extra columns."""
  rest = points[..., 3:]
  if rest.shape[-1] == 0:
    return xyz
  # Broadcast extra columns to the (possibly batch-broadcast) xyz shape.
  rest = jnp.broadcast_to(rest, xyz.shape[:-1] + rest.shape[-1:])
  dtype = jnp.result_type(xyz, rest)
  return jnp.concatenate([xyz.astype(dtype), rest.astype(dtype)], axis=-1)


# 2*pi split for `wrap_angle`: _TWO_PI_HI has 13 significant bits, so turns *
# _TWO_PI_HI is exact in float32 for |turns| < 2**11 (|angle| < 12,800 rad).
_TWO_PI_HI = 6434 / 1024
_TWO_PI_LO = 2 * math.pi - _TWO_PI_HI


def wrap_angle(angle: ArrayLike) -> Array | np.ndarray:
  """Wraps angles into [-pi, pi): the one definition, for device and host code.

  NumPy in, NumPy out: a NumPy array or scalar is wrapped with NumPy in its own
  precision, so host code (metrics, synthetic trajectories) keeps float64 even
  with x64 off; NumPy ints and low-precision floats become float64. Anything
  else (jax arrays, tracers, Python numbers, lists) goes through jnp and is cast
  like every function here. Angles inside [-pi, pi) come back unchanged (all
  but those within rounding of +pi); others are accurate to about one ulp of
  pi for |angle| < 12,800 rad.

  Args:
    angle: (...) angles in radians.

  Returns:
    (...) the same angles modulo 2*pi, in [-pi, pi); a NumPy array (or scalar)
    for NumPy input, a jax.Array otherwise.
  """
  if isinstance(angle, (np.ndarray, np.generic)):
    xp, scalar = np, np.ndim(angle) == 0
    angle = np.asarray(angle)
    if angle.dtype not in (np.float32, np.float64):
      angle = angle.astype(np.float64)
  else:
    xp, scalar = jnp, False
    angle = as_float(angle)
  pi = xp.asarray(math.pi, angle.dtype)
  two_pi = xp.asarray(2 * math.pi, angle.dtype)
  turns = xp.floor((angle + pi) / two_pi)
  # Cody-Waite: with 2*pi as one rounded constant, turns * 2*pi errs by up to
  # the input's ulp (3e-5 at 100*pi in float32), and eager and jit (fused)
  # round it differently. turns * _TWO_PI_HI is exact, so only the small
  # _TWO_PI_LO term rounds: about one ulp of pi, with or without jit.
  out = (angle - turns * xp.asarray(_TWO_PI_HI, angle.dtype)) - turns * xp.asarray(
    _TWO_PI_LO, angle.dtype
  )
  # Rounding can still leave the result a hair below -pi or on +pi.
  out = xp.where(out >= pi, out - two_pi, out)
  out = xp.where(out < -pi, out + two_pi, out)
  return out[()] if scalar else out  # np.where makes 0-d arrays of scalars


# atan(t)/t ~= P(t²) on |t| <= tan(π/8): a least-squares fit on Chebyshev nodes, made
# once at import. Its own error (4e-8 rad) is below float32 rounding.
_TAN_PI_8 = math.tan(math.pi / 8)
_ATAN_NODES = _TAN_PI_8 * 0.5 * (1 + np.cos(np.linspace(0, np.pi, 2000, endpoint=False)))
_ATAN_COEFFS = tuple(
  float(c)
  for c in np.polynomial.polynomial.polyfit(
    _ATAN_NODES**2, np.arctan(_ATAN_NODES) / _ATAN_NODES, 4
  )[::-1]
)


@jax.jit
def azimuth(x: ArrayLike, y: ArrayLike) -> Array:
  """atan2(y, x) wrapped to [0, 2π), as a polynomial that vectorizes.

  XLA's CPU atan2 is a scalar library call, several times slower than these
  few fused multiply-adds, and slicing computes one azimuth per point. Against a
  float64 atan2 the error is at most 6e-7 rad (about 3 float32 ulps of 2π;
  ``tests/test_geometry.py`` pins it); (0, 0) and subnormal pairs give 0.

  Args:
    x, y: (...) float coordinates, broadcasting against each other.

  Returns:
    (...) angles in [0, 2π), counter-clockwise from +x.
  """
  x, y = as_float(x), as_float(y)
  ax, ay = jnp.abs(x), jnp.abs(y)
  hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
  tiny = jnp.finfo(hi.dtype).tiny
  t = jnp.where(hi >= tiny, lo / jnp.where(hi >= tiny, hi, 1), 0)  # in [0, 1]
  # atan(t) = π/4 + atan((t - 1)/(t + 1)) keeps the polynomial's argument small.
  upper = t > _TAN_PI_8
  t = jnp.where(upper, (t - 1) / (t + 1), t)
  t2 = t * t
  poly = jnp.zeros_like(t)
  for c in _ATAN_COEFFS:
    poly = poly * t2 + c
  a = poly * t + jnp.where(upper, math.pi / 4, 0)  # atan(lo/hi), [0, π/4]
  a = jnp.where(ay > ax, math.pi / 2 - a, a)  # [0, π/2]
  a = jnp.where(x <= -tiny, math.pi - a, a)  # [0, π]
  a = jnp.where(y <= -tiny, 2 * math.pi - a, a)  # [0, 2π]
  # 2π - tiny rounds to 2π in float32; that direction is 0 modulo 2π.
  return jnp.where(a >= 2 * math.pi, 0, a).astype(x.dtype)


@jax.jit
def cartesian_to_spherical(xyz: ArrayLike) -> tuple[Array, Array, Array]:
  """Converts Cartesian points to (azimuth, elevation, radius).

  Args:
    xyz: (..., C) points with C >= 3; only the first three columns (x, y, z)
      are used, so (..., 4) rows with intensity can be passed as they are.
      Subnormal coordinates are treated as zero.

  Returns:
    azimuth: (...) atan2(y, x) in [0, 2*pi), counter-clockwise from +x.
    elevation: (...) atan2(z, hypot(x, y)) in [-pi/2, pi/2].
    radius: (...) Euclidean norm of (x, y, z).
  """
  xyz = as_float(xyz)
  if xyz.ndim < 1 or xyz.shape[-1] < 3:
    raise shape_error("cartesian_to_spherical", "(..., C>=3)", xyz.shape)
  xyz = xyz[..., :3]
  # XLA's CPU atan2 returns NaN for two subnormal arguments while other ops
  # flush them to zero; flushing up front keeps all three outputs consistent.
  xyz = jnp.where(jnp.abs(xyz) < jnp.finfo(xyz.dtype).tiny, jnp.zeros_like(xyz), xyz)
  x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
  azimuth_ = azimuth(x, y)
  horizontal = jnp.hypot(x, y)
  elevation = jnp.arctan2(z, horizontal)
  # Nested hypot instead of sqrt(x^2 + y^2 + z^2): no under/overflow of the
  # squares for very small or very large coordinates.
  radius = jnp.hypot(horizontal, z)
  return azimuth_, elevation, radius


@jax.jit
def spherical_to_cartesian(azimuth: ArrayLike, elevation: ArrayLike, radius: ArrayLike) -> Array:
  """Converts (azimuth, elevation, radius) to Cartesian points.

  Args:
    azimuth: (...) angle from +x towards +y, radians.
    elevation: (...) angle above the xy plane, radians.
    radius: (...) distance from the origin.
    The three inputs broadcast against each other.

  Returns:
    (..., 3) points [x, y, z].
  """
  azimuth, elevation, radius = (as_float(azimuth), as_float(elevation), as_float(radius))
  horizontal = radius * jnp.cos(elevation)
  return jnp.stack(
    jnp.broadcast_arrays(
      horizontal * jnp.cos(azimuth),
      horizontal * jnp.sin(azimuth),
      radius * jnp.sin(elevation),
    ),
    axis=-1,
  )


@jax.jit
def rotation_z(angle: ArrayLike) -> Array:
  """Rotation matrices about +z (counter-clockwise for a positive angle).

  Args:
    angle: (...) angles in radians.

  Returns:
    (..., 3, 3) matrices [[c, -s, 0], [s, c, 0], [0, 0, 1]].
  """
  angle = as_float(angle)
  c, s = jnp.cos(angle), jnp.sin(angle)
  zero, one = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.stack(
    [
      jnp.stack([c, -s, zero], axis=-1),
      jnp.stack([s, c, zero], axis=-1),
      jnp.stack([zero, zero, one], axis=-1),
    ],
    axis=-2,
  )


@jax.jit
def rotate_z(points: ArrayLike, angle: ArrayLike) -> Array:
  """Rotates the xyz columns of point clouds about +z.

  Args:
    points: (..., N, C) with C >= 3; columns 3.. are returned unchanged.
    angle: scalar or (...) angles in radians, broadcasting against the leading
      dimensions of `points` (one angle per cloud).

  Returns:
    (..., N, C) rotated clouds.
  """
  points = as_float(points)
  _check_points("rotate_z", points)
  rot = rotation_z(angle)  # (..., 3, 3)
  # Row vectors: p' = p @ R^T.
  xyz = _matmul(points[..., :3], jnp.swapaxes(rot, -1, -2))
  return _replace_xyz(points, xyz)


@jax.jit
def euler_to_matrix(rpy: ArrayLike) -> Array:
  """Rotation matrices R = Rz(yaw) @ Ry(pitch) @ Rx(roll).

  Args:
    rpy: (..., 3) [roll, pitch, yaw] in radians.

  Returns:
    (..., 3, 3) rotation matrices.
  """
  rpy = as_float(rpy)
  _check_trailing("euler_to_matrix", rpy, (3,))
  cr, sr = jnp.cos(rpy[..., 0]), jnp.sin(rpy[..., 0])
  cp, sp = jnp.cos(rpy[..., 1]), jnp.sin(rpy[..., 1])
  cy, sy = jnp.cos(rpy[..., 2]), jnp.sin(rpy[..., 2])
  # Closed form of the product, written out to avoid two batched matmuls.
  return jnp.stack(
    [
      jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
      jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
      jnp.stack([-sp, cp * sr, cp * cr], axis=-1),
    ],
    axis=-2,
  )


@jax.jit
def matrix_to_euler(rot: ArrayLike) -> Array:
  """Inverse of `euler_to_matrix`.

  For pitch in (-pi/2, pi/2) the angles are unique and recovered exactly (up to
  rounding); roll and yaw come back in [-pi, pi]. At gimbal lock
  (|pitch| = pi/2, detected as cos(pitch) below ~10 float eps) only roll - yaw
  (pitch = +pi/2) or roll + yaw (pitch = -pi/2) is defined; we then choose
  roll = 0 and put the whole rotation about z into yaw, which still satisfies
  euler_to_matrix(matrix_to_euler(R)) == R.

  Args:
    rot: (..., 3, 3) rotation matrices.

  Returns:
    (..., 3) [roll, pitch, yaw] in radians, pitch in [-pi/2, pi/2].
  """
  rot = as_float(rot)
  _check_trailing("matrix_to_euler", rot, (3, 3))
  cos_pitch = jnp.hypot(rot[..., 0, 0], rot[..., 1, 0])
  # atan2 rather than asin(-R20): stays accurate near +-pi/2 and tolerates
  # |R20| slightly above 1 from rounding.
  pitch = jnp.arctan2(-rot[..., 2, 0], cos_pitch)
  locked = cos_pitch < 10 * jnp.finfo(rot.dtype).eps
  # Near (not at) gimbal lock R21, R22, R10 and R00 all shrink to O(cos pitch)
  # and their rounding noise would give unrelated roll and yaw errors. Taking
  # yaw from them but roll from unit-size entries, compensated by that yaw
  # (sy*R02 - cy*R12 = sin(roll), cy*R11 - sy*R01 = cos(roll)), keeps the
  # angles consistent so the matrix is reproduced to float precision.
  # At lock, with roll = 0 the second column is (-sin yaw, cos yaw, 0) for
  # either sign of sin(pitch), which gives yaw directly.
  yaw = jnp.where(
    locked,
    jnp.arctan2(-rot[..., 0, 1], rot[..., 1, 1]),
    jnp.arctan2(rot[..., 1, 0], rot[..., 0, 0]),
  )
  cy, sy = jnp.cos(yaw), jnp.sin(yaw)
  roll = jnp.arctan2(
    sy * rot[..., 0, 2] - cy * rot[..., 1, 2], cy * rot[..., 1, 1] - sy * rot[..., 0, 1]
  )
  roll = jnp.where(locked, jnp.zeros_like(roll), roll)
  return jnp.stack([roll, pitch, yaw], axis=-1).astype(rot.dtype)


def _assemble(rot: Array, trans: Array) -> Array:
  """(..., 3, 3) rotation and (..., 3) translation -> (..., 4, 4)."""
  batch = jnp.broadcast_shapes(rot.shape[:-2], trans.shape[:-1])
  dtype = jnp.result_type(rot, trans)
  top = jnp.concatenate(
    [
      jnp.broadcast_to(rot, batch + (3, 3)).astype(dtype),
      jnp.broadcast_to(trans[..., None], batch + (3, 1)).astype(dtype),
    ],
    axis=-1,
  )
  bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], dtype), batch + (1, 4))
  return jnp.concatenate([top, bottom], axis=-2)


@jax.jit
def pose_to_matrix(pose: ArrayLike) -> Array:
  """Pose vectors to homogeneous transforms.

  Args:
    pose: (..., 6) [x, y, z, roll, pitch, yaw].

  Returns:
    (..., 4, 4) transforms [[R, t], [0, 0, 0, 1]].
  """
  pose = as_float(pose)
  _check_trailing("pose_to_matrix", pose, (6,))
  return _assemble(euler_to_matrix(pose[..., 3:]), pose[..., :3])


@jax.jit
def matrix_to_pose(transform: ArrayLike) -> Array:
  """Homogeneous transforms to pose vectors (inverse of `pose_to_matrix`).

  Args:
    transform: (..., 4, 4) rigid transforms; see `matrix_to_euler` for the
      angle ranges and the gimbal-lock choice.

  Returns:
    (..., 6) [x, y, z, roll, pitch, yaw].
  """
  transform = as_float(transform)
  _check_trailing("matrix_to_pose", transform, (4, 4))
  rpy = matrix_to_euler(transform[..., :3, :3])
  return jnp.concatenate([transform[..., :3, 3], rpy], axis=-1)


@jax.jit
def invert_transform(transform: ArrayLike) -> Array:
  """Inverts rigid transforms as [[R^T, -R^T t], [0, 0, 0, 1]].

  Cheaper and better conditioned than a general matrix inverse, but only
  correct when the 3x3 block is a rotation.

  Args:
    transform: (..., 4, 4) rigid transforms.

  Returns:
    (..., 4, 4) inverse transforms.
  """
  transform = as_float(transform)
  _check_trailing("invert_transform", transform, (4, 4))
  rot_t = jnp.swapaxes(transform[..., :3, :3], -1, -2)
  trans = -_matmul(rot_t, transform[..., :3, 3:])[..., 0]
  return _assemble(rot_t, trans)


@jax.jit
def transform_points(transform: ArrayLike, points: ArrayLike) -> Array:
  """Applies rigid transforms to the xyz columns of point clouds.

  Args:
    transform: (4, 4) or (..., 4, 4); leading dimensions broadcast against the
      leading dimensions of `points` (one transform per cloud).
    points: (..., N, C) with C >= 3; columns 3.. are returned unchanged.

  Returns:
    (..., N, C) points with xyz replaced by R @ xyz + t.
  """
  transform = as_float(transform)
  points = as_float(points)
  _check_trailing("transform_points", transform, (4, 4))
  _check_points("transform_points", points)
  rot = transform[..., :3, :3]
  trans = transform[..., None, :3, 3]  # (..., 1, 3) broadcasts over N.
  xyz = _matmul(points[..., :3], jnp.swapaxes(rot, -1, -2)) + trans
  return _replace_xyz(points, xyz)


@jax.jit
def chain_transforms(relative: ArrayLike, initial: ArrayLike | None = None) -> Array:
  """Composes relative transforms into global poses.

  Builds ground truth the way the Perth-WA paper does:
  T_g1 = T_0 @ T_1, T_g2 = T_g1 @ T_2, ..., where T_0 = `initial` and
  T_1, T_2, ... are `relative[0], relative[1], ...`. Matrix multiplication is
  associative, so the prefix products are computed with
  `jax.lax.associative_scan` in O(log T) depth instead of a sequential loop;
  results agree with the loop up to float rounding (the product order is the
  same, only the grouping differs).

  Args:
    relative: (..., T, 4, 4) relative transforms, frame i-1 -> frame i.
    initial: optional (4, 4) or (..., 4, 4) starting pose T_0; identity when
      None.

  Returns:
    (..., T, 4, 4) global poses; element i is
    initial @ relative[0] @ ... @ relative[i].
  """
  relative = as_float(relative)
  check_shape(
    relative,
    (..., None, 4, 4),
    shape_message("chain_transforms", "relative of shape (..., T, 4, 4)", relative.shape),
  )
  if initial is not None:
    initial = as_float(initial)
    _check_trailing("chain_transforms", initial, (4, 4))
    batch = jnp.broadcast_shapes(relative.shape[:-3], initial.shape[:-2])
    relative = jnp.broadcast_to(relative, batch + relative.shape[-3:])
    initial = jnp.broadcast_to(initial, batch + (4, 4))
    # Folding T_0 into the first element keeps a single scan.
    first = _matmul(initial[..., None, :, :], relative[..., :1, :, :])
    relative = jnp.concatenate([first, relative[..., 1:, :, :]], axis=-3)
  if relative.shape[-3] == 0:
    return relative
  # `fn(a, b)` receives the earlier prefix as `a`, so a @ b keeps the order.
  return jax.lax.associative_scan(_matmul, relative, axis=relative.ndim - 3)


@jax.jit
def kitti_camera_to_velodyne(poses_cam: ArrayLike, tr: ArrayLike) -> Array:
  """KITTI odometry cam0 poses to Velodyne poses.

  poses/XX.txt holds P_i: cam0 frame at time i -> world (cam0 frame at time 0).
  calib.txt's `Tr` maps Velodyne -> cam0. The Velodyne pose in the Velodyne
  world (the Velodyne frame at time 0) is then inv(Tr) @ P_i @ Tr.

  Args:
    poses_cam: (..., 4, 4) cam0 -> world poses.
    tr: (4, 4) Velodyne -> cam0 calibration.

  Returns:
    (..., 4, 4) Velodyne -> Velodyne-world poses.
  """
  poses_cam = as_float(poses_cam)
  tr = as_float(tr)
  _check_trailing("kitti_camera_to_velodyne", poses_cam, (4, 4))
  check_shape(tr, (4, 4), shape_message("kitti_camera_to_velodyne", "tr of shape (4, 4)", tr.shape))
  return _matmul(_matmul(invert_transform(tr), poses_cam), tr)
