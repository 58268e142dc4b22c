"""Tests for slicetr_jax.losses: values, wrap-around, s-optimum, params, stats."""

import functools
import math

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

from slicetr_jax import losses
from slicetr_jax.model import PoseLossWeights

PROPERTY = settings(max_examples=50, deadline=None)

# One compile per shape; eager mode would compile every primitive instead.
_pose_loss = jax.jit(losses.pose_loss)
_grad_s = jax.jit(
  jax.grad(
    lambda s_t, s_r, pred, target: losses.pose_loss(pred, target, s_t, s_r)[0], argnums=(0, 1)
  )
)


def _numpy_pose_loss(pred, target, s_t, s_r):
  """Reference: the contract's formula written out in float64 NumPy."""
  pred, target = np.float64(pred), np.float64(target)
  l1 = np.abs(pred[:, :3] - target[:, :3]).sum() / (3 * len(pred))
  rot = (1.0 - np.cos(pred[:, 3:] - target[:, 3:])).sum() / (3 * len(pred))
  return math.exp(-s_t) * l1 + s_t + math.exp(-s_r) * rot + s_r, l1, rot


def _residual_batch(e_t: float, d_r: float) -> tuple[np.ndarray, np.ndarray]:
  """(2, 6) pred/target with translation L1 exactly e_t, every angle off d_r."""
  target = np.zeros((2, 6), np.float32)
  pred = np.zeros((2, 6), np.float32)
  pred[0, :3] = e_t
  pred[1, :3] = -e_t
  pred[:, 3:] = d_r
  return pred, target


# ----------------------------------------------------------------------------
# Classification.
# ----------------------------------------------------------------------------


