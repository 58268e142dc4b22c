"""Tests for slicetr_jax.geometry: conventions, round trips, shapes, jit."""

import math
import re

from absl.testing import parameterized
import chex
from hypothesis import given
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicetr_jax import geometry

import compiles  # tests/: the programs a block compiles

# jit compiles make the first example slow; a fixed shape per test keeps
# recompiles (and the run time) down.
PROPERTY = settings(max_examples=50, deadline=None)
TWO_PI32 = np.float32(2 * np.pi)
PI32 = np.float32(np.pi)
SAFE_PITCH = math.pi / 2 - 0.05


def _to_numpy(fn):
  # NumPy outputs keep the assertions' indexing and arithmetic off JAX's
  # eager (per-op compiled) path.
  return lambda *args: jax.tree.map(np.asarray, fn(*args))


# The functions are jitted themselves (one compile per shape; eager mode would compile one
# program per primitive). The hand cases (the chex.TestCase classes) run them called
# directly and inside an outer jit through chex.variants, and
# `test_a_call_outside_jit_compiles_one_program_and_equals_the_call_inside_one` compares the
# two on random inputs.


J = {
  name: _to_numpy(getattr(geometry, name))
  for name in (
    "cartesian_to_spherical",
    "spherical_to_cartesian",
    "rotation_z",
    "rotate_z",
    "euler_to_matrix",
    "matrix_to_euler",
    "pose_to_matrix",
    "matrix_to_pose",
    "invert_transform",
    "transform_points",
    "chain_transforms",
    "kitti_camera_to_velodyne",
    "wrap_angle",
  )
}


def _floats(lo: float, hi: float, subnormal: bool = False) -> st.SearchStrategy:
  # Bounds must be float32-representable; rounding them moves them < 1 ulp.
  return st.floats(
    float(np.float32(lo)),
    float(np.float32(hi)),
    width=32,
    allow_nan=False,
    allow_infinity=False,
    allow_subnormal=subnormal,
  )


def _array(shape: tuple[int, ...], lo: float, hi: float) -> st.SearchStrategy:
  return hnp.arrays(np.float32, shape, elements=_floats(lo, hi))


def _rpy(n: int, pitch: float = SAFE_PITCH) -> st.SearchStrategy:
  """(n, 3) [roll, pitch, yaw] with |pitch| <= `pitch`."""
  return st.tuples(
    _array((n,), -math.pi, math.pi), _array((n,), -pitch, pitch), _array((n,), -math.pi, math.pi)
  ).map(lambda c: np.stack(c, axis=-1))


def _poses(n: int, trans: float = 100.0) -> st.SearchStrategy:
  """(n, 6) poses with translations in [-trans, trans]."""
  return st.tuples(_array((n, 3), -trans, trans), _rpy(n)).map(lambda c: np.concatenate(c, axis=-1))


def _circular_diff(a, b) -> np.ndarray:
  """|a - b| modulo 2*pi, in [0, pi], computed in float64."""
  d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
  return np.abs(np.angle(np.exp(1j * d)))


def _random_transforms(rng: np.random.Generator, n: int, trans: float = 2.0) -> np.ndarray:
  """(n, 4, 4) float64 rigid transforms built with NumPy only."""
  rpy = rng.uniform(-np.pi, np.pi, size=(n, 3))
  rpy[:, 1] /= 2.5
  out = np.tile(np.eye(4), (n, 1, 1))
  for i, (r, p, y) in enumerate(rpy):
    out[i, :3, :3] = _rz(y) @ _ry(p) @ _rx(r)
  out[:, :3, 3] = rng.uniform(-trans, trans, size=(n, 3))
  return out


# Elementary rotations written out by hand, independent of the library.
def _rx(a: float) -> np.ndarray:
  c, s = np.cos(a), np.sin(a)
  return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
  c, s = np.cos(a), np.sin(a)
  return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ----------------------------------------------------------------- conventions


