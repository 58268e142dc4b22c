"""Checkpoints with Orbax: the train state, the input iterator's position and the run's
metadata (task, model, translation statistics, the resolved config), together, in
``<workdir>/checkpoints/<step>``.

The iterator's position goes through Grain's Orbax handler (``grain.checkpoint``): every
process writes its own ``data/process_<i>-of-<n>.json``, where Orbax's JSON handler writes
from process 0 only. It is read when ``save`` is called, not later: Orbax writes in the
background while the loop draws further batches. Orbax finalizes a step directory only once
every item is written, so a run killed mid-save leaves the previous step as the latest.

A step whose files were damaged afterwards (a truncated copy, a bad disk) raises
:class:`CheckpointError`, naming the step, the file and why. Each step also holds a CRC-32 of
every array (item ``sums``), checked on every read: TensorStore's zstd chunks carry no checksum,
so flipped bits inside a data file could otherwise decode to other numbers without an error.
The same item keeps every array's global shape, which the partial restores compare with their
target before reading: Orbax's own metadata opens each array (1.8 s for the tiny state).
:func:`resume` then tries the next older step, and sets the damaged ones aside in
``<workdir>/checkpoints_damaged/`` (never deleted) so that the run can save those steps again.

Small arrays are saved packed. Orbax spends about 2 ms of CPU on every array it writes or
reads, whatever its size, so the tiny state's 1,458 arrays took ~3 s a save and ~4 s a restore.
Every array under :data:`PACK_BELOW_BYTES` that is replicated (or on one device) is instead
copied into one vector per top-level field and dtype (``state/packed/params/float32``); the
``sums`` item records where each one sits. Larger arrays, which hold nearly all of a big model's
bytes, and sharded ones are saved as themselves under ``state/arrays/<name>``. Steps saved
before this (the state as Orbax's tree of the TrainState) restore as before.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import re
import zlib
from typing import Any, Callable

from absl import logging
from flax.traverse_util import unflatten_dict
import grain
import jax
import numpy as np
import orbax.checkpoint as ocp

from slicetr_jax.training.state import TrainState

# Where checkpoints before Grain's handler kept the position: Orbax's JSON item ``data``
# (process 0's only).
_LEGACY_POSITION = "metadata"
# Where :func:`resume` moves the steps it could not restore, beside ``checkpoints/``.
DAMAGED_DIR = "checkpoints_damaged"
# Replicated arrays smaller than this are saved packed (see above). At ~2 ms an array, Orbax's
# fixed cost is about that of writing 1 MB; the tiny state keeps 6 arrays of its 1,458 apart,
# the paper preset 150 (2.4 GB of its 2.4 GB).
PACK_BELOW_BYTES = 1 << 20


class CheckpointError(ValueError):
  """A saved step that cannot be read. The message names the step, the file and the reason.

  Attributes:
    step: the step.
    path: the file (or item folder) that failed.
    reason: what was wrong with it, one line.
  """

  def __init__(
    self, step: int, path: str | pathlib.Path, reason: str, *, what: str = "", hint: str = ""
  ):
    self.step, self.path, self.reason = step, pathlib.Path(path), reason
    super().__init__(
      (f"{what}: " if what else "")
      + f"checkpoint step {step}: {path}: {reason}"
      + (f"; {hint}" if hint else "")
    )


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
  return ocp.CheckpointManager(
    directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
  )


def save(
  mngr: ocp.CheckpointManager,
  state: TrainState,
  data_iterator: Any,
  meta: dict[str, Any] | None = None,
) -> TrainState:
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
  fresh = _copied(state)  # before Orbax starts reading
  tree, sums = _packed(_leaves(state))
  mngr.save(
    step,
    args=ocp.args.Composite(
      state=ocp.args.PyTreeSave(tree),  # PyTree args throughout: a manager takes one kind
      data=grain.checkpoint.CheckpointSave(position),
      meta=ocp.args.JsonSave(meta),
      sums=ocp.args.JsonSave(sums),
    ),
    force=True,
  )
  return fresh


def restore(
  mngr: ocp.CheckpointManager,
  abstract_state: TrainState,
  shardings: TrainState,
  data_iterator: Any,
  step: int | None = None,
) -> TrainState:
  """Restores onto ``shardings`` (any mesh) and moves ``data_iterator`` to the saved position
  (``set_state(bytes)``; this process's own).

  Checkpoints written before Grain's handler hold process 0's position only: they resume
  one-process runs (on another process Grain refuses the position of another shard).

  Raises:
    CheckpointError: the step cannot be restored (a file missing, truncated or garbled, or
      arrays of other shapes than ``abstract_state``'s); it names the step and the file.
  """
  step = mngr.latest_step() if step is None else step
  target = _abstract(abstract_state, shardings)
  step_dir = mngr.directory / str(step)
  legacy = step_dir / "data" / _LEGACY_POSITION
  hint = _other_steps(mngr, step)
  with _reading(step_dir, step, ("state", "data"), hint=hint):
    items = {}
    if legacy.exists():
      data_iterator.set_state(legacy.read_text().encode())
    else:
      items["data"] = grain.checkpoint.CheckpointRestore(_Position(data_iterator))
    return _restore_checked(mngr, step, target, items, hint=hint)


def resume(
  mngr: ocp.CheckpointManager,
  abstract_state: TrainState,
  shardings: TrainState,
  data_iterator: Any,
  *,
  check_meta: Callable[[dict[str, Any]], None] | None = None,
  report: Callable[[str], None] | None = None,
) -> tuple[TrainState, dict[str, Any], int] | None:
  """Restores the newest step that restores whole (state, input position and meta), newest
  first: a step that fails is reported (step, file, reason) and the next older one tried.

  The steps newer than the one restored that failed are moved to
  ``<workdir>/checkpoints_damaged/<step>`` (reported, never deleted): left in place, they would
  stay the "latest" for eval.py and block the run from saving those steps again.

  Args:
    mngr, abstract_state, shardings, data_iterator: as for :func:`restore`.
    check_meta: called with each step's meta before its state is read; what it raises (a run
      of another task, say) is not damage and propagates.
    report: takes each message (default: ``absl.logging.warning``).

  Returns:
    (state, meta, step), or None when ``mngr`` holds no step.

  Raises:
    CheckpointError: no step restores; the message names every step's file and reason, and
      nothing is moved.
  """
  report = report or (lambda message: logging.warning("%s", message))
  steps = sorted(mngr.all_steps(), reverse=True)
  failed = []
  for i, step in enumerate(steps):
    try:
      meta = read_meta(mngr, step)
      if check_meta is not None:
        check_meta(meta)
      state = restore(mngr, abstract_state, shardings, data_iterator, step)
    except CheckpointError as e:
      failed.append(e)
      later = f"trying step {steps[i + 1]}" if i + 1 < len(steps) else "no older step"
      report(f"checkpoint step {e.step}: {e.path}: {e.reason}; {later}")
      continue
    for e in failed:
      report(
        f"checkpoint step {e.step}: moved to {_set_aside(mngr, e.step)} (kept for a look; "
        f"the run goes on from step {step})"
      )
    if failed:
      mngr.reload()
    return state, meta, step
  if failed:
    raise CheckpointError(
      failed[0].step,
      mngr.directory,
      "no saved step restores ("
      + "; ".join(f"step {e.step}: {e.path}: {e.reason}" for e in failed)
      + "); move the checkpoints folder away to start afresh",
    )
  return None


def _set_aside(mngr: ocp.CheckpointManager, step: int) -> pathlib.Path:
  """Moves step ``step`` out of the manager's folder; the lead process moves, all wait."""
  root = mngr.directory.parent / DAMAGED_DIR
  target, n = root / str(step), 1
  while target.exists():  # an earlier damaged copy of the same step stays too
    target, n = root / f"{step}.{n}", n + 1
  if jax.process_index() == 0:
    root.mkdir(parents=True, exist_ok=True)
    (mngr.directory / str(step)).rename(target)
  if jax.process_count() > 1:
    ocp.multihost.sync_global_processes(f"slicetr_set_aside_{step}")
  return target


def read_meta(mngr: ocp.CheckpointManager, step: int | None = None) -> dict[str, Any]:
  """The ``meta`` dict saved with a step (default: the latest).

  Raises:
    CheckpointError: the step's meta cannot be read (names the step and the file).
  """
  step = mngr.latest_step() if step is None else step
  with _reading(mngr.directory / str(step), step, ("meta",), hint=_other_steps(mngr, step)):
    return dict(mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])


