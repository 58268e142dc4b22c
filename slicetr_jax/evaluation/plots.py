"""Report plots written by eval.py: trajectories, error CDFs, per-axis error histograms, training
curves and confusion matrices, each saved as one PNG. Figures are built with the object-oriented
matplotlib API (``Figure`` + ``savefig``, rendered by Agg), so nothing touches pyplot's global
state or the selected backend, and plotting is safe in headless and threaded evaluation runs.
"""

from collections.abc import Mapping
import math
import os
import pathlib

from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
import numpy as np

_DPI = 120

# Panels of training_curves, in display order; other logged keys (grad_norm, frames_per_s, the
# learned pose-loss weights s_t / s_r, ...) are bookkeeping and are not drawn.
_CURVES = ("loss", "accuracy", "translation_error_m", "rotation_error_deg", "class_accuracy")


def _save(fig: Figure, path: str | os.PathLike) -> pathlib.Path:
  """Writes `fig` as a PNG at `path` (creating parent folders) and returns the path."""
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=_DPI, format="png")
  return path


def _checked(
  fn: str, name: str, x: np.ndarray, expected: tuple[int | None, ...], spelled: str
) -> np.ndarray:
  """`x` as a float array whose shape matches `expected` (None: any size), else a ValueError.

  `spelled` is the expected shape as the message shows it, e.g. "(N, 2) like true_xy (N=60)".
  """
  x = np.asarray(x, dtype=float)
  if x.ndim != len(expected) or any(e is not None and e != s for e, s in zip(expected, x.shape)):
    raise ValueError(f"{fn}: {name} must have shape {spelled}, got {tuple(x.shape)}")
  return x


def _nonempty(fn: str, name: str, x: np.ndarray, dim: str = "N") -> None:
  """Raises a ValueError when `x` has no rows: an empty plot would hide an upstream bug."""
  if x.shape[0] == 0:
    raise ValueError(f"{fn}: {name} is empty ({dim}=0); there is nothing to plot")


