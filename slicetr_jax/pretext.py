"""The self-supervised pretext task: shuffle the 4 quadrants of a sliced frame, predict the shuffle.

The S slices form 4 quadrants of S/4 consecutive slices. Label ``l`` in [0, 24)
names ``PERMUTATIONS[l]``, the l-th permutation of (0, 1, 2, 3) in lexicographic
order (label 0 is the identity), and shuffling puts input quadrant
``PERMUTATIONS[l][j]`` at position j.
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from slicetr_jax import geometry
from slicetr_jax._arrays import check_shape, check_type, shape_message

NUM_QUADRANTS = 4
PERMUTATIONS = np.array(list(itertools.permutations(range(NUM_QUADRANTS))), np.int32)  # (24, 4)
NUM_PERMUTATIONS = len(PERMUTATIONS)
# INVERSE_PERMUTATIONS[l] undoes PERMUTATIONS[l]; INVERSE_LABELS[l] is its label.
INVERSE_PERMUTATIONS = np.argsort(PERMUTATIONS, axis=1).astype(np.int32)
INVERSE_LABELS = np.array(
  [int(np.flatnonzero((PERMUTATIONS == inv).all(axis=1))[0]) for inv in INVERSE_PERMUTATIONS],
  np.int32,
)


def _check_labels(label) -> jax.Array | np.ndarray:
  if not isinstance(label, jax.Array):  # host values stay on the host: jnp.asarray compiles
    label = np.asarray(label)
  check_type(
    label,
    int,
    f"labels must be integers in [0, {NUM_PERMUTATIONS}), got dtype {label.dtype}",
    error=ValueError,
  )
  if not isinstance(label, jax.core.Tracer):  # concrete: check the range now, not silently clip
    value = np.asarray(label)
    if value.size and (value.min() < 0 or value.max() >= NUM_PERMUTATIONS):
      raise ValueError(
        f"labels must be in [0, {NUM_PERMUTATIONS}), got values {value.min()}..{value.max()}"
      )
  return label


def _permute_quadrants(slices: jax.Array, label: jax.Array, inverse: bool) -> jax.Array:
  # The labels' range is checked here, outside jit, while they are still concrete.
  return _take_quadrants(slices, _check_labels(label), inverse)


@functools.partial(jax.jit, static_argnames="inverse")
def _take_quadrants(slices: jax.Array, label: jax.Array, inverse: bool) -> jax.Array:
  table = INVERSE_PERMUTATIONS if inverse else PERMUTATIONS
  label = label.astype(jnp.int32)
  axis = label.ndim  # slices = label.shape + (S, ...)
  check_shape(
    slices,
    (*label.shape, None, ...),
    f"slices must have shape label.shape + (S, ...) = {tuple(label.shape)} + "
    f"(S, ...); got {tuple(slices.shape)}",
  )
  S = slices.shape[axis]
  if S % NUM_QUADRANTS:
    raise ValueError(f"the slice axis (axis {axis}, size {S}) must be divisible by {NUM_QUADRANTS}")
  q = S // NUM_QUADRANTS
  position = np.arange(S)
  quadrant_at = jnp.asarray(table)[label]  # label.shape + (4,)
  source = quadrant_at[..., position // q] * q + position % q  # label.shape + (S,)
  source = source.reshape(source.shape + (1,) * (slices.ndim - axis - 1))
  return jnp.take_along_axis(slices, source, axis=axis)


def shuffle_quadrants(slices: jax.Array, label: jax.Array) -> jax.Array:
  """Reorders quadrants: output quadrant j is input quadrant ``PERMUTATIONS[label][j]``.

  Args:
    slices: label.shape + (S, ...), e.g. (S, D, 3) with a scalar label, or
      (B, S, D, 3) with labels (B,). S must be divisible by 4.
    label: int array in [0, 24), any batch shape.

  Returns:
    The shuffled slices, same shape and dtype.
  """
  return _permute_quadrants(slices, label, inverse=False)


def unshuffle_quadrants(shuffled: jax.Array, label: jax.Array) -> jax.Array:
  """The inverse of :func:`shuffle_quadrants` for the same label. Shapes as there."""
  return _permute_quadrants(shuffled, label, inverse=True)


def sample_labels(key: jax.Array, batch: int) -> jax.Array:
  """(batch,) int32 labels, uniform over the 24 permutations."""
  return jax.random.randint(key, (batch,), 0, NUM_PERMUTATIONS, dtype=jnp.int32)


def make_pretext_batch(key: jax.Array, slices: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Draws one label per frame and shuffles each frame's quadrants by it.

  Args:
    key: PRNG key.
    slices: (B, S, ...) sliced frames, e.g. (B, S, D, 3).

  Returns:
    shuffled: (B, S, ...) and labels: (B,) int32, the classification targets.
  """
  slices = jnp.asarray(slices)
  check_shape(
    slices,
    (None, None, ...),
    shape_message("make_pretext_batch", "slices of shape (B, S, ...)", slices.shape),
  )
  labels = sample_labels(key, slices.shape[0])
  return shuffle_quadrants(slices, labels), labels


def random_yaw(
  key: jax.Array, points: jax.Array, max_angle: float = np.pi / 8
) -> tuple[jax.Array, jax.Array]:
  """Rotates each frame about z by its own angle, uniform in [-max_angle, max_angle).

  An augmentation before slicing. Keep ``max_angle`` well under 45° for the pretext task: a
  uniform full turn makes the 4 cyclic quadrant labels indistinguishable (docs/pretext.md).

  Args:
    key: PRNG key.
    points: (B, N, C >= 3) frames; columns past xyz (intensity) are kept.
    max_angle: the largest rotation, radians.

  Returns:
    rotated points (B, N, C) and the angles (B,) in radians.
  """
  angles = jax.random.uniform(key, (points.shape[0],), jnp.float32, -max_angle, max_angle)
  return geometry.rotate_z(points, angles), angles
