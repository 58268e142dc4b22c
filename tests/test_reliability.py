"""What survives a damaged checkpoint, a kill mid-save and a user's mistake (issue 17).

- Every kind of file of a checkpoint truncated, deleted or garbled: the resume goes on from the
  next older step and names the step and the file; eval's readers name them too.
- ``kill -9`` during saves, many times at random offsets: every resume works, and
  ``metrics.jsonl`` holds each step once, with the values of a run never killed.
- ``eval.py --scans`` treats each scan on its own (status, points used, NaN rows).
- The usage errors of train.py and eval.py are one line each.

Most of it runs on a small TrainState-like pytree, with no model and no dataset. Run as a
script, this file forks the processes the kill test kills (``zygote``) and is the driver that
walks the CLIs' mistakes in one process (``cli``).
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import jax
import numpy as np
import optax
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
if __name__ == "__main__":  # the workers import what the tests do
  sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import compiles  # noqa: E402  (tests/: the programs a block compiles)
from slicetr_jax.training import checkpoint, monitor  # noqa: E402
from slicetr_jax.training.state import TrainState  # noqa: E402

# --- a TrainState-like state whose values follow from the step ---------------------------------

_SHAPE = (256, 1024)  # 1 MB arrays: TensorStore writes them to data files, not inline


class Position:
  """Stands in for the Grain iterator: its position is the step; a garbled one fails to parse."""

  def __init__(self, position: int = 0):
    self.position = position

  def get_state(self) -> bytes:
    return json.dumps({"position": self.position}).encode()

  def set_state(self, state: bytes) -> None:
    self.position = json.loads(state)["position"]


def toy_state() -> TrainState:
  rng = np.random.default_rng(0)
  return TrainState(
    step=np.int32(0),
    params={"w": rng.standard_normal(_SHAPE, np.float32)},
    batch_stats={"m": np.zeros(_SHAPE[1], np.float32)},
    opt_state={"mu": np.zeros(_SHAPE, np.float32)},
    rng=np.array([0, 17], np.uint32),
  )


def advance(state: TrainState) -> TrainState:
  """One deterministic "train step" on the host (so a replay is bit-exact)."""
  step = np.int32(int(state.step) + 1)
  w = np.asarray(state.params["w"]) * np.float32(0.999) + np.float32(np.sin(step))
  mu = np.asarray(state.opt_state["mu"]) * np.float32(0.9) + np.float32(0.1) * w
  m = np.asarray(state.batch_stats["m"]) + w[0]
  return TrainState(
    step=step,
    params={"w": w},
    batch_stats={"m": m},
    opt_state={"mu": mu},
    rng=np.asarray(state.rng) + np.uint32(1),
  )


def loss(state: TrainState) -> float:
  return float(np.mean(np.asarray(state.params["w"]), dtype=np.float32))


def toy_abstract() -> tuple[TrainState, TrainState]:
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  state = toy_state()
  return (
    jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state),
    jax.tree_util.tree_map(lambda _: device, state),
  )


def same(a: TrainState, b: TrainState) -> bool:
  return all(
    np.array_equal(np.asarray(x), np.asarray(y))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
  )


def states_up_to(n: int) -> list[TrainState]:
  states = [toy_state()]
  for _ in range(n):
    states.append(advance(states[-1]))
  return states


def random_checkpoint(workdir: pathlib.Path, config, step: int, **task_meta) -> None:
  """A checkpoint of ``config``'s model laid out as train.py writes one (its meta and resolved
  config), of random weights with BatchNorm statistics 0 and 1 and no optimizer state: no
  initializer to compile (tests/checkpoints.py runs the model's, ~45 s in a cold process)."""
  from slicetr_jax import model as model_lib, tasks
  from slicetr_jax.training import recipe

  meta = {
    "task": config.task,
    "dataset": config.dataset,
    "model": config.model,
    **{k: np.asarray(v).tolist() for k, v in task_meta.items()},
    "config": recipe.to_json(config),
  }
  abstract = model_lib.abstract_variables(tasks.get(config.task).model_config(config, meta))
  rng = np.random.default_rng(step)

  def fill(path, a):
    name = getattr(path[-1], "key", "")
    if name in ("mean", "var"):
      return np.full(a.shape, float(name == "var"), a.dtype)
    noise = np.float32(0.05) * rng.standard_normal(a.shape, np.float32)
    return (noise + np.float32(name == "scale")).astype(a.dtype)

  variables = jax.tree_util.tree_map_with_path(fill, abstract)
  state = TrainState(
    step=np.int32(step),
    params=variables["params"],
    batch_stats=variables.get("batch_stats", {}),
    opt_state={},
    rng=np.zeros(2, np.uint32),
  )
  mngr = checkpoint.manager(workdir)
  checkpoint.save(mngr, jax.device_put(state), Position(), meta)
  mngr.wait_until_finished()
  mngr.close()


def save_as_before_packing(workdir, state, position, meta, sums=("crc32", "shape")) -> None:
  """A step as checkpoint.save wrote it before small arrays were packed, by a process of its
  own: the state as Orbax's tree of the TrainState, and ``sums`` holding the CRCs and shapes
  (or less: older still)."""
  import orbax.checkpoint as ocp

  mngr = checkpoint.manager(workdir)
  leaves = checkpoint._leaves(state)
  kept = {
    "crc32": {n: checkpoint._crc(np.asarray(x)) for n, x in leaves.items()},
    "shape": {n: list(np.shape(x)) for n, x in leaves.items()},
  }
  items = dict(
    state=ocp.args.StandardSave(state),
    data=grain_save(position),
    meta=ocp.args.JsonSave(meta),
  )
  if sums:
    items["sums"] = ocp.args.JsonSave({k: kept[k] for k in sums})
  mngr.save(int(state.step), args=ocp.args.Composite(**items), force=True)
  mngr.wait_until_finished()
  mngr.close()


def grain_save(position):
  import grain

  return grain.checkpoint.CheckpointSave(checkpoint._Position(position, position.get_state()))


# --- damaged checkpoints ---------------------------------------------------------------------

# Every file of an Orbax step directory, by kind; the test checks that this covers them all, so
# a new Orbax layout shows up here. Some are not read on restore (the per-process OCDBT files,
# once merged; _sharding; the commit markers): damaging them must change nothing.
FILE_KINDS = (
  "_CHECKPOINT_METADATA",
  "commit_success.txt",
  "*/commit_success.txt",
  "data/process_0-of-1.json",
  "meta/metadata",
  "state/_METADATA",
  "state/_sharding",
  "state/array_metadatas/process_0",
  "state/manifest.ocdbt",
  "state/d/*",
  "state/ocdbt.process_0/manifest.ocdbt",
  "state/ocdbt.process_0/d/*",
  "sums/metadata",
)


def damage(path: pathlib.Path, how: str) -> None:
  if how == "delete":
    path.unlink()
    return
  data = bytearray(path.read_bytes())
  if how == "truncate":  # a partial copy
    path.write_bytes(bytes(data[: len(data) // 2]))
  else:  # garble: a bad disk, flipped bits spread over the file
    for i in range(0, len(data), max(1, len(data) // 50)):
      data[i] ^= 0x5A
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
  """A workdir with steps 1, 2 and 3 of the toy state."""
  workdir = tmp_path_factory.mktemp("saved")
  mngr = checkpoint.manager(workdir)
  states = states_up_to(3)
  for step in (1, 2, 3):  # device arrays, as train.py saves (their sharding is saved too)
    checkpoint.save(
      mngr, jax.device_put(states[step]), Position(step), {"task": "toy", "step": step}
    )
  mngr.wait_until_finished()
  mngr.close()
  return workdir, states


def test_the_file_kinds_cover_every_file_of_a_step(saved):
  step_dir = saved[0] / "checkpoints" / "3"
  files = {p.relative_to(step_dir) for p in step_dir.rglob("*") if p.is_file()}

  def kind_of(f):
    return [k for k in FILE_KINDS if f.match(k) and len(f.parts) == len(pathlib.PurePath(k).parts)]

  assert all(kind_of(f) for f in files), sorted(str(f) for f in files if not kind_of(f))
  assert {k for f in files for k in kind_of(f)} == set(FILE_KINDS)


@pytest.mark.parametrize("how", ["truncate", "delete", "garble"])
@pytest.mark.parametrize("kind", FILE_KINDS)
def test_a_damaged_step_is_named_and_the_resume_goes_on_from_the_next_older(
  saved, tmp_path, kind, how
):
  source, states = saved
  shutil.copytree(source / "checkpoints", tmp_path / "checkpoints")
  step_dir = tmp_path / "checkpoints" / "3"
  for path in sorted(p for p in step_dir.glob(kind) if p.is_file()):
    damage(path, how)
  abstract, shardings = toy_abstract()

  # eval.py's readers: the state and meta of step 3 are right, or the error names step and file.
  def named(e):
    return e.step == 3 and e.path.is_relative_to(step_dir) and str(e.path) in str(e)

  readable = True
  for read in (
    lambda m: checkpoint.read_meta(m),
    lambda m: checkpoint.restore(m, abstract, shardings, Position()),
  ):
    mngr = checkpoint.manager(tmp_path)
    try:
      got = read(mngr)
      assert got == {"task": "toy", "step": 3} if isinstance(got, dict) else same(got, states[3])
    except checkpoint.CheckpointError as e:
      assert named(e), str(e)
      readable = False
    mngr.close()
  variables = {"params": abstract.params, "batch_stats": abstract.batch_stats}
  try:
    got, _ = checkpoint.load_variables(tmp_path, variables)
    assert same(got, {"params": states[3].params, "batch_stats": states[3].batch_stats})
  except checkpoint.CheckpointError as e:
    assert named(e) and "the other saved steps: 1, 2" in str(e), str(e)

  # The resume: step 3 whole, or step 2 with step 3 reported and moved aside.
  reports, position = [], Position()
  mngr = checkpoint.manager(tmp_path)
  state, meta, step = checkpoint.resume(mngr, abstract, shardings, position, report=reports.append)
  assert (step, meta["step"], position.position) == (int(state.step),) * 3
  assert same(state, states[step])
  if step == 3:
    assert not reports and readable
  else:
    assert step == 2 and not readable, reports
    assert (
      reports[0].startswith(f"checkpoint step 3: {step_dir}") and "trying step 2" in reports[0]
    ), reports
    assert f"moved to {tmp_path / 'checkpoints_damaged' / '3'}" in reports[1], reports
    assert mngr.all_steps() == [1, 2] and mngr.latest_step() == 2
    assert (tmp_path / "checkpoints_damaged" / "3").is_dir()  # kept, not deleted
    # The run can save step 3 again.
    checkpoint.save(mngr, jax.device_put(advance(state)), Position(3), {"task": "toy", "step": 3})
    mngr.wait_until_finished()
    assert mngr.all_steps() == [1, 2, 3]
  mngr.close()


def test_an_array_that_reads_back_other_numbers_is_named_by_its_crc(saved, tmp_path):
  # What a flipped bit inside a zstd chunk can do (zstd keeps no checksum): decode without an
  # error. A saved CRC that no longer matches stands in for it, deterministically.
  shutil.copytree(saved[0] / "checkpoints", tmp_path / "checkpoints")
  sums = tmp_path / "checkpoints" / "3" / "sums" / "metadata"
  saved_sums = json.loads(sums.read_text())
  assert set(saved_sums["crc32"]) == {"step", "params/w", "batch_stats/m", "opt_state/mu", "rng"}
  saved_sums["crc32"]["params/w"] = f"{int(saved_sums['crc32']['params/w'], 16) ^ 1:08x}"
  sums.write_text(json.dumps(saved_sums))
  abstract, shardings = toy_abstract()
  variables = {"params": abstract.params, "batch_stats": abstract.batch_stats}
  with pytest.raises(
    checkpoint.CheckpointError,
    match=r"checkpoint step 3: .*3/state: array "
    r"'params/w' reads back other numbers than were saved \(CRC-32 mismatch\)",
  ):
    checkpoint.load_variables(tmp_path, variables)
  reports = []
  state, _, step = checkpoint.resume(
    checkpoint.manager(tmp_path), abstract, shardings, Position(), report=reports.append
  )
  assert step == 2 and same(state, saved[1][2]) and "CRC-32 mismatch" in reports[0], reports
  # Only the arrays read are checked: with the optimizer state's CRC wrong, the variables load.
  shutil.rmtree(tmp_path / "checkpoints")
  shutil.copytree(saved[0] / "checkpoints", tmp_path / "checkpoints")
  saved_sums["crc32"]["params/w"] = f"{int(saved_sums['crc32']['params/w'], 16) ^ 1:08x}"
  saved_sums["crc32"]["opt_state/mu"] = "00000000"
  sums.write_text(json.dumps(saved_sums))
  got, step = checkpoint.load_variables(tmp_path, variables)
  assert step == 3 and same(
    got, {"params": saved[1][3].params, "batch_stats": saved[1][3].batch_stats}
  )
  # A packed array is checked too, on the host, before it is placed.
  saved_sums = json.loads((saved[0] / "checkpoints" / "3" / "sums" / "metadata").read_text())
  assert "batch_stats/m" in saved_sums["packed"]
  saved_sums["crc32"]["batch_stats/m"] = "00000000"
  sums.write_text(json.dumps(saved_sums))
  with pytest.raises(checkpoint.CheckpointError, match="array 'batch_stats/m' reads back other"):
    checkpoint.load_variables(tmp_path, variables)


def test_the_checksums_take_every_dtype_of_a_state(tmp_path):
  import ml_dtypes

  state = toy_state().replace(params={"w": np.arange(6, dtype=ml_dtypes.bfloat16)})
  mngr = checkpoint.manager(tmp_path)
  checkpoint.save(mngr, jax.device_put(state), Position())
  mngr.wait_until_finished()
  abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  restored = checkpoint.restore(
    mngr, abstract, jax.tree_util.tree_map(lambda _: device, state), Position()
  )
  assert same(restored, state) and restored.params["w"].dtype == ml_dtypes.bfloat16
  sums = json.loads((tmp_path / "checkpoints" / "0" / "sums" / "metadata").read_text())["crc32"]
  assert set(sums) == {"step", "params/w", "batch_stats/m", "opt_state/mu", "rng"}


def test_the_shapes_kept_with_the_sums_are_orbax_s_and_older_steps_read_orbax_s(tmp_path):
  """The partial restores (init_from, inference) compare shapes before reading. They take
  them from the ``sums`` item, not from Orbax's metadata, which opens every array. An optax
  state (tuples, an empty state) must read the same both ways, and so must a step saved before
  the sums kept shapes."""
  params = {"w": np.ones((3, 2), np.float32), "b": np.zeros((2,), np.float32)}
  tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
  state = toy_state().replace(params=params, opt_state=tx.init(params))
  mngr = checkpoint.manager(tmp_path)
  checkpoint.save(mngr, jax.device_put(state), Position())
  mngr.wait_until_finished()
  sums = tmp_path / "checkpoints" / "0" / "sums" / "metadata"
  kept = json.loads(sums.read_text())
  assert kept["shape"]["opt_state/1/0/mu/w"] == [3, 2] and kept["shape"]["step"] == []
  fast = checkpoint.saved_shapes(tmp_path)
  assert fast["params"] == {"w": (3, 2), "b": (2,)}
  assert fast["opt_state"]["1"]["0"]["nu"] == {"w": (3, 2), "b": (2,)}
  for sums in (("crc32",), ()):  # as steps were saved before the shapes, and before the sums
    shutil.rmtree(tmp_path / "checkpoints")
    save_as_before_packing(tmp_path, jax.device_put(state), Position(), {}, sums)
    assert (tmp_path / "checkpoints" / "0" / "sums").exists() == bool(sums)
    assert checkpoint.saved_shapes(tmp_path) == fast


def test_save_returns_copies_that_a_donating_step_may_overwrite_and_compiles_nothing(tmp_path):
  # Shapes no other test uses: a per-leaf XLA copy would have to compile here.
  state = toy_state().replace(
    params={"w": np.full((13, 7), 2.0, np.float32)}, opt_state={"mu": np.ones((11,), np.float32)}
  )
  on_device = jax.device_put(state)
  with compiles.recorded() as names:
    mngr = checkpoint.manager(tmp_path)
    fresh = checkpoint.save(mngr, on_device, Position())
  assert names == []
  for a, b in zip(jax.tree_util.tree_leaves(on_device), jax.tree_util.tree_leaves(fresh)):
    assert a.unsafe_buffer_pointer() != b.unsafe_buffer_pointer()
  # Overwrite the returned buffers in place at once, as train.py's next step does.
  step = jax.jit(lambda s: jax.tree_util.tree_map(lambda x: x * 0, s), donate_argnums=0)
  jax.block_until_ready(step(fresh))
  mngr.wait_until_finished()
  abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
  device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  restored = checkpoint.restore(
    mngr, abstract, jax.tree_util.tree_map(lambda _: device, state), Position()
  )
  assert same(restored, state)


@pytest.mark.parametrize("sums", [("crc32", "shape"), ("crc32",), ()])
def test_a_step_saved_before_packing_restores_and_resumes(saved, tmp_path, sums):
  """Steps saved before small arrays were packed (and before the shapes, and the checksums)
  restore whole, load their variables, and a run resumed from one saves packed steps beside it."""
  states = saved[1]
  save_as_before_packing(tmp_path, jax.device_put(states[3]), Position(3), {"task": "toy"}, sums)
  mngr = checkpoint.manager(tmp_path)
  assert not (tmp_path / "checkpoints" / "3" / "state" / "packed").exists()
  state, meta, step = checkpoint.resume(mngr, *toy_abstract(), Position(), report=pytest.fail)
  assert step == 3 and same(state, states[3])
  abstract = toy_abstract()[0]
  variables = {"params": abstract.params, "batch_stats": abstract.batch_stats}
  got, _ = checkpoint.load_variables(tmp_path, variables)
  assert same(got, {"params": states[3].params, "batch_stats": states[3].batch_stats})
  checkpoint.save(mngr, jax.device_put(advance(state)), Position(4), {"task": "toy"})
  mngr.wait_until_finished()
  assert "packed" in json.loads((tmp_path / "checkpoints/4/sums/metadata").read_text())
  assert same(checkpoint.restore(mngr, *toy_abstract(), Position()), advance(states[3]))
  if "crc32" in sums:  # the old steps' checksums are still checked
    path = tmp_path / "checkpoints" / "3" / "sums" / "metadata"
    kept = json.loads(path.read_text())
    kept["crc32"]["batch_stats/m"] = "00000000"
    path.write_text(json.dumps(kept))
    with pytest.raises(checkpoint.CheckpointError, match="'batch_stats/m' reads back other"):
      checkpoint.restore(mngr, *toy_abstract(), Position(), step=3)
  mngr.close()


def test_small_arrays_are_packed_and_large_or_sharded_ones_saved_as_themselves(saved):
  """The toy state's two 1-MB arrays are saved as themselves, its three small ones in one
  vector per field and dtype, and ``sums`` says where each sits."""
  step_dir = saved[0] / "checkpoints" / "3"
  sums = json.loads((step_dir / "sums" / "metadata").read_text())
  assert sums["packed"] == {
    "step": ["step", "int32", 0],
    "batch_stats/m": ["batch_stats", "float32", 0],
    "rng": ["rng", "uint32", 0],
  }
  assert (
    set(sums["crc32"])
    == set(sums["shape"])
    == {"step", "params/w", "batch_stats/m", "opt_state/mu", "rng"}
  )
  tree, _ = checkpoint._packed(checkpoint._leaves(jax.device_put(saved[1][3])))
  assert set(tree["arrays"]) == {"params", "opt_state"}
  np.testing.assert_array_equal(
    tree["packed"]["batch_stats"]["float32"], saved[1][3].batch_stats["m"]
  )
  assert not checkpoint._packable(np.zeros(checkpoint.PACK_BELOW_BYTES // 4, np.float32))
  assert checkpoint._packable(np.zeros(checkpoint.PACK_BELOW_BYTES // 4 - 1, np.float32))
  assert not checkpoint._packable(jax.random.key(0))  # typed keys: Orbax's own handler


def test_a_packed_step_without_its_sums_is_damaged_and_the_resume_goes_on(saved, tmp_path):
  # The layout of the packed arrays is in ``sums``: without it the step cannot be read whole.
  shutil.copytree(saved[0] / "checkpoints", tmp_path / "checkpoints")
  shutil.rmtree(tmp_path / "checkpoints" / "3" / "sums")
  reports = []
  mngr = checkpoint.manager(tmp_path)
  state, _, step = checkpoint.resume(mngr, *toy_abstract(), Position(), report=reports.append)
  assert step == 2 and same(state, saved[1][2])
  assert reports[0].startswith(f"checkpoint step 3: {tmp_path / 'checkpoints' / '3'}"), reports
  mngr.close()


def test_a_packed_step_refuses_a_target_of_other_shapes_or_names(saved):
  mngr = checkpoint.manager(saved[0])
  abstract, shardings = toy_abstract()
  other = abstract.replace(batch_stats={"m": jax.ShapeDtypeStruct((3,), np.float32)})
  with pytest.raises(
    checkpoint.CheckpointError, match=r"3/state: array 'batch_stats/m' was saved with shape"
  ):
    checkpoint.restore(mngr, other, shardings, Position())
  more = abstract.replace(batch_stats={"m": abstract.batch_stats["m"], "v": abstract.step})
  more_shardings = shardings.replace(batch_stats={"m": shardings.step, "v": shardings.step})
  with pytest.raises(checkpoint.CheckpointError, match="holds no array 'batch_stats/v'"):
    checkpoint.restore(mngr, more, more_shardings, Position())
  mngr.close()


def test_when_no_step_restores_the_error_names_each_and_nothing_moves(saved, tmp_path):
  shutil.copytree(saved[0] / "checkpoints", tmp_path / "checkpoints")
  for step in (1, 2, 3):
    (tmp_path / "checkpoints" / str(step) / "state" / "manifest.ocdbt").unlink()
  mngr = checkpoint.manager(tmp_path)
  with pytest.raises(
    checkpoint.CheckpointError,
    match=r"no saved step restores \(step 3: "
    r".*manifest.ocdbt: missing; step 2: .*; step 1: ",
  ):
    checkpoint.resume(mngr, *toy_abstract(), Position(), report=lambda _: None)
  assert mngr.all_steps() == [1, 2, 3] and not (tmp_path / "checkpoints_damaged").exists()
  mngr.close()


def test_a_run_of_another_task_is_not_taken_for_damage(saved, tmp_path):
  shutil.copytree(saved[0] / "checkpoints", tmp_path / "checkpoints")

  def refuse(meta):
    raise LookupError(f"holds a {meta['task']} run")

  mngr = checkpoint.manager(tmp_path)
  with pytest.raises(LookupError, match="holds a toy run"):
    checkpoint.resume(mngr, *toy_abstract(), Position(), check_meta=refuse)
  assert mngr.all_steps() == [1, 2, 3]
  mngr.close()


# --- the training loop on a damaged workdir ----------------------------------------------------


def test_train_resumes_from_the_newest_good_step_and_drops_the_later_log_rows(
  tfds_dir, tmp_path, capfd
):
  """A pretext workdir with steps 5 (good) and 7 (its state's metadata truncated: the issue's
  raw JSONDecodeError) and a log up to step 8: the run reports step 7, goes on from 5, and
  keeps the log rows up to 5. Its budget is 5 steps, so it trains none (nothing to compile),
  and the state is zeros of the model's shapes (no initializer to run)."""
  from train_runs import config, metrics
  from slicetr_jax import tasks
  from slicetr_jax.data import datasets
  from slicetr_jax.training import loop, mesh as mesh_lib, optim, recipe, state as state_lib

  c = config("pretext:tiny", tfds_dir, num_steps=5, tensorboard=False)
  abstract, _ = state_lib.state_shardings(
    tasks.get("pretext").model_config(c), optim.make_optimizer(c.optimizer, 1), mesh_lib.make_mesh()
  )
  zeros = jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), abstract)
  source = datasets.open_split(datasets.prepare(c.dataset, c.data_dir), c.train_split)
  position = iter(loop._loader(c, source, c.batch_size, c.seed, None))  # train.py's loader
  mngr = checkpoint.manager(tmp_path)
  checkpoint.save(
    mngr,
    zeros.replace(step=np.int32(5)),
    position,
    {"task": "pretext", "dataset": c.dataset, "model": "tiny", "config": recipe.to_json(c)},
  )
  mngr.wait_until_finished()
  mngr.close()
  shutil.copytree(tmp_path / "checkpoints" / "5", tmp_path / "checkpoints" / "7")
  damage(tmp_path / "checkpoints" / "7" / "state" / "_METADATA", "truncate")
  (tmp_path / "metrics.jsonl").write_text(
    "".join(json.dumps({"step": s, "loss": 1.0 / s}) + "\n" for s in (1, 2, 3, 4, 5, 6, 7, 8))
  )

  summary = loop.train_and_evaluate(c, tmp_path)
  err = capfd.readouterr().err
  assert summary["resumed_at"] == 5 and summary["steps"] == 5
  assert (
    f"checkpoint step 7: {tmp_path / 'checkpoints' / '7' / 'state' / '_METADATA'}: not "
    "valid JSON" in err
  ), err[-2000:]
  assert "trying step 5" in err and "at step 5" in err
  assert (tmp_path / "checkpoints_damaged" / "7" / "state").is_dir()
  assert [m["step"] for m in metrics(tmp_path)] == [1, 2, 3, 4, 5]
  assert "dropped 3 rows past step 5" in err


# --- the metrics log ---------------------------------------------------------------------------


def test_a_resumed_writer_drops_the_rows_past_its_step_and_a_cut_line(tmp_path):
  rows = "".join(json.dumps({"step": s, "loss": float(s)}) + "\n" for s in (5, 10, 15, 20))
  (tmp_path / "metrics.jsonl").write_text(rows + '{"step": 25, "lo')  # a kill mid-write
  writer = monitor.MetricWriter(tmp_path, tensorboard=False, resume_from=10)
  assert writer.dropped == 3
  writer.write(15, {"loss": -15.0})
  writer.close()
  logged = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
  assert logged == [
    {"step": 5, "loss": 5.0},
    {"step": 10, "loss": 10.0},
    {"step": 15, "loss": -15.0},
  ]
  # None leaves a log as it is (a reader, or a writer that is not resuming).
  monitor.MetricWriter(tmp_path, tensorboard=False).close()
  assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 3


def test_the_reader_keeps_each_step_once_from_a_log_written_before_the_fix(tmp_path):
  """A log of the old writer, resumed at 15 after a kill at 22 and again at 20: the resumed
  run's rows supersede the earlier ones from their step on."""
  steps = [5, 10, 15, 20, 20, 25, 30, 25, 30]
  (tmp_path / "metrics.jsonl").write_text(
    "".join(json.dumps({"step": s, "run": i}) + "\n" for i, s in enumerate(steps)) + "{bad\n"
  )
  got = monitor.read_metrics(tmp_path)
  assert [(r["step"], r["run"]) for r in got] == [
    (5, 0),
    (10, 1),
    (15, 2),
    (20, 4),
    (25, 7),
    (30, 8),
  ]
  from slicetr_jax.evaluation import runner

  assert runner.read_log(tmp_path) == got  # what the reports plot
  assert monitor.read_metrics(tmp_path / "nothing") == []


# --- kill -9 during saves ----------------------------------------------------------------------

KILLS = 12


def save_worker(workdir: str, num_steps: int) -> None:
  """The loop's log-then-save order on the toy state, a save every step (so that a kill lands
  in one), resuming from the newest good step: prints ``RESUMED n`` then ``SAVE n`` lines.

  With the save first, a suite run on 2026-12-17 lost step 18: Orbax had finalized it in the
  background, the kill came before its row was written, and the run resumed at step 19."""
  mngr = checkpoint.manager(workdir)
  position = Position()
  resumed = checkpoint.resume(
    mngr, *toy_abstract(), position, report=lambda m: print("REPORT", m, flush=True)
  )
  state, first = (toy_state(), 0) if resumed is None else (resumed[0], resumed[2])
  assert position.position == first
  print(f"RESUMED {first}", flush=True)
  writer = monitor.MetricWriter(workdir, tensorboard=False, resume_from=first)
  for step in range(first + 1, num_steps + 1):
    state = advance(state)
    position.position = step
    writer.write(step, {"loss": loss(state)})
    print(f"SAVE {step}", flush=True)
    checkpoint.save(mngr, jax.device_put(state), position, {"task": "toy", "step": step})
  mngr.wait_until_finished()
  writer.close()


def zygote() -> None:
  """Forks a :func:`save_worker` per ``<workdir> <num_steps>`` line of stdin, so that each
  restart costs a fork, not the imports (JAX is imported, not started, before forking); prints
  ``PID n`` (the child's, to kill) and ``EXIT code`` when it ends."""
  import traceback

  for request in sys.stdin:
    workdir, num_steps = request.split()
    sys.stdout.flush()
    pid = os.fork()
    if pid == 0:
      code = 0
      try:
        print(f"PID {os.getpid()}", flush=True)
        save_worker(workdir, int(num_steps))
      except BaseException:
        traceback.print_exc()
        code = 1
      sys.stdout.flush()
      sys.stderr.flush()
      os._exit(code)
    _, status = os.waitpid(pid, 0)
    print(f"EXIT {os.waitstatus_to_exitcode(status)}", flush=True)


def test_kill_9_during_saves_always_resumes_and_logs_each_step_once(tmp_path):
  rng = np.random.default_rng(17)
  log = open(tmp_path / "worker.log", "a")
  proc = subprocess.Popen(
    [sys.executable, __file__, "zygote"],
    stdin=subprocess.PIPE,
    stdout=subprocess.PIPE,
    stderr=log,
    text=True,
    env=dict(os.environ, JAX_PLATFORMS="cpu"),
  )
  watchdog = threading.Timer(300, proc.kill)
  watchdog.start()

  def run(num_steps, saves_before_kill=None):
    """Starts a worker; kills it after that many SAVE lines and a random pause. Returns
    (resumed from, newest finalized step before it started, exit code)."""
    complete = (
      max(
        (int(p.name) for p in (tmp_path / "checkpoints").glob("*") if p.name.isdigit()), default=0
      )
      if (tmp_path / "checkpoints").is_dir()
      else 0
    )
    proc.stdin.write(f"{tmp_path} {num_steps}\n")
    proc.stdin.flush()
    pid, resumed, saves = None, None, 0
    for line in proc.stdout:
      if line.startswith("PID"):
        pid = int(line.split()[1])
      elif line.startswith("RESUMED"):
        resumed = int(line.split()[1])
      elif line.startswith("REPORT"):
        raise AssertionError(f"a kill damaged a finalized step: {line}")
      elif line.startswith("EXIT"):
        return resumed, complete, int(line.split()[1])
      saves += line.startswith("SAVE")
      if saves == saves_before_kill:
        time.sleep(rng.uniform(0.0, 0.2))  # somewhere in the save (or the log line after it)
        os.kill(pid, signal.SIGKILL)
        saves_before_kill = None
    raise AssertionError((tmp_path / "worker.log").read_text()[-3000:])

  in_a_save = 0
  for _ in range(KILLS):
    resumed, complete, code = run(10**6, int(rng.integers(1, 5)))
    assert code == -signal.SIGKILL and resumed == complete, (resumed, complete, code)
    in_a_save += any((tmp_path / "checkpoints").glob("*.orbax-checkpoint-tmp*"))
  assert in_a_save, "no kill landed in a save"

  last = max(m["step"] for m in monitor.read_metrics(tmp_path)) + 2
  resumed, complete, code = run(last)
  assert code == 0 and resumed == complete, (tmp_path / "worker.log").read_text()[-3000:]
  proc.stdin.close()
  proc.wait(timeout=60)
  watchdog.cancel()
  lines = (tmp_path / "metrics.jsonl").read_text().splitlines()
  states = states_up_to(last)
  assert [json.loads(line) for line in lines] == [
    {"step": s, "loss": loss(states[s])} for s in range(1, last + 1)
  ]  # once each, bit-exact
  abstract, shardings = toy_abstract()
  mngr = checkpoint.manager(tmp_path)
  assert same(checkpoint.restore(mngr, abstract, shardings, Position()), states[last])
  mngr.close()


# --- eval.py --scans, each scan on its own -----------------------------------------------------


@pytest.fixture(scope="module")
def localize_run(tfds_dir, tmp_path_factory):
  """An untrained localize checkpoint (step 7) and a folder of scans: three whole ones, an
  empty one, one with every point beyond 70 m, one with NaN rows, one all NaN, a truncated one."""
  from slicetr_jax import losses
  from slicetr_jax.data import datasets
  from slicetr_jax.training import recipe

  town = datasets.prepare("synthetic_town/tiny", tfds_dir)
  train = datasets.open_split(town, "train")
  stats = losses.TranslationStats.from_poses(
    np.stack([train[i]["pose"] for i in range(len(train))])
  )
  root = tmp_path_factory.mktemp("localize")
  c = recipe.load("localize:tiny", ROOT / "configs")
  c.data_dir = str(tfds_dir)
  c.num_pairs = 1  # one (transformer, MLP) pair: eval.py's programs compile faster
  random_checkpoint(root / "run", c, step=7, translation_mean=stats.mean, translation_std=stats.std)
  test = datasets.open_split(town, "test")
  frames = [np.asarray(test[i]["points"], np.float32) for i in range(5)]
  scans = root / "scans"
  scans.mkdir()
  far = frames[3].copy()
  far[:, :3] = far[:, :3] / np.linalg.norm(far[:, :3], axis=1, keepdims=True) * 75.0
  with_nan = frames[4].copy()
  with_nan[::3, 1] = np.nan
  all_nan = frames[4].copy()
  all_nan[:, 0] = np.nan
  for name, points in [
    ("000000", frames[0]),
    ("000001", frames[1]),
    ("000002", frames[2]),
    ("000003", np.zeros((0, 4), np.float32)),
    ("000004", far),
    ("000005", with_nan),
    ("000006", all_nan),
  ]:
    (scans / f"{name}.bin").write_bytes(np.asarray(points, "<f4").tobytes())
  (scans / "000007.bin").write_bytes(b"\0" * 20)
  return {
    "workdir": root / "run",
    "scans": scans,
    "config": c,
    "frames": frames,
    "with_nan": with_nan,
  }


def test_scans_get_a_status_and_the_points_they_used(localize_run, tmp_path):
  from slicetr_jax import slicing
  from slicetr_jax.data import pipeline
  from slicetr_jax.data.real import bad_input
  from slicetr_jax.evaluation import inference, runner

  run = localize_run
  with pytest.raises(bad_input.BadInputError, match=r"000007.bin: size 20 bytes"):
    runner.localize_scans(None, run["workdir"], run["scans"], tmp_path / "strict.csv")
  out = runner.localize_scans(
    None, run["workdir"], run["scans"], tmp_path / "poses.csv", bad_input="skip"
  )
  rows = list(csv.DictReader(open(out)))
  assert [(r["file"], r["status"]) for r in rows] == [
    ("000000.bin", "ok"),
    ("000001.bin", "ok"),
    ("000002.bin", "ok"),
    ("000003.bin", "no_points"),
    ("000004.bin", "no_points"),
    ("000005.bin", "ok"),
    ("000006.bin", "no_points"),
    ("000007.bin", "truncated_scan"),
  ]
  for r in rows:  # no pose where nothing was sliced
    assert (r["x"] != "") == (r["status"] == "ok"), r
  kept = run["with_nan"][np.isfinite(run["with_nan"]).all(axis=1)]
  assert [r["nan_rows"] for r in rows] == ["0"] * 5 + [
    str(len(run["with_nan"]) - len(kept)),
    str(len(run["with_nan"])),
    "",
  ]
  # The points column is what the slicer keeps of the frame inference feeds it.
  variables, infer = inference.load(run["workdir"], run["config"])
  good = [*run["frames"][:3], kept]
  for r, frame in zip([rows[0], rows[1], rows[2], rows[5]], good):
    p, v = pipeline.pad_or_subsample(frame, infer.max_points)
    assert int(r["points"]) == int(np.sum(slicing.keep_mask(p, v, infer.slice_config))) > 0
  assert [r["points"] for r in rows[3:5]] == ["0", "0"]
  # Each pose is the scan's own: a bad scan beside it changes nothing.
  expected = inference.predict_poses(
    variables, infer, good, batch_size=run["config"].eval_batch_size
  )
  got = np.array(
    [
      [float(r[k]) for k in ("x", "y", "z", "roll", "pitch", "yaw")]
      for r in (rows[0], rows[1], rows[2], rows[5])
    ]
  )
  np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


# --- usage errors: one line each ---------------------------------------------------------------


def cli_driver(cases_file: str) -> None:
  """Runs ``main`` of train.py, then eval.py, on each case's argv in this one process (absl's
  flags are global: each script's are removed before the next is imported), and prints, per
  case, what a user would see: the SystemExit message, or the traceback."""
  import importlib
  import traceback
  from absl import flags
  from slicetr_jax.training import recipe

  results = []
  for script, cases in json.loads(pathlib.Path(cases_file).read_text()).items():
    before = set(flags.FLAGS)
    module = importlib.import_module(script)
    for argv in cases:
      for name in [f for f in flags.FLAGS if f.startswith("config.")]:  # the last case's overrides
        delattr(flags.FLAGS, name)
      flags.FLAGS.unparse_flags()
      err, message = io.StringIO(), None
      with contextlib.redirect_stderr(err):
        try:
          argv = recipe.resolve_argv([f"{script}.py", *argv], ROOT / "configs", f"{script}.py")
          sys.argv = argv  # ml_collections reads the --config.* overrides from there
          flags.FLAGS(argv)
          module.main(argv)
        except SystemExit as e:
          message = e.code
        except flags.Error as e:  # absl prints these as one "FATAL Flags parsing error" line
          message = f"{script}.py: flags: {e}"
        except BaseException:
          traceback.print_exc()
      results.append({"argv": argv[1:], "message": message, "stderr": err.getvalue()})
    for name in set(flags.FLAGS) - before:
      delattr(flags.FLAGS, name)
  print("RESULTS " + json.dumps(results, default=str))


def test_usage_errors_of_train_py_and_eval_py_are_one_line_each(
  tfds_dir, localize_run, compilation_cache, tmp_path
):
  from train_runs import process_env

  (tmp_path / "file").write_text("")
  (tmp_path / "empty").mkdir()
  every_step_damaged = tmp_path / "pretext"
  from slicetr_jax.training import recipe

  c = recipe.load("pretext:tiny", ROOT / "configs")
  c.data_dir = str(tfds_dir)
  random_checkpoint(every_step_damaged, c, step=3)
  (every_step_damaged / "checkpoints" / "3" / "meta" / "metadata").write_text("{")
  damaged = tmp_path / "damaged"
  shutil.copytree(localize_run["workdir"], damaged)
  damage(damaged / "checkpoints" / "7" / "meta" / "metadata", "garble")
  loc, scans = localize_run["workdir"], localize_run["scans"]
  data = f"--config.data_dir={tfds_dir}"
  train = [
    (
      ["--config=pretext:tiny", f"--workdir={tmp_path / 'file'}", data],
      "is a file, not a directory",
    ),
    (["--config=pretext:tiny", f"--workdir={tmp_path / 'file' / 'run'}", data], "is inside"),
    (
      ["--config=pretext:tiny", f"--workdir={tmp_path / 'w'}", data, "--config.batch_size=0"],
      "batch_size=0 must be a positive multiple",
    ),
    (
      ["--config=pretext:tiny", f"--workdir={tmp_path / 'w'}", data, "--config.log_every=0"],
      "log_every=0 must be a positive integer",
    ),
    (
      ["--config=pretext:tiny", f"--workdir={tmp_path / 'w'}", data, "--config.train_split=val"],
      "no split 'val'",
    ),
    (
      ["--config=pretext:tiny", f"--workdir={every_step_damaged}", data],
      "checkpoint step 3: .*no saved step restores \\(step 3: .*meta/metadata: not valid JSON",
    ),
    (
      ["--config=pretext:tiny", f"--workdir={tmp_path / 'w'}", data, "--num_processes=2"],
      "coordinator_address, process_id missing",
    ),
    (
      ["--config=pretext:tiny", f"--workdir={tmp_path / 'w'}", data, "--config.batch_size=abc"],
      "batch_size",
    ),
  ]
  evaluate = [
    ([f"--workdir={tmp_path / 'file'}"], "is a file, not a train.py --workdir"),
    ([f"--workdir={tmp_path / 'empty'}"], "no checkpoint in"),
    ([f"--workdir={damaged}"], "checkpoint step 7: .*/checkpoints/7/meta/metadata: not valid JSON"),
    ([f"--workdir={loc}", "--step=3"], "no step 3 .* holds steps 7"),
    ([f"--workdir={loc}", "--batch_size=0"], "--batch_size=0 must be a positive"),
    ([f"--workdir={loc}", "--split=val"], "no split 'val'"),
    ([f"--workdir={loc}", f"--out_dir={tmp_path / 'file' / 'x'}"], "is a file, not a"),
    ([f"--workdir={loc}", "--out=x.csv"], "--out and --bad_input go with --scans"),
    ([f"--workdir={loc}", f"--scans={tmp_path / 'nothing'}"], "no such folder"),
    ([f"--workdir={loc}", f"--scans={tmp_path / 'file'}"], "is a file; give the"),
    ([f"--workdir={loc}", f"--scans={tmp_path / 'empty'}"], "no \\*.bin files"),
    ([f"--workdir={loc}", f"--scans={scans}", f"--out={tmp_path}"], "is a folder"),
    ([f"--workdir={loc}", f"--scans={scans}"], "000007.bin: size 20 bytes"),
    (
      [
        f"--workdir={loc}",
        f"--scans={scans}",
        "--bad_input=skip",
        f"--map={tmp_path / 'nothing.npz'}",
      ],
      "nothing.npz: no such file",
    ),
    ([f"--workdir={loc}", "--config=pretext:tiny", data], "holds a localize run"),
  ]
  cases = {"train": [argv for argv, _ in train], "eval": [argv for argv, _ in evaluate]}
  (tmp_path / "cases.json").write_text(json.dumps(cases))
  proc = subprocess.run(
    [sys.executable, __file__, "cli", str(tmp_path / "cases.json")],
    capture_output=True,
    text=True,
    timeout=300,
    env=process_env(compilation_cache),
  )
  line = [x for x in proc.stdout.splitlines() if x.startswith("RESULTS ")]
  assert proc.returncode == 0 and line, proc.stderr[-3000:]
  results = json.loads(line[0][len("RESULTS ") :])
  for (script, (argv, expected)), got in zip(
    [("train", case) for case in train] + [("eval", case) for case in evaluate], results
  ):
    message = got["message"]
    assert isinstance(message, str), (argv, got["stderr"][-2000:])
    assert "Traceback" not in got["stderr"], (argv, got["stderr"][-2000:])
    assert message.startswith(f"{script}.py: ") and "\n" not in message, (argv, message)
    assert re.search(expected, message), (argv, message)


if __name__ == "__main__":
  if sys.argv[1] == "zygote":
    zygote()
  elif sys.argv[1] == "cli":
    cli_driver(sys.argv[2])