def trajectory(
  path: str | os.PathLike,
  true_xy: np.ndarray,
  pred_xy: np.ndarray,
  error: np.ndarray,
  *,
  map_xy: np.ndarray | None = None,
  title: str = "Trajectory",
  max_map_points: int = 200_000,
  track_ids: np.ndarray | None = None,
) -> pathlib.Path:
  """Top-down view of predicted against ground-truth positions.

  Ground truth is a line with markers; predictions are points colored by `error` (colorbar in
  meters), each joined to its ground truth by a thin segment. The optional map is drawn underneath
  as small light-grey dots, randomly subsampled (numpy Generator, seed 0) to `max_map_points`
  when larger. The view is fitted to the trajectory, not the map, so that errors stay visible.
  Equal aspect, axes in meters.

  Args:
    path: the PNG to write.
    true_xy: (N, 2) ground-truth x, y in meters, N >= 1.
    pred_xy: (N, 2) predicted x, y in meters.
    error: (N,) error per frame in meters (colors the predictions).
    map_xy: optional (M, 2) map points x, y in meters, M >= 1.
    title: the figure title.
    max_map_points: most map points drawn (>= 1).
    track_ids: optional (N,) drive (sequence) of each frame: the ground-truth line breaks
      wherever it changes, instead of joining one drive's end to the next one's start.

  Returns:
    The path written.
  """
  fn = "trajectory"
  true_xy = _checked(fn, "true_xy", true_xy, (None, 2), "(N, 2)")
  n = true_xy.shape[0]
  _nonempty(fn, "true_xy", true_xy)
  like = f"like true_xy (N={n})"
  pred_xy = _checked(fn, "pred_xy", pred_xy, (n, 2), f"(N, 2) {like}")
  error = _checked(fn, "error", error, (n,), f"(N,) {like}")
  if (
    isinstance(max_map_points, bool)
    or not isinstance(max_map_points, (int, np.integer))
    or max_map_points < 1
  ):
    raise ValueError(f"{fn}: max_map_points must be a positive int, got {max_map_points!r}")
  if map_xy is not None:
    map_xy = _checked(fn, "map_xy", map_xy, (None, 2), "(M, 2)")
    if map_xy.shape[0] == 0:
      raise ValueError(f"{fn}: map_xy is empty (M=0); pass map_xy=None to draw no map")
    if map_xy.shape[0] > max_map_points:
      keep = np.random.default_rng(0).choice(map_xy.shape[0], max_map_points, replace=False)
      map_xy = map_xy[np.sort(keep)]

  fig = Figure(figsize=(8, 7), layout="constrained")
  ax = fig.add_subplot()
  both = np.concatenate([true_xy, pred_xy])
  both = both[np.isfinite(both).all(axis=1)]
  if len(both):
    # A square view (equal aspect in a fixed box); the fixed margin keeps a single frame from
    # collapsing it.
    lo, hi = both.min(axis=0), both.max(axis=0)
    center, half = (lo + hi) / 2, 0.55 * float((hi - lo).max()) + 2.0
    ax.set_xlim(center[0] - half, center[0] + half)
    ax.set_ylim(center[1] - half, center[1] + half)
  if map_xy is not None:
    ax.plot(
      map_xy[:, 0],
      map_xy[:, 1],
      linestyle="none",
      marker=".",
      markersize=1.0,
      markeredgewidth=0,
      color="0.82",
      zorder=0,
      label="map",
    )
  ax.add_collection(
    LineCollection(np.stack([true_xy, pred_xy], axis=1), colors="0.45", linewidths=0.6, zorder=1)
  )
  if track_ids is None:
    runs = [np.arange(n)]
  else:
    track_ids = _checked(fn, "track_ids", track_ids, (n,), f"(N,) {like}")
    runs = np.split(np.arange(n), np.flatnonzero(track_ids[1:] != track_ids[:-1]) + 1)
  for i, run in enumerate(runs):
    ax.plot(
      true_xy[run, 0],
      true_xy[run, 1],
      color="k",
      linewidth=1.0,
      marker=".",
      markersize=3,
      zorder=2,
      label="ground truth" if i == 0 else None,
    )
  points = ax.scatter(
    pred_xy[:, 0],
    pred_xy[:, 1],
    c=error,
    cmap="viridis",
    s=14,
    linewidths=0,
    zorder=3,
    label="prediction",
  )
  fig.colorbar(points, ax=ax, label="error (m)", shrink=0.8)
  ax.set_aspect("equal", adjustable="box")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.set_title(title)
  ax.legend(loc="best", markerscale=2)
  return _save(fig, path)


def _cdf_panel(ax, values: np.ndarray, unit: str, quantity: str) -> None:
  """Draws the empirical CDF of the finite `values` and a dashed line at their median."""
  finite = np.sort(values[np.isfinite(values)])
  dropped = len(values) - len(finite)
  if len(finite):
    fraction = np.arange(1, len(finite) + 1) / len(finite)
    label = f"{len(finite)} frames" + (f" ({dropped} non-finite dropped)" if dropped else "")
    ax.step(finite, fraction, where="post", color="C0", label=label)
    median = float(np.median(finite))
    ax.axvline(median, color="C3", linestyle="--", label=f"median {median:.3g} {unit}")
  else:
    ax.text(0.5, 0.5, "no finite values", transform=ax.transAxes, ha="center", va="center")
  ax.set_ylim(0.0, 1.02)
  ax.set_xlabel(f"{quantity} error ({unit})")
  ax.set_ylabel("fraction of frames")
  ax.grid(alpha=0.3)
  ax.legend(loc="lower right")


def error_cdf(
  path: str | os.PathLike,
  translation_error_m: np.ndarray,
  rotation_error_deg: np.ndarray,
  *,
  title: str = "Error CDF",
) -> pathlib.Path:
  """Empirical CDFs of the translation and rotation errors, side by side.

  Each panel marks its median with a dashed line stated in the legend. Non-finite errors (a
  diverged frame) are left out of the curve and counted in the legend.

  Args:
    path: the PNG to write.
    translation_error_m: (N,) translation error per frame in meters, N >= 1.
    rotation_error_deg: (N,) rotation error per frame in degrees.
    title: the figure title.

  Returns:
    The path written.
  """
  fn = "error_cdf"
  t = _checked(fn, "translation_error_m", translation_error_m, (None,), "(N,)")
  _nonempty(fn, "translation_error_m", t)
  r = _checked(
    fn,
    "rotation_error_deg",
    rotation_error_deg,
    (t.shape[0],),
    f"(N,) like translation_error_m (N={t.shape[0]})",
  )

  fig = Figure(figsize=(10, 4), layout="constrained")
  ax_t, ax_r = fig.subplots(1, 2)
  _cdf_panel(ax_t, t, "m", "translation")
  _cdf_panel(ax_r, r, "deg", "rotation")
  fig.suptitle(title)
  return _save(fig, path)


