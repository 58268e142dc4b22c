"""The files ``eval.py`` writes for one split: ``metrics.json``, ``report.md`` (tables in the
paper's layouts), ``predictions.csv`` and the PNG plots, all in one directory.
"""

from __future__ import annotations

import csv
import json
import pathlib
from typing import Any, Mapping, Sequence

import numpy as np

from slicetr_jax.evaluation import metrics

PREDICTIONS = "predictions.csv"
TRAJECTORY, CDF, HISTOGRAMS = "trajectory.png", "error_cdf.png", "axis_errors.png"
CURVES, CONFUSION = "training_curves.png", "confusion.png"
REFINEMENT_CDF = "refinement_cdf.png"


def _f(value: float, digits: int = 3) -> str:
  return f"{value:.{digits}g}" if abs(value) < 10**digits else f"{value:.0f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
  lines = ["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * (len(header) - 1)]
  return lines + ["| " + " | ".join(row) + " |" for row in rows]


def table2_row(m: Mapping[str, float]) -> list[str]:
  """Perth-WA layout (paper Table II): 'mean, max' of the absolute error, yaw roll pitch in
  degrees, then Rot, x y z in meters, then Trans."""
  cell = lambda key, unit: f"{_f(m[f'mae_{key}_{unit}'])}, {_f(m[f'max_{key}_{unit}'])}"
  return (
    [cell(a, "deg") for a in metrics.PAPER_ROTATION_ORDER]
    + [f"{_f(m['rot_mae_deg'])}, {_f(m['rot_max_deg'])}"]
    + [cell(a, "m") for a in metrics.TRANSLATION_AXES]
    + [f"{_f(m['trans_mae_m'])}, {_f(m['trans_max_m'])}"]
  )


def table3_row(m: Mapping[str, float]) -> list[str]:
  """Apollo-SouthBay layout (paper Table III): RMSE, yaw roll pitch (degrees), Rot, x y z (m),
  Trans."""
  return (
    [_f(m[f"rmse_{a}_deg"]) for a in metrics.PAPER_ROTATION_ORDER]
    + [_f(m["rot_rmse_deg"])]
    + [_f(m[f"rmse_{a}_m"]) for a in metrics.TRANSLATION_AXES]
    + [_f(m["trans_rmse_m"])]
  )


TABLE2_HEADER = [
  "Yaw (°)",
  "Roll (°)",
  "Pitch (°)",
  "Rot (°)",
  "X (m)",
  "Y (m)",
  "Z (m)",
  "Trans (m)",
]


def localization_lines(scores: Mapping[str, Any]) -> list[str]:
  m = scores["overall"]
  lines = ["## Perth-WA protocol (paper Table II): mean absolute error, maximum", ""]
  lines += _table(TABLE2_HEADER, [table2_row(m)])
  lines += [
    "",
    "Rot and Trans: each frame's mean over its three axes, then the mean and the "
    "maximum over frames (the paper's Trans 5.23 m is the mean of its X, Y, Z).",
    "",
    "## Apollo-SouthBay protocol (paper Table III): RMSE",
    "",
  ]
  groups = scores.get("per_sequence", {"all": m})
  rows = [[name] + table3_row(g) + [str(int(g["num_frames"]))] for name, g in groups.items()]
  lines += _table(["sequence / route"] + TABLE2_HEADER + ["frames"], rows)
  lines += [
    "",
    "Rotation in degrees (the paper's Table III gives radians). Rot and Trans: the "
    "mean of the three per-axis RMSEs. 'average' is the unweighted mean over the rows, as Table III averages routes.",
    "",
    "## Summary",
    "",
  ]
  lines += _table(
    ["figure", "value"],
    [
      ["frames", str(int(m["num_frames"]))],
      [
        "translation error (m): mean / median / RMSE / max",
        " / ".join(
          _f(m[k])
          for k in (
            "translation_error_m",
            "translation_error_median_m",
            "translation_error_rmse_m",
            "translation_error_max_m",
          )
        ),
      ],
      [
        "rotation angle error (°): mean / median / max",
        " / ".join(
          _f(m[k])
          for k in ("rotation_angle_deg", "rotation_angle_median_deg", "rotation_angle_max_deg")
        ),
      ],
      ["frames within 0.1 m and 0.5°", f"{m['within_0.1m_0.5deg']:.1%}"],
      ["frames within 1 m and 2°", f"{m['within_1m_2deg']:.1%}"],
      ["frames within 5 m and 5°", f"{m['within_5m_5deg']:.1%}"],
    ],
  )
  lines += [
    "",
    "Translation error: Euclidean. Rotation angle: the geodesic angle of the relative rotation.",
    "",
    "## Plots",
    "",
    f"![trajectory]({TRAJECTORY})",
    f"![error CDF]({CDF})",
    f"![per-axis errors]({HISTOGRAMS})",
  ]
  return lines


def refinement_lines(scores: Mapping[str, Any]) -> list[str]:
  """The regressed and the refined poses side by side (``scores`` of a ``--refine`` eval:
  the refined scores, with ``regressed`` and ``registration`` beside them)."""
  before, after = scores["regressed"]["overall"], scores["overall"]
  reg = scores["registration"]
  lines = [
    "## Two stages: regressed, then registered against the map",
    "",
    "### Perth-WA protocol (paper Table II): mean absolute error, maximum",
    "",
  ]
  lines += _table(
    ["poses"] + TABLE2_HEADER, [["regressed"] + table2_row(before), ["refined"] + table2_row(after)]
  )
  lines += ["", "### Apollo-SouthBay protocol (paper Table III): RMSE", ""]
  lines += _table(
    ["poses"] + TABLE2_HEADER, [["regressed"] + table3_row(before), ["refined"] + table3_row(after)]
  )
  lines += ["", "### Shares of frames", ""]
  lines += _table(
    ["within", "regressed", "refined"],
    [
      [label, f"{before[key]:.1%}", f"{after[key]:.1%}"]
      for label, key in (
        ("0.1 m and 0.5°", "within_0.1m_0.5deg"),
        ("1 m and 2°", "within_1m_2deg"),
        ("5 m and 5°", "within_5m_5deg"),
      )
    ],
  )
  lines += ["", "### Registration", ""]
  lines += _table(
    ["figure", "value"],
    [
      ["frames converged", f"{reg['converged']:.1%}"],
      ["fitness (inlier share): median", f"{reg['fitness_median']:.3f}"],
      ["structure fitness: median", f"{reg['structure_fitness_median']:.3f}"],
      ["solver time per frame (ms)", f"{reg['ms_per_frame']:.1f}"],
      ["map", str(reg["map"])],
    ],
  )
  lines += [
    "",
    "A frame whose registration did not converge keeps its regressed pose in the refined rows.",
    "",
    f"![error CDF before and after]({REFINEMENT_CDF})",
    "",
  ]
  return lines


def classification_lines(scores: Mapping[str, Any], per: str = "class") -> list[str]:
  """Accuracy tables; ``per`` names a label ('class', or 'permutation' for the pretext task,
  whose scores count ``num_frames``, each scored under all 24 permutations)."""
  frames = "num_frames" in scores
  lines = ["## Accuracy", ""]
  rows = [
    ["frames" if frames else "examples", str(scores.get("num_frames", scores["num_examples"]))],
    ["overall accuracy", f"{scores['accuracy']:.1%}"],
    ["mean per-class accuracy", f"{scores['class_accuracy']:.1%}"],
  ]
  if "chance" in scores:
    rows.append(["chance", f"{scores['chance']:.1%}"])
  lines += _table(["figure", "value"], rows)
  if frames:
    lines += [
      "",
      f"Every one of the {scores['num_frames']} frames is scored under all 24 "
      "permutations, so every label counts equally.",
    ]
  lines += ["", f"## Per {per}", ""]
  lines += _table(
    [per, "examples", "accuracy"],
    [
      [name, str(c["count"]), "-" if c["accuracy"] is None else f"{c['accuracy']:.1%}"]
      for name, c in scores["per_class"].items()
    ],
  )
  return lines + ["", "## Plots", "", f"![confusion matrix]({CONFUSION})"]


def _ids(result: Mapping[str, np.ndarray]) -> list[str]:
  return [k for k in ("sequence_id", "frame_id", "object_id") if k in result]


def poses_csv(path: pathlib.Path, result: Mapping[str, np.ndarray]) -> None:
  """One row per frame: ids, true and predicted poses, translation and rotation errors. After
  ``--refine`` the predicted pose is the regressed one, followed by the refined pose, its
  errors, and the registration's fitness, structure fitness and converged flag."""
  refined = "regressed" in result
  pred = result["regressed"] if refined else result["prediction"]
  ids = _ids(result)
  axes = metrics.TRANSLATION_AXES + metrics.ROTATION_AXES
  e = metrics.pose_errors(pred, result["pose"])
  header = (
    ids
    + [f"true_{a}" for a in axes]
    + [f"pred_{a}" for a in axes]
    + ["translation_error_m", "rotation_angle_deg"]
  )
  if refined:
    er = metrics.pose_errors(result["prediction"], result["pose"])
    header += [f"refined_{a}" for a in axes] + [
      "refined_translation_error_m",
      "refined_rotation_angle_deg",
      "fitness",
      "structure_fitness",
      "converged",
    ]
  with open(path, "w", newline="") as f:
    out = csv.writer(f)
    out.writerow(header)
    for i in range(len(pred)):
      row = (
        [int(result[k][i]) for k in ids]
        + [f"{v:.6g}" for v in result["pose"][i]]
        + [f"{v:.6g}" for v in pred[i]]
        + [f"{e.translation_norm[i]:.6g}", f"{np.rad2deg(e.rotation_angle[i]):.6g}"]
      )
      if refined:
        row += [f"{v:.6g}" for v in result["prediction"][i]] + [
          f"{er.translation_norm[i]:.6g}",
          f"{np.rad2deg(er.rotation_angle[i]):.6g}",
          f"{result['fitness'][i]:.4f}",
          f"{result['structure_fitness'][i]:.4f}",
          int(result["converged"][i]),
        ]
      out.writerow(row)


def labels_csv(path: pathlib.Path, result: Mapping[str, np.ndarray], names: Sequence[str]) -> None:
  """One row per example: ids, true and predicted class (index and name), from (N, C) logits."""
  ids = _ids(result)
  with open(path, "w", newline="") as f:
    out = csv.writer(f)
    out.writerow(ids + ["label", "predicted", "label_name", "predicted_name"])
    for i, p in enumerate(np.argmax(result["prediction"], -1)):
      label = int(result["label"][i])
      out.writerow([int(result[k][i]) for k in ids] + [label, int(p), names[label], names[p]])


def permutations_csv(
  path: pathlib.Path, result: Mapping[str, np.ndarray], names: Sequence[str]
) -> None:
  """One row per frame: the permutation predicted for it under each of the 24 shuffles."""
  pred, ids = result["prediction"], _ids(result)
  with open(path, "w", newline="") as f:
    out = csv.writer(f)
    out.writerow(ids + [f"pred_given_{n}" for n in names])
    for i in range(len(pred)):
      out.writerow([int(result[k][i]) for k in ids] + [names[j] for j in pred[i]])


def localization_files(
  out: pathlib.Path,
  result: Mapping[str, np.ndarray],
  scores: Mapping[str, Any],
  header: Mapping[str, Any],
  map_xy: np.ndarray | None = None,
) -> list[str]:
  """The trajectory, error CDF and per-axis plots; returns the report body."""
  from slicetr_jax.evaluation import plots  # matplotlib, imported where a report draws

  pred = result["prediction"]
  e = metrics.pose_errors(pred, result["pose"])
  plots.trajectory(
    out / TRAJECTORY,
    result["pose"][:, :2],
    pred[:, :2],
    e.translation_norm,
    map_xy=map_xy,
    title=f"{header.get('dataset', '')} {header.get('split', '')}",
    track_ids=result.get("sequence_id"),
  )
  plots.error_cdf(out / CDF, e.translation_norm, np.rad2deg(e.rotation_angle))
  plots.axis_histograms(out / HISTOGRAMS, e.translation, np.rad2deg(e.rotation))
  if "regressed" not in result:
    return localization_lines(scores)
  b = metrics.pose_errors(result["regressed"], result["pose"])
  plots.refinement_cdf(
    out / REFINEMENT_CDF,
    (b.translation_norm, np.rad2deg(b.rotation_angle)),
    (e.translation_norm, np.rad2deg(e.rotation_angle)),
  )
  return (
    refinement_lines(scores) + ["## The refined poses in detail", ""] + localization_lines(scores)
  )


def classification_files(
  out: pathlib.Path,
  scores: Mapping[str, Any],
  header: Mapping[str, Any],
  names: Sequence[str],
  title: str,
  per: str = "class",
) -> list[str]:
  """The confusion matrix plot; returns the report body (:func:`classification_lines`)."""
  from slicetr_jax.evaluation import plots

  plots.confusion_matrix(
    out / CONFUSION,
    np.asarray(scores["confusion"]),
    labels=list(names),
    title=f"{title} confusion ({header.get('split', '')})",
  )
  return classification_lines(scores, per)


def write(
  out_dir: str | pathlib.Path,
  *,
  task: Any,
  result: Mapping[str, np.ndarray],
  scores: Mapping[str, Any],
  header: Mapping[str, Any],
  training_log: Sequence[Mapping[str, Any]] = (),
  **context,
) -> pathlib.Path:
  """Writes every file of one split's evaluation into ``out_dir``; returns ``report.md``.

  Args:
    task: the job (a ``slicetr_jax.tasks.Task``): it writes its predictions CSV and plots.
    result: ``runner.predict_split``'s output.
    scores: ``task.score``'s output.
    header: what was evaluated (checkpoint, dataset, split, ...), printed at the top and
      stored in ``metrics.json``.
    training_log: the run's ``metrics.jsonl`` records, for the training curves.
    context: ``task.report_context``'s values (e.g. ``map_xy`` (M, 2) map points for the
      trajectory plot, ``class_names``).
  """
  out = pathlib.Path(out_dir)
  out.mkdir(parents=True, exist_ok=True)
  (out / "metrics.json").write_text(json.dumps({**header, "metrics": scores}, indent=1) + "\n")
  body = task.write_files(out, result, scores, header, **context)
  if training_log:
    from slicetr_jax.evaluation import plots

    try:
      plots.training_curves(out / CURVES, list(training_log))
      body += [f"![training curves]({CURVES})"]
    except ValueError:  # a log with nothing drawable yet: no plot rather than no report
      pass
  title = f"# Evaluation: {task.name}, {header.get('dataset', '?')}:{header.get('split', '?')}"
  about = [f"- {k}: {v}" for k, v in header.items()]
  report = out / "report.md"
  report.write_text("\n".join([title, "", *about, "", *body]) + "\n")
  return report
