"""Initial values drawn by one small program per (initializer, shape), not one large one.

Flax derives a key per parameter (a threefry ``fold_in`` of the root key) and calls each
initializer on its key, so a jitted init holds two threefry loops per kernel. The tiny preset's
135 kernels made a 65,000-line HLO that took 12 s to compile, as long as its train step
(docs/performance.md). For a concrete root key, :func:`initialize` instead

1. traces the flax init abstractly with the fold_ins run at once (one small compiled program
   serves them all), while each initializer wrapped by :func:`deferred` records its key and
   returns a placeholder;
2. draws every recorded value with a jitted program per (initializer, shape, dtype, sharding),
   cached: the tiny preset's 135 kernels need 14, and its three heads share the backbone's.

Each key draws the same bits as in flax's own init, and every value is the same
(``tests/test_model.py`` compares them all), so seeds and checkpoints mean what they meant.
Under a trace (``jax.jit(model.init)``, ``jax.eval_shape``), the key is not concrete and the
flax init runs as it is.
"""

from __future__ import annotations

import contextvars
import functools
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

Initializer = Callable[..., jax.Array]

# The calls recorded by the running `initialize` trace, and how it makes a placeholder.
_state: contextvars.ContextVar[tuple[list, Callable] | None] = contextvars.ContextVar(
  "deferred_inits", default=None
)


def deferred(init: Initializer) -> Initializer:
  """``init`` (key, shape, dtype) -> array, recorded for a later draw when called under
  :func:`initialize`, and drawn at once otherwise."""

  def draw(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
    state = _state.get()
    if state is None:
      return init(key, shape, dtype)
    calls, placeholder = state
    shape, dtype = tuple(shape), jnp.dtype(dtype)
    value = placeholder(shape, dtype)  # a fresh object: its identity marks the call
    calls.append((value, key, init, shape, dtype))
    return value

  return draw


@functools.lru_cache(maxsize=None)
def _drawer(init: Initializer, shape: tuple[int, ...], dtype: jnp.dtype, sharding) -> Callable:
  return jax.jit(lambda key: init(key, shape, dtype), out_shardings=sharding)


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
      each value is created in its sharding, with no full copy on one device first.
  """
  if isinstance(key, jax.core.Tracer):
    return init_fn(key, jnp.zeros(sample.shape, sample.dtype))
  out: dict[str, Any] = {}

  def trace(x, zero):
    calls: list = []
    token = _state.set((calls, lambda shape, dtype: jnp.broadcast_to(zero.astype(dtype), shape)))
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
      values.append(_drawer(init, shape, dtype, sharding)(call_key))
  return jax.tree_util.tree_unflatten(out["treedef"], values)
