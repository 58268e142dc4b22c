"""Evaluation metrics over whole splits, in NumPy (float64), from per-frame predictions.

Localization follows the paper's two protocols (DESIGN.md, "Evaluation protocols"):

- Perth-WA, Table II: per-axis mean absolute error and maximum, x, y, z in meters and yaw, roll,
  pitch in degrees. Its "Trans" and "Rot" columns are the mean over the three axes: the paper's
  5.23 m is the mean of its 6.26, 6.55 and 2.86. So ``trans_mae_m`` is the mean over frames of
  each frame's mean absolute axis error, and ``trans_max_m`` the largest such frame error.
- Apollo-SouthBay, Table III: RMSE per axis, and ``trans_rmse_m`` / ``rot_rmse_deg`` the mean
  of the three per-axis RMSEs (the paper's 0.021 is the mean of 0.011, 0.033 and 0.020).

Beside these, ``translation_error_m`` is the mean Euclidean error (as logged in training),
``rotation_angle_deg`` the geodesic angle of the relative rotation, and ``within_*`` the share
of frames under both a translation and a rotation threshold. Angle differences wrap: 359° against
1° is 2°.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from slicetr_jax import geometry

TRANSLATION_AXES = ("x", "y", "z")
ROTATION_AXES = ("roll", "pitch", "yaw")  # the pose vector's order
PAPER_ROTATION_ORDER = ("yaw", "roll", "pitch")  # the order the paper's tables print
# (meters, degrees) pairs for the ``within_*`` shares.
THRESHOLDS = ((0.1, 0.5), (1.0, 2.0), (5.0, 5.0))


def _poses(name: str, value: Any) -> np.ndarray:
  array = np.asarray(value, np.float64)
  if array.ndim != 2 or array.shape[1] != 6:
    raise ValueError(
      f"{name} must have shape (N, 6) [x, y, z, roll, pitch, yaw], got {array.shape}"
    )
  if not np.all(np.isfinite(array)):
    rows = np.flatnonzero(~np.all(np.isfinite(array), axis=1))
    raise ValueError(
      f"{name} holds non-finite values in rows {rows[:10].tolist()}"
      + (" ..." if len(rows) > 10 else "")
    )
  return array


def angle_difference(a: Any, b: Any) -> np.ndarray:
  """``a - b`` wrapped into [-pi, pi), radians, elementwise."""
  return geometry.wrap_angle(np.asarray(a, np.float64) - np.asarray(b, np.float64))


def rotation_angle(rpy_a: Any, rpy_b: Any) -> np.ndarray:
  """Geodesic angle (N,) in [0, pi] between rotations given as (N, 3) [roll, pitch, yaw].

  From the chordal distance ``|Ra - Rb|_F = 2 sqrt(2) sin(angle / 2)``, which, unlike the
  arccos of the trace, keeps its precision for small angles.
  """
  ra = np.asarray(geometry.euler_to_matrix(np.asarray(rpy_a, np.float32)), np.float64)
  rb = np.asarray(geometry.euler_to_matrix(np.asarray(rpy_b, np.float32)), np.float64)
  chord = np.linalg.norm(ra - rb, axis=(-2, -1)) / (2 * np.sqrt(2))
  return 2 * np.arcsin(np.clip(chord, 0.0, 1.0))


@dataclasses.dataclass(frozen=True)
class PoseErrors:
  """Per-frame errors of N predicted poses.

  Attributes:
    translation: (N, 3) signed pred - true, meters, x y z.
    rotation: (N, 3) signed, wrapped pred - true, radians, roll pitch yaw.
    translation_norm: (N,) Euclidean translation error, meters.
    rotation_angle: (N,) geodesic rotation error, radians (None when not asked for).
  """

  translation: np.ndarray
  rotation: np.ndarray
  translation_norm: np.ndarray
  rotation_angle: np.ndarray


def pose_errors(pred: Any, true: Any, geodesic: bool = True) -> PoseErrors:
  """Errors of predicted (N, 6) poses against the true (N, 6), meters and radians.

  The one definition of the errors: NumPy inputs are checked and computed in float64 (the
  reports); jax arrays are used as they are, inside a jitted step (``tasks.Localize``), where
  ``geodesic=False`` leaves ``rotation_angle`` None.
  """
  if isinstance(pred, jax.Array) or isinstance(true, jax.Array):
    xp = jnp
  else:
    xp, pred, true = np, _poses("pred", pred), _poses("true", true)
  if pred.shape != true.shape:
    raise ValueError(f"pred {pred.shape} and true {true.shape} must have the same shape")
  dt = pred[:, :3] - true[:, :3]
  return PoseErrors(
    translation=dt,
    rotation=geometry.wrap_angle(pred[:, 3:] - true[:, 3:]),
    translation_norm=xp.linalg.norm(dt, axis=1),
    rotation_angle=rotation_angle(pred[:, 3:], true[:, 3:]) if geodesic else None,
  )


def localization_metrics(pred: Any, true: Any) -> dict[str, float]:
  """Every localization figure of the reports, from (N, 6) predicted and true poses.

  Keys, per axis ``a`` (x, y, z in meters ``_m``; roll, pitch, yaw in degrees ``_deg``):
  ``mae_a``, ``max_a``, ``rmse_a``, ``median_a`` (of the absolute error). Then ``trans_mae_m``,
  ``trans_max_m``, ``rot_mae_deg``, ``rot_max_deg`` (Table II), ``trans_rmse_m``,
  ``rot_rmse_deg`` (Table III), ``translation_error_m`` (mean Euclidean), its ``_median``,
  ``_rmse`` and ``_max``, ``rotation_error_deg`` (mean absolute over frames and axes, as training
  logs it), ``rotation_angle_deg`` (mean geodesic) and its ``_median`` and ``_max``,
  ``within_1m_2deg`` and ``within_5m_5deg``, and ``num_frames``.
  """
  e = pose_errors(pred, true)
  n = len(e.translation)
  if n == 0:
    raise ValueError("localization_metrics: no frames")
  out: dict[str, float] = {"num_frames": n}
  columns = [(a, "m", np.abs(e.translation[:, i])) for i, a in enumerate(TRANSLATION_AXES)]
  columns += [(a, "deg", np.rad2deg(np.abs(e.rotation[:, i]))) for i, a in enumerate(ROTATION_AXES)]
  for axis, unit, err in columns:
    out[f"mae_{axis}_{unit}"] = float(np.mean(err))
    out[f"max_{axis}_{unit}"] = float(np.max(err))
    out[f"rmse_{axis}_{unit}"] = float(np.sqrt(np.mean(err**2)))
    out[f"median_{axis}_{unit}"] = float(np.median(err))
  frame_t = np.mean(np.abs(e.translation), axis=1)
  frame_r = np.rad2deg(np.mean(np.abs(e.rotation), axis=1))
  out.update(
    trans_mae_m=float(np.mean(frame_t)),
    trans_max_m=float(np.max(frame_t)),
    rot_mae_deg=float(np.mean(frame_r)),
    rot_max_deg=float(np.max(frame_r)),
    trans_rmse_m=float(np.mean([out[f"rmse_{a}_m"] for a in TRANSLATION_AXES])),
    rot_rmse_deg=float(np.mean([out[f"rmse_{a}_deg"] for a in ROTATION_AXES])),
  )
  angle = np.rad2deg(e.rotation_angle)
  out.update(
    translation_error_m=float(np.mean(e.translation_norm)),
    translation_error_median_m=float(np.median(e.translation_norm)),
    translation_error_rmse_m=float(np.sqrt(np.mean(e.translation_norm**2))),
    translation_error_max_m=float(np.max(e.translation_norm)),
    rotation_error_deg=float(np.mean(frame_r)),
    rotation_angle_deg=float(np.mean(angle)),
    rotation_angle_median_deg=float(np.median(angle)),
    rotation_angle_max_deg=float(np.max(angle)),
  )
  for meters, degrees in THRESHOLDS:
    hit = (e.translation_norm < meters) & (angle < degrees)
    out[f"within_{meters:g}m_{degrees:g}deg"] = float(np.mean(hit))
  return out


def grouped_localization_metrics(
  pred: Any, true: Any, groups: Sequence[Any]
) -> dict[str, dict[str, float]]:
  """:func:`localization_metrics` per group (a sequence or route id per frame), in sorted order,
  plus ``'average'``: the unweighted mean of the groups' figures, as Table III averages routes."""
  pred, true = _poses("pred", pred), _poses("true", true)
  groups = np.asarray(groups)
  if groups.shape != (len(pred),):
    raise ValueError(f"groups must have shape ({len(pred)},), one id per frame, got {groups.shape}")
  out = {
    str(g): localization_metrics(pred[groups == g], true[groups == g]) for g in np.unique(groups)
  }
  keys = next(iter(out.values())).keys()
  out["average"] = {k: float(np.mean([m[k] for m in out.values()])) for k in keys}
  out["average"]["num_frames"] = len(pred)
  return out


