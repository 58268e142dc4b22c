"""``train_and_evaluate(config, workdir)``: one run of any task, as a function.

``train.py`` is a flag-parsing shell around it; tests, notebooks and ``bench/`` call it (or
:func:`build`, the same steps without the loop) directly. The sections follow the run: mesh,
data, model, steps, loop.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import json
import pathlib
import sys
import time
from typing import Any, Callable, Iterator, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import tqdm

from slicetr_jax import tasks as tasks_lib
from slicetr_jax.data import datasets, pipeline
from slicetr_jax.slicing import SliceConfig
from slicetr_jax.training import (
  checkpoint,
  interrupts,
  mesh as mesh_lib,
  monitor,
  optim,
  prefetch,
  recipe,
  state as state_lib,
)
from slicetr_jax.training.state import TrainState


class ConfigError(ValueError):
  """A mistake in a run's config or inputs that the user can fix; the message says which."""


@dataclasses.dataclass
class Run:
  """Everything :func:`build` sets up for a run, before its loop.

  Attributes:
    task: the job (``slicetr_jax.tasks``).
    mesh, rules, batch_sharding: where arrays live.
    model_config, slice_config: the network and its slicing.
    tx: the optimizer.
    state: the train state (fresh, fine-tuned from ``init_from``, or restored).
    meta: what the checkpoints keep beside the state (task, model, config, statistics).
    train_fn: the train step with its arguments bound, not jitted.
    train_step: ``(state, batch) -> (state, metrics)``, jitted, the state donated.
    train_steps: ``(state, (batch, ...)) -> (state, metrics)``: K steps in one jitted call
      (:func:`scan_steps`), metrics with a leading (K,) axis; the state donated.
    eval_step: ``(state, batch, key) -> metrics``, jitted.
    batches: the prefetching iterator of global training batches (None without data).
    eval_batches: a function returning a fresh iterator of local eval batches.
    num_steps, steps_per_epoch: the budget.
    ckpt: the checkpoint manager; resumed_at: the step restored, or None.
  """

  task: tasks_lib.Task
  mesh: jax.sharding.Mesh
  rules: mesh_lib.Rules
  batch_sharding: jax.sharding.NamedSharding
  model_config: Any
  slice_config: SliceConfig
  tx: optax.GradientTransformation
  state: TrainState
  meta: dict[str, Any]
  train_fn: functools.partial
  train_step: Callable
  train_steps: Callable
  eval_step: Callable
  batches: Any
  eval_batches: Callable[[], Iterator[dict[str, np.ndarray]]]
  num_steps: int
  steps_per_epoch: int
  ckpt: Any
  resumed_at: int | None


def _stderr(message: str) -> None:
  print(message, file=sys.stderr)


def _loader(config, source, batch_size: int, seed: int, epochs: int | None, shuffle: bool = True):
  return pipeline.make_loader(
    source,
    pipeline.PipelineConfig(
      batch_size=batch_size // jax.process_count(),
      max_points=config.max_points,
      seed=seed,
      num_epochs=epochs,
      shuffle=shuffle,
    ),
  )


# The jitted steps of the latest runs built in this process, by everything that defines them:
# a second build of the same run (a resume, a notebook cell run again, a sweep's repeats, the
# tests' short runs) reuses their traces and compiled programs instead of tracing again and
# reading the persistent cache, which costs a tenth to a third of a compile on the CPU, more
# for larger programs (docs/training.md, "Start-up: the compilation cache").
_STEPS: collections.OrderedDict = collections.OrderedDict()
_STEPS_KEPT = 8


def _hashable(tree: Any) -> tuple:
  """A hashable key of a pytree whose leaves are hashable or NumPy values (by their bytes)."""

  def key(x):
    if not isinstance(x, (np.ndarray, np.generic)):
      return x
    x = np.asarray(x)
    return x.dtype.str, x.shape, x.tobytes()

  leaves, treedef = jax.tree_util.tree_flatten(tree)
  return treedef, tuple(map(key, leaves))


def train_step_compiler_options() -> dict[str, Any] | None:
  """XLA options for the train step's program on this process's backend (None: none).

  On the CPU, copy insertion by region analysis: by default XLA copies every parameter that
  the backward pass reads before the donated state is updated in place (230 copies in the tiny
  step), 8 bytes a parameter. The steps' bits are the same (docs/performance.md).
  """
  if jax.default_backend() != "cpu":
    return None
  return {"xla_cpu_copy_insertion_use_region_analysis": True}


class Steps(NamedTuple):
  """A run's compiled steps (see :class:`Run`)."""

  train_fn: functools.partial
  train_step: Callable
  train_steps: Callable
  eval_step: Callable


