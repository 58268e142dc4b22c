"""Initial values drawn by a few small shared programs, not one large one.

Flax derives a key per parameter (a threefry ``fold_in`` of the root key) and calls each
initializer on its key, so a jitted init holds two threefry loops per kernel. The tiny preset's
135 kernels made a 65,000-line HLO that took 12 s to compile, as long as its train step
(docs/performance.md). For a concrete root key, :func:`initialize` instead

1. traces the flax init abstractly with the fold_ins run at once (one small compiled program
   serves them all), while each :class:`Deferred` initializer records its key and returns a
   placeholder;
2. draws every recorded value. The initializers of this module (:func:`lecun_normal`,
   :func:`xavier_uniform`, :func:`normal`) are a standard draw times a factor of the shape;
   their draws share one program per (distribution, dtype, power-of-two size), which draws
   that many values, scaled, and the value is the prefix it needs. Threefry's bits depend only
   on the key and each value's flat index (``jax_threefry_partitionable``, JAX's default), so
   the prefix is the draw of the value's own shape. :func:`constant` values are filled on the
   host. Any other initializer wrapped by :func:`deferred` gets a program per (initializer,
   shape, dtype, sharding).

Each key draws the same bits as in flax's own init, and every value is the same
(``tests/test_model.py`` compares them all), so seeds and checkpoints mean what they meant.
Under a trace (``jax.jit(model.init)``, ``jax.eval_shape``), the key is not concrete and the
flax init runs as it is.
"""

from __future__ import annotations

import abc
import contextvars
import functools
import math
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Initializer = Callable[..., jax.Array]

# The calls recorded by the running `initialize` trace, and how it makes a placeholder.
_state: contextvars.ContextVar[tuple[list, Callable] | None] = contextvars.ContextVar(
  "deferred_inits", default=None
)
# The smallest shared draw: smaller values (biases of a few channels) all share it.
_MIN_DRAW = 1024