class ConventionsTest(chex.TestCase):
  """The conventions on hand cases, with and without jit (eager runs each op on its own)."""

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    ("yaw_x", (0, 0, 90), (1, 0, 0), (0, 1, 0)),  # yaw: x -> y (counter-clockwise)
    ("yaw_y", (0, 0, 90), (0, 1, 0), (-1, 0, 0)),
    ("pitch_x", (0, 90, 0), (1, 0, 0), (0, 0, -1)),  # pitch: x -> -z
    ("pitch_z", (0, 90, 0), (0, 0, 1), (1, 0, 0)),
    ("roll_y", (90, 0, 0), (0, 1, 0), (0, 0, 1)),  # roll: y -> z
    # Order: Rz(90) @ Rx(90) sends y -> z; Rx @ Rz would send it to -x.
    ("yaw_after_roll", (90, 0, 90), (0, 1, 0), (0, 0, 1)),
    # Rz(90) @ Ry(90) sends x -> -z; Ry @ Rz would send it to y.
    ("yaw_after_pitch", (0, 90, 90), (1, 0, 0), (0, 0, -1)),
    # Ry(90) @ Rx(90) sends y -> z -> x; Rx @ Ry would send it to z.
    ("pitch_after_roll", (90, 90, 0), (0, 1, 0), (1, 0, 0)),
  )
  def test_euler_convention_hand_cases(self, rpy, vector, expected):
    rot = _to_numpy(self.variant(geometry.euler_to_matrix))(np.radians(rpy))
    np.testing.assert_allclose(rot @ np.asarray(vector, np.float32), expected, atol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_euler_to_matrix_matches_elementary_product(self):
    roll, pitch, yaw = 0.1, -0.7, 2.3
    expected = _rz(yaw) @ _ry(pitch) @ _rx(roll)
    np.testing.assert_allclose(
      _to_numpy(self.variant(geometry.euler_to_matrix))(np.array([roll, pitch, yaw])),
      expected,
      atol=1e-6,
    )

  @chex.variants(with_jit=True, without_jit=True)
  def test_pose_to_matrix_hand_case(self):
    # Yaw 90 deg then translate by (1, 2, 3): (1, 0, 0) -> (0, 1, 0) + t.
    transform = _to_numpy(self.variant(geometry.pose_to_matrix))(
      np.array([1, 2, 3, 0, 0, np.pi / 2])
    )
    point = _to_numpy(self.variant(geometry.transform_points))(
      transform, np.array([[1.0, 0.0, 0.0]])
    )
    np.testing.assert_allclose(point, [[1, 3, 3]], atol=1e-6)
    np.testing.assert_array_equal(transform[3], [0, 0, 0, 1])

  @chex.variants(with_jit=True, without_jit=True)
  def test_rotation_z_is_counter_clockwise(self):
    rot = _to_numpy(self.variant(geometry.rotation_z))(np.pi / 2)
    np.testing.assert_allclose(rot @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(rot, _rz(np.pi / 2), atol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_rotate_z_hand_case(self):
    points = np.array([[1.0, 0.0, 2.0, 0.25]], np.float32)
    np.testing.assert_allclose(
      _to_numpy(self.variant(geometry.rotate_z))(points, np.pi / 2),
      [[0.0, 1.0, 2.0, 0.25]],
      atol=1e-6,
    )

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(("up", np.pi / 2), ("down", -np.pi / 2))
  def test_gimbal_lock_chooses_zero_roll(self, pitch):
    to_matrix = _to_numpy(self.variant(geometry.euler_to_matrix))
    rot = to_matrix(np.array([0.3, pitch, -1.1]))
    rpy = _to_numpy(self.variant(geometry.matrix_to_euler))(rot)
    assert float(rpy[0]) == 0.0
    np.testing.assert_allclose(rpy[1], pitch, atol=1e-6)
    np.testing.assert_allclose(to_matrix(rpy), rot, atol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    ("below_2pi_tiny", (1.0, -1e-30, 0.0), 0.0),  # atan2 = -1e-30; + 2*pi rounds to 2*pi.
    ("below_2pi_ulp", (1.0, -1e-7, 0.0), 0.0),  # Same, one ulp below 2*pi in float32.
    ("minus_zero", (1.0, -0.0, 0.0), 0.0),
    ("minus_x_minus_zero", (-1.0, -0.0, 0.0), np.pi),  # atan2 = -pi.
    ("minus_x", (-1.0, 0.0, 0.0), np.pi),
    ("minus_y", (0.0, -1.0, 0.0), 1.5 * np.pi),
    ("origin", (0.0, 0.0, 0.0), 0.0),
  )
  def test_azimuth_edge_cases(self, point, expected):
    az, _, _ = _to_numpy(self.variant(geometry.cartesian_to_spherical))(np.array(point, np.float32))
    az = float(az)
    assert 0.0 <= az < TWO_PI32
    assert _circular_diff(az, expected) < 2e-7

  @chex.variants(with_jit=True, without_jit=True)
  def test_cartesian_to_spherical_ignores_extra_columns(self):
    points = np.array([[3.0, 4.0, 12.0, 0.5], [0.0, 2.0, 0.0, 0.9]], np.float32)
    az, el, r = _to_numpy(self.variant(geometry.cartesian_to_spherical))(points)
    np.testing.assert_allclose(r, [13.0, 2.0], rtol=1e-6)
    np.testing.assert_allclose(az, [np.arctan2(4, 3), np.pi / 2], rtol=1e-6)
    np.testing.assert_allclose(el, [np.arctan2(12, 5), 0.0], atol=1e-6)


# ------------------------------------------------------------------- spherical


@PROPERTY
@given(_array((16, 3), -50, 50))
def test_cartesian_spherical_round_trip(xyz):
  az, el, r = J["cartesian_to_spherical"](xyz)
  np.testing.assert_allclose(J["spherical_to_cartesian"](az, el, r), xyz, atol=2e-4)
  # Definitions, checked against float64 NumPy.
  x, y, z = xyz.astype(np.float64).T
  np.testing.assert_allclose(r, np.sqrt(x**2 + y**2 + z**2), rtol=1e-6, atol=1e-6)
  np.testing.assert_allclose(el, np.arctan2(z, np.hypot(x, y)), atol=1e-6)
  # On the z axis the azimuth is arbitrary (atan2(-0, -0) = -pi, for one).
  off_axis = np.hypot(x, y) > 0
  assert np.all(_circular_diff(az, np.arctan2(y, x))[off_axis] < 1e-6)


@PROPERTY
@given(
  _array((16,), 0, 2 * math.pi - 1e-3),
  _array((16,), -SAFE_PITCH, SAFE_PITCH),
  _array((16,), 0.1, 100),
)
def test_spherical_cartesian_round_trip(az, el, r):
  az2, el2, r2 = J["cartesian_to_spherical"](J["spherical_to_cartesian"](az, el, r))
  assert np.all(_circular_diff(az2, az) < 1e-5)
  np.testing.assert_allclose(el2, el, atol=1e-5)
  np.testing.assert_allclose(r2, r, rtol=1e-5)


# Signed zeros, values whose angle rounds onto 2*pi, and subnormals.
# Each as the float32 it stands for: Hypothesis refuses an element the array cannot hold exactly.
_EDGE = st.sampled_from(
  [float(np.float32(v)) for v in (0.0, -0.0, 1e-30, -1e-30, -1e-7, 1e-38, -1e-45)]
)


@PROPERTY
@given(hnp.arrays(np.float32, (32, 3), elements=st.one_of(_EDGE, _floats(-1e3, 1e3, True))))
def test_azimuth_always_in_range(xyz):
  az, el, r = J["cartesian_to_spherical"](xyz)
  az = np.asarray(az)
  assert az.dtype == np.float32
  assert np.all(az >= 0) and np.all(az < TWO_PI32), az
  assert not np.any(np.signbit(az)), "azimuth must not be -0.0"
  assert np.all(np.isfinite(el)) and np.all(r >= 0)


# ---------------------------------------------------------------- euler, pose


@PROPERTY
@given(_rpy(8))
def test_euler_matrix_round_trip(rpy):
  rpy2 = J["matrix_to_euler"](J["euler_to_matrix"](rpy))
  assert np.all(_circular_diff(rpy2, rpy) < 5e-5), (rpy, rpy2)


@PROPERTY
@given(_rpy(8, pitch=math.pi / 2))
def test_matrix_euler_matrix_round_trip_including_near_lock(rpy):
  # Full pitch range: the matrix must be reproduced even where the angles
  # are ill-conditioned (or undefined) near |pitch| = pi/2.
  rot = J["euler_to_matrix"](rpy)
  rpy2 = J["matrix_to_euler"](rot)
  np.testing.assert_allclose(J["euler_to_matrix"](rpy2), rot, atol=2e-6)
  assert np.all(np.abs(rpy2[:, 1]) <= np.pi / 2 + 1e-6)


@PROPERTY
@given(_poses(8))
def test_pose_matrix_round_trip(pose):
  transform = J["pose_to_matrix"](pose)
  assert transform.shape == (8, 4, 4)
  np.testing.assert_array_equal(transform[:, 3], np.tile([0, 0, 0, 1], (8, 1)))
  pose2 = J["matrix_to_pose"](transform)
  np.testing.assert_array_equal(pose2[:, :3], pose[:, :3])
  assert np.all(_circular_diff(pose2[:, 3:], pose[:, 3:]) < 5e-5)
  np.testing.assert_allclose(J["pose_to_matrix"](pose2), transform, atol=2e-6)


# ------------------------------------------------------------ transforms


@PROPERTY
@given(_poses(8))
def test_invert_transform(pose):
  transform = J["pose_to_matrix"](pose)
  inverse = J["invert_transform"](transform)
  eye = np.broadcast_to(np.eye(4), (8, 4, 4))
  np.testing.assert_allclose(inverse @ transform, eye, atol=1e-4)
  np.testing.assert_allclose(transform @ inverse, eye, atol=1e-4)
  np.testing.assert_allclose(inverse, np.linalg.inv(np.asarray(transform, np.float64)), atol=1e-4)


@PROPERTY
@given(_array((8,), -10, 10))
def test_rotation_z_orthonormal(angle):
  rot = np.asarray(J["rotation_z"](angle), np.float64)
  assert rot.shape == (8, 3, 3)
  np.testing.assert_allclose(
    rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), (8, 3, 3)), atol=1e-6
  )
  np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-6)


