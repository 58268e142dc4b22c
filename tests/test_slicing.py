"""Slicing: config validation, bad input, the DESIGN.md invariants, and real KITTI scans."""

import math

from absl.testing import parameterized
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicetr_jax import pretext, slicing, sort_kernel
from slicetr_jax.data.real import kitti
from slicetr_jax.slicing import SliceConfig, input_channels, slice_frame, slice_frames

import compiles  # tests/: the programs a block compiles
from conftest import KITTI_SCANS
from scenes import NMAX, pad, random_frame
from slicing_numpy import slice_frame_numpy  # tests/ helper: the per-slice NumPy oracle

CFG = SliceConfig(points_per_slice=64)  # the full geometry, fewer picks: fast tests
slice_jit = jax.jit(slice_frame, static_argnames="config")
slice_batch_jit = jax.jit(slice_frames, static_argnames="config")
SETTINGS = settings(max_examples=40, deadline=None)


def brute_force_counts(points: np.ndarray, config: SliceConfig, eps_deg: float = 1e-4):
  """Counts per slice in float64, and how many kept points lie within eps of an edge (ambiguous)."""
  p = points[np.isfinite(points).all(axis=1)].astype(np.float64)
  r = np.linalg.norm(p[:, :3], axis=1)
  az = np.degrees(np.arctan2(p[:, 1], p[:, 0])) % 360.0
  keep = (r >= config.min_radius) & (r <= config.max_radius)
  start = np.arange(config.num_slices) * config.stride
  local = (az[keep, None] - start[None, :]) % 360.0
  counts = (local < config.width).sum(axis=0)
  edge = np.abs(((az + config.stride / 2) % config.stride) - config.stride / 2) < eps_deg
  radial = (np.abs(r - config.max_radius) < 1e-4) | (np.abs(r - config.min_radius) < 1e-4)
  return counts, int((edge & keep).sum() + radial.sum())


def local_azimuth_deg(slices: np.ndarray) -> np.ndarray:
  return np.degrees(np.arctan2(slices[..., 1], slices[..., 0]))


# --- SliceConfig -------------------------------------------------------------------------------


def test_default_config_is_the_paper_geometry():
  c = SliceConfig()
  assert (c.num_slices, c.width, c.stride, c.points_per_slice, c.max_radius) == (
    36,
    30,
    10,
    2048,
    70,
  )
  assert c.slices_per_window == 3
  assert hash(c) == hash(SliceConfig())  # static under jit


@pytest.mark.parametrize(
  "kwargs, field",
  [
    (dict(num_slices=30, stride=12.0), "num_slices"),
    (dict(stride=12.0), "stride"),
    (dict(width=25.0), "width"),
    (dict(width=0.0), "width"),
    (dict(width=370.0), "width"),
    (dict(points_per_slice=0), "points_per_slice"),
    (dict(points_per_slice=2.5), "points_per_slice"),
    (dict(max_radius=1.0, min_radius=2.0), "max_radius"),
    (dict(min_radius=-1.0), "min_radius"),
    (dict(max_radius=float("nan")), "max_radius"),
    (dict(azimuth_bins_per_stride=0), "azimuth_bins_per_stride"),
  ],
)
def test_bad_config_names_the_field(kwargs, field):
  with pytest.raises(ValueError, match=f"SliceConfig.{field}"):
    SliceConfig(**kwargs)


def test_other_valid_geometries():
  c = SliceConfig(num_slices=72, width=15.0, stride=5.0)
  points = random_frame(0, 300)
  slices, counts = slice_jit(*pad(points), config=c)
  assert slices.shape == (72, c.points_per_slice, 3)
  kept = int((np.linalg.norm(points[:, :3], axis=1) <= 70).sum())
  assert int(counts.sum()) == 3 * kept
  np.testing.assert_array_equal(counts, brute_force_counts(points, c)[0])


# --- shapes, dtypes, bad input ---------------------------------------------------------------