def scan_steps(
  train_fn: Callable, state: TrainState, batches: tuple[dict[str, jax.Array], ...]
) -> tuple[TrainState, dict[str, jax.Array]]:
  """K train steps in one program: ``train_fn`` scanned over K batches, in their order.

  ``(state, (batch_1, ..., batch_K)) -> (state, metrics)``, each batch a dict of (B, ...)
  arrays and each metric of shape (K,). One call per K steps saves K - 1 dispatches of the
  whole state and lets XLA reuse the step's buffers; on the tiny step (1,459 state arrays) that
  is 1.16-1.35× on 2 CPU cores, with the same bits as K calls (docs/performance.md).
  """
  stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *batches)
  return jax.lax.scan(train_fn, state, stacked)


def step_functions(
  task: tasks_lib.Task,
  model_config,
  slice_config: SliceConfig,
  tx: optax.GradientTransformation,
  meta: Mapping[str, Any],
  config: ml_collections.ConfigDict,
  shardings: TrainState,
  batch_sharding: jax.sharding.Sharding,
  donate: bool = True,
) -> Steps:
  """The train step of ``task`` with its arguments bound, the same jitted one step a call and
  K steps a call (:func:`scan_steps`), and its eval step jitted, with the run's shardings.

  The train steps donate their state (unless ``donate`` is False) and return metrics averaged
  over the global batch. The same arguments (``tx`` the same object) return the same
  functions, already compiled for what they ran on.
  """
  args = dict(model_config=model_config, slice_config=slice_config, **task.step_args(meta))
  train_args = task.train_args(config)
  key = _hashable((task.name, args, train_args, tx, shardings, batch_sharding, donate))
  if key in _STEPS:
    _STEPS.move_to_end(key)
    return _STEPS[key]
  train = functools.partial(task.train_step, tx=tx, **args, **train_args)
  jit_train = functools.partial(
    jax.jit,
    in_shardings=(shardings, batch_sharding),
    out_shardings=(shardings, None),
    donate_argnums=0 if donate else (),
    compiler_options=train_step_compiler_options(),
  )
  train_steps = functools.partial(scan_steps, train)
  train_steps.__name__ = "train_steps"  # jit's name for the program (and its cache entry)
  eval_step = jax.jit(
    functools.partial(task.eval_step, **args), in_shardings=(shardings, batch_sharding, None)
  )
  steps = Steps(train, jit_train(train), jit_train(train_steps), eval_step)
  _STEPS[key] = steps
  if len(_STEPS) > _STEPS_KEPT:
    _STEPS.popitem(last=False)
  return steps


@functools.lru_cache(maxsize=_STEPS_KEPT)
def _optimizer(config_json: str, steps_per_epoch: int) -> optax.GradientTransformation:
  """``optim.make_optimizer``, one object per optimizer config (so that the steps' cache can
  know it again)."""
  return optim.make_optimizer(json.loads(config_json), steps_per_epoch)