class ClassificationTest(chex.TestCase):
  """Cross-entropy and accuracy on hand values and bad shapes, with and without jit."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_softmax_cross_entropy_hand_value(self):
    logits = np.array([[0.0, 0.0], [math.log(3.0), 0.0]], np.float32)
    labels = np.array([0, 1])
    # Row 0: -log(1/2); row 1: softmax = (3/4, 1/4), label 1 -> -log(1/4).
    expected = (math.log(2.0) + math.log(4.0)) / 2
    got = self.variant(losses.softmax_cross_entropy)(logits, labels)
    assert got.shape == ()
    np.testing.assert_allclose(got, expected, rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_softmax_cross_entropy_three_classes(self):
    logits = np.array([[1.0, 2.0, 3.0]], np.float32)
    expected = -(1.0 - math.log(math.exp(1) + math.exp(2) + math.exp(3)))
    np.testing.assert_allclose(
      self.variant(losses.softmax_cross_entropy)(logits, np.array([0])), expected, rtol=1e-6
    )

  @chex.variants(with_jit=True, without_jit=True)
  def test_accuracy_hand_case(self):
    logits = np.array(
      [[2.0, 1.0, 0.0], [0.0, 5.0, 1.0], [0.0, 0.0, 9.0], [3.0, 1.0, 2.0]], np.float32
    )
    labels = np.array([0, 1, 1, 2])  # Hits on rows 0 and 1 only.
    got = self.variant(losses.accuracy)(logits, labels)
    assert got.dtype == jnp.float32 and got.shape == ()
    assert float(got) == 0.5

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    (f"{fn.__name__}_{case}", fn, logits_shape, labels_shape, match)
    for fn in (losses.softmax_cross_entropy, losses.accuracy)
    for case, logits_shape, labels_shape, match in [
      ("rank1_logits", (4,), (4,), r"logits of shape \(B, C\)"),
      ("rank3_logits", (2, 4, 3), (2,), r"logits of shape \(B, C\)"),
      ("short_labels", (4, 3), (3,), r"labels of shape \(B,\)"),
      ("rank2_labels", (4, 3), (4, 1), r"labels of shape \(B,\)"),
    ]
  )
  def test_classification_shape_errors(self, fn, logits_shape, labels_shape, match):
    with pytest.raises(ValueError, match=match):
      self.variant(fn)(np.zeros(logits_shape, np.float32), np.zeros(labels_shape, np.int32))

  @chex.variants(with_jit=True, without_jit=True)
  def test_classification_rejects_float_labels(self):
    with pytest.raises(TypeError, match="integer labels"):
      self.variant(losses.softmax_cross_entropy)(np.zeros((2, 3)), np.zeros((2,), np.float32))


def test_cross_entropy_under_jit():
  logits = np.array([[0.0, 0.0], [math.log(3.0), 0.0]], np.float32)
  got = jax.jit(losses.softmax_cross_entropy)(logits, np.array([0, 1]))
  np.testing.assert_allclose(got, (math.log(2.0) + math.log(4.0)) / 2, rtol=1e-6)


# ----------------------------------------------------------------------------
# Pose loss.
# ----------------------------------------------------------------------------


class PoseLossTest(chex.TestCase):
  """The pose loss on hand values, wrap-around and bad shapes, with and without jit."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_pose_loss_hand_value(self):
    pred = np.array(
      [[0.5, -1.0, 2.0, 0.1, -0.2, 3.0], [0.0, 0.3, -0.4, -3.0, 0.5, 0.0]], np.float32
    )
    target = np.array(
      [[0.0, 1.0, 1.5, 0.0, 0.0, -3.0], [0.2, 0.3, 0.6, 3.0, 0.25, 1.0]], np.float32
    )
    s_t, s_r = 0.7, -2.0
    # |residuals| = 0.5, 2, 0.5, 0.2, 0, 1 -> mean 4.2 / 6 = 0.7.
    expected_l1 = 0.7
    expected, l1, rot = _numpy_pose_loss(pred, target, s_t, s_r)
    np.testing.assert_allclose(l1, expected_l1, rtol=1e-6)

    loss, aux = self.variant(losses.pose_loss)(pred, target, s_t, s_r)
    assert loss.shape == ()
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    np.testing.assert_allclose(aux["translation_l1"], expected_l1, rtol=1e-6)
    np.testing.assert_allclose(aux["rotation_cos"], rot, rtol=1e-5)
    np.testing.assert_allclose(aux["s_t"], s_t, rtol=1e-6)
    np.testing.assert_allclose(aux["s_r"], s_r, rtol=1e-6)
    assert set(aux) == {"translation_l1", "rotation_cos", "s_t", "s_r"}
    assert all(v.shape == () for v in aux.values())

  @chex.variants(with_jit=True, without_jit=True)
  def test_pose_loss_rotation_only_uses_angles_and_translation_only_xyz(self):
    # A translation error must not leak into the rotation term and vice versa.
    pose_loss = self.variant(losses.pose_loss)
    pred, target = _residual_batch(2.0, 0.0)
    _, aux = pose_loss(pred, target, 0.0, 0.0)
    np.testing.assert_allclose(aux["translation_l1"], 2.0, rtol=1e-6)
    assert float(aux["rotation_cos"]) == 0.0
    pred, target = _residual_batch(0.0, 0.5)
    _, aux = pose_loss(pred, target, 0.0, 0.0)
    assert float(aux["translation_l1"]) == 0.0
    np.testing.assert_allclose(aux["rotation_cos"], 1 - math.cos(0.5), rtol=1e-5)

  @chex.variants(with_jit=True, without_jit=True)
  def test_rotation_wraps_around(self):
    pose_loss = self.variant(losses.pose_loss)
    eps = 1e-3
    pred = np.zeros((1, 6), np.float32)
    target = np.zeros((1, 6), np.float32)
    pred[:, 3:] = np.pi - eps
    target[:, 3:] = -np.pi + eps
    _, aux = pose_loss(pred, target, 0.0, 0.0)
    near = float(aux["rotation_cos"])
    # The true angular gap is 2 eps, not 2 pi - 2 eps.
    assert 0.0 <= near < 1e-5
    np.testing.assert_allclose(near, 1 - math.cos(2 * eps), atol=1e-6)

    pred[:, 3:] = np.pi / 2
    target[:, 3:] = -np.pi / 2
    _, aux = pose_loss(pred, target, 0.0, 0.0)
    np.testing.assert_allclose(aux["rotation_cos"], 2.0, rtol=1e-6)

  @chex.variants(with_jit=True, without_jit=True)
  def test_vector_cosine_is_one_minus_the_angle_between_the_vectors(self):
    """The text's 'cosine similarity embedding loss' (PyTorch's CosineEmbeddingLoss, target
    1), by hand: 1 - r_hat·r / (|r_hat| |r|), blind to the vector's length."""
    pose_loss = self.variant(functools.partial(losses.pose_loss, rotation="vector_cosine"))
    pred = np.zeros((2, 6), np.float32)
    target = np.zeros((2, 6), np.float32)
    pred[0, 3:], target[0, 3:] = [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]  # 45°: 1 - cos 45°
    pred[1, 3:], target[1, 3:] = [0.0, 0.2, 0.0], [0.0, 0.0, -3.0]  # 90°: 1
    _, aux = pose_loss(pred, target, 0.0, 0.0)
    np.testing.assert_allclose(aux["rotation_cos"], ((1 - math.sqrt(0.5)) + 1.0) / 2, rtol=1e-6)
    pred[:, 3:] = 2.5 * target[:, 3:]  # parallel: no loss, whatever the length
    _, aux = pose_loss(pred, target, 0.0, 0.0)
    np.testing.assert_allclose(aux["rotation_cos"], 0.0, atol=1e-6)
    loss, aux = pose_loss(np.zeros((1, 6)), np.zeros((1, 6)), 0.0, 0.0)  # zero vectors: finite
    assert np.isfinite(float(loss)) and float(aux["rotation_cos"]) == 1.0
    with pytest.raises(ValueError, match="rotation must be one of"):
      losses.pose_loss(pred, target, 0.0, 0.0, rotation="quaternion")

  @chex.variants(with_jit=True, without_jit=True)
  @parameterized.named_parameters(
    ("pred_width", (2, 5), (2, 5), (), r"pred of shape \(B, 6\)"),
    ("pred_rank", (6,), (6,), (), r"pred of shape \(B, 6\)"),
    ("target_batch", (2, 6), (3, 6), (), r"target of shape \(2, 6\)"),
    ("s_t_rank", (2, 6), (2, 6), (1,), r"scalar s_t of shape \(\)"),
  )
  def test_pose_loss_shape_errors(self, pred_shape, target_shape, s_shape, match):
    with pytest.raises(ValueError, match=match):
      self.variant(losses.pose_loss)(
        np.zeros(pred_shape), np.zeros(target_shape), np.zeros(s_shape), 0.0
      )


