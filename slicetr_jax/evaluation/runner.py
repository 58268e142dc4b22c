"""Evaluation of a train.py run as functions: whole splits into reports, or a folder of scans.

    metrics = runner.evaluate(config, workdir, ["test", "test_far"])   # what eval.py does

Unlike the eval inside training, which uses whole batches only, :func:`predict_split` pads the
last batch (repeating its last frame) and drops the copies, so every frame of the split is
scored once. What is predicted, scored and plotted is the task's (``slicetr_jax.tasks``).
"""

from __future__ import annotations

import collections
import csv
import datetime
import pathlib
import sys
import time
from typing import Any, Mapping, Sequence

import ml_collections
import numpy as np
import tqdm

from slicetr_jax import tasks
from slicetr_jax.data import datasets, pipeline
from slicetr_jax.data.real import bad_input as bad_input_lib
from slicetr_jax.data.real import kitti
from slicetr_jax.evaluation import inference, report
from slicetr_jax.registration import refine as refine_lib
from slicetr_jax.registration import voxel_map
from slicetr_jax.training import monitor


def predict_split(
  variables: Mapping[str, Any],
  config: inference.InferenceConfig,
  source: Sequence[Mapping[str, Any]],
  batch_size: int = 8,
  *,
  show_progress: bool = True,
  desc: str = "eval",
) -> dict[str, np.ndarray]:
  """Runs the task's prediction on every example of ``source`` (a TFDS data source or a list).

  Returns:
    ``prediction``: localize (N, 6) poses; pretext (N, 24) the label predicted for each frame
    shuffled by each permutation; classify (N, C) logits. Plus the examples' own features of
    the task's ``carried`` (e.g. ``pose`` (N, 6)) that the dataset has, and ``index`` (N,),
    each row's position in ``source``. Examples with a ``sequence_id`` and ``frame_id`` come
    back sorted by them, in drive order.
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
      batch, real = inference.fit_batch(
        [e["points"] for e in examples], batch_size, config.max_points
      )
      outputs.append(task.per_example(inference.predict_batch(variables, config, batch), real))
      bar.update(real)
  result = {"prediction": np.concatenate(outputs), "index": np.arange(n)}
  result.update({k: np.stack(v) for k, v in carried.items()})
  if "sequence_id" in result and "frame_id" in result:  # drive order, for plots and the CSV
    order = np.lexsort((result["frame_id"], result["sequence_id"]))
    result = {k: v[order] for k, v in result.items()}
  return result


def read_log(workdir: str | pathlib.Path) -> list[dict]:
  """The run's ``metrics.jsonl`` records, one per step in step order (none if it has no log;
  ``monitor.read_metrics``: rows a resume superseded are left out)."""
  return monitor.read_metrics(pathlib.Path(workdir) / monitor.METRICS_FILE)


def evaluate(
  config: ml_collections.ConfigDict | None,
  workdir: str | pathlib.Path,
  splits: Sequence[str] | None = None,
  *,
  step: int | None = None,
  batch_size: int | None = None,
  out_dir: str | pathlib.Path | None = None,
  show_progress: bool = True,
  refine: bool = False,
  map_path: str | pathlib.Path | None = None,
) -> dict[str, dict[str, Any]]:
  """Scores a run's checkpoint on whole splits and writes one report per split.

  Args:
    config: the recipe the run trained with; None reads the config saved in the checkpoint.
    workdir: the run's ``--workdir``.
    splits: TFDS split names (default: the config's ``eval_split``).
    step: the checkpoint step (default: the latest).
    batch_size: frames per call (default: the config's ``eval_batch_size``).
    out_dir: where reports go, one folder per split (default: ``<workdir>/eval``).
    refine: register every regressed pose against the map (a task that predicts poses), and
      report both (:func:`refine_result`).
    map_path: the map for ``refine`` (default: the config's ``refine.map``, else one built from
      its ``refine.map_split`` and cached as ``<out_dir>/map.npz``).

  Returns:
    split -> the task's scores (what ``metrics.json`` holds under ``metrics``); with
    ``refine``, those of the refined poses, plus ``regressed`` (the network's) and
    ``registration`` (converged share, fitness, time).

  Raises:
    FileNotFoundError: no checkpoint, or no such step.
    ValueError: a config, dataset or split that does not fit the checkpoint.
  """
  workdir = pathlib.Path(workdir).expanduser().resolve()
  if config is None:
    config = inference.saved_config(workdir, step)
  variables, infer = inference.load(workdir, config, step)
  task = tasks.get(config.task)
  batch_size = _check_batch_size(batch_size or config.eval_batch_size)
  print(f"checkpoint {workdir / 'checkpoints' / str(infer.step)}", file=sys.stderr)
  builder = datasets.prepare(config.dataset, config.data_dir, config.manual_dir, config.bad_input)
  splits = list(splits or [config.eval_split])
  sources = {split: datasets.open_split(builder, split) for split in splits}
  context = task.report_context(builder)
  groups = datasets.report_groups(builder)
  training_log = read_log(workdir)
  out_root = pathlib.Path(out_dir).expanduser() if out_dir else workdir / "eval"
  _check_folder_can_be(out_root, f"--out_dir={out_root}")
  refine = refine or bool(map_path)
  if refine:
    if not task.predicts_poses:
      raise ValueError(f"--refine needs a task that predicts poses, not {task.name}")
    block, reg_config = refine_lib.settings(config.get("refine"))
    vmap, map_name = load_map(builder, block, map_path, out_root / "map.npz", show_progress)
  out = {}
  for split, source in sources.items():
    result = predict_split(
      variables, infer, source, batch_size, desc=f"eval {split}", show_progress=show_progress
    )
    scores = task.score(result, groups=groups, **context)
    if refine:
      result, scores = refine_result(
        task,
        result,
        scores,
        source,
        vmap,
        reg_config,
        block,
        groups=groups,
        map_name=map_name,
        desc=f"refine {split}",
        show_progress=show_progress,
        **context,
      )
    header = {
      "task": task.name,
      "dataset": config.dataset,
      "split": split,
      "model": config.model,
      "checkpoint": str(workdir / "checkpoints" / str(infer.step)),
      "step": infer.step,
      "examples": len(source),
      "evaluated": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    path = report.write(
      out_root / split.replace("/", "_"),
      task=task,
      result=result,
      scores=scores,
      header=header,
      training_log=training_log,
      **context,
    )
    if "regressed" in scores:
      before, after = scores["regressed"]["overall"], scores["overall"]
      print(
        f"{split}: regressed {task.headline(scores['regressed'])}; refined within 0.1 m/0.5° "
        f"{after['within_0.1m_0.5deg']:.0%} (regressed {before['within_0.1m_0.5deg']:.0%}),"
        f" converged {scores['registration']['converged']:.0%}  ->  {path}"
      )
    else:
      print(f"{split}: {task.headline(scores)}  ->  {path}")
    out[split] = scores
  return out


def load_map(
  builder: Any,
  block: ml_collections.ConfigDict,
  map_path: str | pathlib.Path | None,
  cache: pathlib.Path,
  show_progress: bool = True,
) -> tuple[voxel_map.VoxelMap, str]:
  """(the map, what it is): ``map_path``, else ``block.map``, else the dataset's
  ``block.map_split`` built and cached at ``cache``."""
  path = map_path or block.map
  if path:
    return voxel_map.load(pathlib.Path(path).expanduser()), str(path)
  vmap = refine_lib.dataset_map(
    builder,
    block.map_split,
    resolutions=block.resolutions,
    voxel=block.map_voxel,
    cache=cache,
    show_progress=show_progress,
  )
  return vmap, f"{builder.name}:{block.map_split} ({cache})"


def refine_result(
  task: Any,
  result: dict[str, np.ndarray],
  scores: dict[str, Any],
  source: Sequence[Mapping[str, Any]],
  vmap: voxel_map.VoxelMap,
  reg_config: Any,
  block: ml_collections.ConfigDict,
  *,
  groups=None,
  map_name: str = "",
  desc: str = "refine",
  show_progress: bool = True,
  **context,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
  """Registers the regressed poses of ``result`` against the map.

  Returns:
    The result with ``prediction`` the refined poses (a frame that did not converge keeps
    the regressed one), ``regressed`` the network's, and the registration's outputs; and the
    scores of the refined poses with ``regressed`` (``scores``) and ``registration`` added.
  """
  frames = [np.asarray(source[int(i)]["points"]) for i in result["index"]]
  started = time.perf_counter()
  reg = refine_lib.refine_frames(
    vmap,
    frames,
    result["prediction"],
    reg_config,
    batch_size=block.batch_size,
    max_points=block.max_points,
    show_progress=show_progress,
    desc=desc,
  )
  seconds = time.perf_counter() - started
  result = dict(result)
  result["regressed"] = result["prediction"]
  result["prediction"] = np.where(reg["converged"][:, None], reg["pose"], result["regressed"])
  result.update({k: reg[k] for k in refine_lib.OUTPUTS})
  refined = task.score(result, groups=groups, **context)
  refined["regressed"] = scores
  refined["registration"] = {
    "converged": float(np.mean(reg["converged"])),
    "fitness_median": float(np.median(reg["fitness"])),
    "structure_fitness_median": float(np.median(reg["structure_fitness"])),
    "iterations_median": float(np.median(reg["iterations"])),
    "ms_per_frame": 1e3 * seconds / len(frames),
    "map": map_name,
    "config": {k: v for k, v in block.to_dict().items()},
  }
  return result, refined


# The --scans CSV's ``status``: a pose only for "ok"; the rest leave the pose cells empty.
SCAN_STATUSES = ("ok", "no_points", "truncated_scan", "unreadable_scan")


def scan_points_used(points: np.ndarray, infer: inference.InferenceConfig) -> int:
  """How many rows of a scan (finite rows only) the network reads: of the even-stride
  subsample to ``infer.max_points`` that inference takes, those the task keeps
  (``Task.points_used``: within the slicing's radii, or every row for PointLoc)."""
  fitted, valid = pipeline.pad_or_subsample(points, infer.max_points)
  return tasks.get(infer.task).points_used(fitted, valid, infer.slice_config)


def _read_scan(
  path: pathlib.Path, checker: bad_input_lib.InputChecker
) -> tuple[np.ndarray | None, str, int]:
  """(finite rows or None, status, NaN rows dropped) of one scan; a bad file goes through the
  policy (strict raises naming it, skip gives its status and no rows)."""
  try:
    points = kitti.read_velodyne_bin(path)
  except ValueError as e:  # the size is not a multiple of 16 bytes
    checker.bad("truncated_scan", str(path), str(e).removeprefix(f"{path}: "))
    return None, "truncated_scan", 0
  except OSError as e:
    checker.bad("unreadable_scan", str(path), f"cannot read it: {e.strerror or e}")
    return None, "unreadable_scan", 0
  finite = np.isfinite(points).all(axis=1)
  return points[finite], "ok", int(len(points) - np.count_nonzero(finite))


def localize_scans(
  config: ml_collections.ConfigDict | None,
  workdir: str | pathlib.Path,
  folder: str | pathlib.Path,
  out: str | pathlib.Path | None = None,
  *,
  step: int | None = None,
  batch_size: int | None = None,
  map_path: str | pathlib.Path | None = None,
  bad_input: str | None = None,
) -> pathlib.Path:
  """Localizes every ``*.bin`` scan (KITTI Velodyne format) of ``folder``, each on its own, into
  the CSV ``out`` (default ``<folder>/poses.csv``): ``file, status, points, nan_rows, x, y, z,
  roll, pitch, yaw`` (meters, radians).

  ``points`` is how many rows the network slices (:func:`scan_points_used`), ``nan_rows`` the
  rows holding NaN or inf, dropped first. ``status`` is one of :data:`SCAN_STATUSES`: ``ok``
  (a pose); ``no_points`` (nothing left to slice: an empty scan, or all its points NaN or
  beyond the slicing's ``max_radius``), with no pose; and under ``bad_input='skip'`` a file that
  cannot be read (``truncated_scan``, ``unreadable_scan``), with no pose.

  With ``map_path`` (a map of ``python -m slicetr_jax.registration.build_map``), each pose is
  then registered against the map: the columns add the refined pose (``refined_x`` ...),
  ``fitness``, ``structure_fitness`` and ``converged``.

  Args:
    bad_input: what a truncated or unreadable scan does: ``'strict'`` raises naming it,
      ``'skip'`` gives it a row with its status (default: the config's ``bad_input``).

  Raises:
    ValueError: the run does not predict poses, the folder holds no scans, or (strict) a scan
      cannot be read; FileNotFoundError: no such folder, or no checkpoint.
  """
  folder = pathlib.Path(folder).expanduser()
  if not folder.is_dir():
    if folder.exists():
      raise ValueError(f"--scans={folder} is a file; give the folder of the *.bin scans")
    raise FileNotFoundError(f"--scans={folder}: no such folder")
  files = sorted(folder.glob("*.bin"))
  if not files:
    raise ValueError(f"--scans={folder}: no *.bin files there")
  out = pathlib.Path(out).expanduser() if out else folder / "poses.csv"
  if out.is_dir():
    raise ValueError(f"--out={out} is a folder; give the path of the CSV to write")
  _check_folder_can_be(out.parent, f"--out={out}")
  if config is None:
    config = inference.saved_config(workdir, step)
  checker = bad_input_lib.InputChecker("--scans", bad_input or config.get("bad_input", "strict"))
  batch_size = _check_batch_size(batch_size or config.eval_batch_size)
  variables, infer = inference.load(workdir, config, step)
  if not tasks.get(infer.task).predicts_poses:
    raise ValueError(f"--scans needs a localize run, not {infer.task}")
  if map_path:
    block, reg_config = refine_lib.settings(config.get("refine"))
    vmap = voxel_map.load(pathlib.Path(map_path).expanduser())
  pose_columns = ["x", "y", "z", "roll", "pitch", "yaw"]
  header = ["file", "status", "points", "nan_rows", *pose_columns]
  if map_path:
    header += [f"refined_{a}" for a in pose_columns] + ["fitness", "structure_fitness", "converged"]
  rows = []
  for start in tqdm.trange(0, len(files), batch_size, desc="localize", unit="batch"):
    chunk = files[start : start + batch_size]
    scans, fields = [], []
    for f in chunk:
      points, status, nan_rows = _read_scan(f, checker)
      used = scan_points_used(points, infer) if points is not None else 0
      if status == "ok" and used == 0:
        status = "no_points"
      if status == "ok":
        scans.append(points)
      fields.append(
        [f.name, status] + ([str(used), str(nan_rows)] if points is not None else ["", ""])
      )
    good = [row for row in fields if row[1] == "ok"]
    if scans:  # each scan is its own frame: a bad one beside it changes nothing
      poses = inference.predict_poses(variables, infer, scans, batch_size=batch_size)
      for row, pose in zip(good, poses):
        row += [f"{v:.6f}" for v in pose]
      if map_path:
        reg = refine_lib.refine_frames(
          vmap,
          scans,
          poses,
          reg_config,
          batch_size=block.batch_size,
          max_points=block.max_points,
          show_progress=False,
        )
        for i, row in enumerate(good):
          row += [f"{v:.6f}" for v in reg["pose"][i]] + [
            f"{reg['fitness'][i]:.4f}",
            f"{reg['structure_fitness'][i]:.4f}",
            str(int(reg["converged"][i])),
          ]
    rows += [row + [""] * (len(header) - len(row)) for row in fields]
  try:
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
      writer = csv.writer(f)
      writer.writerow(header)
      writer.writerows(rows)
  except OSError as e:
    raise ValueError(f"--out={out}: cannot write it ({e.strerror or e})") from None
  statuses = collections.Counter(row[1] for row in rows)
  flagged = ", ".join(f"{n} {status}" for status, n in sorted(statuses.items()) if status != "ok")
  nan_scans = [row for row in rows if row[3] not in ("", "0")]
  print(
    f"{statuses['ok']} poses"
    + (f"; no pose for {flagged}" if flagged else "")
    + (
      f"; {sum(int(r[3]) for r in nan_scans)} NaN rows dropped in {len(nan_scans)} scans"
      if nan_scans
      else ""
    )
    + f"  ->  {out}"
  )
  checker.log()
  return out


def _check_folder_can_be(folder: pathlib.Path, flag: str) -> None:
  """Raises ValueError now, before any work, when ``folder`` cannot be made: a file on its way."""
  on_way = next(p for p in (folder.absolute(), *folder.absolute().parents) if p.exists())
  if not on_way.is_dir():
    raise ValueError(f"{flag}: {on_way} is a file, not a folder")


def _check_batch_size(batch_size: int) -> int:
  if not isinstance(batch_size, int) or batch_size < 1:
    raise ValueError(f"batch_size={batch_size} must be a positive integer")
  return batch_size