def build(
  config: ml_collections.ConfigDict,
  workdir: str | pathlib.Path | None,
  *,
  show: bool = True,
  donate: bool = True,
  task_meta: Mapping[str, Any] | None = None,
  steps_per_epoch: int = 1,
  model_overrides: Mapping[str, Any] | None = None,
) -> Run:
  """Sets up a run: mesh, data, model, optimizer, state (restored from ``workdir`` when it holds
  a checkpoint) and the jitted steps.

  Args:
    config: a resolved recipe (``configs/*.py`` with its overrides).
    workdir: where checkpoints go; None builds a run with no checkpoints (``bench/``).
    show: progress bars for the one-off work (translation statistics).
    donate: the train step donates its state.
    task_meta: None opens the dataset. Given, the run has no input pipeline (``bench/``
      feeds its own batches) and this is the task's meta from the data (``num_classes``,
      translation statistics).
    steps_per_epoch: without a dataset, the epoch length of the learning-rate schedule.
    model_overrides: ``ModelConfig`` fields set after the recipe's (benchmarks, ablations).

  Raises:
    ConfigError: a mistake the user can fix (sizes, dataset, split, init_from, workdir).
  """
  try:
    task = tasks_lib.get(config.task)
  except ValueError as e:
    raise ConfigError(str(e)) from None
  is_lead = jax.process_index() == 0
  if workdir is not None:
    workdir = pathlib.Path(workdir).expanduser()
    if workdir.exists() and not workdir.is_dir():
      raise ConfigError(f"--workdir={workdir} is a file, not a directory")
    above = next(p for p in workdir.absolute().parents if p.exists())
    if not above.is_dir():
      raise ConfigError(f"--workdir={workdir} is inside {above}, a file, not a directory")

  # --- Mesh -----------------------------------------------------------------------------------
  try:
    rules = mesh_lib.check_rules(config.mesh.rules)
    mesh = mesh_lib.make_mesh(config.mesh.data, config.mesh.model)
  except ValueError as e:
    raise ConfigError(str(e)) from None
  for name in ("batch_size", "eval_batch_size"):
    size = config[name]
    if size < 1 or size % mesh.shape["data"] or size % jax.process_count():
      raise ConfigError(
        f"{name}={size} must be a positive multiple of the "
        f"{mesh.shape['data']} data shards and {jax.process_count()} processes"
      )
  for name in (
    "max_points",
    "log_every",
    "eval_every",
    "checkpoint_every",
    "keep_checkpoints",
    "steps_per_call",
  ):
    if not config[name] >= 1:
      raise ConfigError(f"{name}={config[name]} must be a positive integer")
  for name in ("num_steps", "num_epochs", "prefetch"):
    if (config[name] or 0) < 0:
      raise ConfigError(f"{name}={config[name]} must be >= 0")
  batch_sharding = mesh_lib.batch_sharding(mesh, rules)

  # --- Data -----------------------------------------------------------------------------------
  data = task_meta is None
  if data:
    try:
      builder = datasets.prepare(
        config.dataset, config.data_dir, config.manual_dir, config.bad_input
      )
      train_source = datasets.open_split(builder, config.train_split)
      eval_source = datasets.open_split(builder, config.eval_split)
    except (ValueError, FileNotFoundError) as e:
      raise ConfigError(str(e)) from None
    info = builder.info
    for name in task.features:
      if name not in info.features:
        raise ConfigError(
          f"task {task.name!r} needs a {name!r} feature; {config.dataset} has "
          f"{', '.join(info.features)}"
        )
    dataset_meta = task.dataset_meta(info)
    steps_per_epoch = len(train_source) // config.batch_size
    if steps_per_epoch == 0:
      raise ConfigError(
        f"batch_size={config.batch_size} is larger than the {len(train_source)} "
        f"examples of {config.dataset}:{config.train_split}"
      )
  else:
    train_source = eval_source = None
    dataset_meta = dict(task_meta)
  num_steps = config.num_steps or config.num_epochs * steps_per_epoch

  # --- Model ----------------------------------------------------------------------------------
  slice_config = SliceConfig(**config.slicing)
  try:  # the task checks its network against the recipe (the slices' D, for the Slice Transformer)
    model_config = task.model_config(config, dataset_meta).replace(**(model_overrides or {}))
  except ValueError as e:
    raise ConfigError(str(e)) from None

  # --- Optimizer and state --------------------------------------------------------------------
  try:
    tx = _optimizer(json.dumps(config.optimizer.to_dict(), sort_keys=True), steps_per_epoch)
  except ValueError as e:
    raise ConfigError(str(e)) from None
  abstract_state, shardings = state_lib.state_shardings(model_config, tx, mesh, rules)
  batches = None
  if data:
    # Global device batches, built on a thread `config.prefetch` steps ahead of the loop.
    batches = prefetch.Prefetcher(
      iter(_loader(config, train_source, config.batch_size, config.seed, None)),
      lambda b: mesh_lib.global_batch(b, batch_sharding, task.batch_keys),
      depth=config.prefetch,
    )
  ckpt, resumed, resumed_at = None, None, None
  if workdir is not None:
    try:
      ckpt = checkpoint.manager(workdir, keep=config.keep_checkpoints)
    except OSError as e:
      raise ConfigError(f"--workdir={workdir}: cannot create it ({e.strerror})") from None

    def check_meta(saved: Mapping[str, Any]) -> None:
      if (saved.get("task"), saved.get("model")) != (task.name, config.model):
        raise ConfigError(
          f"{workdir} holds a {saved.get('task')} run of model "
          f"{saved.get('model')!r}, not {task.name} of {config.model!r}; use "
          "another --workdir (or --config.init_from to fine-tune from it)"
        )

    # A damaged step is reported and the next older one tried (checkpoint.resume).
    try:
      resumed = checkpoint.resume(
        ckpt,
        abstract_state,
        shardings,
        batches,
        check_meta=check_meta,
        report=_stderr if is_lead else lambda _: None,
      )
    except checkpoint.CheckpointError as e:
      raise ConfigError(str(e)) from None
  if resumed is not None:
    state, saved_meta, resumed_at = resumed
    meta = {**dataset_meta, **saved_meta}
    if is_lead:
      print(f"resumed from {ckpt.directory} at step {resumed_at}", file=sys.stderr)
  else:
    state = state_lib.create(model_config, tx, shardings, jax.random.key(config.seed))
    meta = {"task": task.name, "dataset": config.dataset, "model": config.model, **dataset_meta}
    if config.init_from:
      try:
        params, batch_stats, step = checkpoint.load_backbone(
          config.init_from, abstract_state, shardings
        )
      except (FileNotFoundError, ValueError) as e:
        raise ConfigError(str(e)) from None
      state = state_lib.with_backbone(state, params, batch_stats)
      meta["init_from"] = f"{pathlib.Path(config.init_from).expanduser().resolve()} @ {step}"
      if is_lead:
        print(f"backbone from {meta['init_from']}; heads fresh", file=sys.stderr)
    if train_source is not None:
      meta.update(task.fit_meta(train_source, show and is_lead))
  meta["config"] = recipe.to_json(config)  # the config of the latest save: eval.py reads it

  # --- Steps ----------------------------------------------------------------------------------
  try:
    steps = step_functions(
      task, model_config, slice_config, tx, meta, config, shardings, batch_sharding, donate
    )
  except ValueError as e:
    raise ConfigError(str(e)) from None
  eval_batches = (
    (lambda: iter(_loader(config, eval_source, config.eval_batch_size, 0, 1, shuffle=False)))
    if eval_source is not None
    else (lambda: iter(()))
  )
  return Run(
    task=task,
    mesh=mesh,
    rules=rules,
    batch_sharding=batch_sharding,
    model_config=model_config,
    slice_config=slice_config,
    tx=tx,
    state=state,
    meta=meta,
    train_fn=steps.train_fn,
    train_step=steps.train_step,
    train_steps=steps.train_steps,
    eval_step=steps.eval_step,
    batches=batches,
    eval_batches=eval_batches,
    num_steps=num_steps,
    steps_per_epoch=steps_per_epoch,
    ckpt=ckpt,
    resumed_at=resumed_at,
  )