@PROPERTY
@given(e=st.floats(1e-2, 1e2))
def test_grad_s_t_vanishes_at_log_residual(e):
  pred, target = _residual_batch(e, 0.3)
  log_e = math.log(e)
  g_at, _ = _grad_s(np.float32(log_e), np.float32(0.0), pred, target)
  g_below, _ = _grad_s(np.float32(log_e - 0.5), np.float32(0.0), pred, target)
  g_above, _ = _grad_s(np.float32(log_e + 0.5), np.float32(0.0), pred, target)
  assert abs(float(g_at)) < 1e-5
  assert float(g_below) < 0 < float(g_above)
  # d/ds (e exp(-s) + s) = 1 - e exp(-s) exactly.
  np.testing.assert_allclose(g_below, 1 - math.exp(0.5), rtol=1e-5)


@PROPERTY
@given(d=st.floats(0.05, 3.0))
def test_grad_s_r_vanishes_at_log_residual(d):
  pred, target = _residual_batch(1.0, d)
  e = 1.0 - math.cos(np.float32(d))
  log_e = math.log(e)
  _, g_at = _grad_s(np.float32(0.0), np.float32(log_e), pred, target)
  _, g_below = _grad_s(np.float32(0.0), np.float32(log_e - 0.5), pred, target)
  _, g_above = _grad_s(np.float32(0.0), np.float32(log_e + 0.5), pred, target)
  assert abs(float(g_at)) < 1e-4
  assert float(g_below) < 0 < float(g_above)
  np.testing.assert_allclose(g_above, 1 - math.exp(-0.5), rtol=1e-4)