class SliceFrameTest(chex.TestCase):
  """Bad input and small frames, with and without jit (eager runs every op on its own)."""

  def slicer(self, fn=slice_frame):
    return self.variant(fn, static_argnames="config")

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    ("two_columns", (100, 2)),
    ("rank1", (100,)),
    ("five_columns", (100, 5)),
    ("batched", (2, 100, 3)),
  )
  def test_wrong_shape_raises_at_trace_time(self, shape):
    with pytest.raises(ValueError, match=r"\(N, 3\) or \(N, 4\)"):
      self.slicer()(jnp.zeros(shape), None, config=CFG)

  @chex.variants(with_jit=True, without_jit=True)
  def test_wrong_mask_shape_raises(self):
    with pytest.raises(ValueError, match="valid must have shape"):
      self.slicer()(jnp.zeros((10, 3)), jnp.ones((11,), bool), config=CFG)
    with pytest.raises(ValueError, match=r"\(B, N, 3\) or \(B, N, 4\)"):
      self.slicer(slice_frames)(jnp.zeros((10, 3)), None, config=CFG)

  @chex.variants(with_jit=True, without_jit=True)
  def test_empty_and_fully_filtered_frames_give_zeros(self):
    for points, valid in [
      (np.zeros((0, 3), np.float32), None),
      (np.zeros((0, 4), np.float32), None),
      pad(np.zeros((0, 4), np.float32)),
      pad(random_frame(4, 50) * 100.0),  # all beyond max_radius
      (np.full((20, 3), np.nan, np.float32), None),
    ]:
      slices, counts = self.slicer()(points, valid, config=CFG)
      assert slices.shape == (36, 64, 3)
      assert not np.any(np.asarray(slices)) and not np.any(np.asarray(counts))

  @chex.variants(with_jit=True, without_jit=True)
  def test_padding_intensity_and_float64_do_not_change_the_result(self):
    slicer = self.slicer()
    points = random_frame(7, 300)
    want = slicer(points, None, config=CFG)
    for variant in [
      slicer(points[:, :3], None, config=CFG),
      slicer(points.astype(np.float64), None, config=CFG),
      slicer(*pad(points, 1000), config=CFG),
    ]:
      np.testing.assert_array_equal(variant[0], want[0])
      np.testing.assert_array_equal(variant[1], want[1])

  @chex.variants(with_jit=True, without_jit=True)
  def test_sparse_slices_repeat_members_in_order(self):
    # Three points, all in slice 0's first stride bin (so also in slices 34 and 35).
    points = np.array([[10, 1, 0], [10, 0.5, 0], [10, 1.5, 0]], np.float32)
    slices, counts = map(
      np.asarray, self.slicer()(points, None, config=SliceConfig(points_per_slice=6))
    )
    assert counts.tolist() == [3] + [0] * 33 + [3, 3]
    np.testing.assert_allclose(slices[0, :, 1], [0.5, 0.5, 1, 1, 1.5, 1.5], atol=1e-6)
    assert not slices[1:34].any()


def test_too_many_rows_for_the_key_raises():
  c = SliceConfig(points_per_slice=8, azimuth_bins_per_stride=2**20)
  with pytest.raises(ValueError, match="packed sort key"):
    jax.eval_shape(
      lambda p: slice_frame(p, None, c), jax.ShapeDtypeStruct((c.max_points + 1, 3), jnp.float32)
    )


def test_shapes_dtypes_and_static_under_jit_and_vmap():
  points, valid = pad(random_frame(1, 400))
  slices, counts = slice_jit(points, valid, config=CFG)
  assert slices.shape == (36, 64, 3) and slices.dtype == jnp.float32
  assert counts.shape == (36,) and counts.dtype == jnp.int32
  batch = (
    np.stack([points, pad(random_frame(2, 100))[0]]),
    np.stack([valid, pad(random_frame(2, 100))[1]]),
  )
  b_slices, b_counts = slice_batch_jit(*batch, config=CFG)
  assert b_slices.shape == (2, 36, 64, 3) and b_counts.shape == (2, 36)
  np.testing.assert_array_equal(b_slices[0], slices)
  np.testing.assert_array_equal(b_counts[0], counts)
  # Training mode under vmap: the batched version splits the key once per frame.
  key = jax.random.key(3)
  t_slices, _ = slice_batch_jit(*batch, config=CFG, key=key)
  k0 = jax.random.split(key, 2)[0]
  np.testing.assert_array_equal(t_slices[0], slice_jit(points, valid, config=CFG, key=k0)[0])