@PROPERTY
@given(_array((2, 16, 4), -50, 50), _array((2,), -math.pi, math.pi))
def test_rotate_z_inverse_and_extra_columns(points, angle):
  rotated = J["rotate_z"](points, angle)
  back = J["rotate_z"](rotated, -angle)
  np.testing.assert_allclose(back, points, atol=1e-4)
  # Intensity is carried through bit for bit; z does not move about z.
  np.testing.assert_array_equal(rotated[..., 3], points[..., 3])
  np.testing.assert_allclose(rotated[..., 2], points[..., 2], atol=1e-5)


@PROPERTY
@given(_array((32, 3), -50, 50), _floats(-math.pi, math.pi))
def test_rotate_z_shifts_azimuth(xyz, angle):
  az, el, r = J["cartesian_to_spherical"](xyz)
  az2, el2, r2 = J["cartesian_to_spherical"](J["rotate_z"](xyz, angle))
  # Azimuth is only defined (and well conditioned) away from the z axis.
  keep = np.hypot(xyz[:, 0], xyz[:, 1]) > 0.5
  assert np.all(_circular_diff(az2[keep] - az[keep], angle) < 1e-5)
  np.testing.assert_allclose(el2[keep], el[keep], atol=1e-5)
  np.testing.assert_allclose(r2, r, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1])
