"""Checkpoints with Orbax: the train state and the input iterator's position, together.

The iterator's position is captured when ``save`` is called, as JSON: Orbax writes in the
background, and by then the loop has already drawn further batches.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import jax
import orbax.checkpoint as ocp

from slicetr_jax.training.state import TrainState


def manager(workdir: str | pathlib.Path, keep: int = 3) -> ocp.CheckpointManager:
  """A CheckpointManager in ``<workdir>/checkpoints`` keeping the last ``keep`` steps."""
  directory = pathlib.Path(workdir).expanduser().resolve() / "checkpoints"
  return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(
      max_to_keep=keep, create=True))


def save(mngr: ocp.CheckpointManager, state: TrainState, data_iterator: Any) -> TrainState:
  """Saves ``state`` and the position of ``data_iterator`` (a Grain iterator) at ``state.step``.

  Returns a device copy of ``state`` to train on: Orbax reads the saved buffers in the
  background, and a train step that donates its input would overwrite them mid-write (on CPU,
  where device buffers are host memory, that corrupts the checkpoint).
  """
  step = int(jax.device_get(state.step))
  position = json.loads(data_iterator.get_state())
  mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                          data=ocp.args.JsonSave(position)), force=True)
  return jax.tree_util.tree_map(lambda x: x.copy(), state)


def restore(mngr: ocp.CheckpointManager, abstract_state: TrainState, shardings: TrainState,
            data_iterator: Any, step: int | None = None) -> TrainState:
  """Restores onto ``shardings`` (any mesh) and moves ``data_iterator`` to the saved position."""
  step = mngr.latest_step() if step is None else step
  target = jax.tree_util.tree_map(
      lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract_state, shardings)
  restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                        data=ocp.args.JsonRestore()))
  data_iterator.set_state(json.dumps(restored["data"]).encode())
  return restored["state"]