def test_a_legacy_uint32_key_draws_what_its_typed_key_draws():
  """slice_frame batches its frame (and its key) as a batch of one; a legacy (2,) uint32 key
  must batch as one key, not as two, and give the typed key's picks."""
  points, valid = pad(random_frame(5, 400))
  typed = slice_frame(points, valid, CFG, jax.random.key(11))
  legacy = slice_frame(points, valid, CFG, jax.random.PRNGKey(11))
  chex.assert_trees_all_equal(legacy, typed)
  assert not np.array_equal(typed[0], slice_frame(points, valid, CFG)[0])  # the draws moved it


def test_calls_outside_jit_compile_one_program_each_and_equal_the_calls_inside_one():
  """The slicer's functions and the pretext shuffle, called outside jit (a notebook, eval.py's
  point counts), compile one program per shape, and give the bits of the same call traced
  into a larger program."""
  points, valid = pad(random_frame(4, 333), nmax=700)  # NumPy: the calls' indexing compiles nothing
  key = jax.random.key(1)
  calls = {
    "keep_mask": lambda p, v, k: slicing.keep_mask(p, v, CFG),
    "slice_frame": lambda p, v, k: slice_frame(p, v, CFG),
    "slice_frames": lambda p, v, k: slice_frames(p[None], v[None], CFG, k),
    "input_channels": lambda p, v, k: input_channels(p[:72, :3].reshape(2, 36, 1, 3)),
    "normalize_objects": lambda p, v, k: slicing.normalize_objects(p[None], v[None]),
    "_take_quadrants": lambda p, v, k: pretext.shuffle_quadrants(p[:72], 5),
  }
  direct, again = compiles.run_twice(
    {name: lambda call=call: call(points, valid, key) for name, call in calls.items()}
  )
  # The inputs as arguments, not constants: XLA would fold constants in its own order.
  inside = jax.jit(lambda *a: {name: call(*a) for name, call in calls.items()})(points, valid, key)
  chex.assert_trees_all_equal(direct, again, inside)


def test_bad_rows_are_dropped_and_not_counted():
  rng = np.random.default_rng(5)
  clean = random_frame(5, 300)
  bad = np.array(
    [
      [np.nan, 1, 1, 0],
      [1, np.inf, 1, 0],
      [1, 1, -np.inf, 0],
      [1, 2, 0, np.nan],
      [80, 0, 0, 0.5],
      [0, 0, 200, 0.5],
    ],
    np.float32,
  )
  dirty = clean.copy()
  for row in bad:  # insert at random places: the survivors keep their relative order
    dirty = np.insert(dirty, rng.integers(0, len(dirty) + 1), row, axis=0)
  want = slice_jit(*pad(clean), config=CFG)
  got = slice_jit(*pad(dirty), config=CFG)
  np.testing.assert_array_equal(got[0], want[0])
  np.testing.assert_array_equal(got[1], want[1])


def test_min_radius_drops_near_points():
  c = SliceConfig(points_per_slice=64, min_radius=5.0)
  points = random_frame(6, 300)
  far = points[np.linalg.norm(points[:, :3], axis=1) >= 5.0]
  np.testing.assert_array_equal(
    slice_jit(*pad(points), config=c)[1], slice_jit(*pad(far), config=c)[1]
  )
  slices = np.asarray(slice_jit(*pad(points), config=c)[0])
  assert np.linalg.norm(slices, axis=-1).min() >= 5.0 - 1e-4


