"""The prefetching iterator of train.py (Grain's thread): order, the saved position, errors;
and that position in a checkpoint."""

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from slicetr_jax.training import checkpoint
from slicetr_jax.training.prefetch import Prefetcher
from slicetr_jax.training.state import TrainState


class Counter:
  """A resumable iterator like Grain's: get_state/set_state as JSON bytes."""

  def __init__(self, stop=None, fail_at=None):
    self.i, self.stop, self.fail_at = 0, stop, fail_at

  def __next__(self):
    if self.i == self.fail_at:
      raise OSError(f"cannot read record {self.i}")
    if self.i == self.stop:
      raise StopIteration
    self.i += 1
    return self.i - 1

  def get_state(self):
    return json.dumps({"i": self.i}).encode()

  def set_state(self, state):
    self.i = json.loads(state)["i"]


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_batches_come_in_order_and_the_state_is_the_consumed_one(depth):
  p = Prefetcher(Counter(), lambda x: 10 * x, depth=depth)
  assert [next(p) for _ in range(5)] == [0, 10, 20, 30, 40]
  # However far ahead the thread has read, the position is after the 5th batch.
  assert json.loads(p.get_state()) == {"i": 5}
  resumed = Prefetcher(Counter(), lambda x: 10 * x, depth=depth)
  resumed.set_state(p.get_state())
  assert next(resumed) == 50
  p.close()
  resumed.close()


def test_errors_and_the_end_reach_the_consumer():
  p = Prefetcher(Counter(fail_at=2), lambda x: x, depth=2)
  assert [next(p), next(p)] == [0, 1]
  with pytest.raises(OSError, match="record 2"):
    next(p)
  p = Prefetcher(Counter(stop=1), lambda x: x, depth=2)
  assert list(p) == [0]


def test_set_state_after_prefetching_started_reads_on_from_there():
  p = Prefetcher(Counter(), lambda x: x, depth=2)
  assert [next(p), next(p)] == [0, 1]  # the thread has read ahead
  p.set_state(b'{"i": 7}')
  assert [next(p), next(p)] == [7, 8] and json.loads(p.get_state()) == {"i": 9}
  p.close()
  with pytest.raises(ValueError, match="depth"):
    Prefetcher(Counter(), lambda x: x, depth=-1)


# --- The position in a checkpoint (training/checkpoint.py, Grain's Orbax handler) ------------


class SlowCounter(Counter):
  """Reads its position 0.3 s late: a handler running after ``save`` returned would see the
  batches the loop drew meanwhile."""

  def get_state(self):
    time.sleep(0.3)
    return super().get_state()


def _state(step: int) -> TrainState:
  return TrainState(
    step=jnp.int32(step),
    params={"w": jnp.arange(3.0)},
    batch_stats={},
    opt_state={},
    rng=jax.random.key_data(jax.random.key(0)),
  )


def _restore(mngr, iterator, step=None):
  state = _state(0)
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  return checkpoint.restore(
    mngr, state, jax.tree_util.tree_map(lambda _: device, state), iterator, step
  )


def test_the_saved_position_is_the_one_at_save_time(tmp_path):
  mngr = checkpoint.manager(tmp_path)
  p = Prefetcher(SlowCounter(), lambda x: x, depth=0)
  assert [next(p) for _ in range(3)] == [0, 1, 2]
  checkpoint.save(mngr, _state(3), p, {})
  assert [next(p), next(p)] == [3, 4]  # while Orbax writes in the background
  mngr.wait_until_finished()
  assert json.loads((tmp_path / "checkpoints/3/data/process_0-of-1.json").read_text()) == {"i": 3}
  assert checkpoint.saved_shapes(tmp_path)["params"] == {"w": (3,)}
  for depth in (0, 2):
    resumed = Prefetcher(Counter(), lambda x: x, depth=depth)
    assert int(_restore(mngr, resumed).step) == 3
    assert next(resumed) == 3
    resumed.close()


def test_meta_keeps_a_nested_config_and_refuses_what_json_cannot_write(tmp_path):
  mngr = checkpoint.manager(tmp_path)
  meta = {
    "task": "pretext",
    "config": {"mesh": {"data": -1, "rules": (("heads", "model"),)}, "init_from": None, "lr": 1e-3},
  }
  checkpoint.save(mngr, _state(1), Counter(), meta)
  mngr.wait_until_finished()
  assert checkpoint.read_meta(mngr) == json.loads(json.dumps(meta))  # tuples come back as lists
  with pytest.raises(TypeError, match="float32"):
    checkpoint.save(mngr, _state(2), Counter(), {"lr": np.float32(1e-3)})
  assert mngr.all_steps() == [1]


def test_a_checkpoint_from_before_grain_s_handler_still_resumes(tmp_path):
  mngr = checkpoint.manager(tmp_path)
  old = Counter()
  for _ in range(4):
    next(old)
  # What checkpoint.save wrote until Grain's handler: the position as Orbax JSON item "data".
  mngr.save(
    4,
    args=ocp.args.Composite(
      state=ocp.args.StandardSave(_state(4)),
      data=ocp.args.JsonSave(json.loads(old.get_state())),
      meta=ocp.args.JsonSave({"task": "pretext"}),
    ),
  )
  mngr.wait_until_finished()
  resumed = Prefetcher(Counter(), lambda x: x, depth=2)
  assert int(_restore(checkpoint.manager(tmp_path), resumed).step) == 4
  assert next(resumed) == 4
  resumed.close()
  assert checkpoint.saved_shapes(tmp_path)["params"] == {"w": (3,)}
