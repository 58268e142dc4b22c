"""Trains a Slice Transformer.

    python train.py --config=pretext:tiny --workdir=/tmp/pretext_tiny
    python train.py --config=configs/pretext.py:tiny --config.batch_size=4 --workdir=...

``--config`` takes a recipe name (``pretext``), ``name:variant`` or a path with an optional
``:variant``; ``--config.key=value`` overrides any field. A run resumes from the latest
checkpoint in ``--workdir``. Built so far: the pretext task. Localization and classification
training are the rest of the Training issue; their configs exit with a clear message.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import pathlib
import sys
import time

from absl import app, flags, logging
import jax
from ml_collections import config_flags
import numpy as np
import optax
import tensorflow_datasets as tfds
import tqdm

from slicetr_jax import model as model_lib
from slicetr_jax.data import pipeline, synthetic_town
from slicetr_jax.slicing import SliceConfig
from slicetr_jax.training import checkpoint, mesh as mesh_lib, state as state_lib, steps

CONFIGS_DIR = pathlib.Path(__file__).resolve().parent / "configs"
FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", None, "Recipe: NAME, NAME:VARIANT or path/to/file.py[:VARIANT].",
                                lock_config=True)
flags.DEFINE_string("workdir", None, "Checkpoints and metrics go here; a run resumes from it.")
flags.mark_flags_as_required(["config", "workdir"])


def _load_recipe(path: str, variant: str):
  spec = importlib.util.spec_from_file_location("recipe", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(variant or None)


def resolve_config_argv(argv: list[str]) -> list[str]:
  """Rewrites ``--config=NAME[:VARIANT]`` to ``configs/NAME.py[:VARIANT]``, and checks every
  ``--config.key=value`` names a field of that recipe, before anything is built."""
  out, recipe = [], None
  for arg in argv:
    if arg.startswith("--config="):
      path, _, variant = arg.split("=", 1)[1].partition(":")
      if not path.endswith(".py") and "/" not in path:
        if not (CONFIGS_DIR / f"{path}.py").exists():
          known = sorted(p.stem for p in CONFIGS_DIR.glob("*.py"))
          raise SystemExit(f"train.py: no recipe {path!r}; expected one of {known} or a path")
        path = str(CONFIGS_DIR / f"{path}.py")
      if not pathlib.Path(path).exists():
        raise SystemExit(f"train.py: no config file {path}")
      try:
        recipe = _load_recipe(path, variant)
      except ValueError as e:
        raise SystemExit(f"train.py: {e}") from None
      arg = f"--config={path}" + (f":{variant}" if variant else "")
    out.append(arg)
  for arg in argv:
    if arg.startswith("--config.") and recipe is not None:
      key = arg[len("--config."):].split("=", 1)[0]
      node = recipe
      for i, part in enumerate(key.split(".")):
        if not hasattr(node, "keys") or part not in node:
          where = ".".join(key.split(".")[:i]) or "the config"
          fields = sorted(node.keys()) if hasattr(node, "keys") else []
          raise SystemExit(f"train.py: --config.{key}: {where} has no field {part!r}; "
                           f"fields: {', '.join(fields)}")
        node = node[part]
  return out


def global_batch(local: dict[str, np.ndarray], sharding) -> dict[str, jax.Array]:
  """Each process holds its shard of the batch; assemble the global, data-sharded arrays."""
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(v)) for k, v in local.items()}


def main(argv: list[str]) -> None:
  del argv
  logging.set_verbosity(logging.WARNING)  # Orbax logs every file it writes at INFO
  config = FLAGS.config
  workdir = pathlib.Path(FLAGS.workdir).expanduser()
  if config.task != "pretext":
    raise app.UsageError(f"train.py: task {config.task!r} is not built yet; only 'pretext' trains "
                         "so far (the rest of the Training issue)")
  is_lead = jax.process_index() == 0

  # --- Mesh -----------------------------------------------------------------------------------
  mesh = mesh_lib.make_mesh(config.mesh.data, config.mesh.model)
  if config.batch_size % mesh.shape["data"] or config.batch_size % jax.process_count():
    raise app.UsageError(f"batch_size={config.batch_size} must divide over {mesh.shape['data']} "
                         f"data shards and {jax.process_count()} processes")
  batch_sharding = mesh_lib.batch_sharding(mesh)

  # --- Data -----------------------------------------------------------------------------------
  name, _, variant = config.dataset.partition("/")
  if name != "synthetic_town":
    raise app.UsageError(f"train.py: dataset {config.dataset!r} is not built yet; use "
                         f"synthetic_town/{{{','.join(synthetic_town.CONFIGS)}}}")
  builder = synthetic_town.builder(variant or "tiny", config.data_dir)
  builder.download_and_prepare()  # a no-op once generated
  sources = tfds.data_source(config.dataset, data_dir=config.data_dir)
  local_batch = config.batch_size // jax.process_count()
  make = lambda split, seed, epochs: pipeline.make_loader(sources[split], pipeline.PipelineConfig(
      batch_size=local_batch, max_points=config.max_points, seed=seed, num_epochs=epochs))
  train_iter = iter(make(config.train_split, config.seed, None))
  steps_per_epoch = len(sources[config.train_split]) // config.batch_size
  num_steps = config.num_epochs * steps_per_epoch

  # --- Model ----------------------------------------------------------------------------------
  slice_config = SliceConfig(**config.slicing)
  model_config = model_lib.get_preset(config.model, task="pretext")
  if model_config.points_per_slice != slice_config.points_per_slice:
    raise app.UsageError(f"slicing.points_per_slice={slice_config.points_per_slice} must equal "
                         f"the {config.model!r} preset's D={model_config.points_per_slice}")

  # --- Optimizer and state --------------------------------------------------------------------
  tx = optax.adam(config.optimizer.learning_rate, b1=config.optimizer.b1, b2=config.optimizer.b2)
  abstract_state, shardings = state_lib.state_shardings(model_config, tx, mesh)
  ckpt = checkpoint.manager(workdir, keep=config.keep_checkpoints)
  if ckpt.latest_step() is not None:
    state = checkpoint.restore(ckpt, abstract_state, shardings, train_iter)
    if is_lead:
      print(f"resumed from {ckpt.directory} at step {int(state.step)}", file=sys.stderr)
  else:
    state = state_lib.create(model_config, tx, shardings, jax.random.key(config.seed))

  # --- Steps ----------------------------------------------------------------------------------
  train_step = jax.jit(
      functools.partial(steps.pretext_train_step, model_config=model_config,
                        slice_config=slice_config, tx=tx,
                        yaw_jitter=float(np.deg2rad(config.yaw_jitter_deg))),
      in_shardings=(shardings, batch_sharding), out_shardings=(shardings, None), donate_argnums=0)
  eval_step = jax.jit(
      functools.partial(steps.pretext_eval_step, model_config=model_config,
                        slice_config=slice_config),
      in_shardings=(shardings, batch_sharding, None))

  def evaluate() -> dict[str, float]:
    totals, n = {}, 0
    for i, batch in enumerate(make(config.eval_split, 0, 1)):
      if i == config.eval_batches:
        break
      m = jax.device_get(eval_step(state, global_batch(batch, batch_sharding),
                                   jax.random.fold_in(jax.random.key(0), i)))
      totals = {k: totals.get(k, 0.0) + float(v) for k, v in m.items()}
      n += 1
    return {f"eval_{k}": v / max(n, 1) for k, v in totals.items()}

  # --- Loop -----------------------------------------------------------------------------------
  log = (workdir / "metrics.jsonl").open("a") if is_lead else None
  first = int(jax.device_get(state.step))
  bar = tqdm.tqdm(total=num_steps, initial=first, disable=not is_lead, unit="step",
                  desc=f"pretext {config.variant}")
  window, timed, tick = [], 0, time.perf_counter()
  for step in range(first + 1, num_steps + 1):
    state, metrics = train_step(state, global_batch(next(train_iter), batch_sharding))
    window.append(metrics)
    if step == first + 1:  # frames/s leaves out compilation
      jax.block_until_ready(metrics)
      tick = time.perf_counter()
    else:
      timed += 1
    bar.update(1)
    record = {}
    if step % config.log_every == 0 or step == num_steps:
      means = {k: float(np.mean([jax.device_get(m[k]) for m in window])) for k in window[0]}
      if timed:
        means["frames_per_s"] = timed * config.batch_size / (time.perf_counter() - tick)
      window, timed, tick = [], 0, time.perf_counter()
      bar.set_postfix(loss=f"{means['loss']:.3f}", acc=f"{means['accuracy']:.3f}",
                      fps=f"{means.get('frames_per_s', 0):.1f}")
      record.update(means)
    if step % config.eval_every == 0 or step == num_steps:
      record.update(evaluate())
    if step % config.checkpoint_every == 0 or step == num_steps:
      state = checkpoint.save(ckpt, state, train_iter)
    if record and log is not None:
      log.write(json.dumps({"step": step, **record}) + "\n")
      log.flush()
  bar.close()
  ckpt.wait_until_finished()
  if log is not None:
    log.close()


if __name__ == "__main__":
  app.run(main, argv=resolve_config_argv(sys.argv))