# --- invariants ------------------------------------------------------------------------------


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, NMAX))
def test_counts_equal_brute_force(seed, n):
  points = random_frame(seed, n)
  want, ambiguous = brute_force_counts(points, CFG)
  counts = np.asarray(slice_jit(*pad(points), config=CFG)[1])
  assert np.abs(counts - want).sum() <= CFG.slices_per_window * ambiguous
  kept = int((np.linalg.norm(points[:, :3], axis=1) <= CFG.max_radius).sum())
  assert counts.sum() == CFG.slices_per_window * kept  # every kept point is in exactly 3 slices


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, NMAX), train=st.booleans())
def test_every_output_point_is_a_member_inside_its_window(seed, n, train):
  points = random_frame(seed, n)
  key = jax.random.key(seed % 1000) if train else None
  slices, counts = map(np.asarray, slice_jit(*pad(points), config=CFG, key=key))
  az = local_azimuth_deg(slices)
  full = counts > 0
  if not full.any():
    assert not slices.any()
    return
  assert np.all(az[full] >= -1e-3) and np.all(az[full] < CFG.width + 1e-3)
  assert np.all(np.linalg.norm(slices, axis=-1)[full] <= CFG.max_radius + 1e-3)
  # Rotating slice k back by +k·stride recovers input points exactly (up to rounding).
  angle = np.deg2rad(CFG.stride) * np.arange(CFG.num_slices)[:, None]
  x, y = slices[..., 0], slices[..., 1]
  back = np.stack(
    [np.cos(angle) * x - np.sin(angle) * y, np.sin(angle) * x + np.cos(angle) * y, slices[..., 2]],
    -1,
  )[full].reshape(-1, 3)
  dist = np.abs(back[:, None, :] - points[None, :, :3]).max(-1).min(-1)
  assert dist.max() < 1e-3


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, NMAX))
def test_slices_are_in_ascending_local_azimuth(seed, n):
  slices, counts = map(np.asarray, slice_jit(*pad(random_frame(seed, n)), config=CFG))
  az = local_azimuth_deg(slices)[counts > 0]
  cell = CFG.stride / CFG.azimuth_bins_per_stride  # order resolution
  assert np.all(np.diff(az, axis=-1) >= -cell - 1e-4)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, NMAX), m=st.integers(-40, 40))
def test_rotating_by_m_strides_shifts_the_slices_by_m(seed, n, m):
  points = random_frame(seed, n, safe=True)
  angle = np.deg2rad(m * CFG.stride)
  c, s = np.cos(angle), np.sin(angle)
  rotated = points.copy()
  rotated[:, 0] = c * points[:, 0] - s * points[:, 1]
  rotated[:, 1] = s * points[:, 0] + c * points[:, 1]
  slices, counts = slice_jit(*pad(points), config=CFG)
  r_slices, r_counts = slice_jit(*pad(rotated), config=CFG)
  np.testing.assert_array_equal(r_counts, np.roll(counts, m))
  np.testing.assert_allclose(r_slices, np.roll(slices, m, axis=0), atol=1e-4)


@SETTINGS
@given(
  seed=st.integers(0, 2**32 - 1),
  n=st.integers(0, NMAX),
  train=st.booleans(),
  d=st.sampled_from([1, 7, 64, 700]),
)
def test_matches_the_per_slice_numpy_reference(seed, n, train, d):
  """Exact agreement with the straightforward loop, in both modes, for n_k above and below D."""
  config = SliceConfig(points_per_slice=d)
  points = random_frame(seed, n, safe=True)
  key = jax.random.key(seed % 997)
  u = np.asarray(jax.random.uniform(key, (config.num_slices, d))) if train else None
  slices, counts = slice_jit(*pad(points), config=config, key=key if train else None)
  want_slices, want_counts = slice_frame_numpy(points, None, config, u=u)
  np.testing.assert_array_equal(counts, want_counts)
  np.testing.assert_allclose(slices, want_slices, atol=1e-4)


def test_determinism_and_training_jitter():
  points, valid = pad(random_frame(8, NMAX))
  k1, k2 = jax.random.key(1), jax.random.key(2)
  np.testing.assert_array_equal(
    slice_jit(points, valid, config=CFG, key=k1)[0], slice_jit(points, valid, config=CFG, key=k1)[0]
  )
  eval_slices = slice_jit(points, valid, config=CFG)[0]
  np.testing.assert_array_equal(eval_slices, slice_jit(points, valid, config=CFG)[0])
  assert not np.array_equal(
    slice_jit(points, valid, config=CFG, key=k1)[0], slice_jit(points, valid, config=CFG, key=k2)[0]
  )
  assert not np.array_equal(slice_jit(points, valid, config=CFG, key=k1)[0], eval_slices)


