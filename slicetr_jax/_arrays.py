"""Input coercion and the shape and dtype checks shared by the pure-function modules.

The checks are chex's (``chex.assert_shape``, ``chex.assert_type``): static, so under ``jit``
they run once at trace time and cost nothing per step. Their error messages are ours: chex
names an input by position ("input 0 has shape ..."), which tells a user of a three-argument
function nothing, so every check takes the message to raise instead, naming the function, the
argument and the shape expected. ``chex.disable_asserts()`` turns them off like any chex check.
"""

from collections.abc import Sequence
from typing import Any

import chex
import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

# chex's shape notation: an int, None (any size), a set of allowed sizes, or ``...`` (any
# number of leading dimensions).
ShapeSpec = Sequence[Any]


def as_float(x: ArrayLike) -> jax.Array:
  """``x`` as a float32/float64 array: ints would truncate, f16/bf16 are too coarse for geometry."""
  x = jnp.asarray(x)
  if x.dtype in (jnp.float32, jnp.float64):
    return x
  return x.astype(jnp.float32)


def shape_message(fn: str, expected: str, got: Sequence[int]) -> str:
  """The text of every shape error: who, what was expected, what came."""
  return f"{fn} expects {expected}, got shape {tuple(got)}"


def shape_error(fn: str, expected: str, got: Sequence[int]) -> ValueError:
  """The ValueError for a bad shape, for the checks chex cannot express (e.g. C >= 3)."""
  return ValueError(shape_message(fn, expected, got))


def check_shape(x: chex.Array, expected: ShapeSpec, message: str) -> None:
  """``chex.assert_shape(x, expected)``, raising ``ValueError(message)`` when it fails.

  Args:
    x: the array to check (jax, NumPy or a tracer: only its static shape is read).
    expected: the shape in chex's notation, e.g. ``(..., 4, 4)`` or ``(None, {3, 4})``.
    message: the error text, usually ``shape_message(fn, "pose of shape (..., 6)", x.shape)``.
  """
  try:
    chex.assert_shape(x, expected)
  except AssertionError:
    raise ValueError(message) from None


def check_type(
  x: chex.Array, expected: Any, message: str, error: type[Exception] = TypeError
) -> None:
  """``chex.assert_type(x, expected)`` (``int``: any integer dtype), raising ``error(message)``."""
  try:
    chex.assert_type(x, expected)
  except AssertionError:
    raise error(message) from None
