"""Batch inference with a trained checkpoint: the functions a notebook or ``eval.py`` calls.

    variables, infer = inference.load("/tmp/loc")           # params + BatchNorm statistics
    poses = inference.predict_poses(variables, infer, frames)  # (B, 6) meters and radians
    out = inference.localize(variables, infer, frames, vmap)   # + registration to the map

Frames go in as they come from a sensor: a list of (N_i, 3 or 4) arrays, in the sensor frame.
Slicing, and for localization the translation normalization, happen inside, exactly as in the
eval step. A frame with more than ``max_points`` rows keeps an even stride of them, so a
frame's prediction does not depend on the others in its batch.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib
from typing import Any, Iterator, Mapping, Sequence

import jax
import ml_collections
import numpy as np

from slicetr_jax import losses, tasks
from slicetr_jax import model as model_lib
from slicetr_jax.data import pipeline
from slicetr_jax.slicing import SliceConfig
from slicetr_jax.training import checkpoint, recipe

Variables = Mapping[str, Any]


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
  """What inference needs besides the variables.

  Attributes:
    task: the job's name ('pretext', 'localize', 'pointloc', 'classify'; ``slicetr_jax.tasks``).
    model_config: the network (a ``model.ModelConfig`` or ``model.PointLocConfig``).
    slice_config: the slicing geometry it was trained with.
    max_points: Nmax, rows per frame after padding or subsampling.
    step_args: the job's step arguments from the checkpoint (localize: ``stats``, the training
      split's translation statistics).
    step: the checkpoint step the variables come from, if loaded from one.
  """

  task: str
  model_config: model_lib.NetworkConfig
  slice_config: SliceConfig
  max_points: int
  step_args: Mapping[str, Any] = dataclasses.field(default_factory=dict)
  step: int | None = None

  @property
  def stats(self) -> losses.TranslationStats | None:
    return self.step_args.get("stats")


def saved_config(workdir: str | pathlib.Path, step: int | None = None) -> ml_collections.ConfigDict:
  """The resolved config a train.py run saved with its checkpoint (default: the latest).

  Raises:
    FileNotFoundError: no checkpoint (or no such step) in ``workdir``.
    ValueError: the checkpoint predates saved configs; pass the recipe (``--config``).
  """
  _, mngr, step = checkpoint.find(workdir, "checkpoint", step)
  return _config_in(checkpoint.read_meta(mngr, step), workdir, step)


def _config_in(
  meta: Mapping[str, Any], workdir: str | pathlib.Path, step: int
) -> ml_collections.ConfigDict:
  if "config" not in meta:
    raise ValueError(
      f"{workdir}: the checkpoint at step {step} holds no config (written before "
      "configs were saved); pass the recipe it was trained with (--config)"
    )
  return recipe.from_json(meta["config"])


def load(
  workdir: str | pathlib.Path,
  config: ml_collections.ConfigDict | None = None,
  step: int | None = None,
) -> tuple[dict[str, Any], InferenceConfig]:
  """Restores the variables of a train.py run for inference (not its optimizer state).

  Args:
    workdir: the run's ``--workdir``.
    config: the recipe it was trained with; None reads the one saved in the checkpoint.
    step: a saved step; None is the latest.

  Returns:
    (``{'params', 'batch_stats'}`` on the first device, the :class:`InferenceConfig`).

  Raises:
    FileNotFoundError: no checkpoint, or no such step, in ``workdir``.
    ValueError: the checkpoint holds another task or model than ``config``.
  """
  _, mngr, step = checkpoint.find(workdir, "checkpoint", step)
  meta = checkpoint.read_meta(mngr, step)
  if config is None:
    config = _config_in(meta, workdir, step)
  if (meta.get("task"), meta.get("model")) != (config.task, config.model):
    raise ValueError(
      f"{workdir} holds a {meta.get('task')} run of model {meta.get('model')!r}, "
      f"but the config is {config.task} of {config.model!r}; pass the recipe it "
      "was trained with"
    )
  task = tasks.get(config.task)
  try:
    meta = task.complete_meta(meta, lambda: checkpoint.saved_shapes(workdir, step))
    model_config = task.model_config(config, meta)
    step_args = task.step_args(meta)
  except ValueError as e:
    raise ValueError(f"{workdir}: {e}") from None
  variables, step = checkpoint.load_variables(
    workdir, model_lib.abstract_variables(model_config), step=step
  )
  return variables, InferenceConfig(
    task=task.name,
    model_config=model_config,
    slice_config=SliceConfig(**config.slicing),
    max_points=config.max_points,
    step_args=step_args,
    step=step,
  )


def fit_frames(frames: Sequence[Any] | np.ndarray, max_points: int) -> dict[str, np.ndarray]:
  """Frames to a padded batch ``{'points': (B, Nmax, 4), 'valid': (B, Nmax)}``.

  Args:
    frames: B arrays (N_i, 3) or (N_i, 4) [x, y, z(, intensity)], or one (B, N, 3|4) array.
    max_points: Nmax.

  Raises:
    ValueError: naming the frame that is not (N, 3|4) or holds non-finite values.
  """
  points, valid = [], []
  for i, frame in enumerate(frames):
    frame = np.asarray(frame, np.float32)
    if frame.ndim != 2 or frame.shape[1] not in (3, 4):
      raise ValueError(f"frame {i}: expected points of shape (N, 3) or (N, 4), got {frame.shape}")
    if not np.all(np.isfinite(frame)):
      rows = np.flatnonzero(~np.all(np.isfinite(frame), axis=1))
      raise ValueError(f"frame {i}: rows {rows[:10].tolist()} hold non-finite values")
    if frame.shape[1] == 3:  # no intensity: the network reads x, y, z only
      frame = np.concatenate([frame, np.zeros((len(frame), 1), np.float32)], axis=1)
    p, v = pipeline.pad_or_subsample(frame, max_points)
    points.append(p)
    valid.append(v)
  if not points:
    raise ValueError("no frames given")
  return {"points": np.stack(points), "valid": np.stack(valid)}


@functools.partial(jax.jit, static_argnames=("task", "model_config", "slice_config"))
def _predict(variables, batch, step_args, *, task, model_config, slice_config):
  return tasks.get(task).predict(
    variables, batch, model_config=model_config, slice_config=slice_config, **step_args
  )


def predict_batch(
  variables: Variables, config: InferenceConfig, batch: Mapping[str, np.ndarray]
) -> np.ndarray:
  """The task's prediction for a padded batch (``points`` (B, Nmax, 4), ``valid`` (B, Nmax)):
  ``slicetr_jax.tasks.Task.predict``, compiled once per task, network and batch shape.

  Returns:
    localize, pointloc: (B, 6) poses, meters and radians; pretext: (24, B) predicted labels,
    row ``l`` for the frames shuffled by permutation ``l``; classify: (B, C) logits.
  """
  batch = {"points": batch["points"], "valid": batch["valid"]}
  return np.asarray(
    _predict(
      variables,
      batch,
      dict(config.step_args),
      task=config.task,
      model_config=config.model_config,
      slice_config=config.slice_config,
    )
  )


def fit_batch(
  frames: Sequence[Any], batch_size: int, max_points: int
) -> tuple[dict[str, np.ndarray], int]:
  """(padded batch of exactly ``batch_size`` frames, number of real frames). A short batch is
  filled up by repeating its last frame, so every batch has one shape and compiles once."""
  chunk = list(frames)
  real = len(chunk)
  if not 0 < real <= batch_size:
    raise ValueError(f"fit_batch: expected 1 to {batch_size} frames, got {real}")
  return fit_frames(chunk + [chunk[-1]] * (batch_size - real), max_points), real


def batches(
  frames: Sequence[Any], batch_size: int, max_points: int
) -> Iterator[tuple[dict[str, np.ndarray], int]]:
  """:func:`fit_batch` over consecutive chunks of ``batch_size`` frames."""
  for start in range(0, len(frames), batch_size):
    yield fit_batch(frames[start : start + batch_size], batch_size, max_points)


def predict_poses(
  variables: Variables, config: InferenceConfig, frames: Sequence[Any], batch_size: int = 8
) -> np.ndarray:
  """Localizes frames against the map the checkpoint was trained on.

  Args:
    variables: ``{'params', 'batch_stats'}`` of a localization model (:func:`load`).
    config: its :class:`InferenceConfig`.
    frames: B frames, each (N_i, 3 or 4) float, sensor frame.
    batch_size: frames per compiled call.

  Returns:
    (B, 6) float32 poses [x, y, z, roll, pitch, yaw] in the map frame, meters and radians in
    [-pi, pi).
  """
  if not tasks.get(config.task).predicts_poses:
    raise ValueError(f"predict_poses needs a localization model, got task {config.task!r}")
  out = [
    predict_batch(variables, config, batch)[:real]
    for batch, real in batches(frames, batch_size, config.max_points)
  ]
  return np.concatenate(out).astype(np.float32)


def localize(
  variables: Variables,
  config: InferenceConfig,
  frames: Sequence[Any],
  vmap: Any,
  registration: Any = None,
  batch_size: int = 8,
  show_progress: bool = False,
) -> dict[str, np.ndarray]:
  """Both stages: :func:`predict_poses`, then each pose registered against the map.

  Args:
    vmap: a ``slicetr_jax.registration.VoxelMap`` (``registration.load(path)``).
    registration: a ``RegistrationConfig`` (default: the recipes' ``refine`` defaults, with the
      global search for the network's priors).

  Returns:
    ``regressed`` (B, 6), the network's poses; ``pose`` (B, 6), the refined ones (a frame whose
    registration did not converge keeps its regressed pose); ``registered`` (B, 6), the
    registration's own result; and its ``fitness``, ``structure_fitness``, ``converged``,
    ``rmse``, ``iterations``, ``condition`` per frame.
  """
  from slicetr_jax.registration import refine  # the second stage, only when asked for

  regressed = predict_poses(variables, config, frames, batch_size)
  settings = registration or refine.registration_config(None)
  out = refine.refine_frames(
    vmap, list(frames), regressed, settings, batch_size=batch_size, show_progress=show_progress
  )
  pose = np.where(out["converged"][:, None], out["pose"], regressed).astype(np.float32)
  return {
    "regressed": regressed,
    "pose": pose,
    "registered": out["pose"],
    **{k: out[k] for k in refine.OUTPUTS},
  }
