"""Training runs of the pretext recipe: configs, logging, resume, faults, signals, fine-tuning.

The runs call ``loop.train_and_evaluate`` in this process; only the kill and signal test starts
``train.py`` subprocesses. A persistent compilation cache (tests/conftest.py) lets the runs of
one task share their compiled steps.
"""

import json
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import optax
import pytest

from train_runs import ROOT, command, config, metrics, process_env, steps_saved, train

from slicetr_jax import model, tasks
from slicetr_jax.training import (
  checkpoint,
  host_memory,
  interrupts,
  loop,
  mesh as mesh_lib,
  monitor,
  optim,
  recipe,
  state as state_lib,
)

CONFIGS_DIR = ROOT / "configs"


def _abstract_state():
  """(abstract state, shardings) of the quickstart's pretext run (the `straight` run's)."""
  tx = optim.make_optimizer(recipe.base("pretext", "tiny").optimizer, steps_per_epoch=1)
  return state_lib.state_shardings(model.get_preset("tiny"), tx, mesh_lib.make_mesh())


def _sums(workdir, step: int) -> dict:
  """A checkpoint's ``sums`` item: every array's CRC-32 and shape, by name."""
  return json.loads((workdir / "checkpoints" / str(step) / "sums" / "metadata").read_text())


def _untimed(rows: list[dict]) -> list[dict]:
  """Logged rows without frames/s, the one field that depends on the machine's speed."""
  return [{k: v for k, v in m.items() if k != "frames_per_s"} for m in rows]


def restore_params(workdir):
  abstract, shardings = _abstract_state()
  mngr = checkpoint.manager(workdir)

  class Iterator:
    def set_state(self, s):
      pass

  return checkpoint.restore(mngr, abstract, shardings, Iterator())


# --- configs ---------------------------------------------------------------------------------


def resolve(argv):
  return recipe.resolve_argv(argv, CONFIGS_DIR, "train.py")


@pytest.mark.parametrize("name", ["pretext", "localize", "classify"])
def test_config_names_resolve_to_recipe_files(name):
  path = CONFIGS_DIR / f"{name}.py"
  assert resolve(["x", f"--config={name}"]) == ["x", f"--config={path}"]
  assert resolve([f"--config={name}:tiny"]) == [f"--config={path}:tiny"]
  assert resolve([f"--config={path}:tiny", "--config.batch_size=4"]) == [
    f"--config={path}:tiny",
    "--config.batch_size=4",
  ]


@pytest.mark.parametrize(
  "argv, message",
  [
    (["--config=pretxt"], "no recipe 'pretxt'"),
    (["--config=pretext:huge"], "unknown variant 'huge'"),
    (["--config=localize:huge"], "unknown variant 'huge'"),
    (["--config=configs/nothing.py"], "no config file"),
    (["--config=pretext", "--config.batchsize=4"], "has no field 'batchsize'"),
    (["--config=pretext", "--config.optimizer.lr=1"], "optimizer has no field 'lr'"),
    (["--config=classify", "--config.pose_loss.init_s_t=1"], "has no field 'pose_loss'"),
    (["--config=pretext", "--config.model.fused_bn=false"], r"model is a value \('paper'\)"),
  ],
)
def test_bad_configs_fail_before_anything_is_built(argv, message):
  with pytest.raises(SystemExit, match=message):
    resolve(argv)


@pytest.mark.parametrize(
  "overrides, message",
  [
    ({"batch_size": 0}, "batch_size=0 must be a positive multiple"),
    ({"batch_size": 4096}, "larger than the"),
    ({"slicing.points_per_slice": 32}, "must equal the 'tiny' preset's D=64"),
    ({"mesh.rules": (("batch", "rows"),)}, r"mesh.rules\[0\]: expected a pair"),
    ({"optimizer.learning_rate": -1.0}, "learning_rate: expected > 0"),
    ({"train_split": "train+val"}, "no split 'val'"),
    ({"manual_dir": " "}, "manual_dir=' ' is empty"),
  ],
)
def test_config_mistakes_are_one_clear_error(tfds_dir, tmp_path, overrides, message):
  with pytest.raises(loop.ConfigError, match=message):
    loop.build(config("pretext:tiny", tfds_dir, **overrides), tmp_path)


def test_an_empty_data_dir_is_refused_not_taken_for_the_current_directory(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)  # where TFDS would have written the dataset
  with pytest.raises(loop.ConfigError, match="data_dir='' is empty"):
    loop.build(config("pretext:tiny", ""), tmp_path / "run")
  assert list(tmp_path.iterdir()) == []


