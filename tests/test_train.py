"""train.py: recipe resolution, early config errors, a pretext run, and exact resume."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import train  # noqa: E402

FAST = ["--config.max_points=2048", "--config.batch_size=16", "--config.eval_batches=1",
        "--config.log_every=5", "--config.eval_every=15", "--config.checkpoint_every=15"]


def run(workdir, data_dir, *flags, cache=None):
  env = dict(os.environ, PYTHONPATH=str(ROOT))
  if cache:  # a persistent compilation cache makes the later runs cheaper
    env["JAX_COMPILATION_CACHE_DIR"] = str(cache)
  return subprocess.run([sys.executable, str(ROOT / "train.py"), "--config=pretext:tiny",
                         f"--workdir={workdir}", f"--config.data_dir={data_dir}", *FAST, *flags],
                        capture_output=True, text=True, timeout=600, env=env)


def metrics(workdir):
  return [json.loads(line) for line in (pathlib.Path(workdir) / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
  from slicetr_jax.data import synthetic_town
  data_dir = tmp_path_factory.mktemp("tfds")
  synthetic_town.builder("tiny", data_dir).download_and_prepare()
  return data_dir


def test_config_names_resolve_to_recipe_files():
  path = ROOT / "configs" / "pretext.py"
  assert train.resolve_config_argv(["x", "--config=pretext"]) == ["x", f"--config={path}"]
  assert train.resolve_config_argv(["--config=pretext:tiny"]) == [f"--config={path}:tiny"]
  assert train.resolve_config_argv([f"--config={path}:tiny", "--config.batch_size=4"]) == [
      f"--config={path}:tiny", "--config.batch_size=4"]


@pytest.mark.parametrize("argv, message", [
    (["--config=pretxt"], "no recipe 'pretxt'"),
    (["--config=pretext:huge"], "unknown variant 'huge'"),
    (["--config=configs/nothing.py"], "no config file"),
    (["--config=pretext", "--config.batchsize=4"], "has no field 'batchsize'"),
    (["--config=pretext", "--config.optimizer.lr=1"], "optimizer has no field 'lr'"),
])
def test_bad_configs_fail_before_anything_is_built(argv, message):
  with pytest.raises(SystemExit, match=message):
    train.resolve_config_argv(argv)


def test_bad_value_is_refused_by_the_flag_parser(tmp_path):
  result = subprocess.run([sys.executable, str(ROOT / "train.py"), "--config=pretext:tiny",
                           f"--workdir={tmp_path}", "--config.batch_size=abc"],
                          capture_output=True, text=True, timeout=120)
  assert result.returncode != 0 and "batch_size" in result.stderr


def test_pretext_run_checkpoints_and_resumes_exactly(tiny_data, tmp_path):
  """Run 30 steps; drop the step-30 checkpoint; rerun. The rerun resumes at step 15 and must
  log bit-identical step-30 metrics: params, optimizer state, RNG and the input iterator all
  come back from the checkpoint."""
  cache, workdir = tmp_path / "jax_cache", tmp_path / "run"
  first = run(workdir, tiny_data, "--config.num_epochs=2", cache=cache)
  assert first.returncode == 0, first.stderr[-3000:]
  ckpts = workdir / "checkpoints"
  assert sorted(p.name for p in ckpts.iterdir() if p.name.isdigit()) == ["15", "30"]
  logged = metrics(workdir)
  assert [m["step"] for m in logged] == [5, 10, 15, 20, 25, 30]
  assert all(m["frames_per_s"] > 0 for m in logged) and "eval_accuracy" in logged[2]
  assert all(m["loss"] > 0 and 0 <= m["accuracy"] <= 1 for m in logged)

  shutil.rmtree(ckpts / "30")
  again = run(workdir, tiny_data, "--config.num_epochs=2", cache=cache)
  assert again.returncode == 0, again.stderr[-3000:]
  assert "at step 15" in again.stderr
  rerun = metrics(workdir)[len(logged):]
  assert [m["step"] for m in rerun] == [20, 25, 30]
  for want, got in zip(logged[3:], rerun):
    for key in ("loss", "accuracy", "grad_norm"):
      assert got[key] == want[key], (want["step"], key)
  assert rerun[-1]["eval_loss"] == logged[-1]["eval_loss"]