def refinement_cdf(
  path: str | os.PathLike,
  before: tuple[np.ndarray, np.ndarray],
  after: tuple[np.ndarray, np.ndarray],
  *,
  labels: tuple[str, str] = ("regressed", "refined"),
  title: str = "Error CDF before and after registration",
) -> pathlib.Path:
  """Translation and rotation error CDFs of two pose sources on log axes (errors span
  centimeters to hundreds of meters), with the 0.1 m / 0.5° and 1 m / 2° marks.

  Args:
    path: the PNG to write.
    before, after: each (translation_error_m (N,), rotation_error_deg (N,)), N >= 1.
    labels: the two curves' names.
  """
  fn = "refinement_cdf"
  curves = []
  for name, (t, r) in zip(labels, (before, after)):
    t = _checked(fn, f"{name} translation", t, (None,), "(N,)")
    _nonempty(fn, f"{name} translation", t)
    r = _checked(fn, f"{name} rotation", r, (t.shape[0],), f"(N,) (N={t.shape[0]})")
    curves.append((name, t, r))
  fig = Figure(figsize=(10, 4), layout="constrained")
  for ax, col, unit, marks in zip(
    fig.subplots(1, 2), (1, 2), ("m", "deg"), ((0.1, 1.0), (0.5, 2.0))
  ):
    for i, (name, *values) in enumerate(curves):
      v = np.sort(np.maximum(values[col - 1][np.isfinite(values[col - 1])], 1e-4))
      ax.step(
        v,
        np.arange(1, len(v) + 1) / max(len(v), 1),
        where="post",
        color=f"C{i}",
        label=f"{name} (median {np.median(v):.3g} {unit})",
      )
    for m in marks:
      ax.axvline(m, color="0.5", linestyle=":", linewidth=1)
    ax.set_xscale("log")
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel(f"{'translation' if col == 1 else 'rotation'} error ({unit}, log scale)")
    ax.set_ylabel("fraction of frames")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
  fig.suptitle(title)
  return _save(fig, path)