class Deferred(abc.ABC):
  """An initializer ``(key, shape, dtype) -> array`` whose value :func:`initialize` draws after
  its trace; outside it, the value is drawn at once (:meth:`at_once`)."""

  def __call__(self, key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
    state = _state.get()
    if state is None:
      return self.at_once(key, shape, dtype)
    calls, placeholder = state
    shape, dtype = tuple(shape), jnp.dtype(dtype)
    value = placeholder(shape, dtype)  # a fresh object: its identity marks the call
    calls.append((value, key, self, shape, dtype))
    return value

  @abc.abstractmethod
  def at_once(self, key: jax.Array, shape, dtype) -> jax.Array:
    """The value, drawn now (or traced): flax's own initializer."""

  def draw(self, key: jax.Array, shape: tuple[int, ...], dtype: jnp.dtype, sharding) -> jax.Array:
    """The value for a concrete ``key``, placed in ``sharding`` (None: the default device)."""
    return _drawer(self.at_once, shape, dtype, sharding)(key)


class _Wrapped(Deferred):
  def __init__(self, init: Initializer):
    self._init = init

  def at_once(self, key, shape, dtype):
    return self._init(key, shape, dtype)

  def draw(self, key, shape, dtype, sharding):
    # Keyed on the wrapped function: every wrapper of one initializer shares its programs.
    return _drawer(self._init, shape, dtype, sharding)(key)


def deferred(init: Initializer) -> Deferred:
  """``init`` (key, shape, dtype) -> array, recorded for a later draw when called under
  :func:`initialize` (by a program of its own per shape), and drawn at once otherwise."""
  return init if isinstance(init, Deferred) else _Wrapped(init)


@functools.lru_cache(maxsize=None)
def _drawer(init: Initializer, shape: tuple[int, ...], dtype: jnp.dtype, sharding) -> Callable:
  return jax.jit(lambda key: init(key, shape, dtype), out_shardings=sharding)


def _shared_draws_are_prefixes(key: jax.Array) -> bool:
  # Only partitionable threefry draws value i from (key, i) alone.
  return bool(jax.config.jax_threefry_partitionable) and (
    str(jax.random.key_impl(key)) == "threefry2x32"
  )


@functools.lru_cache(maxsize=None)
def _shared_draw(distribution: str, size: int, dtype: jnp.dtype, factor: float | None):
  """A jitted ``(key, factor) -> (size,)`` standard draw times ``factor``; with ``factor``
  given here, it is the program's constant, as it is in flax's own init."""
  if distribution == "truncated_normal":
    sample = lambda key: jax.random.truncated_normal(key, -2, 2, (size,), dtype)
  elif distribution == "uniform":
    sample = lambda key: jax.random.uniform(key, (size,), dtype, -1)
  else:
    sample = lambda key: jax.random.normal(key, (size,), dtype)
  if factor is None:
    return jax.jit(lambda key, f: sample(key) * f)
  return jax.jit(lambda key, f: sample(key) * jnp.array(factor, dtype))


class _Scaled(Deferred):
  """flax's ``at_once`` initializer, written as ``distribution(key, shape) * factor(shape)``."""

  def __init__(
    self,
    at_once: Initializer,
    distribution: str,
    factor: Callable[[tuple[int, ...], jnp.dtype], np.ndarray],
    *,
    constant: bool,
    min_rank: int = 0,
  ):
    self._at_once, self.distribution, self._factor = at_once, distribution, factor
    self._min_rank = min_rank  # fans need (in, out): flax's own error for fewer axes
    # A constant factor (normal(stddev)) stays a constant of the program, as in flax's init,
    # where XLA may fold it into the draw's own scaling; a factor after a clip cannot be.
    self._constant = constant

  def at_once(self, key, shape, dtype):
    return self._at_once(key, shape, dtype)

  def draw(self, key, shape, dtype, sharding):
    size = math.prod(shape)
    shared = len(shape) >= self._min_rank and jnp.issubdtype(dtype, jnp.floating)
    if not (shared and _shared_draws_are_prefixes(key)):
      return super().draw(key, shape, dtype, sharding)
    factor = np.asarray(self._factor(shape, dtype), dtype)
    n = max(_MIN_DRAW, 1 << max(size - 1, 0).bit_length())
    program = _shared_draw(self.distribution, n, dtype, float(factor) if self._constant else None)
    values = np.asarray(program(key, factor))[:size].reshape(shape)
    return jax.device_put(values, sharding)


def _variance(scale: float, mode: str, shape: tuple[int, ...], dtype) -> np.ndarray:
  # jax.nn.initializers.variance_scaling's fans, for kernels (..., in, out).
  receptive = math.prod(shape[:-2])
  fan_in, fan_out = shape[-2] * receptive, shape[-1] * receptive
  denominator = {"fan_in": fan_in, "fan_out": fan_out, "fan_avg": (fan_in + fan_out) / 2}[mode]
  return np.asarray(scale / denominator, dtype)


def lecun_normal() -> Deferred:
  """flax's ``nn.initializers.lecun_normal()``: a truncated normal of variance 1 / fan_in."""
  # flax: sqrt(variance) / 0.8796... in the parameter's dtype, the truncated normal's stddev.
  factor = lambda shape, dtype: (
    np.sqrt(_variance(1.0, "fan_in", shape, dtype)) / np.asarray(0.87962566103423978, dtype)
  )
  return _Scaled(
    nn.initializers.lecun_normal(), "truncated_normal", factor, constant=False, min_rank=2
  )


def xavier_uniform() -> Deferred:
  """flax's ``nn.initializers.xavier_uniform()``: uniform of variance 2 / (fan_in + fan_out)."""
  factor = lambda shape, dtype: np.sqrt(
    np.asarray(3, dtype) * _variance(1.0, "fan_avg", shape, dtype)
  )
  return _Scaled(nn.initializers.xavier_uniform(), "uniform", factor, constant=False, min_rank=2)


def normal(stddev: float) -> Deferred:
  """flax's ``nn.initializers.normal(stddev)``."""
  factor = lambda shape, dtype: np.asarray(stddev, dtype)
  return _Scaled(nn.initializers.normal(stddev), "normal", factor, constant=True)


class _Constant(Deferred):
  def __init__(self, value: float):
    self.value = value

  def at_once(self, key, shape, dtype):
    return jnp.full(shape, self.value, dtype)

  def draw(self, key, shape, dtype, sharding):
    return jax.device_put(np.full(shape, self.value, dtype), sharding)  # nothing to compile


def constant(value: float) -> Deferred:
  """flax's ``nn.initializers.constant(value)`` (``zeros_init()``, ``ones_init()``); filled on
  the host."""
  return _Constant(value)


def initialize(
  init_fn: Callable[[jax.Array, jax.Array], Any],
  key: jax.Array,
  sample: jax.ShapeDtypeStruct,
  shardings: Sequence[Any] | None = None,
) -> Any:
  """``init_fn(key, zeros(sample))``, the same variables, with the deferred initializers' values
  drawn by small cached programs when ``key`` is concrete.

  Args:
    init_fn: ``(key, x) -> variables``, a flax ``Module.init`` call.
    key: the root key.
    sample: the abstract input ``x``.
    shardings: optional, one sharding per leaf of the variables (in ``tree_leaves`` order):
      each value is placed in its sharding as it is drawn.
  """
  if isinstance(key, jax.core.Tracer):
    return init_fn(key, jnp.zeros(sample.shape, sample.dtype))
  out: dict[str, Any] = {}

  def trace(x, zero):
    calls: list = []

    def placeholder(shape, dtype):
      # A new tracer per call: a broadcast to its operand's own shape returns the operand.
      z = jnp.broadcast_to(zero.astype(dtype), shape)
      return jax.lax.add(z, z)

    token = _state.set((calls, placeholder))
    try:
      with jax.ensure_compile_time_eval():  # flax's fold_ins of the concrete key run now
        variables = init_fn(key, x)
    finally:
      _state.reset(token)
    leaves, out["treedef"] = jax.tree_util.tree_flatten(variables)
    slot = {id(value): i for i, (value, *_) in enumerate(calls)}
    # Each leaf: (call, None) for a recorded draw, or (None, its value, computed already).
    out["leaves"] = [
      (calls[slot[id(leaf)]][1:], None) if id(leaf) in slot else (None, leaf) for leaf in leaves
    ]

  jax.eval_shape(trace, sample, jax.ShapeDtypeStruct((), jnp.float32))
  layout = out["leaves"]
  if shardings is None:
    shardings = [None] * len(layout)
  if len(shardings) != len(layout):
    raise ValueError(f"initialize: {len(shardings)} shardings for {len(layout)} variables")
  values = []
  for (call, kept), sharding in zip(layout, shardings):
    if call is None:
      if isinstance(kept, jax.core.Tracer):
        raise ValueError(
          "initialize: a variable's initial value depends on the input; wrap "
          "its initializer in batched_init.deferred or give it a constant"
        )
      values.append(kept if sharding is None else jax.device_put(kept, sharding))
    else:
      call_key, init, shape, dtype = call
      values.append(init.draw(call_key, shape, dtype, sharding))
  return jax.tree_util.tree_unflatten(out["treedef"], values)