def evaluate_during_training(run: Run, state: TrainState, max_batches: int) -> dict[str, float]:
  """Mean eval metrics (``eval_`` keys) over the eval split, or its first ``max_batches``."""
  sums, batches = {}, 0
  for i, batch in enumerate(run.eval_batches()):
    if i == max_batches:
      break
    metrics = jax.device_get(
      run.eval_step(
        state,
        mesh_lib.global_batch(batch, run.batch_sharding, run.task.batch_keys),
        jax.random.fold_in(jax.random.key(0), i),
      )
    )
    for k, v in metrics.items():
      sums[k] = sums.get(k, 0.0) + np.asarray(v, np.float64)
    batches += 1
  return run.task.reduce_eval(sums, batches) if batches else {}


def train_and_evaluate(
  config: ml_collections.ConfigDict, workdir: str | pathlib.Path
) -> dict[str, Any]:
  """Trains ``config``'s task in ``workdir``, resuming from its latest checkpoint.

  Writes ``<workdir>/metrics.jsonl`` (one JSON line per logged step), TensorBoard events and
  checkpoints (the state, the input position and the meta, resolved config included); shows a
  progress bar on the lead process. SIGINT / SIGTERM save a checkpoint and end the run early.

  Returns:
    The summary: ``steps`` (done), ``num_steps``, ``resumed_at``, ``stopped_by`` (a signal
    number or None), ``seconds``, ``frames_per_s`` (median over the logged windows, or None),
    ``train`` and ``eval`` (the last logged metrics), ``checkpoint`` (latest step directory),
    ``kept`` (saved steps), ``metrics`` (the JSONL path), ``tensorboard`` (a path or None),
    ``title`` and ``summary_keys``.

  Raises:
    ConfigError: a mistake the user can fix.
    interrupts.Diverged: the loss became non-finite; its message names the last good
      checkpoint. Nothing was saved past it.
  """
  started = time.perf_counter()
  workdir = pathlib.Path(workdir).expanduser()
  run = build(config, workdir)
  task, ckpt, batches, num_steps = run.task, run.ckpt, run.batches, run.num_steps
  is_lead = jax.process_index() == 0
  state = run.state

  # --- Loop -----------------------------------------------------------------------------------
  first = int(jax.device_get(state.step))
  # Rows past the restored step are logged again below: the writer drops the old ones.
  writer = monitor.MetricWriter(
    workdir, enabled=is_lead, tensorboard=config.tensorboard, resume_from=first
  )
  if writer.dropped:
    _stderr(
      f"{writer.path}: dropped {writer.dropped} rows past step {first}, the step resumed "
      "from (they are logged again)"
    )
  bar = tqdm.tqdm(
    total=num_steps,
    initial=first,
    disable=not is_lead,
    unit="step",
    desc=f"{task.name} {config.variant}",
  )
  window, unchecked, timed, tick = [], [], 0, time.perf_counter()
  last_train, last_eval, frames_per_s, stopped_by = {}, {}, [], None
  compiled = set()  # the call sizes run so far: the first call of each compiles its program

  def call_size(done: int) -> int:
    """Steps in the next call: ``steps_per_call`` where no log, eval, checkpoint or the end
    falls before its last step, else 1 (so that those land on the steps they name)."""
    events = (config.log_every, config.eval_every, config.checkpoint_every)
    upto = min(num_steps, *(done // every * every + every for every in events))
    return config.steps_per_call if upto - done >= config.steps_per_call else 1

  def check_finite():
    if not unchecked:
      return
    losses = jax.device_get([loss for _, loss in unchecked])
    steps = [start + i for (start, _), loss in zip(unchecked, losses) for i in range(loss.size)]
    unchecked.clear()
    bad = interrupts.first_non_finite(steps, np.concatenate([np.ravel(x) for x in losses]))
    if bad:
      raise interrupts.Diverged(*bad)

  try:
    with mesh_lib.activate(run.mesh, run.rules), interrupts.StopRequest() as stop:
      step = first
      while step < num_steps:
        n = call_size(step)
        if n == 1:
          state, metrics = run.train_step(state, next(batches))
        else:
          state, metrics = run.train_steps(state, tuple(next(batches) for _ in range(n)))
        window.append(metrics)
        unchecked.append((step + 1, metrics["loss"]))
        step += n
        if n not in compiled:  # frames/s leaves out compilation
          compiled.add(n)
          jax.block_until_ready(metrics)
          timed, tick = 0, time.perf_counter()
        else:
          timed += n
        bar.update(n)
        record = {}
        if step % config.log_every == 0 or step == num_steps:
          check_finite()
          logged = jax.device_get(window)
          last_train = {
            k: float(np.mean(np.concatenate([np.ravel(m[k]) for m in logged]))) for k in logged[0]
          }
          if timed:
            last_train["frames_per_s"] = timed * config.batch_size / (time.perf_counter() - tick)
            frames_per_s.append(last_train["frames_per_s"])
          window, timed, tick = [], 0, time.perf_counter()
          bar.set_postfix(
            {short: f"{last_train[k]:.3g}" for k, short in task.shown.items() if k in last_train}
          )
          record.update(last_train)
        paused = time.perf_counter()  # frames/s counts training only
        if step % config.eval_every == 0 or step == num_steps:
          last_eval = evaluate_during_training(run, state, config.eval_batches)
          record.update(last_eval)
        signum = (
          stop.agreed() if (jax.process_count() == 1 or step % config.log_every == 0) else None
        )
        save = step % config.checkpoint_every == 0 or step == num_steps or signum
        if save:
          check_finite()  # never checkpoint (nor log past) a diverged state
        # The row before the save: a checkpoint Orbax finalizes in the background then never
        # exists without its rows, so a kill between the two cannot lose a step on resume.
        writer.write(step, record)
        if save:
          state = checkpoint.save(ckpt, state, batches, run.meta)
        tick += time.perf_counter() - paused
        if signum:
          stopped_by = signum
          break
  except interrupts.Diverged as e:
    ckpt.wait_until_finished()
    bar.close()
    last_good = ckpt.latest_step()
    raise interrupts.Diverged(
      e.step,
      e.value,
      last_good=(
        f"step {last_good} in {ckpt.directory}"
        if last_good is not None
        else "none (no checkpoint was written yet)"
      ),
    ) from None
  finally:
    batches.close()
    writer.close()
  bar.close()
  ckpt.wait_until_finished()

  latest = ckpt.latest_step()
  return {
    "title": f"{task.name} ({config.variant})",
    "steps": int(jax.device_get(state.step)),
    "num_steps": num_steps,
    "resumed_at": run.resumed_at,
    "stopped_by": stopped_by,
    "seconds": time.perf_counter() - started,
    "frames_per_s": float(np.median(frames_per_s)) if frames_per_s else None,
    "train": last_train,
    "eval": last_eval,
    "checkpoint": str(ckpt.directory / str(latest)) if latest is not None else None,
    "kept": list(ckpt.all_steps()),
    "metrics": str(writer.path),
    "tensorboard": str(writer.tensorboard_dir) if writer.tensorboard_dir else None,
    "summary_keys": task.summary_keys,
  }