def test_a_workdir_that_is_a_file_is_refused(tfds_dir, tmp_path):
  (tmp_path / "file").write_text("")
  with pytest.raises(loop.ConfigError, match="is a file, not a directory"):
    loop.build(config("pretext:tiny", tfds_dir), tmp_path / "file")


def test_unknown_dataset_or_split_is_refused_with_the_known_ones(tfds_dir):
  from slicetr_jax.data import datasets

  with pytest.raises(
    ValueError, match="unknown; expected one of .*synthetic_town/.*kitti_odometry/"
  ):
    datasets.prepare("kitty/00", tfds_dir)
  with pytest.raises(ValueError, match="has no config 'huge'"):
    datasets.prepare("synthetic_town/huge", tfds_dir)
  with pytest.raises(ValueError, match="no split 'val'.*test"):
    datasets.open_split(datasets.prepare("synthetic_town/tiny", tfds_dir), "train+val")


def test_every_task_is_one_object_and_no_entry_point_names_one():
  assert set(tasks.TASKS) == {"pretext", "localize", "pointloc", "classify"}
  with pytest.raises(ValueError, match="unknown task 'segment'"):
    tasks.get("segment")
  import re

  pattern = re.compile(r"task ==|\[task\]")
  files = [
    ROOT / "train.py",
    ROOT / "eval.py",
    *ROOT.glob("bench/*.py"),
    *ROOT.glob("scripts/*.py"),
    *(ROOT / "slicetr_jax").rglob("*.py"),
  ]
  hits = [
    f"{f.relative_to(ROOT)}:{i + 1}"
    for f in files
    if f.name != "tasks.py"
    for i, line in enumerate(f.read_text().splitlines())
    if pattern.search(line)
  ]
  assert not hits, hits


# --- the quickstart, unchanged ---------------------------------------------------------------

# The first 20 steps of `python train.py --config=pretext:tiny` (seed 0), as the code before the
# redesign (2fe6d1e) logged them (its metrics.jsonl, and a 20-step run with eval every 10 steps on
# 2 batches), and the eval it scored. The quickstart's schedule is constant, so these are the
# first rows of the full 2,940-step run.
#
# XLA compiles for the host CPU, and its vector width changes the rounding: the same code logs
# other numbers on an AVX-512 Xeon, an AVX2 EPYC and an AVX-512 EPYC. So each CPU kind has its own
# reference, each logged by that commit on such a machine. The runs use flax's BatchNorm then ReLU
# (fused_bn=False), the arithmetic that code had: the fused op computes the same formula in fewer
# passes, which rounds alike on the Xeon but not on the EPYC (its step-1 loss there is 2e-5
# off, and Adam's lr·sign(g) steps grow that); tests/test_model_options.py compares the two.
QUICKSTART = {
  "GenuineIntel avx512": {
    5: (3.5527470111846924, 0.02500000037252903, 14442.6953125),
    10: (3.3870697021484375, 0.0, 9645.990234375),
    15: (3.7989208698272705, 0.02500000037252903, 7291.63134765625),
    20: (3.6792235374450684, 0.05000000074505806, 5200.2392578125),
  },
  "AuthenticAMD avx2": {  # 2026-12-17, AMD EPYC (KVM), 2 cores
    5: (3.4997916221618652, 0.05000000074505806, 15176.5576171875),
    10: (3.3614211082458496, 0.05000000074505806, 11708.298828125),
    15: (3.9553139209747314, 0.0, 8685.0830078125),
    20: (4.029295921325684, 0.07500000298023224, 6828.5908203125),
  },
  "AuthenticAMD avx512": {  # 2026-12-24, AMD EPYC (Zen 5, KVM), 2 cores
    5: (3.3437302112579346, 0.02500000037252903, 16213.5546875),
    10: (3.378690004348755, 0.0, 10359.3935546875),
    15: (3.788618564605713, 0.05000000074505806, 7846.02880859375),
    20: (3.6856117248535156, 0.02500000037252903, 5814.875),
  },
}
QUICKSTART_EVAL = {
  "GenuineIntel avx512": {10: (4.916006565093994, 0.0), 20: (5.568742752075195, 0.0)},
  "AuthenticAMD avx2": {10: (4.910825252532959, 0.0), 20: (5.467757940292358, 0.0)},
  "AuthenticAMD avx512": {10: (4.773801565170288, 0.0), 20: (4.721825361251831, 0.0)},
}