def confusion_matrix(true: Any, pred: Any, num_classes: int) -> np.ndarray:
  """(K, K) int64 counts; row = true class, column = predicted."""
  true, pred = np.asarray(true), np.asarray(pred)
  if true.shape != pred.shape or true.ndim != 1:
    raise ValueError(f"true {true.shape} and pred {pred.shape} must be equal-length vectors")
  for name, v in (("true", true), ("pred", pred)):
    if v.size and (v.min() < 0 or v.max() >= num_classes):
      raise ValueError(f"{name} labels must be in [0, {num_classes}), got {v.min()}..{v.max()}")
  out = np.zeros((num_classes, num_classes), np.int64)
  np.add.at(out, (true, pred), 1)
  return out


def classification_metrics(true: Any, pred: Any, class_names: Sequence[str]) -> dict[str, Any]:
  """Overall accuracy, mean per-class accuracy (over the classes present) and the per-class
  table and confusion matrix, from (N,) true and predicted labels."""
  matrix = confusion_matrix(true, pred, len(class_names))
  counts = matrix.sum(axis=1)
  if counts.sum() == 0:
    raise ValueError("classification_metrics: no examples")
  present = counts > 0
  per_class = np.divide(np.diag(matrix), counts, out=np.zeros(len(counts)), where=present)
  return {
    "num_examples": int(counts.sum()),
    "accuracy": float(np.trace(matrix) / counts.sum()),
    "class_accuracy": float(np.mean(per_class[present])),
    "per_class": {
      name: {"accuracy": float(per_class[i]) if present[i] else None, "count": int(counts[i])}
      for i, name in enumerate(class_names)
    },
    "confusion": matrix.tolist(),
  }
