"""Checkpoints with Orbax: the train state, the input iterator's position and the run's
metadata (task, model, translation statistics), together, in ``<workdir>/checkpoints/<step>``.

The iterator's position is captured when ``save`` is called, as JSON: Orbax writes in the
background, and by then the loop has already drawn further batches. Orbax finalizes a step
directory only once every item is written, so a run killed mid-save leaves the previous
step as the latest.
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


def save(mngr: ocp.CheckpointManager, state: TrainState, data_iterator: Any,
         meta: dict[str, Any] | None = None) -> TrainState:
  """Saves ``state``, the position of ``data_iterator`` (a Grain iterator) and ``meta`` (JSON)
  at ``state.step``.

  Returns a device copy of ``state`` to train on: Orbax reads the saved buffers in the
  background, and a train step that donates its input would overwrite them mid-write (on CPU,
  where device buffers are host memory, that corrupts the checkpoint).
  """
  step = int(jax.device_get(state.step))
  position = json.loads(data_iterator.get_state())
  mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                          data=ocp.args.JsonSave(position),
                                          meta=ocp.args.JsonSave(meta or {})), force=True)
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


def read_meta(mngr: ocp.CheckpointManager, step: int | None = None) -> dict[str, Any]:
  """The ``meta`` dict saved with a step (default: the latest)."""
  step = mngr.latest_step() if step is None else step
  return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])


def _abstract(tree: Any, shardings: Any) -> Any:
  return jax.tree_util.tree_map(
      lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree, shardings)


def load_backbone(source: str | pathlib.Path, abstract_state: TrainState, shardings: TrainState
                  ) -> tuple[dict[str, Any], dict[str, Any], int]:
  """Reads only the backbone of the latest checkpoint in workdir ``source``.

  The target's backbone (from ``abstract_state``, placed by ``shardings``) gives the shapes;
  heads, optimizer state and everything else in the checkpoint are not read.

  Returns:
    ({'backbone': params}, {'backbone': batch_stats}, the step it was saved at).

  Raises:
    FileNotFoundError: if ``source`` holds no checkpoint.
    ValueError: if the saved backbone does not match the target's shapes.
  """
  directory = pathlib.Path(source).expanduser().resolve() / "checkpoints"
  mngr = ocp.CheckpointManager(directory) if directory.is_dir() else None
  step = mngr.latest_step() if mngr is not None else None
  if step is None:
    raise FileNotFoundError(f"init_from: no checkpoint in {directory} (give the --workdir of a "
                            "pretext run)")
  target = {"params": {"backbone": _abstract(abstract_state.params["backbone"],
                                             shardings.params["backbone"])},
            "batch_stats": {"backbone": _abstract(abstract_state.batch_stats["backbone"],
                                                  shardings.batch_stats["backbone"])}}
  # Compare shapes from the metadata first: a failed partial restore leaves Orbax's reads
  # dangling, with a wall of tracebacks.
  saved = ocp.CheckpointManager(directory, item_handlers={
      "state": ocp.StandardCheckpointHandler()}).item_metadata(step)["state"]
  saved = getattr(saved, "tree", saved)
  shapes = lambda tree: jax.tree_util.tree_map(lambda x: tuple(x.shape), tree)
  try:
    got = {k: {"backbone": shapes(saved[k]["backbone"])} for k in ("params", "batch_stats")}
  except (KeyError, TypeError):
    raise ValueError(f"init_from: {directory / str(step)} holds no backbone") from None
  if got != shapes(target):
    raise ValueError(f"init_from: the backbone in {directory / str(step)} has other shapes than "
                     "this model's; train and fine-tune with the same model preset")
  restored = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
      item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
      partial_restore=True)))["state"]
  return restored["params"], restored["batch_stats"], step