def cpu_kind() -> str:
  """The CPU's vendor and widest vector extension, as in /proc/cpuinfo ('' where unreadable)."""
  try:
    info = pathlib.Path("/proc/cpuinfo").read_text()
  except OSError:
    return ""
  fields = dict(line.split(":", 1) for line in info.splitlines()[:30] if ":" in line)
  fields = {k.strip(): v.strip() for k, v in fields.items()}
  flags = set(fields.get("flags", "").split())
  width = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "other"
  return f"{fields.get('vendor_id', '')} {width}"


# The quickstart's recipe as it stands, for the 20 steps above; checkpoints at 10 and 20 (which
# the resume test needs; saving changes nothing in the run). Every pretext run of this file
# uses these settings, so they share one compiled train step and eval step.
QUICKSTART_RUN = {
  "num_steps": 20,
  "eval_every": 10,
  "eval_batches": 2,
  "checkpoint_every": 10,
  "fused_bn": False,
}


def test_the_quickstart_logs_the_losses_it_logged_before_the_redesign(straight):
  """The `straight` run is the quickstart's recipe, unchanged but for the 20-step budget, the
  eval and checkpoint intervals, and flax's unfused BatchNorm (see QUICKSTART)."""
  workdir, summary = straight
  c = recipe.load("pretext:tiny", CONFIGS_DIR)
  c.data_dir = checkpoint.read_meta(checkpoint.manager(workdir))["config"]["data_dir"]
  for key, value in QUICKSTART_RUN.items():
    c[key] = value
  assert checkpoint.read_meta(checkpoint.manager(workdir))["config"] == recipe.to_json(c)
  assert summary["steps"] == 20
  logged = {m["step"]: m for m in metrics(workdir)}
  assert sorted(logged) == [5, 10, 15, 20]
  kind = cpu_kind()
  if kind not in QUICKSTART:
    pytest.skip(
      f"no reference recorded on a {kind or 'unknown'} CPU: run commit 2fe6d1e's "
      "train.py --config=pretext:tiny with these settings there to record one"
    )
  for step, (loss, accuracy, grad_norm) in QUICKSTART[kind].items():
    got = logged[step]
    np.testing.assert_allclose(
      [got["loss"], got["accuracy"], got["grad_norm"]],
      [loss, accuracy, grad_norm],
      rtol=1e-6,
      err_msg=f"step {step}",
    )
  for step, (loss, accuracy) in QUICKSTART_EVAL[kind].items():
    np.testing.assert_allclose(
      [logged[step]["eval_loss"], logged[step]["eval_accuracy"]],
      [loss, accuracy],
      rtol=1e-6,
      err_msg=f"eval at step {step}",
    )


# --- pretext: logging, resume, divergence ------------------------------------------------------


@pytest.fixture(scope="module")
def straight(tfds_dir, tmp_path_factory):
  """20 pretext steps of the quickstart's recipe in one run (checkpoints at 10 and 20)."""
  workdir = tmp_path_factory.mktemp("straight")
  summary = train("pretext:tiny", tfds_dir, workdir, QUICKSTART_RUN)
  return workdir, summary


def test_a_run_logs_checkpoints_and_summarizes(straight):
  workdir, summary = straight
  assert steps_saved(workdir) == [10, 20]
  logged = metrics(workdir)
  assert [m["step"] for m in logged] == [5, 10, 15, 20]
  assert all(m["loss"] > 0 and 0 <= m["accuracy"] <= 1 for m in logged)
  # Steps 1-5 are one call (steps_per_call), which compiled: frames/s leaves compiles out.
  assert "frames_per_s" not in logged[0] and all(m["frames_per_s"] > 0 for m in logged[1:])
  assert "eval_accuracy" in logged[1] and "eval_loss" in logged[3]
  text = monitor.format_summary(summary)
  assert "slicetr_jax train: pretext (tiny)" in text
  assert "20 / 20" in text and "metrics" in text
  if monitor.tensorboard_available():
    assert list((workdir / "tensorboard").glob("events.out.tfevents.*"))


