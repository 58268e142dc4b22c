"""The Grain input pipeline: static shapes, pad/subsample, shuffling, process shards, resume."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicetr_jax.data.pipeline import PipelineConfig, make_loader, pad_or_subsample


class FrameSource:
  """An in-memory random-access source of frames with 0..~300 rows, like tfds.data_source."""

  def __init__(self, n: int):
    self.n = n

  def __len__(self):
    return self.n

  def __repr__(self):  # Grain checks a restored state against repr(source)
    return f"FrameSource({self.n})"

  def __getitem__(self, i):
    rows = (i * 37) % 300
    points = np.full((rows, 4), i, np.float32)
    points[:, 0] = np.arange(rows)  # row order is visible in column 0
    return {"points": points, "pose": np.full(6, i, np.float32), "frame_id": np.int64(i)}


def ids(batches):
  return [int(i) for b in batches for i in b["frame_id"]]


def test_batches_have_static_shapes_and_masks():
  loader = make_loader(
    FrameSource(20),
    PipelineConfig(batch_size=4, max_points=128, num_epochs=1, shard_index=0, shard_count=1),
  )
  batches = list(loader)
  assert len(batches) == 5
  for b in batches:
    assert b["points"].shape == (4, 128, 4) and b["points"].dtype == np.float32
    assert b["valid"].shape == (4, 128) and b["valid"].dtype == bool
    assert b["pose"].shape == (4, 6)
    for points, valid, i in zip(b["points"], b["valid"], b["frame_id"]):
      rows = (int(i) * 37) % 300
      assert valid.sum() == min(rows, 128)
      assert not points[~valid].any()  # padding is zeros
      np.testing.assert_array_equal(points[valid][:, 1], i)


@settings(max_examples=50, deadline=None)
@given(n=st.integers(0, 400), max_points=st.integers(1, 200), seed=st.integers(0, 2**31))
def test_pad_or_subsample(n, max_points, seed):
  points = np.arange(n * 3, dtype=np.float32).reshape(n, 3)
  for rng in (None, np.random.default_rng(seed)):
    out, valid = pad_or_subsample(points, max_points, rng)
    assert out.shape == (max_points, 3) and valid.shape == (max_points,)
    kept = out[valid]
    assert len(kept) == min(n, max_points)
    # A subset of the input rows, in input order, never repeated.
    rows = kept[:, 0] / 3
    assert np.all(np.diff(rows) > 0) and np.all(np.isin(kept, points))


def test_zero_row_frame_is_all_padding():
  out, valid = pad_or_subsample(np.zeros((0, 4)), 16)
  assert out.shape == (16, 4) and not valid.any()
  with pytest.raises(ValueError, match=r"\(N, C\)"):
    pad_or_subsample(np.zeros(5), 16)


def test_shuffle_is_seeded_and_covers_each_record_once_per_epoch():
  run = lambda seed: ids(
    make_loader(
      FrameSource(24),
      PipelineConfig(
        batch_size=4, max_points=32, seed=seed, num_epochs=2, shard_index=0, shard_count=1
      ),
    )
  )
  a, b, c = run(0), run(0), run(1)
  assert a == b and a != c
  assert sorted(a[:24]) == list(range(24)) and sorted(a[24:]) == list(range(24))
  assert a[:24] != a[24:]  # reshuffled each epoch
  ordered = ids(
    make_loader(
      FrameSource(8),
      PipelineConfig(
        batch_size=2, max_points=8, shuffle=False, num_epochs=1, shard_index=0, shard_count=1
      ),
    )
  )
  assert ordered == list(range(8))


def test_subsampling_is_deterministic_per_seed():
  config = PipelineConfig(batch_size=2, max_points=50, num_epochs=1, shard_index=0, shard_count=1)
  a = [b["points"] for b in make_loader(FrameSource(10), config)]
  b = [b["points"] for b in make_loader(FrameSource(10), config)]
  for x, y in zip(a, b):
    np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("records, count", [(24, 3), (25, 4), (7, 2)])
def test_process_shards_partition_the_records(records, count):
  shards = [
    ids(
      make_loader(
        FrameSource(records),
        PipelineConfig(batch_size=1, max_points=8, num_epochs=1, shard_index=i, shard_count=count),
      )
    )
    for i in range(count)
  ]
  seen = [i for s in shards for i in s]
  assert len(seen) == len(set(seen))  # no example twice
  assert len({len(s) for s in shards}) == 1  # equal work per process: lock-step hosts
  assert len(seen) == records - records % count  # only the uneven tail is dropped
  with pytest.raises(ValueError, match="shard_index"):
    PipelineConfig(batch_size=1, max_points=8, shard_index=3, shard_count=3)


def test_resume_continues_on_the_exact_next_batch():
  config = PipelineConfig(batch_size=3, max_points=64, seed=5, shard_index=0, shard_count=1)
  it = iter(make_loader(FrameSource(17), config))
  for _ in range(7):  # past the first epoch boundary
    next(it)
  state = it.get_state()
  want = [next(it) for _ in range(4)]
  resumed = iter(make_loader(FrameSource(17), config))
  resumed.set_state(state)
  for w in want:
    got = next(resumed)
    np.testing.assert_array_equal(got["frame_id"], w["frame_id"])
    np.testing.assert_array_equal(got["points"], w["points"])


def test_bad_config_raises():
  with pytest.raises(ValueError, match="PipelineConfig.batch_size"):
    PipelineConfig(batch_size=0, max_points=8)
  with pytest.raises(ValueError, match="PipelineConfig.max_points"):
    PipelineConfig(batch_size=2, max_points=-1)
  with pytest.raises(ValueError, match="no records"):
    make_loader(FrameSource(0), PipelineConfig(batch_size=1, max_points=8))