@PROPERTY
@given(e=st.floats(1e-2, 1e2), s_t=st.floats(-10.0, 10.0), s_r=st.floats(-10.0, 10.0))
def test_loss_bounded_below_by_one_plus_log_residual(e, s_t, s_r):
  d = 1.0
  e_r = 1.0 - math.cos(np.float32(d))
  pred, target = _residual_batch(e, d)
  bound = (1 + math.log(e)) + (1 + math.log(e_r))
  loss, _ = _pose_loss(pred, target, s_t, s_r)
  assert float(loss) >= bound - 1e-4 * (1 + abs(bound))
  # The bound is attained at s = log(residual).
  loss_min, _ = _pose_loss(pred, target, math.log(e), math.log(e_r))
  np.testing.assert_allclose(loss_min, bound, rtol=1e-5, atol=1e-5)


def test_printed_eq3_has_no_lower_bound():
  # The paper's printed term e * exp(alpha) + alpha, against the fixed one.
  printed = lambda e, alpha: e * math.exp(alpha) + alpha
  e = 2.0
  values = [printed(e, a) for a in (-10.0, -100.0, -1000.0)]
  assert values[0] > values[1] > values[2] < -999.0
  pred, target = _residual_batch(e, 0.0)
  for s in (10.0, 100.0, 1000.0):  # s = -alpha.
    loss, _ = _pose_loss(pred, target, s, 0.0)
    assert float(loss) >= 1 + math.log(e)


def test_pose_loss_jit_matches_eager():
  pred, target = _residual_batch(0.4, 0.2)
  eager, eager_aux = losses.pose_loss(pred, target, 0.1, -1.0)
  jitted, jit_aux = _pose_loss(pred, target, 0.1, -1.0)
  np.testing.assert_allclose(jitted, eager, rtol=1e-6)
  for k in eager_aux:
    np.testing.assert_allclose(jit_aux[k], eager_aux[k], rtol=1e-6)


# ----------------------------------------------------------------------------
# PoseLossWeights (defined beside the pose head, in model/heads.py).
# ----------------------------------------------------------------------------


def test_pose_loss_weights_default_init():
  variables = PoseLossWeights().init(jax.random.key(0))
  assert set(variables) == {"params"}
  params = jax.tree.map(np.asarray, variables["params"])
  assert set(params) == {"s_t", "s_r"}
  assert params["s_t"].shape == () and params["s_r"].shape == ()
  assert float(params["s_t"]) == 0.0 and float(params["s_r"]) == -3.0


def test_pose_loss_weights_custom_init_and_call():
  module = PoseLossWeights(init_s_t=1.5, init_s_r=-0.25)
  variables = module.init(jax.random.key(0))
  assert float(variables["params"]["s_t"]) == 1.5
  assert float(variables["params"]["s_r"]) == -0.25
  s_t, s_r = module.apply(variables)
  assert float(s_t) == 1.5 and float(s_r) == -0.25