def test_transform_points_matches_homogeneous_numpy(seed):
  rng = np.random.default_rng(seed)
  transforms = _random_transforms(rng, 3, trans=20.0)
  points = rng.normal(scale=10.0, size=(3, 50, 4)).astype(np.float32)
  out = J["transform_points"](transforms, points)
  homogeneous = np.concatenate([points[..., :3], np.ones((3, 50, 1))], -1)
  expected = np.einsum("bij,bnj->bni", transforms, homogeneous)[..., :3]
  np.testing.assert_allclose(out[..., :3], expected, atol=1e-4)
  np.testing.assert_array_equal(out[..., 3], points[..., 3])
  # One (4, 4) transform broadcasts over any batch of clouds.
  single = J["transform_points"](transforms[0], points[:, None])
  assert single.shape == (3, 1, 50, 4)
  np.testing.assert_allclose(single[0, 0], out[0], atol=1e-5)


# ----------------------------------------------------------- chain, KITTI


def _chain_loop(relative: np.ndarray, initial: np.ndarray) -> np.ndarray:
  out, current = [], initial
  for step in relative:
    current = current @ step
    out.append(current)
  return np.stack(out)


@PROPERTY
@given(st.integers(0, 2**32 - 1), st.sampled_from([1, 2, 7]), st.booleans())
def test_chain_transforms_matches_loop(seed, length, with_initial):
  rng = np.random.default_rng(seed)
  relative = _random_transforms(rng, length)
  initial = _random_transforms(rng, 1, trans=50.0)[0] if with_initial else None
  out = J["chain_transforms"](relative, initial)
  expected = _chain_loop(relative, np.eye(4) if initial is None else initial)
  assert out.shape == (length, 4, 4)
  np.testing.assert_allclose(out, expected, atol=2e-4)