def convergence_basin(
  path: str | os.PathLike,
  translation_m: np.ndarray,
  success_by_translation: dict[str, np.ndarray],
  yaw_deg: np.ndarray,
  success_by_yaw: dict[str, np.ndarray],
  *,
  title: str = "Convergence basin",
) -> pathlib.Path:
  """Success rate against the initial translation error and against the initial yaw error,
  one curve per method.

  Args:
    translation_m: (T,) initial translation errors (meters); success_by_translation: method ->
      (T,) success rates in [0, 1].
    yaw_deg: (Y,) initial yaw errors (degrees); success_by_yaw: method -> (Y,) rates.
  """
  fn = "convergence_basin"
  t = _checked(fn, "translation_m", translation_m, (None,), "(T,)")
  y = _checked(fn, "yaw_deg", yaw_deg, (None,), "(Y,)")
  fig = Figure(figsize=(10, 4), layout="constrained")
  ax_t, ax_y = fig.subplots(1, 2)
  for ax, x, rates, label in (
    (ax_t, t, success_by_translation, "initial translation error (m)"),
    (ax_y, y, success_by_yaw, "initial yaw error (°)"),
  ):
    for i, (name, rate) in enumerate(rates.items()):
      rate = _checked(fn, name, rate, (x.shape[0],), f"({x.shape[0]},)")
      ax.plot(x, rate, marker="o", color=f"C{i}", label=name)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel(label)
    ax.set_ylabel("success rate (0.1 m, 0.5°)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
  fig.suptitle(title)
  return _save(fig, path)


def axis_histograms(
  path: str | os.PathLike,
  translation_errors: np.ndarray,
  rotation_errors_deg: np.ndarray,
  *,
  title: str = "Per-axis errors",
) -> pathlib.Path:
  """A 2x3 grid of histograms of the signed per-axis errors.

  The top row is x, y, z in meters; the bottom row is yaw, roll, pitch in degrees (the paper's
  order, not the column order). Each panel is titled with its axis and mean absolute error;
  non-finite errors are left out.

  Args:
    path: the PNG to write.
    translation_errors: (N, 3) signed errors, columns x, y, z in meters, N >= 1.
    rotation_errors_deg: (N, 3) signed errors, columns roll, pitch, yaw in degrees.
    title: the figure title.

  Returns:
    The path written.
  """
  fn = "axis_histograms"
  t = _checked(fn, "translation_errors", translation_errors, (None, 3), "(N, 3)")
  _nonempty(fn, "translation_errors", t)
  r = _checked(
    fn,
    "rotation_errors_deg",
    rotation_errors_deg,
    (t.shape[0], 3),
    f"(N, 3) like translation_errors (N={t.shape[0]})",
  )
  panels = [
    ("x", t[:, 0], "m"),
    ("y", t[:, 1], "m"),
    ("z", t[:, 2], "m"),
    ("yaw", r[:, 2], "deg"),
    ("roll", r[:, 0], "deg"),
    ("pitch", r[:, 1], "deg"),
  ]

  fig = Figure(figsize=(12, 6.5), layout="constrained")
  for ax, (axis, values, unit) in zip(fig.subplots(2, 3).ravel(), panels):
    values = values[np.isfinite(values)]
    if len(values):
      # A fixed bin count: 'auto' can ask for millions of bins when a few outliers are far out.
      ax.hist(values, bins=40, color="C0" if unit == "m" else "C2")
      mae = f"{float(np.abs(values).mean()):.3g} {unit}"
    else:
      mae = "n/a"
    ax.axvline(0.0, color="k", linewidth=0.8)
    ax.set_title(f"{axis}: MAE {mae}")
    ax.set_xlabel(f"{axis} error ({unit})")
    ax.set_ylabel("frames")
  fig.suptitle(title)
  return _save(fig, path)


def _finite_number(value) -> bool:
  """Whether `value` is a real finite number (JSON null, strings and NaN/inf are skipped)."""
  return (
    isinstance(value, (int, float, np.integer, np.floating))
    and not isinstance(value, bool)
    and math.isfinite(value)
  )


def training_curves(
  path: str | os.PathLike, records: list[dict], *, title: str = "Training curves"
) -> pathlib.Path:
  """Train and eval metrics against step, one panel per metric, from metrics.jsonl records.

  Panels follow the order loss, accuracy, translation_error_m, rotation_error_deg,
  class_accuracy, for those present; any other key (grad_norm, frames_per_s, s_t, s_r, ...) is
  not drawn. Each panel shows the train series (key `name`) and the eval series (key
  `eval_<name>`) when present, so a metric logged only at evaluation still gets its panel.
  Non-finite (or non-numeric) values are skipped.

  Args:
    path: the PNG to write.
    records: dicts, each with a numeric 'step' and float metrics (the lines of a metrics.jsonl).
    title: the figure title.

  Returns:
    The path written.

  Raises:
    ValueError: a record is not a dict or lacks a numeric 'step', or no drawable metric has a
      finite value.
  """
  fn = "training_curves"
  steps = []
  for i, record in enumerate(records):
    if not isinstance(record, Mapping):
      raise ValueError(f"{fn}: records[{i}] must be a dict, got {type(record).__name__}")
    if not _finite_number(record.get("step")):
      raise ValueError(
        f"{fn}: records[{i}] has no numeric 'step' (keys: {sorted(map(str, record))})"
      )
    steps.append(float(record["step"]))

  def series(key: str) -> tuple[np.ndarray, np.ndarray]:
    pairs = [(s, float(r[key])) for s, r in zip(steps, records) if _finite_number(r.get(key))]
    xy = np.asarray(pairs, dtype=float).reshape(-1, 2)
    # Sorted by step, in case a resumed run logged steps out of order.
    return xy[np.argsort(xy[:, 0], kind="stable")].T

  panels = []
  for name in _CURVES:
    train, evaluation = series(name), series("eval_" + name)
    if train.shape[1] or evaluation.shape[1]:
      panels.append((name, train, evaluation))
  if not panels:
    seen = sorted({str(k) for r in records for k in r})
    raise ValueError(
      f"{fn}: no drawable metric with finite values (looked for "
      f"{', '.join(_CURVES)}, with or without 'eval_'); keys seen: {seen}"
    )

  ncols = min(len(panels), 3)
  nrows = math.ceil(len(panels) / ncols)
  fig = Figure(figsize=(4.5 * ncols, 3.4 * nrows), layout="constrained")
  axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
  for ax, (name, train, evaluation) in zip(axes, panels):
    if train.shape[1]:
      ax.plot(train[0], train[1], color="C0", linewidth=1.0, label="train")
    if evaluation.shape[1]:
      ax.plot(
        evaluation[0],
        evaluation[1],
        color="C1",
        marker="o",
        markersize=3,
        linewidth=1.2,
        label="eval",
      )
    ax.set_title(name)
    ax.set_xlabel("step")
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
  for ax in axes[len(panels) :]:
    ax.set_visible(False)
  fig.suptitle(title)
  return _save(fig, path)


def confusion_matrix(
  path: str | os.PathLike,
  matrix: np.ndarray,
  *,
  labels: list[str] | None = None,
  title: str = "Confusion matrix",
  normalize: bool = True,
) -> pathlib.Path:
  """A confusion matrix as an image with a colorbar.

  With `normalize`, each row is divided by its sum (rows summing to 0 stay 0), so a cell is the
  fraction of that true class predicted as the column's class. Cell values are written as text
  when K <= 12; above 30 classes only every 5th tick is labelled.

  Args:
    path: the PNG to write.
    matrix: (K, K) counts, rows = true class, columns = predicted class, K >= 1.
    labels: optional K class names (default 0..K-1).
    title: the figure title.
    normalize: whether to show row fractions instead of counts.

  Returns:
    The path written.
  """
  fn = "confusion_matrix"
  m = np.asarray(matrix, dtype=float)
  k = m.shape[0] if m.ndim == 2 else None
  m = _checked(fn, "matrix", m, (k, k), "(K, K)")
  _nonempty(fn, "matrix", m, dim="K")
  if labels is None:
    labels = [str(i) for i in range(k)]
  elif len(labels) != k:
    raise ValueError(
      f"{fn}: labels must have length K={k} like matrix {m.shape}, got {len(labels)}"
    )
  if normalize:
    sums = m.sum(axis=1, keepdims=True)
    m = np.divide(m, sums, out=np.zeros_like(m), where=sums > 0)

  side = min(max(4.5, 0.32 * k + 2.5), 14.0)
  fig = Figure(figsize=(side + 1.2, side), layout="constrained")
  ax = fig.add_subplot()
  vmax = 1.0 if normalize else max(float(m.max()), 1.0)
  image = ax.imshow(m, cmap="Blues", interpolation="nearest", vmin=0.0, vmax=vmax)
  fig.colorbar(image, ax=ax, label="fraction of true class" if normalize else "count", shrink=0.8)
  ticks = np.arange(0, k, 5 if k > 30 else 1)
  tick_labels = [str(labels[i]) for i in ticks]
  ax.set_xticks(
    ticks, labels=tick_labels, rotation=90 if k > 12 else 45, ha="center" if k > 12 else "right"
  )
  ax.set_yticks(ticks, labels=tick_labels)
  ax.set_xlabel("predicted")
  ax.set_ylabel("true")
  ax.set_title(title)
  if k <= 12:
    # White text on the dark half of the colormap.
    threshold = 0.5 * vmax
    integer = not normalize and np.all(m == np.round(m))
    for (row, col), value in np.ndenumerate(m):
      text = f"{value:.0f}" if integer else f"{value:.2f}" if normalize else f"{value:.3g}"
      ax.text(
        col,
        row,
        text,
        ha="center",
        va="center",
        fontsize=8,
        color="white" if value > threshold else "black",
      )
  return _save(fig, path)