# --- real KITTI scans -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def kitti_frames(kitti_dir):
  return [
    kitti.read_velodyne_bin(kitti_dir / "sequences" / "00" / "velodyne" / f"{s}.bin")
    for s in KITTI_SCANS
  ]


def test_real_scans(kitti_frames):
  config = SliceConfig()
  batch = np.zeros((len(kitti_frames), 131072, 4), np.float32)
  valid = np.zeros(batch.shape[:2], bool)
  for i, frame in enumerate(kitti_frames):
    batch[i, : len(frame)], valid[i, : len(frame)] = frame, True
  slices, counts = map(np.asarray, slice_batch_jit(batch, valid, config=config))
  for frame, s, c in zip(kitti_frames, slices, counts):
    want, ambiguous = brute_force_counts(frame, config)
    assert np.abs(c - want).sum() <= config.slices_per_window * ambiguous
    kept = int((np.linalg.norm(frame[:, :3], axis=1) <= config.max_radius).sum())
    assert c.sum() == config.slices_per_window * kept
    assert np.all(c > 0)  # a full 360° scan leaves no slice empty
    az = local_azimuth_deg(s)
    assert az.min() >= -1e-3 and az.max() < config.width + 1e-3
    assert np.linalg.norm(s, axis=-1).max() <= config.max_radius + 1e-3
    # The per-slice loop agrees on counts, and on all but a few picks (those next to an
    # azimuth-cell edge, where float32 atan2 may round either way).
    ref_slices, ref_counts = slice_frame_numpy(frame, None, config)
    assert np.abs(c - ref_counts).sum() <= config.slices_per_window * ambiguous
    same = c == ref_counts  # a count off by one re-strides that whole slice
    assert same.sum() >= config.num_slices - 2
    mismatched = np.abs(s - ref_slices).max(-1)[same] > 1e-3
    assert mismatched.mean() < 0.01


def test_sort_backends_are_bit_identical(kitti_frames):
  frame = kitti_frames[0]
  points, valid = pad(frame, 131072)
  hows = ("auto", "xla", "host") + (("native",) if sort_kernel.available() else ())
  results = {
    how: slice_jit(points, valid, config=SliceConfig(sort=how), key=jax.random.key(0))
    for how in hows
  }
  for how in hows[1:]:
    np.testing.assert_array_equal(results[how][0], results["auto"][0])
    np.testing.assert_array_equal(results[how][1], results["auto"][1])
  with pytest.raises(ValueError, match="SliceConfig.sort"):
    SliceConfig(sort="gpu")


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, NMAX))
def test_sort_backends_agree_on_random_frames(seed, n):
  points, valid = pad(random_frame(seed, n))
  a = slice_batch_jit(
    points[None], valid[None], config=SliceConfig(points_per_slice=64, sort="xla")
  )
  b = slice_batch_jit(
    points[None], valid[None], config=SliceConfig(points_per_slice=64, sort="host")
  )
  np.testing.assert_array_equal(a[0], b[0])
  np.testing.assert_array_equal(a[1], b[1])


def test_points_on_and_next_to_window_edges():
  """Every kept point is in exactly width/stride slices, however close to an edge it lies,
  and counts stay within those edge points of a float64 brute force. z-axis points too."""
  edges = np.deg2rad(np.arange(36) * 10.0)
  offsets = np.deg2rad(np.array([0.0, 1e-5, -1e-5, 1e-7, -1e-7]))
  az = (edges[:, None] + offsets[None, :]).ravel()
  r = np.linspace(1.0, 60.0, az.size)
  points = np.stack([r * np.cos(az), r * np.sin(az), np.zeros_like(r)], 1).astype(np.float32)
  points = np.concatenate([points, [[0, 0, 5], [0, -0.0, -2], [-0.0, 0, 1]]]).astype(np.float32)
  counts = np.asarray(slice_jit(*pad(points), config=CFG)[1])
  assert counts.sum() == 3 * len(points)
  want, ambiguous = brute_force_counts(points, CFG)
  assert ambiguous >= len(edges) * 3  # the test really sits on the edges
  assert np.abs(counts - want).sum() <= 3 * ambiguous + 3 * 3  # (+ the 3 z-axis points)