def test_chain_transforms_paper_recurrence():
  # (T0 . T1) = Tg1, (Tg1 . T2) = Tg2: translations along x accumulate after
  # the initial pose's yaw turns them onto y.
  step = J["pose_to_matrix"](np.array([[1.0, 0, 0, 0, 0, 0]] * 3))
  initial = J["pose_to_matrix"](np.array([10.0, 0, 0, 0, 0, np.pi / 2]))
  out = J["chain_transforms"](step, initial)
  np.testing.assert_allclose(out[:, :3, 3], [[10, 1, 0], [10, 2, 0], [10, 3, 0]], atol=1e-5)
  np.testing.assert_allclose(
    J["chain_transforms"](step)[:, :3, 3], [[1, 0, 0], [2, 0, 0], [3, 0, 0]], atol=1e-6
  )


def test_chain_transforms_batched_matches_per_sequence():
  rng = np.random.default_rng(3)
  relative = _random_transforms(rng, 12).reshape(2, 6, 4, 4)
  initial = _random_transforms(rng, 2)
  batched = J["chain_transforms"](relative, initial)
  for b in range(2):
    np.testing.assert_allclose(
      batched[b], J["chain_transforms"](relative[b], initial[b]), atol=1e-5
    )
  np.testing.assert_allclose(
    jax.jit(jax.vmap(geometry.chain_transforms))(relative, initial), batched, atol=1e-5
  )


def test_kitti_camera_to_velodyne_synthetic():
  rng = np.random.default_rng(4)
  tr = _random_transforms(rng, 1)[0]
  poses = _random_transforms(rng, 5, trans=30.0)
  vel = J["kitti_camera_to_velodyne"](poses, tr)
  # A Velodyne point mapped to the Velodyne world and then into cam0-world
  # coordinates must agree with going through the camera pose.
  np.testing.assert_allclose(tr @ np.asarray(vel, np.float64), poses @ tr, atol=1e-4)
  # The identity camera pose is the identity Velodyne pose.
  np.testing.assert_allclose(J["kitti_camera_to_velodyne"](np.eye(4), tr), np.eye(4), atol=1e-5)


