"""Input coercion and shape errors shared by the pure-function modules."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike


def as_float(x: ArrayLike) -> jax.Array:
  """``x`` as a float32/float64 array: ints would truncate, f16/bf16 are too coarse for geometry."""
  x = jnp.asarray(x)
  if x.dtype in (jnp.float32, jnp.float64):
    return x
  return x.astype(jnp.float32)


def shape_error(fn: str, expected: str, got: Sequence[int]) -> ValueError:
  """The ValueError every public function raises for a bad shape: who, what was expected, what came."""
  return ValueError(f"{fn} expects {expected}, got shape {tuple(got)}")
