"""Evaluation of a train.py run as functions: whole splits into reports, or a folder of scans.

    metrics = runner.evaluate(config, workdir, ["test", "test_far"])   # what eval.py does

Unlike the eval inside training, which uses whole batches only, :func:`predict_split` pads the
last batch (repeating its last frame) and drops the copies, so every frame of the split is
scored once. What is predicted, scored and plotted is the task's (``slicetr_jax.tasks``).
"""

from __future__ import annotations

import csv
import datetime
import json
import pathlib
import sys
from typing import Any, Mapping, Sequence

import ml_collections
import numpy as np
import tqdm

from slicetr_jax import tasks
from slicetr_jax.data import datasets
from slicetr_jax.data.real import kitti
from slicetr_jax.evaluation import inference, report


def predict_split(variables: Mapping[str, Any], config: inference.InferenceConfig,
                  source: Sequence[Mapping[str, Any]], batch_size: int = 8, *,
                  show_progress: bool = True, desc: str = "eval") -> dict[str, np.ndarray]:
  """Runs the task's prediction on every example of ``source`` (a TFDS data source or a list).

  Returns:
    ``prediction``: localize (N, 6) poses; pretext (N, 24) the label predicted for each frame
    shuffled by each permutation; classify (N, C) logits. Plus the examples' own features of
    the task's ``carried`` (e.g. ``pose`` (N, 6)) that the dataset has. Examples with a
    ``sequence_id`` and ``frame_id`` come back sorted by them, in drive order.
  """
  n = len(source)
  if n == 0:
    raise ValueError("predict_split: the split has no examples")
  task = tasks.get(config.task)
  carried = {k: [] for k in task.carried}
  outputs = []
  with tqdm.tqdm(total=n, desc=desc, unit="frame", disable=not show_progress, leave=False) as bar:
    for start in range(0, n, batch_size):
      examples = [source[i] for i in range(start, min(start + batch_size, n))]
      for k in list(carried):
        if k not in examples[0]:
          del carried[k]
        else:
          carried[k].extend(np.asarray(e[k]) for e in examples)
      batch, real = inference.fit_batch([e["points"] for e in examples], batch_size,
                                        config.max_points)
      outputs.append(task.per_example(inference.predict_batch(variables, config, batch), real))
      bar.update(real)
  result = {"prediction": np.concatenate(outputs)}
  result.update({k: np.stack(v) for k, v in carried.items()})
  if "sequence_id" in result and "frame_id" in result:  # drive order, for plots and the CSV
    order = np.lexsort((result["frame_id"], result["sequence_id"]))
    result = {k: v[order] for k, v in result.items()}
  return result


def read_log(workdir: str | pathlib.Path) -> list[dict]:
  """The run's ``metrics.jsonl`` records (none if it has no log)."""
  path = pathlib.Path(workdir) / "metrics.jsonl"
  if not path.exists():
    return []
  return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def evaluate(config: ml_collections.ConfigDict | None, workdir: str | pathlib.Path,
             splits: Sequence[str] | None = None, *, step: int | None = None,
             batch_size: int | None = None, out_dir: str | pathlib.Path | None = None,
             show_progress: bool = True) -> dict[str, dict[str, Any]]:
  """Scores a run's checkpoint on whole splits and writes one report per split.

  Args:
    config: the recipe the run trained with; None reads the config saved in the checkpoint.
    workdir: the run's ``--workdir``.
    splits: TFDS split names (default: the config's ``eval_split``).
    step: the checkpoint step (default: the latest).
    batch_size: frames per call (default: the config's ``eval_batch_size``).
    out_dir: where reports go, one folder per split (default: ``<workdir>/eval``).

  Returns:
    split -> the task's scores (what ``metrics.json`` holds under ``metrics``).

  Raises:
    FileNotFoundError: no checkpoint, or no such step.
    ValueError: a config, dataset or split that does not fit the checkpoint.
  """
  workdir = pathlib.Path(workdir).expanduser().resolve()
  if config is None:
    config = inference.saved_config(workdir, step)
  variables, infer = inference.load(workdir, config, step)
  task = tasks.get(config.task)
  batch_size = batch_size or config.eval_batch_size
  print(f"checkpoint {workdir / 'checkpoints' / str(infer.step)}", file=sys.stderr)
  builder = datasets.prepare(config.dataset, config.data_dir, config.manual_dir, config.bad_input)
  splits = list(splits or [config.eval_split])
  sources = {split: datasets.open_split(builder, split) for split in splits}
  context = task.report_context(builder)
  groups = datasets.report_groups(builder)
  training_log = read_log(workdir)
  out_root = pathlib.Path(out_dir).expanduser() if out_dir else workdir / "eval"
  out = {}
  for split, source in sources.items():
    result = predict_split(variables, infer, source, batch_size, desc=f"eval {split}",
                           show_progress=show_progress)
    scores = task.score(result, groups=groups, **context)
    header = {"task": task.name, "dataset": config.dataset, "split": split,
              "model": config.model, "checkpoint": str(workdir / "checkpoints" / str(infer.step)),
              "step": infer.step, "examples": len(source),
              "evaluated": datetime.datetime.now().isoformat(timespec="seconds")}
    path = report.write(out_root / split.replace("/", "_"), task=task, result=result,
                        scores=scores, header=header, training_log=training_log, **context)
    print(f"{split}: {task.headline(scores)}  ->  {path}")
    out[split] = scores
  return out


def localize_scans(config: ml_collections.ConfigDict | None, workdir: str | pathlib.Path,
                   folder: str | pathlib.Path, out: str | pathlib.Path | None = None, *,
                   step: int | None = None, batch_size: int | None = None) -> pathlib.Path:
  """Writes ``file, x, y, z, roll, pitch, yaw`` (meters, radians) for every ``*.bin`` scan
  (KITTI Velodyne format) of ``folder`` into ``out`` (default ``<folder>/poses.csv``).

  Raises:
    ValueError: the run does not predict poses, or the folder holds no scans.
  """
  if config is None:
    config = inference.saved_config(workdir, step)
  variables, infer = inference.load(workdir, config, step)
  if not tasks.get(infer.task).predicts_poses:
    raise ValueError(f"--scans needs a localize run, not {infer.task}")
  folder = pathlib.Path(folder).expanduser()
  out = pathlib.Path(out).expanduser() if out else folder / "poses.csv"
  batch_size = batch_size or config.eval_batch_size
  files = sorted(folder.glob("*.bin"))
  if not files:
    raise ValueError(f"--scans={folder}: no *.bin files there")
  rows = []
  for start in tqdm.trange(0, len(files), batch_size, desc="localize", unit="batch"):
    chunk = files[start:start + batch_size]
    poses = inference.predict_poses(variables, infer, [kitti.read_velodyne_bin(f) for f in chunk],
                                    batch_size=batch_size)
    rows += [[f.name, *(f"{v:.6f}" for v in pose)] for f, pose in zip(chunk, poses)]
  out.parent.mkdir(parents=True, exist_ok=True)
  with open(out, "w", newline="") as f:
    writer = csv.writer(f)
    writer.writerow(["file", "x", "y", "z", "roll", "pitch", "yaw"])
    writer.writerows(rows)
  print(f"{len(rows)} poses -> {out}")
  return out
