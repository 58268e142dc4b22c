"""The quadrant-shuffle pretext task."""

import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicetr_jax import pretext

SETTINGS = settings(max_examples=50, deadline=None)
labels_st = st.integers(0, pretext.NUM_PERMUTATIONS - 1)


def frame(seed=0, s=36, d=5):
  return np.random.default_rng(seed).normal(size=(s, d, 3)).astype(np.float32)


def test_permutations_are_lexicographic_with_identity_first():
  assert pretext.PERMUTATIONS.shape == (24, 4)
  assert [tuple(p) for p in pretext.PERMUTATIONS] == list(itertools.permutations(range(4)))
  assert pretext.PERMUTATIONS[0].tolist() == [0, 1, 2, 3]
  assert pretext.PERMUTATIONS[23].tolist() == [3, 2, 1, 0]


class ShuffleTest(chex.TestCase):
  """Shuffling, unshuffling, the pretext batch and the yaw augmentation, with and without jit."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_output_quadrant_j_is_input_quadrant_perm_j(self):
    shuffle = self.variant(pretext.shuffle_quadrants)
    x = frame()

    @SETTINGS
    @given(label=labels_st)
    def check(label):
      out = np.asarray(shuffle(x, label))
      for j, src in enumerate(pretext.PERMUTATIONS[label]):
        np.testing.assert_array_equal(out[9 * j : 9 * (j + 1)], x[9 * src : 9 * (src + 1)])

    check()

  @chex.variants(with_jit=True, without_jit=True)
  def test_label_zero_is_identity_and_labels_differ(self):
    shuffle = self.variant(pretext.shuffle_quadrants)
    x = frame()
    np.testing.assert_array_equal(shuffle(x, 0), x)
    outs = {np.asarray(shuffle(x, l)).tobytes() for l in range(24)}
    assert len(outs) == 24

  @chex.variants(with_jit=True, without_jit=True)
  def test_unshuffle_inverts_shuffle(self):
    shuffle = self.variant(pretext.shuffle_quadrants)
    unshuffle = self.variant(pretext.unshuffle_quadrants)

    @SETTINGS
    @given(label=labels_st, seed=st.integers(0, 1000), s=st.sampled_from([4, 8, 36, 72]))
    def check(label, seed, s):
      x = frame(seed, s)
      shuffled = shuffle(x, label)
      np.testing.assert_array_equal(unshuffle(shuffled, label), x)
      # Shuffling by the inverse label is the same as unshuffling.
      np.testing.assert_array_equal(shuffle(shuffled, pretext.INVERSE_LABELS[label]), x)

    check()

  @chex.variants(with_jit=True, without_jit=True)
  def test_shuffles_compose_like_permutations(self):
    shuffle = self.variant(pretext.shuffle_quadrants)
    x = frame()

    @SETTINGS
    @given(a=labels_st, b=labels_st)
    def check(a, b):
      twice = shuffle(shuffle(x, a), b)
      composed = pretext.PERMUTATIONS[a][pretext.PERMUTATIONS[b]]
      label = int(np.flatnonzero((pretext.PERMUTATIONS == composed).all(axis=1))[0])
      np.testing.assert_array_equal(twice, shuffle(x, label))

    check()

  @chex.variants(with_jit=True, without_jit=True)
  def test_bad_shapes_raise(self):
    with pytest.raises(ValueError, match="divisible by 4"):
      self.variant(pretext.shuffle_quadrants)(np.zeros((2, 6, 3)), np.zeros(2, int))
    with pytest.raises(ValueError, match="label.shape"):
      self.variant(pretext.shuffle_quadrants)(np.zeros((2, 36, 3)), np.zeros(3, int))
    with pytest.raises(
      ValueError, match=r"make_pretext_batch expects slices of shape \(B, S, \.\.\.\)"
    ):
      self.variant(pretext.make_pretext_batch)(jax.random.key(0), np.zeros((36,)))

  @chex.variants(with_jit=True, without_jit=True)
  def test_make_pretext_batch(self):
    x = np.stack([frame(i) for i in range(16)])
    key = jax.random.key(1)
    shuffled, labels = self.variant(pretext.make_pretext_batch)(key, x)
    assert shuffled.shape == x.shape and labels.shape == (16,)
    np.testing.assert_array_equal(labels, pretext.sample_labels(key, 16))
    np.testing.assert_array_equal(pretext.unshuffle_quadrants(shuffled, labels), x)
    assert len(set(np.asarray(labels).tolist())) > 1  # per-example labels, not one per batch

  @chex.variants(with_jit=True, without_jit=True)
  def test_random_yaw_keeps_radius_and_intensity(self):
    pts = np.random.default_rng(2).normal(size=(3, 50, 4)).astype(np.float32)
    rotated, angles = self.variant(pretext.random_yaw)(
      jax.random.key(3), jnp.asarray(pts), max_angle=0.3
    )
    assert rotated.shape == pts.shape and angles.shape == (3,)
    assert np.all(np.abs(np.asarray(angles)) <= 0.3)
    np.testing.assert_array_equal(rotated[..., 2:], pts[..., 2:])
    np.testing.assert_allclose(
      np.linalg.norm(rotated[..., :2], axis=-1), np.linalg.norm(pts[..., :2], axis=-1), rtol=1e-5
    )
    az = np.arctan2(pts[..., 1], pts[..., 0])
    raz = np.arctan2(rotated[..., 1], rotated[..., 0])
    delta = np.mod(raz - az, 2 * np.pi)
    np.testing.assert_allclose(np.cos(delta - np.asarray(angles)[:, None]), 1.0, atol=1e-5)


def test_batched_labels_and_features_shapes():
  x = np.stack([frame(i) for i in range(6)])  # (B, S, D, 3)
  labels = np.array([0, 5, 23, 7, 7, 12])
  out = pretext.shuffle_quadrants(x, labels)
  for i in range(6):
    np.testing.assert_array_equal(out[i], pretext.shuffle_quadrants(x[i], labels[i]))
  feats = x[..., 0]  # (B, S, D) backbone features shuffle the same way
  np.testing.assert_array_equal(pretext.shuffle_quadrants(feats, labels), out[..., 0])
  np.testing.assert_array_equal(jax.vmap(pretext.shuffle_quadrants)(x, labels), out)
  np.testing.assert_array_equal(jax.jit(pretext.shuffle_quadrants)(x, labels), out)


def test_bad_labels_raise():
  x = frame()
  for bad in (24, -1, np.array([0, 30])):
    with pytest.raises(ValueError, match=r"\[0, 24\)"):
      pretext.shuffle_quadrants(x if np.ndim(bad) == 0 else np.stack([x, x]), bad)
  with pytest.raises(ValueError, match="integers"):
    pretext.shuffle_quadrants(x, 1.5)


def test_sample_labels_uniform_and_deterministic():
  key = jax.random.key(0)
  labels = np.asarray(pretext.sample_labels(key, 24_000))
  assert labels.dtype == np.int32 and labels.min() >= 0 and labels.max() <= 23
  np.testing.assert_array_equal(labels, pretext.sample_labels(key, 24_000))
  hist = np.bincount(labels, minlength=24)
  chi2 = ((hist - 1000.0) ** 2 / 1000.0).sum()
  assert chi2 < 50  # 23 dof: p < 0.001 above ~49.7


def test_a_quarter_turn_of_the_scan_is_a_cyclic_quadrant_shuffle():
  """Why random yaw augmentation must stay off for the pretext task (docs/pretext.md): turning
  the scan by -90° produces exactly the slices of the label (1, 2, 3, 0), so under uniform yaw
  the four cyclic labels are indistinguishable and accuracy is capped at 25%."""
  from slicetr_jax import geometry
  from slicetr_jax.slicing import SliceConfig, slice_frame
  from scenes import random_frame

  config = SliceConfig(points_per_slice=32)
  points = random_frame(11, 400, safe=True)
  turned = np.asarray(geometry.rotate_z(points, -np.pi / 2))
  label = int(np.flatnonzero((pretext.PERMUTATIONS == [1, 2, 3, 0]).all(axis=1))[0])
  slices = slice_frame(points, None, config)[0]
  np.testing.assert_allclose(
    slice_frame(turned, None, config)[0], pretext.shuffle_quadrants(slices, label), atol=1e-4
  )
