"""The slicer's CPU sort as an XLA FFI custom call (``sort_kernel.cc``, built by ``pip install``).

The slicer sorts one packed uint32 key per row (:mod:`slicetr_jax.slicing`). On XLA's CPU
backend ``lax.sort`` is a comparator sort about 10x slower than NumPy's, and NumPy's sort
through ``jax.pure_callback`` pays a host round trip. The kernel sorts the keys inside the
compiled program with a counting sort on their cell bits (the row bits are already in order),
frames split over the cores: ``docs/slicing.md`` has the figures.

The kernel is optional: where the extension was not built (no C++ compiler at install time),
:func:`available` is False and ``SliceConfig(sort="auto")`` sorts on the host as before.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util

import jax
import jax.numpy as jnp

from slicetr_jax._arrays import check_shape

TARGET = "slicetr_sort_u32"
_MODULE = "slicetr_jax._sort_kernel"


@functools.cache
def available() -> bool:
  """Whether the built kernel loads and is registered with XLA's CPU backend."""
  spec = importlib.util.find_spec(_MODULE)
  if spec is None or not spec.origin:
    return False
  try:
    library = ctypes.CDLL(spec.origin)
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(library.SlicetrSortU32), platform="cpu")
  except (OSError, AttributeError):
    return False
  return True


def sort_and_search(keys: jax.Array, bounds: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Sorts uint32 keys ascending along the last axis and finds where bounds fall in them.

  Args:
    keys: (..., N) uint32. Keys whose low ``bit_length(N - 1)`` bits are their own position
      (or that are all ones), as the slicer packs them, take the O(N) path; any other row
      is sorted by ``std::sort``, so the result is the sorted keys either way.
    bounds: (..., M) uint32, sorted, with the leading axes of ``keys``.

  Returns:
    sorted: (..., N) uint32, ascending along the last axis.
    positions: (..., M) int32, ``searchsorted(sorted, bounds, side="left")`` per row.

  Raises:
    RuntimeError: where the kernel is not :func:`available`.
  """
  if not available():
    raise RuntimeError(
      f"{_MODULE} was not built (no C++ compiler at install time?); "
      "reinstall with one, or use SliceConfig(sort='host')"
    )
  check_shape(
    bounds,
    keys.shape[:-1] + (None,),
    f"sort_and_search: bounds must have shape {keys.shape[:-1]} + (M,), got {bounds.shape}",
  )
  # broadcast_all: a vmapped call reaches the kernel once, with (B, N) keys and (B, M) bounds.
  return jax.ffi.ffi_call(
    TARGET,
    (jax.ShapeDtypeStruct(keys.shape, jnp.uint32), jax.ShapeDtypeStruct(bounds.shape, jnp.int32)),
    vmap_method="broadcast_all",
  )(keys.astype(jnp.uint32), bounds.astype(jnp.uint32))