@pytest.mark.parametrize("n", [1025, 4097])
def test_frames_of_2_to_the_k_plus_1_rows(n):
  points = random_frame(n, n, safe=True)
  slices, counts = slice_frame(points, None, CFG)
  want_slices, want_counts = slice_frame_numpy(points, None, CFG)
  np.testing.assert_array_equal(counts, want_counts)
  np.testing.assert_allclose(slices, want_slices, atol=1e-4)


def test_normalize_objects_centres_and_scales_valid_rows_only():
  from slicetr_jax.slicing import OBJECT_MAX_RADIUS, normalize_objects

  rng = np.random.default_rng(0)
  points = np.zeros((2, 50, 4), np.float32)
  points[:, :40, :3] = rng.normal(size=(2, 40, 3)) * 5 + 100.0
  points[:, :40, 3] = 0.5
  points[1, 39] = np.nan  # a bad row: passes through, slicing drops it
  valid = np.zeros((2, 50), bool)
  valid[:, :40] = True
  out = np.asarray(normalize_objects(points, valid))
  good = [slice(0, 40), slice(0, 39)]
  for b in range(2):
    xyz = out[b, good[b], :3]
    np.testing.assert_allclose(xyz.mean(0), 0, atol=1e-5)
    assert np.linalg.norm(xyz, axis=1).max() == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_array_equal(out[b, 40:], 0)  # padding untouched
    np.testing.assert_array_equal(out[b, good[b], 3], 0.5)  # intensity passes through
  assert np.isnan(out[1, 39]).all()
  kept = slicing.keep_mask(out, valid, SliceConfig(max_radius=OBJECT_MAX_RADIUS))
  assert int(kept.sum()) == 79


def test_input_channels_spherical_and_scaled():
  """A hand case: a point at local azimuth 20°, 3-4-5 m; an empty slot stays zero; scaling
  divides meters only."""
  slices = np.zeros((1, 2, 2, 3), np.float32)
  a = math.radians(20.0)
  slices[0, 0, 0] = [4 * math.cos(a), 4 * math.sin(a), 3.0]
  got = np.asarray(input_channels(jnp.asarray(slices), "spherical", scale=5.0))
  np.testing.assert_allclose(got[0, 0, 0], [a, math.atan2(3, 4), 1.0], rtol=1e-6)
  assert not got[0, 0, 1].any() and not got[0, 1].any()
  # On the window's start edge, rotated a hair below 0: the azimuth is ~0, not ~2π.
  edge = np.zeros((1, 1, 1, 3), np.float32)
  edge[0, 0, 0] = [50.0, -50.0 * math.sin(1e-6), 1.0]
  azimuth = float(input_channels(jnp.asarray(edge), "spherical")[0, 0, 0, 0])
  assert 0.0 <= azimuth < 1e-5, azimuth
  np.testing.assert_allclose(np.asarray(input_channels(slices, "xyz", 2.0)), slices / 2)
  np.testing.assert_array_equal(input_channels(slices), slices)  # the default: as they are
  jitted = jax.jit(input_channels, static_argnames=("channels", "scale"))
  np.testing.assert_allclose(jitted(slices, "spherical", 5.0), got, rtol=1e-6)
  with pytest.raises(ValueError, match="channels must be one of"):
    input_channels(slices, "polar")
  with pytest.raises(ValueError, match="scale must be meters > 0"):
    input_channels(slices, "xyz", 0.0)
  with pytest.raises(ValueError, match=r"\(\.\.\., S, D, 3\)"):
    input_channels(np.zeros((2, 4)), "xyz")
