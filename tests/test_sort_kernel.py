"""The slicer's CPU sort kernel (slicetr_jax/sort_kernel.cc): the sorted keys and the search
positions equal NumPy's on every path (one counting pass, two passes, std::sort), batched and
not, with and without jit; and slicing falls back to the host sort where it was not built."""

import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicetr_jax import slicing, sort_kernel
from slicetr_jax.slicing import SliceConfig, slice_frames

from scenes import pad, random_frame

CELLS = 36 * 256  # SliceConfig()'s azimuth cells


def packed(rng, n, dropped=0.1):
  """Keys as the slicer packs them: cell << bit_length(n - 1) | row; dropped rows all ones."""
  bits = max(1, (n - 1).bit_length())
  cell = rng.integers(0, min(CELLS, 2 ** (32 - bits) - 1), n).astype(np.uint32)
  keys = (cell << bits) | np.arange(n, dtype=np.uint32)
  return np.where(rng.random(n) < dropped, np.uint32(2**32 - 1), keys)


def expected(keys, bounds):
  order = np.sort(keys, axis=-1)
  if keys.ndim == 1:
    return order, np.searchsorted(order, bounds, side="left")
  return order, np.stack([np.searchsorted(o, b, side="left") for o, b in zip(order, bounds)])


@pytest.fixture(autouse=True, scope="module")
def built():
  if not sort_kernel.available():
    if shutil.which("c++") or shutil.which("g++"):
      pytest.fail(
        "a C++ compiler is here, but slicetr_jax._sort_kernel was not built: "
        "reinstall with pip install -e ."
      )
    pytest.skip("no C++ compiler: the kernel is not built, slicing sorts on the host")


class SortAndSearchTest(chex.TestCase):
  @chex.variants(with_jit=True, without_jit=True)
  def test_every_path_gives_numpys_order_and_positions(self):
    rng = np.random.default_rng(0)
    # 131,072 rows: 15 cell bits, one counting pass; 2,048 rows: 21 bits, two passes;
    # arbitrary keys: std::sort; and the smallest frames.
    cases = [
      packed(rng, 131072),
      packed(rng, 2048),
      packed(rng, 2048, dropped=0.0),
      rng.integers(0, 2**32, 5000, dtype=np.uint32),
      packed(rng, 2),
      packed(rng, 1),
      np.full(7, 2**32 - 1, np.uint32),
    ]
    run = self.variant(sort_kernel.sort_and_search)
    for keys in cases:
      bounds = np.sort(
        np.concatenate(
          [rng.integers(0, 2**32, 30, dtype=np.uint32), keys[:3], [0, 0, 2**32 - 1]]
        ).astype(np.uint32)
      )
      order, positions = run(jnp.asarray(keys), jnp.asarray(bounds))
      want_order, want_positions = expected(keys, bounds)
      chex.assert_shape(positions, bounds.shape)
      assert positions.dtype == jnp.int32 and order.dtype == jnp.uint32
      np.testing.assert_array_equal(order, want_order)
      np.testing.assert_array_equal(positions, want_positions)

  @chex.variants(with_jit=True, without_jit=True)
  def test_a_vmapped_batch_sorts_each_row_on_its_own(self):
    rng = np.random.default_rng(1)
    # Eight rows, so that the kernel splits them over threads; one breaks the packing.
    keys = np.stack(
      [packed(rng, 16384) for _ in range(7)] + [rng.integers(0, 2**32, 16384, dtype=np.uint32)]
    )
    bounds = np.sort(rng.integers(0, 2**32, 37, dtype=np.uint32))
    order, positions = self.variant(jax.vmap(lambda k: sort_kernel.sort_and_search(k, bounds)))(
      jnp.asarray(keys)
    )
    want_order, want_positions = expected(keys, np.broadcast_to(bounds, (8, 37)))
    np.testing.assert_array_equal(order, want_order)
    np.testing.assert_array_equal(positions, want_positions)
    np.testing.assert_array_equal(
      jax.vmap(lambda k: slicing.sort_keys(k, "native"))(jnp.asarray(keys)), want_order
    )


def test_bounds_must_share_the_keys_leading_axes():
  with pytest.raises(ValueError, match="bounds must have shape"):
    sort_kernel.sort_and_search(jnp.zeros((2, 8), jnp.uint32), jnp.zeros((3, 4), jnp.uint32))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 4096))
def test_native_slices_equal_the_xla_sorts(seed, n):
  points, valid = pad(random_frame(seed, n), 4096)
  config = SliceConfig(points_per_slice=64, sort="xla")
  a = jax.jit(slice_frames, static_argnames="config")(points[None], valid[None], config=config)
  b = jax.jit(slice_frames, static_argnames="config")(
    points[None], valid[None], config=SliceConfig(points_per_slice=64, sort="native")
  )
  np.testing.assert_array_equal(a[0], b[0])
  np.testing.assert_array_equal(a[1], b[1])


@pytest.mark.parametrize(
  "n, on_host",
  [(slicing.HOST_SORT_ABOVE + 1, True), (slicing.HOST_SORT_ABOVE, False), (4096, False)],
)
def test_auto_sorts_large_frames_on_the_host_where_the_kernel_is_missing(monkeypatch, n, on_host):
  """Without the kernel: NumPy's sort through a callback above HOST_SORT_ABOVE rows, XLA's sort
  at and below it; the same results either way."""
  rng = np.random.default_rng(2)
  keys, bounds = packed(rng, n), np.arange(0, 2**32 - 1, 2**28, dtype=np.uint32)
  monkeypatch.setattr(sort_kernel, "available", lambda: False)
  lowered = jax.jit(lambda k, b: slicing.sort_and_search(k, b, "auto")).lower(keys, bounds)
  text = lowered.as_text()
  assert sort_kernel.TARGET not in text
  assert ("callback" in text) == on_host and ("stablehlo.sort" in text) != on_host, text[:2000]
  order, positions = lowered.compile()(keys, bounds)
  want_order, want_positions = expected(keys, bounds)
  np.testing.assert_array_equal(order, want_order)
  np.testing.assert_array_equal(positions, want_positions)
  with pytest.raises(RuntimeError, match="was not built"):
    slicing.sort_keys(jnp.asarray(keys), "native")