# --- Checksums of the arrays -----------------------------------------------------------------


def _leaves(tree: Any) -> dict[str, Any]:
  """``{'params/backbone/.../kernel': leaf}``: names that a partial restore's dict of the same
  arrays shares with the TrainState's attributes."""

  def name(path):
    return "/".join(str(getattr(k, "name", getattr(k, "key", getattr(k, "idx", k)))) for k in path)

  return {name(path): leaf for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _host_copy(leaf: Any) -> np.ndarray | None:
  """The whole array on this host, or None where other processes hold parts of it."""
  if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
    if not leaf.sharding.is_fully_replicated:
      return None
  return np.ascontiguousarray(np.asarray(_addressable(leaf)))


def _addressable(leaf: Any) -> Any:
  """``leaf``, or this host's whole copy of a replicated array that spans processes."""
  if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
    return leaf.addressable_data(0)
  return leaf


def _size(shape: Any) -> int:
  return int(np.prod(shape, dtype=np.int64))


def _crc(array: np.ndarray) -> str:
  # Through a uint8 view: bfloat16 (ml_dtypes) has no buffer format of its own.
  return f"{zlib.crc32(array.reshape(-1).view(np.uint8)):08x}"


def _copied(state: Any) -> Any:
  """``state`` with every array copied into new buffers, on the same shardings.

  One batched ``device_put`` of the device arrays, which copies buffers and compiles nothing:
  ``x.copy()`` per leaf ran (and per shape compiled) an XLA copy each, about 1 ms a leaf beside
  Orbax's background reads, 2 s a save for the tiny state's 1,459 arrays. The shardings are
  given, because ``device_put`` to the default device refuses arrays that span processes.
  """
  leaves, treedef = jax.tree_util.tree_flatten(state)
  arrays = [x for x in leaves if isinstance(x, jax.Array)]
  copies = iter(jax.device_put(arrays, [x.sharding for x in arrays], may_alias=False))
  return jax.tree_util.tree_unflatten(
    treedef,
    [
      next(copies) if isinstance(x, jax.Array) else np.array(x) if isinstance(x, np.ndarray) else x
      for x in leaves
    ],
  )


def _packable(leaf: Any) -> bool:
  """Whether ``leaf`` goes into a packed vector: a numeric array under PACK_BELOW_BYTES that
  each host holds whole."""
  dtype = getattr(leaf, "dtype", None)
  if dtype is None or jax.dtypes.issubdtype(dtype, jax.dtypes.extended):
    return False
  if isinstance(leaf, jax.Array) and not leaf.sharding.is_fully_replicated:
    return False
  return _size(np.shape(leaf)) * np.dtype(dtype).itemsize < PACK_BELOW_BYTES


def _packed(leaves: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
  """(the tree Orbax saves, the ``sums`` item) of a state's ``{name: leaf}``.

  The tree is ``{'packed': {field: {dtype: (n,) vector}}, 'arrays': {nested names: array}}``,
  either part left out when empty. The sums are ``{'crc32': {name: hex}, 'shape': {name:
  [dims]}, 'packed': {name: [field, dtype, offset]}}``: the CRC of every array one host holds
  whole, every array's global shape, and where each packed one sits.
  """
  small = [name for name, leaf in leaves.items() if _packable(leaf)]
  on_host = jax.device_get([_addressable(leaves[name]) for name in small])  # one transfer
  parts, layout, ends = {}, {}, {}
  crc = {}
  for name, value in zip(small, on_host):
    value = np.ascontiguousarray(value)
    field, dtype = name.split("/")[0], value.dtype.name
    at = ends.get((field, dtype), 0)
    layout[name], ends[(field, dtype)] = [field, dtype, at], at + value.size
    parts.setdefault(field, {}).setdefault(dtype, []).append(value.reshape(-1))
    crc[name] = _crc(value)
  arrays = {name: leaf for name, leaf in leaves.items() if name not in layout}
  for name, leaf in arrays.items():
    whole = _host_copy(leaf)
    if whole is not None:
      crc[name] = _crc(whole)
  tree = {}
  if parts:
    tree["packed"] = {f: {d: np.concatenate(v) for d, v in ds.items()} for f, ds in parts.items()}
  if arrays:
    tree["arrays"] = unflatten_dict(arrays, sep="/")
  shapes = {name: list(np.shape(leaf)) for name, leaf in leaves.items()}
  return tree, {"crc32": crc, "shape": shapes, "packed": layout}


def _check_crc(
  array: np.ndarray | None, crc: dict[str, str], name: str, step: int, step_dir, what, hint
) -> None:
  """Raises a CheckpointError naming ``name`` when ``array`` (None: not whole on this host) has
  another CRC-32 than the one saved for it (none saved: unchecked)."""
  if array is not None and name in crc and _crc(array) != crc[name]:
    raise CheckpointError(
      step,
      step_dir / "state",
      f"array {name!r} reads back other "
      "numbers than were saved (CRC-32 mismatch): a data file is damaged",
      what=what,
      hint=hint,
    )


def _restore_checked(
  mngr: ocp.CheckpointManager,
  step: int,
  target: Any,
  items: dict[str, Any],
  what: str = "",
  hint: str = "",
  partial: bool = False,
) -> Any:
  """Restores ``target`` (a tree of ShapeDtypeStructs with shardings; with ``partial`` a
  subtree of the saved state) and ``items``, then checks each restored array against the
  CRC-32 saved with it; the state, or a CheckpointError naming the array."""
  step_dir = mngr.directory / str(step)
  sums_file = step_dir / "sums" / "metadata"
  sums = json.loads(sums_file.read_bytes()) if sums_file.is_file() else None  # parsed before
  if sums is not None and "packed" in sums:
    return _unpacked(mngr, step, target, items, sums, what, hint)
  # A step saved before packing: the state is Orbax's tree of the TrainState.
  items["state"] = ocp.args.PyTreeRestore(
    item=target,
    restore_args=ocp.checkpoint_utils.construct_restore_args(target),
    partial_restore=partial,
  )
  restored = mngr.restore(step, args=ocp.args.Composite(**items))
  saved = (sums or {}).get("crc32", {})
  for name, leaf in _leaves(restored["state"]).items():
    _check_crc(_host_copy(leaf) if name in saved else None, saved, name, step, step_dir, what, hint)
  return restored["state"]


def _unpacked(
  mngr: ocp.CheckpointManager,
  step: int,
  target: Any,
  items: dict[str, Any],
  sums: dict[str, Any],
  what: str,
  hint: str,
) -> Any:
  """:func:`_restore_checked` of a packed step: reads the vectors of the fields ``target``
  draws on and its large arrays, checks the CRCs on the host, and places every array."""
  step_dir = mngr.directory / str(step)
  layout, shapes, crc = sums["packed"], sums["shape"], sums.get("crc32", {})
  treedef = jax.tree_util.tree_structure(target)
  wanted = _leaves(target)
  for name, want in wanted.items():
    if name not in shapes:
      raise CheckpointError(
        step, step_dir / "state", f"holds no array {name!r}", what=what, hint=hint
      )
    if tuple(shapes[name]) != tuple(want.shape):
      raise CheckpointError(
        step,
        step_dir / "state",
        f"array {name!r} was saved with shape {tuple(shapes[name])}, not {tuple(want.shape)}",
        what=what,
        hint=hint,
      )
  sizes = {}
  for name, (field, dtype, at) in layout.items():
    end = at + _size(shapes[name])
    sizes[(field, dtype)] = max(sizes.get((field, dtype), 0), end)
  fields = {tuple(layout[name][:2]) for name in wanted if name in layout}
  large = {name: want for name, want in wanted.items() if name not in layout}
  tree, args = {}, {}
  for field, dtype in sorted(fields):
    vector = jax.ShapeDtypeStruct((sizes[(field, dtype)],), np.dtype(dtype))
    tree.setdefault("packed", {}).setdefault(field, {})[dtype] = vector
    args.setdefault("packed", {}).setdefault(field, {})[dtype] = ocp.RestoreArgs(
      restore_type=np.ndarray
    )
  if large:
    tree["arrays"] = unflatten_dict(large, sep="/")
    args["arrays"] = ocp.checkpoint_utils.construct_restore_args(tree["arrays"])
  items["state"] = ocp.args.PyTreeRestore(item=tree, restore_args=args, partial_restore=True)
  restored = mngr.restore(step, args=ocp.args.Composite(**items))["state"]
  vectors = restored.get("packed", {})
  read = _leaves(restored.get("arrays", {}))
  host, leaves = [], {}
  for name, want in wanted.items():
    if name in layout:
      field, dtype, at = layout[name]
      value = np.asarray(vectors[field][dtype][at : at + _size(want.shape)]).reshape(want.shape)
      _check_crc(value, crc, name, step, step_dir, what, hint)
      host.append((name, value.astype(want.dtype, copy=False), want.sharding))
    else:
      leaf = leaves[name] = read[name]
      _check_crc(_host_copy(leaf) if name in crc else None, crc, name, step, step_dir, what, hint)
  if host:
    placed = jax.device_put([v for _, v, _ in host], [s for _, _, s in host], may_alias=False)
    leaves.update((name, array) for (name, _, _), array in zip(host, placed))
  return jax.tree_util.tree_unflatten(treedef, [leaves[name] for name in wanted])


# --- Naming what failed -----------------------------------------------------------------------

# The JSON files a restore reads, per item: Orbax's JSONDecodeError names none of them.
_JSON_FILES = {
  "meta": ("metadata",),
  "state": ("_METADATA", "array_metadatas/process_*"),
  "data": ("process_*.json",),
  "sums": ("metadata",),
}
_REQUIRED = {
  "meta": ("metadata",),
  "state": ("_METADATA", "manifest.ocdbt"),
  "data": (),
  "sums": ("metadata",),
}
_PATH = re.compile(r"(/[^\s\"'<>\[\](),\\]+)")
_MAX_REASON = 240


@contextlib.contextmanager
def _reading(
  step_dir: pathlib.Path, step: int, items: tuple[str, ...], what: str = "", hint: str = ""
):
  """Checks the files of ``items`` that a restore reads, then turns any failure inside the
  block into a :class:`CheckpointError` naming the step and the file."""
  found = _check_files(step_dir, items)
  if found:
    raise CheckpointError(step, *found, what=what, hint=hint)
  try:
    yield
  except CheckpointError:
    raise
  except Exception as e:  # Orbax and TensorStore raise many kinds; each one means this step
    raise CheckpointError(step, *_failure(step_dir, e), what=what, hint=hint) from e


def _other_steps(mngr: ocp.CheckpointManager, step: int) -> str:
  others = sorted(s for s in mngr.all_steps() if s != step)
  return f"the other saved steps: {', '.join(map(str, others))}" if others else ""


def _check_files(step_dir: pathlib.Path, items: tuple[str, ...]) -> tuple[pathlib.Path, str] | None:
  """(file, problem) of the first missing or unparsable file ``items`` need, or None."""
  if not step_dir.is_dir():
    return step_dir, "missing"
  if "state" in items and (step_dir / "sums").exists():  # steps saved before it have none
    items = (*items, "sums")
  for item in items:
    folder = step_dir / item
    if not folder.is_dir():
      return folder, "missing"
    for name in _REQUIRED[item]:
      if not (folder / name).is_file():
        return folder / name, "missing"
    if item == "data" and not (folder / _LEGACY_POSITION).exists():
      own = folder / f"process_{jax.process_index()}-of-{jax.process_count()}.json"
      if not own.is_file():
        return own, "missing (this process's input position)"
    for pattern in _JSON_FILES[item]:
      for path in sorted(folder.glob(pattern)):
        try:
          json.loads(path.read_bytes())
        except (ValueError, UnicodeDecodeError) as e:
          return path, f"not valid JSON, truncated or garbled ({_first_line(e)})"
        except OSError as e:
          return path, f"cannot read it ({e.strerror})"
  return None


def _failure(step_dir: pathlib.Path, error: BaseException) -> tuple[pathlib.Path, str]:
  """(the file, the reason) of a failed restore: the most specific path under ``step_dir`` that
  the exception or its causes name (TensorStore nests the useful one), else the folder."""
  chain, seen = [], set()
  while error is not None and id(error) not in seen:
    seen.add(id(error))
    chain.append(error)
    error = error.__cause__ or error.__context__
  best, best_error = None, chain[0]
  for e in chain:  # on a tie the inner error: the outer ones wrap it in less telling words
    for match in _PATH.findall(str(e)):
      path = pathlib.Path(match.rstrip("/.:;"))
      if (
        path != step_dir
        and path.is_relative_to(step_dir)
        and (best is None or len(path.parts) >= len(best.parts))
      ):
        best, best_error = path, e
  reason = re.sub(r'Error opening "\w+" driver: ', "", _first_line(best_error, clip=False))
  reason = re.sub(r' in OCDBT database at local file "[^"]*"', "", reason)
  reason = re.sub(r'"(/[^"]*)"', lambda m: f'"{_short(pathlib.Path(m[1]), step_dir)}"', reason)
  return best or step_dir, _clip(reason)


def _short(path: pathlib.Path, step_dir: pathlib.Path) -> str:
  return str(path.relative_to(step_dir)) if path.is_relative_to(step_dir) else str(path)


def _clip(text: str) -> str:
  return text if len(text) <= _MAX_REASON else text[: _MAX_REASON - 3] + "..."


def _first_line(error: BaseException, clip: bool = True) -> str:
  text = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
  text = text.split(" [tensorstore_spec")[0].split(" See full TensorStore details")[0]
  if not text.startswith(type(error).__name__) and type(error).__name__ not in (
    "ValueError",
    "Exception",
  ):
    text = f"{type(error).__name__}: {text}"
  return _clip(text) if clip else text


def _abstract(tree: Any, shardings: Any) -> Any:
  return jax.tree_util.tree_map(
    lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), tree, shardings
  )


def find(
  source: str | pathlib.Path, what: str = "checkpoint", step: int | None = None
) -> tuple[pathlib.Path, ocp.CheckpointManager, int]:
  """(directory, manager, step) of workdir ``source``'s checkpoints, read-only; ``step`` None
  is the latest. ``what`` starts the error message (FileNotFoundError) when there is none, or
  when ``source`` is a file."""
  source = pathlib.Path(source).expanduser().resolve()
  if source.exists() and not source.is_dir():
    raise FileNotFoundError(f"{what}: {source} is a file, not a train.py --workdir")
  directory = source / "checkpoints"
  mngr = ocp.CheckpointManager(directory) if directory.is_dir() else None
  steps = mngr.all_steps() if mngr is not None else []
  if not steps:
    raise FileNotFoundError(f"{what}: no checkpoint in {directory}")
  if step is None:
    step = mngr.latest_step()
  elif step not in steps:
    raise FileNotFoundError(
      f"{what}: no step {step} in {directory}; it holds steps {', '.join(map(str, sorted(steps)))}"
    )
  return directory, mngr, step


def saved_shapes(source: str | pathlib.Path, step: int | None = None) -> dict[str, Any]:
  """The shape of every array of a checkpoint's state, as nested dicts keyed by the state's
  names (a tuple's entries by their index: ``opt_state['1']['0']['mu']``). Reads no arrays."""
  directory, mngr, step = find(source, "checkpoint", step)
  return unflatten_dict(_saved_shapes(directory, step, hint=_other_steps(mngr, step)), sep="/")


def _saved_shapes(
  directory: pathlib.Path, step: int, what: str = "", hint: str = ""
) -> dict[str, tuple[int, ...]]:
  """``{'params/backbone/.../kernel': shape}`` of a step's state, from its ``sums`` item;
  from Orbax's metadata for steps saved before that item kept the shapes."""
  with _reading(directory / str(step), step, ("state",), what, hint):
    sums = directory / str(step) / "sums" / "metadata"
    if sums.is_file():  # _reading checked that it parses
      shapes = json.loads(sums.read_bytes()).get("shape")
      if isinstance(shapes, dict):
        return {name: tuple(shape) for name, shape in shapes.items()}
    # A handler for every item, or Orbax warns about the ones it was not given.
    saved = ocp.CheckpointManager(
      directory,
      item_handlers={
        "state": ocp.StandardCheckpointHandler(),
        "data": grain.checkpoint.CheckpointHandler(),
        "meta": ocp.JsonCheckpointHandler(),
        "sums": ocp.JsonCheckpointHandler(),
      },
    ).item_metadata(step)["state"]
    saved = getattr(saved, "tree", saved)
    return _shapes(dict(saved))


def _shapes(tree: Any) -> dict[str, tuple[int, ...]]:
  """``{name: shape}`` of a tree whose leaves have a ``shape`` (arrays, their metadata)."""
  return {name: tuple(leaf.shape) for name, leaf in _leaves(tree).items()}


def _partial_restore(
  directory: pathlib.Path,
  mngr: ocp.CheckpointManager,
  step: int,
  target: Any,
  what: str,
  holds: str,
  fix: str,
) -> Any:
  # Compare shapes from the metadata first: a failed partial restore leaves Orbax's reads
  # dangling, with a wall of tracebacks.
  want = _shapes(target)
  hint = _other_steps(mngr, step)
  what_failed = "" if what == "checkpoint" else what  # "checkpoint: checkpoint step" reads badly
  saved = _saved_shapes(directory, step, what_failed, hint)
  if not set(want) <= set(saved):
    raise ValueError(f"{what}: {directory / str(step)} does not hold {holds}; {fix}")
  if any(saved[name] != shape for name, shape in want.items()):
    raise ValueError(
      f"{what}: the arrays in {directory / str(step)} have other shapes than this model's; {fix}"
    )
  with _reading(directory / str(step), step, ("state",), what_failed, hint):
    return _restore_checked(mngr, step, target, {}, what_failed, hint, partial=True)


def load_backbone(
  source: str | pathlib.Path, abstract_state: TrainState, shardings: TrainState
) -> tuple[dict[str, Any], dict[str, Any], int]:
  """Reads only the backbone of the latest checkpoint in workdir ``source``.

  The target's backbone (from ``abstract_state``, placed by ``shardings``) gives the shapes;
  heads, optimizer state and everything else in the checkpoint are not read.

  Returns:
    ({'backbone': params}, {'backbone': batch_stats}, the step it was saved at).

  Raises:
    FileNotFoundError: if ``source`` holds no checkpoint.
    ValueError: if the saved backbone does not match the target's shapes.
    CheckpointError: the latest step cannot be read (names the step and the file).
  """
  try:
    directory, mngr, step = find(source, "init_from")
  except FileNotFoundError as e:
    raise FileNotFoundError(f"{e} (give the --workdir of a pretext run)") from None
  target = {
    "params": {
      "backbone": _abstract(abstract_state.params["backbone"], shardings.params["backbone"])
    },
    "batch_stats": {
      "backbone": _abstract(
        abstract_state.batch_stats["backbone"], shardings.batch_stats["backbone"]
      )
    },
  }
  restored = _partial_restore(
    directory,
    mngr,
    step,
    target,
    "init_from",
    "a backbone",
    "train and fine-tune with the same model preset",
  )
  return restored["params"], restored["batch_stats"], step


def load_variables(
  source: str | pathlib.Path,
  abstract_variables: Any,
  shardings: Any = None,
  step: int | None = None,
) -> tuple[dict[str, Any], int]:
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
    CheckpointError: the step cannot be read (names the step and the file).
  """
  directory, mngr, step = find(source, "checkpoint", step)
  abstract = {k: abstract_variables.get(k, {}) for k in ("params", "batch_stats")}
  if shardings is None:
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    shardings = jax.tree_util.tree_map(lambda _: device, abstract)
  target = _abstract(abstract, {k: shardings.get(k, {}) for k in abstract})
  restored = _partial_restore(
    directory,
    mngr,
    step,
    target,
    "checkpoint",
    "this model's variables",
    "give the recipe (--config) the run was trained with",
  )
  return restored, step