def test_the_checkpoint_keeps_the_resolved_config(straight):
  workdir, _ = straight
  meta = checkpoint.read_meta(checkpoint.manager(workdir))
  saved = recipe.from_json(meta["config"])
  assert saved.task == "pretext" and saved.num_steps == 20 and saved.max_points == 16384
  assert (saved.eval_batches, saved.checkpoint_every) == (2, 10)  # overrides, not the recipe's
  assert tuple(map(tuple, saved.mesh.rules)) == mesh_lib.DEFAULT_RULES


def test_ten_steps_then_a_restart_then_ten_more_equal_twenty_straight(
  tfds_dir, straight, tmp_path, monkeypatch
):
  """The straight run's workdir as it stood after step 10 (the step-20 checkpoint and the
  later metrics removed) is a 10-step run; restarting it to 20 must give the same state.

  The loop also writes a step's row before it saves that step (a kill between the two must
  not leave a final checkpoint without its row): each save sees its step's row on disk."""
  workdir, _ = straight
  save, seen = checkpoint.save, []

  def save_and_see(mngr, state, *args, **kwargs):
    seen.append((int(jax.device_get(state.step)), metrics(tmp_path)[-1]["step"]))
    return save(mngr, state, *args, **kwargs)

  monkeypatch.setattr(checkpoint, "save", save_and_see)
  shutil.copytree(workdir, tmp_path, dirs_exist_ok=True)
  shutil.rmtree(tmp_path / "checkpoints" / "20")
  shutil.rmtree(tmp_path / "tensorboard", ignore_errors=True)
  lines = [m for m in metrics(workdir) if m["step"] <= 10]
  (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
  second = train("pretext:tiny", tfds_dir, tmp_path, QUICKSTART_RUN)
  assert second["resumed_at"] == 10 and seen == [(20, 20)]
  # The same numbers in every array of the two step-20 states: their checkpoints' CRC-32s
  # (one per array, of the bytes saved), without two restores of 1,458 arrays (~2 s each).
  a, b = _sums(workdir, 20), _sums(tmp_path, 20)
  assert a["crc32"].keys() == a["shape"].keys()  # every array has its CRC
  assert len(a["crc32"]) == len(jax.tree_util.tree_leaves(_abstract_state()[0]))
  assert a == b
  assert _untimed(metrics(tmp_path)[-2:]) == _untimed(metrics(workdir)[-2:])


def test_steps_per_call_runs_the_same_steps_as_one_call_each(tfds_dir, straight, tmp_path):
  """K steps a call (one scanned program) log and save what one step a call does, to the bit.
  12 steps of the recipe's 5 a call, with logs every 5 and evals and checkpoints every 10:
  calls of 5, 5, 1 and 1 steps (no call passes the end), so both programs run. The settings are
  the straight run's but for the step count, which the schedule does not depend on: the K-step
  program and the eval step are the straight run's, already compiled, and the one-step program
  (which no other test of the file runs) compiles once for both runs. Their states at step 10
  are also the straight run's."""
  one, five = tmp_path / "one", tmp_path / "five"
  assert config("pretext:tiny", tfds_dir, QUICKSTART_RUN).steps_per_call == 5
  summary = train("pretext:tiny", tfds_dir, five, QUICKSTART_RUN, num_steps=12)
  train("pretext:tiny", tfds_dir, one, QUICKSTART_RUN, num_steps=12, steps_per_call=1)
  assert summary["steps"] == 12
  assert [m["step"] for m in metrics(five)] == [5, 10, 12]
  assert _untimed(metrics(five)) == _untimed(metrics(one))
  assert steps_saved(five) == steps_saved(one) == [10, 12]
  assert _sums(five, 10) == _sums(one, 10) == _sums(straight[0], 10)
  assert _sums(five, 12) == _sums(one, 12)


def test_a_second_build_of_the_same_run_reuses_its_jitted_steps(tfds_dir):
  """A run built again in the process (a resume, a notebook cell run again) gets the same
  jitted steps, so it neither traces nor compiles them again; anything that defines the
  steps (the optimizer, the pose statistics, donation) gets its own."""
  c = config("pretext:tiny", tfds_dir)
  a, b = [loop.build(c, None, show=False, task_meta={}) for _ in range(2)]
  assert b.train_step is a.train_step and b.train_steps is a.train_steps and b.tx is a.tx
  assert b.eval_step is a.eval_step

  pose = model.get_preset("tiny", head="pose")
  _, shardings = state_lib.state_shardings(pose, a.tx, a.mesh)

  def steps(tx=a.tx, mean=0.0, donate=True):
    meta = {"translation_mean": [0.0, 0.0, mean], "translation_std": [1.0, 1.0, 1.0]}
    return loop.step_functions(
      tasks.get("localize"), pose, a.slice_config, tx, meta, c, shardings, a.batch_sharding, donate
    )[1]

  assert steps() is steps()
  assert steps(mean=1.0) is not steps() and steps(donate=False) is not steps()
  assert steps(tx=optax.adam(1e-3)) is not steps()


def test_a_run_of_another_task_in_the_workdir_is_refused(tfds_dir, straight, tmp_path):
  shutil.copytree(straight[0] / "checkpoints", tmp_path / "checkpoints")
  with pytest.raises(loop.ConfigError, match="holds a pretext run"):
    loop.build(config("localize:tiny", tfds_dir), tmp_path)


def test_a_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(
  tfds_dir, straight, tmp_path, monkeypatch
):
  """The straight run's step-10 checkpoint, resumed into the parameters an absurd update
  leaves (each one times 1e30: finite, but the forward pass overflows), with a checkpoint
  every 5 steps: steps 11-15 run as one call, step 11's loss is non-finite, and the run stops
  naming step 11, without saving over step 10 or at step 15. The quickstart's own steps, which the straight run compiled: a learning rate
  that overflows would be a constant of a step that compiles for it alone (16 s)."""
  workdir, _ = straight
  shutil.copytree(workdir / "checkpoints", tmp_path / "checkpoints")
  shutil.rmtree(tmp_path / "checkpoints" / "20")
  resume = checkpoint.resume

  def overflowed(*args, **kwargs):
    state, meta, step = resume(*args, **kwargs)
    # On the host: an eager multiply would compile a program per leaf shape.
    big = lambda x: jax.device_put(np.asarray(x) * np.float32(1e30), x.sharding)
    return state.replace(params=jax.tree_util.tree_map(big, state.params)), meta, step

  monkeypatch.setattr(checkpoint, "resume", overflowed)
  with pytest.raises(interrupts.Diverged, match=r"non-finite.*at step 11\b") as e:
    train("pretext:tiny", tfds_dir, tmp_path, {**QUICKSTART_RUN, "checkpoint_every": 5})
  assert "last good checkpoint is step 10" in str(e.value)
  assert steps_saved(tmp_path) == [10]
  assert _sums(tmp_path, 10) == _sums(workdir, 10)  # step 10 as it was saved


def _last_logged(workdir) -> int:
  """The last step in ``metrics.jsonl`` (0 if none); a line that a kill cut short is skipped."""
  records = monitor.read_metrics(workdir)
  return records[-1]["step"] if records else 0


def _wait_for(predicate, proc, timeout=300):
  deadline = time.monotonic() + timeout
  while not predicate():
    if proc.poll() is not None:
      raise AssertionError(f"train.py exited early: {proc.communicate()[1][-3000:]}")
    if time.monotonic() > deadline:
      proc.kill()
      raise AssertionError("timed out")
    time.sleep(0.2)


def test_kill_9_resumes_from_the_last_complete_checkpoint_and_sigterm_saves(
  tfds_dir, compilation_cache, tmp_path
):
  # The recipe's own settings on one (transformer, MLP) pair (train_runs.SHALLOW): the first
  # process compiles its steps into --compilation_cache (which wins over the session's
  # JAX_COMPILATION_CACHE_DIR), the second loads them from there. A checkpoint every 10 steps
  # (not 5): the kill lands once step 10's is complete, the steps after it are lost; each save
  # more cost ~3 s of CPU and tested nothing new.
  cache = tmp_path / "compiled"
  flags = [
    "--config.num_steps=400",
    "--config.checkpoint_every=10",
    "--config.eval_every=1000",
    "--config.num_pairs=1",
    f"--compilation_cache={cache}",
  ]
  train_steps = lambda: sorted(p.name for p in cache.glob("jit_train_step*-cache"))
  env = process_env(compilation_cache)
  proc = subprocess.Popen(
    command(tfds_dir, "pretext:tiny", tmp_path, *flags, settings={}),
    env=env,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  ckpts = tmp_path / "checkpoints"
  _wait_for(lambda: ckpts.is_dir() and any(s >= 10 for s in steps_saved(tmp_path)), proc)
  # train.py re-executed itself with glibc's huge-page tunable, in the same process (PID).
  if host_memory.huge_page_environment(env, host_memory.glibc_version(), host_memory.thp_mode()):
    environ = pathlib.Path(f"/proc/{proc.pid}/environ").read_bytes().split(b"\0")
    assert b"GLIBC_TUNABLES=glibc.malloc.hugetlb=1" in environ
  proc.send_signal(signal.SIGKILL)
  proc.communicate()
  complete = steps_saved(tmp_path)  # finalized step directories only; partial ones are tmp dirs
  logged = _last_logged(tmp_path)  # the killed run may have logged past its last checkpoint
  compiled = train_steps()
  assert len(compiled) == 1, compiled

  proc = subprocess.Popen(
    command(tfds_dir, "pretext:tiny", tmp_path, *flags, settings={}),
    env=env,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )
  # The resumed run first drops the rows past its checkpoint, then logs its own. (A poll that
  # misses the shortened log waits for the new run to pass the old one.)
  _wait_for(lambda: (last := _last_logged(tmp_path)) <= complete[-1] or last > logged, proc)
  _wait_for(lambda: _last_logged(tmp_path) > complete[-1] + 5, proc)
  proc.send_signal(signal.SIGTERM)
  out, err = proc.communicate(timeout=300)
  assert f"at step {complete[-1]}" in err, err[-3000:]
  assert proc.returncode == 128 + signal.SIGTERM, err[-3000:]
  assert "stopped by SIGTERM" in out
  stopped_at = steps_saved(tmp_path)[-1]
  assert stopped_at > complete[-1] + 5 and stopped_at >= metrics(tmp_path)[-1]["step"]
  # The same entry, read without JAX's warning: the resumed run's step came from the cache.
  assert train_steps() == compiled and "Error reading persistent compilation" not in err


@pytest.mark.parametrize(
  "flag, message",
  [
    ("--config.batch_size=abc", "batch_size"),  # refused by the flag parser
    ("--config.batch_size=0", "train.py: batch_size=0 must be a positive multiple"),
  ],
)
def test_usage_errors_of_train_py_are_one_line(tfds_dir, tmp_path, flag, message):
  result = subprocess.run(
    [
      sys.executable,
      str(ROOT / "train.py"),
      "--config=pretext:tiny",
      f"--workdir={tmp_path}",
      f"--config.data_dir={tfds_dir}",
      flag,
    ],
    capture_output=True,
    text=True,
    timeout=120,
    env=process_env(tmp_path / "cache"),
  )
  assert result.returncode != 0
  assert "Traceback" not in result.stderr, result.stderr[-2000:]
  assert message in result.stderr, result.stderr[-2000:]


# --- fine-tuning -----------------------------------------------------------------------------


def test_init_from_loads_the_backbone_and_leaves_fresh_heads(straight):
  workdir, _ = straight
  pretext = restore_params(workdir)
  config_ = model.get_preset("tiny", head="pose")
  # The localize recipe's optimizer: this state is the one tests/test_train_tasks.py's
  # localize run creates, one compiled initializer for both (the persistent cache).
  tx = optim.make_optimizer(recipe.load("localize:tiny", CONFIGS_DIR).optimizer, 1)
  abstract, shardings = state_lib.state_shardings(config_, tx, mesh_lib.make_mesh())
  fresh = state_lib.create(config_, tx, shardings, jax.random.key(0))
  params, batch_stats, step = checkpoint.load_backbone(workdir, abstract, shardings)
  assert step == 20
  tuned = state_lib.with_backbone(fresh, params, batch_stats)
  for got, want in zip(
    jax.tree_util.tree_leaves((tuned.params["backbone"], tuned.batch_stats["backbone"])),
    jax.tree_util.tree_leaves((pretext.params["backbone"], pretext.batch_stats["backbone"])),
  ):
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
  for name in ("localization_head", "pose_loss_weights"):
    for got, want in zip(
      jax.tree_util.tree_leaves(tuned.params[name]), jax.tree_util.tree_leaves(fresh.params[name])
    ):
      np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_init_from_refuses_a_missing_or_mismatched_checkpoint(straight, tmp_path):
  config_ = model.get_preset("small", head="pose")
  abstract, shardings = state_lib.state_shardings(config_, optax.adam(1e-3), mesh_lib.make_mesh())
  with pytest.raises(FileNotFoundError, match="no checkpoint"):
    checkpoint.load_backbone(tmp_path, abstract, shardings)
  with pytest.raises(ValueError, match="other shapes"):
    checkpoint.load_backbone(straight[0], abstract, shardings)
