"""Checkpoints with Orbax: the train state, the input iterator's position and the run's
metadata (task, model, translation statistics, the resolved config), together, in
``<workdir>/checkpoints/<step>``.

The iterator's position goes through Grain's Orbax handler (``grain.checkpoint``): every
process writes its own ``data/process_<i>-of-<n>.json``, where Orbax's JSON handler writes
from process 0 only. It is read when ``save`` is called, not later: Orbax writes in the
background while the loop draws further batches. Orbax finalizes a step directory only once
every item is written, so a run killed mid-save leaves the previous step as the latest.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

import grain
import jax
import orbax.checkpoint as ocp

from slicetr_jax.training.state import TrainState

# Where checkpoints before Grain's handler kept the position: Orbax's JSON item ``data``
# (process 0's only).
_LEGACY_POSITION = "metadata"


class _Position:
  """A position as Grain's handler takes it: the ``get_state()`` bytes read when ``save`` was
  called, kept as they are (the handler would re-encode a Grain DatasetIterator's state as
  JSON); ``set_state`` moves the iterator on restore, and the handler's ``start_prefetch`` is
  left to the first ``next``, so iterators without one (and the prefetch thread) start as before.
  """

  def __init__(self, iterator: Any, state: bytes | None = None):
    self._iterator, self._state = iterator, state

  def get_state(self) -> bytes:
    return self._state

  def set_state(self, state: bytes) -> None:
    self._iterator.set_state(state)

  def start_prefetch(self) -> None:
    pass


def manager(workdir: str | pathlib.Path, keep: int = 3) -> ocp.CheckpointManager:
  """A CheckpointManager in ``<workdir>/checkpoints`` keeping the last ``keep`` steps."""
  directory = pathlib.Path(workdir).expanduser().resolve() / "checkpoints"
  return ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(
      max_to_keep=keep, create=True))


def save(mngr: ocp.CheckpointManager, state: TrainState, data_iterator: Any,
         meta: dict[str, Any] | None = None) -> TrainState:
  """Saves ``state``, the position of ``data_iterator`` and ``meta`` at ``state.step``.

  Args:
    mngr: from :func:`manager`.
    state: the train state.
    data_iterator: a Grain DataLoader iterator or a ``prefetch.Prefetcher``: anything with
      ``get_state() -> bytes`` (each process saves its own).
    meta: a JSON dict, nested dicts and lists included (a config as ``ConfigDict.to_dict()``);
      :func:`read_meta` gives it back as JSON would (tuples as lists).

  Returns:
    A device copy of ``state`` to train on: Orbax reads the saved buffers in the background,
    and a train step that donates its input would overwrite them mid-write (on CPU, where
    device buffers are host memory, that corrupts the checkpoint).

  Raises:
    TypeError: ``meta`` holds something JSON cannot write (here, not later in Orbax's thread).
  """
  step = int(jax.device_get(state.step))
  meta = json.loads(json.dumps(meta or {}))
  position = _Position(data_iterator, data_iterator.get_state())
  mngr.save(step, args=ocp.args.Composite(
      state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(position),
      meta=ocp.args.JsonSave(meta)), force=True)
  return jax.tree_util.tree_map(lambda x: x.copy(), state)


def restore(mngr: ocp.CheckpointManager, abstract_state: TrainState, shardings: TrainState,
            data_iterator: Any, step: int | None = None) -> TrainState:
  """Restores onto ``shardings`` (any mesh) and moves ``data_iterator`` to the saved position
  (``set_state(bytes)``; this process's own).

  Checkpoints written before Grain's handler hold process 0's position only: they resume
  one-process runs (on another process Grain refuses the position of another shard).
  """
  step = mngr.latest_step() if step is None else step
  target = _abstract(abstract_state, shardings)
  legacy = mngr.directory / str(step) / "data" / _LEGACY_POSITION
  if legacy.exists():
    data_iterator.set_state(legacy.read_text().encode())
    items = ocp.args.Composite(state=ocp.args.StandardRestore(target))
  else:
    items = ocp.args.Composite(state=ocp.args.StandardRestore(target),
                               data=grain.checkpoint.CheckpointRestore(_Position(data_iterator)))
  return mngr.restore(step, args=items)["state"]


def read_meta(mngr: ocp.CheckpointManager, step: int | None = None) -> dict[str, Any]:
  """The ``meta`` dict saved with a step (default: the latest)."""
  step = mngr.latest_step() if step is None else step
  return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])


def _abstract(tree: Any, shardings: Any) -> Any:
  return jax.tree_util.tree_map(
      lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree, shardings)


def find(source: str | pathlib.Path, what: str = "checkpoint", step: int | None = None
         ) -> tuple[pathlib.Path, ocp.CheckpointManager, int]:
  """(directory, manager, step) of workdir ``source``'s checkpoints, read-only; ``step`` None
  is the latest. ``what`` starts the error message (FileNotFoundError) when there is none."""
  directory = pathlib.Path(source).expanduser().resolve() / "checkpoints"
  mngr = ocp.CheckpointManager(directory) if directory.is_dir() else None
  steps = mngr.all_steps() if mngr is not None else []
  if not steps:
    raise FileNotFoundError(f"{what}: no checkpoint in {directory}")
  if step is None:
    step = mngr.latest_step()
  elif step not in steps:
    raise FileNotFoundError(f"{what}: no step {step} in {directory}; it holds steps "
                            f"{', '.join(map(str, sorted(steps)))}")
  return directory, mngr, step


def saved_shapes(source: str | pathlib.Path, step: int | None = None) -> dict[str, Any]:
  """The shape of every array of a checkpoint's state (from its metadata; reads no arrays)."""
  directory, _, step = find(source, "checkpoint", step)
  return _saved_shapes(directory, step)


def _saved_shapes(directory: pathlib.Path, step: int) -> dict[str, Any]:
  # A handler for every item, or Orbax warns about the ones it was not given.
  saved = ocp.CheckpointManager(directory, item_handlers={
      "state": ocp.StandardCheckpointHandler(), "data": grain.checkpoint.CheckpointHandler(),
      "meta": ocp.JsonCheckpointHandler()}).item_metadata(step)["state"]
  saved = getattr(saved, "tree", saved)
  return _shapes(dict(saved))


def _shapes(tree: Any) -> Any:
  return jax.tree_util.tree_map(lambda x: tuple(x.shape), tree)


def _partial_restore(directory: pathlib.Path, mngr: ocp.CheckpointManager, step: int,
                     target: Any, what: str, holds: str, fix: str) -> Any:
  # Compare shapes from the metadata first: a failed partial restore leaves Orbax's reads
  # dangling, with a wall of tracebacks.
  want = _shapes(target)
  try:
    got = _select(_saved_shapes(directory, step), want)
  except (KeyError, TypeError):
    raise ValueError(f"{what}: {directory / str(step)} does not hold {holds}; {fix}") from None
  if got != want:
    raise ValueError(f"{what}: the arrays in {directory / str(step)} have other shapes than "
                     f"this model's; {fix}")
  return mngr.restore(step, args=ocp.args.Composite(state=ocp.args.PyTreeRestore(
      item=target, restore_args=ocp.checkpoint_utils.construct_restore_args(target),
      partial_restore=True)))["state"]


def _select(saved: Any, like: Any) -> Any:
  """The subtree of ``saved`` with the keys of ``like`` (KeyError where one is missing)."""
  if isinstance(like, dict):
    return {k: _select(saved[k], v) for k, v in like.items()}
  return saved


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
  try:
    directory, mngr, step = find(source, "init_from")
  except FileNotFoundError as e:
    raise FileNotFoundError(f"{e} (give the --workdir of a pretext run)") from None
  target = {"params": {"backbone": _abstract(abstract_state.params["backbone"],
                                             shardings.params["backbone"])},
            "batch_stats": {"backbone": _abstract(abstract_state.batch_stats["backbone"],
                                                  shardings.batch_stats["backbone"])}}
  restored = _partial_restore(directory, mngr, step, target, "init_from", "a backbone",
                              "train and fine-tune with the same model preset")
  return restored["params"], restored["batch_stats"], step


def load_variables(source: str | pathlib.Path, abstract_variables: Any, shardings: Any = None,
                   step: int | None = None) -> tuple[dict[str, Any], int]:
  """Reads only ``{'params', 'batch_stats'}`` of a workdir's checkpoint (default: the latest),
  for inference: the optimizer state is not read.

  Args:
    source: a ``--workdir`` of train.py.
    abstract_variables: the model's variables as ``jax.ShapeDtypeStruct`` leaves
      (``slicetr_jax.model.abstract_variables``).
    shardings: a matching tree of shardings; None puts everything on the first device.
    step: a saved step; None is the latest.

  Returns:
    (variables, the step read).

  Raises:
    FileNotFoundError: no checkpoint (or no such step) in ``source``.
    ValueError: the checkpoint's arrays do not match the model's shapes.
  """
  directory, mngr, step = find(source, "checkpoint", step)
  abstract = {k: abstract_variables.get(k, {}) for k in ("params", "batch_stats")}
  if shardings is None:
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shardings = jax.tree_util.tree_map(lambda _: device, abstract)
  target = _abstract(abstract, {k: shardings.get(k, {}) for k in abstract})
  restored = _partial_restore(directory, mngr, step, target, "checkpoint",
                              "this model's variables",
                              "give the recipe (--config) the run was trained with")
  return restored, step
