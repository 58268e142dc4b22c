"""Training losses: cross-entropy for pretext/classification, weighted pose loss.

Pretext and classification heads use softmax cross-entropy over integer labels
(`softmax_cross_entropy`, with `accuracy` for logging).

The localization head uses a pose loss with learnable log-variance weights in
the form of Kendall et al. ("Geometric loss functions for camera pose
regression with deep learning", 2017):

  L = exp(-s_t) * mean|t_hat - t| + s_t
      + exp(-s_r) * mean(1 - cos(r_hat - r)) + s_r,

where t is the translation, normalized per axis with training-split statistics
(`TranslationStats`), and r is (roll, pitch, yaw) in radians. Both means run
over the batch and the three components. The cosine term makes a residual of
2*pi cost nothing, so predictions need not be wrapped into [-pi, pi).

Sign fix relative to the paper. The paper's Eq. 3 is printed as

  L = ||t - t'|| e^alpha + alpha + (1 - cos(r - r')) e^beta + beta.

For any fixed residual e >= 0 the term e * e^alpha + alpha tends to -inf as
alpha -> -inf (e^alpha -> 0 while alpha is unbounded), so the printed loss has
no lower bound and gradient descent on alpha (and beta) diverges instead of
learning a weighting. With s = -alpha, i.e. e * exp(-s) + s, the term is convex
in s with derivative 1 - e * exp(-s), which vanishes at s = log e. Its minimum
is 1 + log e, so the loss is bounded below for every residual, and at the
optimum exp(-s) = 1/e: exp(-s) is a learned inverse scale of the residual (a
learned homoscedastic noise level), while the additive s keeps it from
collapsing to zero. This is the form the equation intends, and the one
implemented here. `s_t` and `s_r` live in the model's params tree through
`slicetr_jax.model.PoseLossWeights`, beside the pose head, and are trained with
the network; their defaults (0, -3) follow Kendall et al.'s initialization for
translation and rotation.

The rotation term, an interpretation. Eq. 3 prints a per-angle 1 - cos(r - r') (the default,
``rotation='per_angle'``), while the text calls it a "cosine similarity embedding loss", which in
PyTorch (``CosineEmbeddingLoss`` with target 1) is 1 - cos of the angle between the vectors r
and r' (``rotation='vector_cosine'``). The vector form ignores the vector's length, so it
cannot tell a yaw of 10° from one of 20° with the same roll/pitch ratio, and is undefined at
r = 0; docs/results.md measures both.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
import numpy as np
import optax

from slicetr_jax._arrays import as_float, check_shape, check_type, shape_error, shape_message

Array = jax.Array

# Translation std floor, meters: a constant axis (z on a flat road) would divide
# by zero, and a millimetre spread would blow residuals up a thousandfold. One
# centimetre is below any real trajectory's spread.
MIN_STD = 1e-2


# ----------------------------------------------------------------------------
# Classification.
# ----------------------------------------------------------------------------


def _check_logits_labels(fn: str, logits: Array, labels: Array) -> None:
  """Checks logits (B, C) and integer labels (B,) at trace time."""
  check_shape(logits, (None, None), shape_message(fn, "logits of shape (B, C)", logits.shape))
  check_shape(
    labels,
    (logits.shape[0],),
    shape_message(
      fn,
      f"labels of shape (B,) = ({logits.shape[0]},) matching logits (B, C) = {tuple(logits.shape)}",
      labels.shape,
    ),
  )
  check_type(labels, int, f"{fn} expects integer labels, got dtype {labels.dtype}")


def softmax_cross_entropy(logits: ArrayLike, labels: ArrayLike) -> Array:
  """Mean softmax cross-entropy over integer class labels.

  Args:
    logits: (B, C) unnormalized class scores.
    labels: (B,) integer class indices in [0, C).

  Returns:
    () mean over the batch of -log softmax(logits)[label].

  Raises:
    ValueError: if the shapes are not (B, C) and (B,).
    TypeError: if `labels` is not an integer array.
  """
  logits, labels = as_float(logits), jnp.asarray(labels)
  _check_logits_labels("softmax_cross_entropy", logits, labels)
  return optax.softmax_cross_entropy_with_integer_labels(logits, labels).mean()


def accuracy(logits: ArrayLike, labels: ArrayLike) -> Array:
  """Fraction of rows whose argmax matches the label.

  Args:
    logits: (B, C) class scores.
    labels: (B,) integer class indices.

  Returns:
    () float32 accuracy in [0, 1].

  Raises:
    ValueError: if the shapes are not (B, C) and (B,).
    TypeError: if `labels` is not an integer array.
  """
  logits, labels = jnp.asarray(logits), jnp.asarray(labels)
  _check_logits_labels("accuracy", logits, labels)
  return jnp.mean(jnp.argmax(logits, axis=-1) == labels, dtype=jnp.float32)


# ----------------------------------------------------------------------------
# Pose.
# ----------------------------------------------------------------------------


ROTATION_LOSSES = ("per_angle", "vector_cosine")
# The norm floor of the vector cosine, as PyTorch's cosine_similarity (eps=1e-8).
_COSINE_EPS = 1e-8


def rotation_cosine(pred: Array, target: Array, rotation: str = "per_angle") -> Array:
  """() the rotation term: mean over the batch (and angles) of 1 - cos.

  Args:
    pred, target: (B, 3) angles in radians.
    rotation: 'per_angle': 1 - cos(r_hat - r) per angle (Eq. 3 as printed); 'vector_cosine':
      1 - (r_hat · r) / (|r_hat| |r|) (the text's cosine similarity embedding loss).
  """
  if rotation == "per_angle":
    # 2*pi periodic: a yaw of pi - eps against -pi + eps costs ~2 eps^2, not ~2.
    return jnp.mean(1.0 - jnp.cos(pred - target))
  if rotation == "vector_cosine":
    norms = jnp.maximum(
      jnp.linalg.norm(pred, axis=-1) * jnp.linalg.norm(target, axis=-1), _COSINE_EPS
    )
    return jnp.mean(1.0 - jnp.sum(pred * target, axis=-1) / norms)
  raise ValueError(f"pose_loss: rotation must be one of {ROTATION_LOSSES}, got {rotation!r}")


def pose_loss(
  pred: ArrayLike,
  target: ArrayLike,
  s_t: ArrayLike,
  s_r: ArrayLike,
  rotation: str = "per_angle",
) -> tuple[Array, dict[str, Array]]:
  """Pose loss with learned log-variance weights (Kendall et al. form).

  L = exp(-s_t) * mean|t_hat - t| + s_t + exp(-s_r) * mean(1 - cos(r_hat - r))
      + s_r; see the module docstring for why this replaces the paper's
  printed Eq. 3.

  Args:
    pred: (B, 6) predicted [tx, ty, tz, roll, pitch, yaw]; translation already
      normalized (`normalize_translation`), angles in radians (any branch).
    target: (B, 6) ground truth in the same layout and normalization.
    s_t: () translation log-variance.
    s_r: () rotation log-variance.
    rotation: the rotation term (:func:`rotation_cosine`): 'per_angle' (default) or
      'vector_cosine'.

  Returns:
    loss: () total loss.
    aux: dict of () scalars for logging: 'translation_l1' (mean |t_hat - t|
      over batch and axes), 'rotation_cos' (the rotation term), 's_t', 's_r'.

  Raises:
    ValueError: if pred/target are not the same (B, 6) shape or s_t, s_r are
      not scalars, or ``rotation`` is unknown.
  """
  pred, target = as_float(pred), as_float(target)
  s_t, s_r = as_float(s_t), as_float(s_r)
  check_shape(pred, (None, 6), shape_message("pose_loss", "pred of shape (B, 6)", pred.shape))
  check_shape(
    target,
    pred.shape,
    shape_message("pose_loss", f"target of shape {tuple(pred.shape)} like pred", target.shape),
  )
  for name, s in (("s_t", s_t), ("s_r", s_r)):
    check_shape(s, (), shape_message("pose_loss", f"scalar {name} of shape ()", s.shape))

  translation_l1 = jnp.mean(jnp.abs(pred[:, :3] - target[:, :3]))
  rotation_cos = rotation_cosine(pred[:, 3:], target[:, 3:], rotation)
  loss = jnp.exp(-s_t) * translation_l1 + s_t + jnp.exp(-s_r) * rotation_cos + s_r
  aux = {
    "translation_l1": translation_l1,
    "rotation_cos": rotation_cos,
    "s_t": s_t,
    "s_r": s_r,
  }
  return loss, aux


# ----------------------------------------------------------------------------
# Translation normalization.
# ----------------------------------------------------------------------------


def _check_stats(fn: str, t: Array, mean: Array, std: Array) -> None:
  """Checks translations (..., 3) and per-axis statistics (3,) at trace time."""
  check_shape(t, (..., 3), shape_message(fn, "t of shape (..., 3)", t.shape))
  check_shape(mean, (3,), shape_message(fn, "mean of shape (3,)", mean.shape))
  check_shape(std, (3,), shape_message(fn, "std of shape (3,)", std.shape))


def normalize_translation(t: ArrayLike, mean: ArrayLike, std: ArrayLike) -> Array:
  """Per-axis standardization (t - mean) / std.

  Args:
    t: (..., 3) translations in meters.
    mean: (3,) per-axis training-split mean.
    std: (3,) per-axis training-split std (> 0; see `TranslationStats`).

  Returns:
    (..., 3) normalized translations.
  """
  t, mean, std = as_float(t), as_float(mean), as_float(std)
  _check_stats("normalize_translation", t, mean, std)
  return (t - mean) / std


def denormalize_translation(t: ArrayLike, mean: ArrayLike, std: ArrayLike) -> Array:
  """Inverse of `normalize_translation`: t * std + mean.

  Args:
    t: (..., 3) normalized translations.
    mean: (3,) per-axis training-split mean.
    std: (3,) per-axis training-split std.

  Returns:
    (..., 3) translations in meters.
  """
  t, mean, std = as_float(t), as_float(mean), as_float(std)
  _check_stats("denormalize_translation", t, mean, std)
  return t * std + mean


class TranslationStats(NamedTuple):
  """Per-axis translation statistics of a training split.

  A NamedTuple, so it is immutable and a JAX pytree (it can be passed through
  `jax.jit`).

  Attributes:
    mean: (3,) float32 per-axis mean, meters.
    std: (3,) float32 per-axis population std (ddof=0), meters, clamped to at
      least `min_std` (default `MIN_STD` = 1 cm) so that a constant axis
      normalizes to finite values (0) instead of dividing by zero.
  """

  mean: np.ndarray
  std: np.ndarray

  @classmethod
  def from_poses(cls, poses: np.ndarray, min_std: float = MIN_STD) -> "TranslationStats":
    """Computes the statistics from training-split poses.

    Args:
      poses: (N, 6) [x, y, z, roll, pitch, yaw] or (N, 3) [x, y, z] NumPy
        array, N >= 1; only the translation columns are used.
      min_std: lower bound applied to each axis' std.

    Returns:
      TranslationStats with float32 (3,) mean and std.

    Raises:
      ValueError: if `poses` is not (N, 6) or (N, 3) with N >= 1, or holds
        non-finite translations.
    """
    poses = np.asarray(poses)
    expected = "poses of shape (N, 6) or (N, 3) with N >= 1"
    check_shape(
      poses, (None, {3, 6}), shape_message("TranslationStats.from_poses", expected, poses.shape)
    )
    if poses.shape[0] < 1:  # by hand: chex's shapes cannot bound a size
      raise shape_error("TranslationStats.from_poses", expected, poses.shape)
    # float64 accumulation: KITTI translations reach hundreds of meters.
    t = poses[:, :3].astype(np.float64)
    if not np.all(np.isfinite(t)):
      raise ValueError("TranslationStats.from_poses got non-finite poses")
    mean = t.mean(axis=0)
    std = np.maximum(t.std(axis=0), min_std)
    return cls(mean=mean.astype(np.float32), std=std.astype(np.float32))

  def normalize(self, t: ArrayLike) -> Array:
    """(..., 3) meters -> (..., 3) normalized; see `normalize_translation`."""
    return normalize_translation(t, self.mean, self.std)

  def denormalize(self, t: ArrayLike) -> Array:
    """(..., 3) normalized -> (..., 3) meters; see `denormalize_translation`."""
    return denormalize_translation(t, self.mean, self.std)