def test_gradients_reach_pose_loss_weights():
  module = PoseLossWeights()
  variables = module.init(jax.random.key(0))
  pred, target = _residual_batch(0.5, 0.2)

  def loss_fn(variables):
    return losses.pose_loss(pred, target, *module.apply(variables))[0]

  grads = jax.jit(jax.grad(loss_fn))(variables)["params"]
  # d/ds_t = 1 - l1 exp(-s_t), d/ds_r = 1 - rot exp(-s_r) at (0, -3).
  np.testing.assert_allclose(grads["s_t"], 1 - 0.5, rtol=1e-5)
  rot = 1 - math.cos(np.float32(0.2))
  np.testing.assert_allclose(grads["s_r"], 1 - rot * math.exp(3.0), rtol=1e-4)
  assert float(grads["s_t"]) != 0.0 and float(grads["s_r"]) != 0.0


# ----------------------------------------------------------------------------
# Translation statistics and normalization.
# ----------------------------------------------------------------------------


def test_translation_stats_from_poses_known_values():
  poses = np.array([[0.0, 0.0, 0.0, 0.1, 0.2, 0.3], [2.0, 4.0, 6.0, -1.0, 5.0, 9.0]])
  stats = losses.TranslationStats.from_poses(poses)
  np.testing.assert_allclose(stats.mean, [1.0, 2.0, 3.0])
  np.testing.assert_allclose(stats.std, [1.0, 2.0, 3.0])  # Population std.
  assert stats.mean.shape == (3,) and stats.std.shape == (3,)
  three = losses.TranslationStats.from_poses(poses[:, :3])
  np.testing.assert_array_equal(three.mean, stats.mean)
  np.testing.assert_array_equal(three.std, stats.std)


def test_translation_stats_are_immutable():
  stats = losses.TranslationStats.from_poses(np.ones((2, 3)))
  with pytest.raises(AttributeError):
    stats.mean = np.zeros(3)


@pytest.mark.parametrize("shape", [(4,), (4, 5), (0, 6), (2, 3, 6)])
def test_translation_stats_shape_errors(shape):
  with pytest.raises(ValueError, match=r"\(N, 6\) or \(N, 3\)"):
    losses.TranslationStats.from_poses(np.zeros(shape))


def test_constant_axis_is_finite():
  poses = np.array([[1.0, 5.0, 2.0], [3.0, 5.0, 2.0], [5.0, 5.0, 2.0]])
  stats = losses.TranslationStats.from_poses(poses)
  assert float(stats.std[1]) == pytest.approx(losses.MIN_STD)
  normed = np.asarray(stats.normalize(poses))
  assert np.all(np.isfinite(normed))
  np.testing.assert_allclose(normed[:, 1:], 0.0)
  np.testing.assert_allclose(stats.denormalize(normed), poses, rtol=1e-6)


class NormalizationTest(chex.TestCase):
  """normalize/denormalize_translation, with and without jit."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_normalize_round_trip(self):
    normalize = self.variant(losses.normalize_translation)
    denormalize = self.variant(losses.denormalize_translation)

    @PROPERTY
    @given(
      t=hnp.arrays(np.float32, (4, 3), elements=st.floats(-500, 500, width=32)),
      mean=hnp.arrays(np.float32, (3,), elements=st.floats(-100, 100, width=32)),
      std=hnp.arrays(np.float32, (3,), elements=st.floats(0.125, 100, width=32)),
    )
    def check(t, mean, std):
      normed = normalize(t, mean, std)
      np.testing.assert_allclose(normed, (t - mean) / std, rtol=1e-5, atol=1e-5)
      np.testing.assert_allclose(denormalize(normed, mean, std), t, rtol=1e-5, atol=1e-3)

    check()

  @chex.variants(with_jit=True, without_jit=True)
  def test_normalize_shape_errors(self):
    normalize = self.variant(losses.normalize_translation)
    with pytest.raises(ValueError, match=r"t of shape \(\.\.\., 3\)"):
      normalize(np.zeros((2, 6)), np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match=r"mean of shape \(3,\)"):
      self.variant(losses.denormalize_translation)(np.zeros((2, 3)), np.zeros(6), np.ones(3))
    with pytest.raises(ValueError, match=r"std of shape \(3,\)"):
      normalize(np.zeros(3), np.zeros(3), np.ones((1, 3)))