# ------------------------------------------------------------------ wrap_angle


class WrapAngleTest(chex.TestCase):
  """wrap_angle's jnp path, with and without jit; inputs are jax arrays, since NumPy input
  takes the NumPy path (tested below) when no jit turns it into a tracer."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_range_and_equivalence(self):
    wrap = _to_numpy(self.variant(geometry.wrap_angle))

    @PROPERTY
    @given(_array((16,), -50, 50))
    def check(angle):
      wrapped = wrap(jnp.asarray(angle))
      assert np.all(wrapped >= -PI32) and np.all(wrapped < PI32)
      assert np.all(_circular_diff(wrapped, angle) < 1e-6)  # ~ulp(pi), not ulp(angle)

    check()

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.parameters(1, -1, 3, -3, -5, 101, -101)
  def test_stays_half_open_at_odd_multiples_of_pi(self, multiple):
    # float32(k*pi) minus the rounded k//2 turns lands a hair outside [-pi, pi)
    # for some k (3, -5, 101 on XLA:CPU) unless the result is folded back.
    angle = np.float32(multiple * np.pi)
    wrapped = float(self.variant(geometry.wrap_angle)(jnp.asarray(angle)))
    assert -PI32 <= wrapped < PI32, wrapped
    assert _circular_diff(wrapped, angle) < 1e-6

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    ("pi", np.pi, -np.pi),
    ("minus_pi", -np.pi, -np.pi),
    ("zero", 0.0, 0.0),
    ("three_halves_pi", 1.5 * np.pi, -0.5 * np.pi),
    ("minus_five_halves_pi", -2.5 * np.pi, -0.5 * np.pi),
    ("seven", 7.0, 7.0 - 2 * np.pi),
  )
  def test_hand_cases(self, angle, expected):
    np.testing.assert_allclose(
      self.variant(geometry.wrap_angle)(jnp.asarray(angle)), expected, atol=1e-6
    )


def test_wrap_angle_numpy_in_numpy_out():
  # Host code (metrics, synthetic trajectories) wraps float64 NumPy arrays: no float32 detour.
  angle = np.concatenate(
    [np.random.default_rng(9).uniform(-50, 50, 1000), np.arange(-101, 102) * np.pi, [-0.0, 1e-300]]
  )
  wrapped = geometry.wrap_angle(angle)
  assert isinstance(wrapped, np.ndarray) and wrapped.dtype == np.float64
  assert np.all(wrapped >= -np.pi) and np.all(wrapped < np.pi)
  assert _circular_diff(wrapped, angle).max() < 1e-12
  assert geometry.wrap_angle(np.float32(3 * np.pi)).dtype == np.float32
  assert geometry.wrap_angle(np.arange(3)).dtype == np.float64
  scalar = geometry.wrap_angle(np.float64(7.0))
  assert isinstance(scalar, np.float64) and scalar == pytest.approx(7.0 - 2 * np.pi, abs=1e-15)
  # Python numbers still take the jnp path, as every function here does.
  assert isinstance(geometry.wrap_angle(7.0), jax.Array)


def test_wrap_angle_leaves_the_principal_range_unchanged():
  angle = np.random.default_rng(10).uniform(-3.14, 3.14, 1000)  # not within rounding of +pi
  np.testing.assert_array_equal(geometry.wrap_angle(angle), angle)
  angle32 = angle.astype(np.float32)
  np.testing.assert_array_equal(J["wrap_angle"](angle32), angle32)


# ------------------------------------------------------------- shapes, dtypes

_Z = np.zeros
_SHAPE_ERRORS = [
  (geometry.pose_to_matrix, (_Z((5, 7)),), "pose_to_matrix expects (..., 6), got shape (5, 7)"),
  (geometry.matrix_to_pose, (_Z((3, 4)),), "(..., 4, 4), got shape (3, 4)"),
  (geometry.euler_to_matrix, (_Z((2,)),), "(..., 3), got shape (2,)"),
  (geometry.matrix_to_euler, (_Z((4, 4)),), "(..., 3, 3), got shape (4, 4)"),
  (geometry.invert_transform, (_Z((4, 3)),), "(..., 4, 4), got shape (4, 3)"),
  (geometry.cartesian_to_spherical, (_Z((10, 2)),), "(..., C>=3)"),
  (geometry.rotate_z, (_Z((10, 2)), 0.0), "(..., N, C>=3), got shape (10, 2)"),
  (geometry.rotate_z, (_Z((3,)), 0.0), "(..., N, C>=3), got shape (3,)"),
  (geometry.transform_points, (np.eye(4), _Z((10, 2))), "(..., N, C>=3)"),
  (geometry.transform_points, (np.eye(3), _Z((10, 3))), "(..., 4, 4)"),
  (geometry.chain_transforms, (np.eye(4),), "(..., T, 4, 4), got shape (4, 4)"),
  (geometry.chain_transforms, (_Z((3, 4, 4)), np.eye(3)), "(..., 4, 4)"),
  (geometry.kitti_camera_to_velodyne, (np.eye(4), _Z((3, 4))), "(4, 4)"),
  (geometry.kitti_camera_to_velodyne, (_Z((3, 4)), np.eye(4)), "(..., 4, 4)"),
]


class ShapesAndDtypesTest(chex.TestCase):
  """Shape errors name the expected shape, eagerly and at trace time; outputs are float."""

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    (f"{fn.__name__}_{i}", fn, args, expected)
    for i, (fn, args, expected) in enumerate(_SHAPE_ERRORS)
  )
  def test_shape_errors_name_expected_shape(self, fn, args, expected):
    with pytest.raises(ValueError, match=re.escape(expected)):
      self.variant(fn)(*args)

  @chex.variants(with_jit=True, without_jit=True)
  def test_dtypes_are_float(self):
    v = lambda name: _to_numpy(self.variant(getattr(geometry, name)))
    assert v("pose_to_matrix")(np.arange(6)).dtype == jnp.float32
    assert v("rotation_z")(1).dtype == jnp.float32
    assert v("euler_to_matrix")(np.zeros(3, np.int32)).dtype == jnp.float32
    assert v("wrap_angle")(4).dtype == jnp.float32
    az, _, _ = v("cartesian_to_spherical")(np.array([[1, 2, 3]]))
    assert az.dtype == jnp.float32
    points = np.ones((4, 3), np.float64)  # float64 -> float32 with x64 off.
    expected = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    assert v("transform_points")(np.eye(4), points).dtype == expected


def test_shape_errors_raise_at_trace_time():
  with pytest.raises(ValueError, match=re.escape("(..., 6), got shape (5, 7)")):
    jax.jit(geometry.pose_to_matrix)(jnp.zeros((5, 7)))


# ------------------------------------------------------------------ jit, vmap


# Every public function but wrap_angle, on small random arguments.
_RNG = np.random.default_rng(5)
_POSE = _RNG.normal(size=(3, 6)).astype(np.float32)
_CLOUD = _RNG.normal(size=(3, 17, 4)).astype(np.float32)
_MATRIX = np.asarray(geometry.pose_to_matrix(_POSE))
JITTED_CALLS = {
  "azimuth": (_CLOUD[..., 0], _CLOUD[..., 1]),
  "cartesian_to_spherical": (_CLOUD,),
  "spherical_to_cartesian": (_POSE[:, 3], _POSE[:, 4], _POSE[:, 5]),
  "rotation_z": (_POSE[:, 5],),
  "rotate_z": (_CLOUD, _POSE[:, 5]),
  "euler_to_matrix": (_POSE[:, 3:],),
  "matrix_to_euler": (_MATRIX[:, :3, :3],),
  "pose_to_matrix": (_POSE[:2],),
  "matrix_to_pose": (_MATRIX,),
  "invert_transform": (_MATRIX,),
  "transform_points": (_MATRIX, _CLOUD),
  "chain_transforms": (_MATRIX, _MATRIX[0]),
  "kitti_camera_to_velodyne": (_MATRIX, _MATRIX[0]),
}


def test_a_call_outside_jit_compiles_one_program_and_equals_the_call_inside_one():
  """Outside jit each function compiles one program per shape (not one per primitive), and
  gives the bits the same call gives traced into a larger program (every call in one)."""
  direct, again = compiles.run_twice(
    {name: lambda f=getattr(geometry, name), a=args: f(*a) for name, args in JITTED_CALLS.items()}
  )
  # The inputs as arguments, not constants: XLA would fold constants in its own order.
  inside = jax.jit(
    lambda calls: {name: getattr(geometry, name)(*args) for name, args in calls.items()}
  )(JITTED_CALLS)
  chex.assert_trees_all_equal(direct, again, inside)


def test_vmap_matches_batched():
  rng = np.random.default_rng(6)
  pose = rng.normal(size=(4, 6)).astype(np.float32)
  points = rng.normal(size=(4, 20, 4)).astype(np.float32)
  angle = pose[:, 5]
  transform = J["pose_to_matrix"](pose)

  def vmapped(name, *args, in_axes=0):
    return jax.jit(jax.vmap(getattr(geometry, name), in_axes=in_axes))(*args)

  np.testing.assert_allclose(vmapped("pose_to_matrix", pose), transform, atol=1e-6)
  np.testing.assert_allclose(
    vmapped("transform_points", transform, points),
    J["transform_points"](transform, points),
    atol=1e-5,
  )
  np.testing.assert_allclose(
    vmapped("rotate_z", points, angle), J["rotate_z"](points, angle), atol=1e-5
  )
  np.testing.assert_allclose(
    vmapped("invert_transform", transform), J["invert_transform"](transform), atol=1e-6
  )
  np.testing.assert_allclose(
    np.stack(vmapped("cartesian_to_spherical", points)),
    np.stack(J["cartesian_to_spherical"](points)),
    atol=1e-6,
  )
  # One transform per frame applied to one shared cloud.
  shared = vmapped("transform_points", transform, points[0], in_axes=(0, None))
  np.testing.assert_allclose(shared[2], J["transform_points"](transform[2], points[0]), atol=1e-5)


def test_polynomial_azimuth_error_bound_against_float64():
  """The slicer's azimuth: at most 6e-7 rad (about 3 float32 ulps of 2π) from float64 atan2."""
  rng = np.random.default_rng(0)
  xy = rng.normal(size=(2, 1_000_000)).astype(np.float32) * np.float32(30)
  special = np.array(
    [
      [1, 0],
      [0, 1],
      [-1, 0],
      [0, -1],
      [1, 1],
      [-1, 1],
      [1, -1e-7],
      [-1, -1e-7],
      [np.cos(np.pi / 8), np.sin(np.pi / 8)],
    ],
    np.float32,
  ).T
  x, y = np.concatenate([xy, special], axis=1)
  got = np.asarray(jax.jit(geometry.azimuth)(x, y), np.float64)
  want = np.mod(np.arctan2(y.astype(np.float64), x.astype(np.float64)), 2 * np.pi)
  err = np.abs(got - want)
  err = np.minimum(err, 2 * np.pi - err)
  assert err.max() < 6e-7
  assert got.min() >= 0 and got.max() < 2 * np.pi
