"""Test helper: training runs of the recipes, in this process (``loop.train_and_evaluate``), or
as ``train.py`` subprocesses for the tests of signals and kills."""

import json
import os
import pathlib
import sys

from slicetr_jax.training import loop, recipe

ROOT = pathlib.Path(__file__).resolve().parents[1]

# sort=xla: a step without host callbacks, so the compilation cache can keep it.
FAST = {
  "slicing.sort": "xla",
  "max_points": 2048,
  "batch_size": 16,
  "eval_batch_size": 16,
  "eval_batches": 1,
  "log_every": 5,
  "eval_every": 10,
  "checkpoint_every": 10,
}
# FAST on a Slice Transformer of one (transformer, MLP) pair instead of three: every block of
# the network, in a program that traces and compiles in about half the time. The tests of the
# loop's mechanics run it; the quickstart's tests and the learning test keep the recipe's 3.
SHALLOW = {**FAST, "num_pairs": 1}


def config(name: str, data_dir, settings=SHALLOW, **overrides):
  """The recipe ``name`` with ``settings`` (the SHALLOW ones unless given), ``data_dir`` and
  ``overrides`` (dotted keys as ``a__b`` or in a dict passed as ``**{"a.b": v}``)."""
  c = recipe.load(name, ROOT / "configs")
  for key, value in {**settings, "data_dir": str(data_dir), **overrides}.items():
    *parents, field = key.replace("__", ".").split(".")
    node = c
    for part in parents:
      node = node[part]
    node[field] = value
  return c


def train(name: str, data_dir, workdir, settings=SHALLOW, **overrides) -> dict:
  """``train_and_evaluate`` of the recipe ``name`` (SHALLOW settings unless given) in
  ``workdir``."""
  return loop.train_and_evaluate(config(name, data_dir, settings, **overrides), workdir)


def command(data_dir, name, workdir, *flags, settings=SHALLOW):
  fast = [f"--config.{k}={v}" for k, v in settings.items()]
  return [
    sys.executable,
    str(ROOT / "train.py"),
    f"--config={name}",
    f"--workdir={workdir}",
    f"--config.data_dir={data_dir}",
    *fast,
    *flags,
  ]


def process_env(cache_dir):
  return dict(
    os.environ,
    PYTHONPATH=str(ROOT),
    JAX_COMPILATION_CACHE_DIR=str(cache_dir),
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
  )


def metrics(workdir):
  path = pathlib.Path(workdir) / "metrics.jsonl"
  return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def steps_saved(workdir):
  return sorted(
    int(p.name) for p in (pathlib.Path(workdir) / "checkpoints").iterdir() if p.name.isdigit()
  )
