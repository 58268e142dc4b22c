"""Tests for the report plots: each writes a readable PNG, validates shapes, leaves pyplot alone."""

import math
import pathlib

import matplotlib.image
import matplotlib.pyplot as plt
import numpy as np
import pytest

from slicetr_jax.evaluation import plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True)
def no_pyplot_figures():
  """Every test must leave pyplot without figures: the module builds Figure objects directly."""
  assert plt.get_fignums() == []
  yield
  assert plt.get_fignums() == []


def _read_png(path: pathlib.Path) -> np.ndarray:
  """Checks that `path` is a non-empty PNG and returns its pixels (H, W, C)."""
  assert path.is_file()
  assert path.read_bytes()[:8] == PNG_SIGNATURE
  image = matplotlib.image.imread(path)
  assert image.ndim == 3 and image.shape[0] > 0 and image.shape[1] > 0
  # Not a blank canvas: something was drawn.
  assert image[..., :3].std() > 0.01
  return image


def _drive(n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  rng = np.random.default_rng(1)
  s = np.linspace(0.0, 3.0, n)
  true_xy = np.stack([40.0 * np.cos(s), 25.0 * np.sin(s)], axis=1)
  pred_xy = true_xy + rng.normal(scale=1.5, size=true_xy.shape)
  return true_xy, pred_xy, np.linalg.norm(pred_xy - true_xy, axis=1)


# --- trajectory ---------------------------------------------------------------------------------


def test_trajectory_without_map(tmp_path):
  true_xy, pred_xy, error = _drive()
  out = plots.trajectory(tmp_path / "traj.png", true_xy, pred_xy, error)
  assert out == tmp_path / "traj.png"
  _read_png(out)


def test_trajectory_with_map_creates_parent_folders_and_accepts_str(tmp_path):
  true_xy, pred_xy, error = _drive()
  map_xy = np.random.default_rng(2).uniform(-60.0, 60.0, size=(5_000, 2))
  out = plots.trajectory(
    str(tmp_path / "a" / "b" / "traj.png"), true_xy, pred_xy, error, map_xy=map_xy, title="seq 00"
  )
  assert isinstance(out, pathlib.Path)
  _read_png(out)


def test_trajectory_map_larger_than_max_map_points(tmp_path):
  true_xy, pred_xy, error = _drive()
  map_xy = np.random.default_rng(3).uniform(-60.0, 60.0, size=(20_000, 2))
  first = plots.trajectory(
    tmp_path / "1.png", true_xy, pred_xy, error, map_xy=map_xy, max_map_points=1_000
  )
  second = plots.trajectory(
    tmp_path / "2.png", true_xy, pred_xy, error, map_xy=map_xy, max_map_points=1_000
  )
  # The subsample is seeded, so the same inputs render the same picture.
  np.testing.assert_array_equal(_read_png(first), _read_png(second))


def test_trajectory_single_frame_and_nan_error(tmp_path):
  error = np.array([math.nan])
  _read_png(plots.trajectory(tmp_path / "one.png", np.zeros((1, 2)), np.ones((1, 2)), error))


@pytest.mark.parametrize(
  "kwargs, match",
  [
    (
      dict(pred_xy=np.zeros((59, 2))),
      r"pred_xy must have shape \(N, 2\) like true_xy \(N=60\), "
      r"got \(59, 2\)",
    ),
    (dict(true_xy=np.zeros((60, 3))), r"true_xy must have shape \(N, 2\), got \(60, 3\)"),
    (dict(error=np.zeros((60, 1))), r"error must have shape \(N,\) .*got \(60, 1\)"),
    (dict(map_xy=np.zeros((10, 3))), r"map_xy must have shape \(M, 2\), got \(10, 3\)"),
    (dict(map_xy=np.zeros((0, 2))), r"map_xy is empty"),
    (
      dict(true_xy=np.zeros((0, 2)), pred_xy=np.zeros((0, 2)), error=np.zeros(0)),
      r"true_xy is empty",
    ),
    (dict(max_map_points=0), r"max_map_points"),
  ],
)
def test_trajectory_rejects_bad_inputs(tmp_path, kwargs, match):
  true_xy, pred_xy, error = _drive()
  args = dict(true_xy=true_xy, pred_xy=pred_xy, error=error) | kwargs
  extra = {k: args.pop(k) for k in ("map_xy", "max_map_points") if k in args}
  with pytest.raises(ValueError, match=r"^trajectory: " + match):
    plots.trajectory(tmp_path / "bad.png", args["true_xy"], args["pred_xy"], args["error"], **extra)
  assert not (tmp_path / "bad.png").exists()


# --- error_cdf and axis_histograms --------------------------------------------------------------


def test_error_cdf(tmp_path):
  rng = np.random.default_rng(4)
  t = np.abs(rng.normal(scale=2.0, size=200))
  r = np.abs(rng.normal(scale=3.0, size=200))
  r[5] = math.nan
  image = _read_png(plots.error_cdf(tmp_path / "cdf.png", t, r))
  assert image.shape[1] > image.shape[0]  # two panels side by side


def test_error_cdf_rejects_bad_shapes(tmp_path):
  with pytest.raises(
    ValueError,
    match=r"rotation_error_deg must have shape \(N,\) like "
    r"translation_error_m \(N=10\), got \(9,\)",
  ):
    plots.error_cdf(tmp_path / "cdf.png", np.ones(10), np.ones(9))
  with pytest.raises(
    ValueError, match=r"translation_error_m must have shape \(N,\), got \(10, 1\)"
  ):
    plots.error_cdf(tmp_path / "cdf.png", np.ones((10, 1)), np.ones(10))
  with pytest.raises(ValueError, match="translation_error_m is empty"):
    plots.error_cdf(tmp_path / "cdf.png", np.ones(0), np.ones(0))


def test_axis_histograms(tmp_path):
  rng = np.random.default_rng(5)
  t = rng.normal(scale=[1.0, 0.5, 0.1], size=(300, 3))
  r = rng.normal(scale=[0.2, 0.2, 2.0], size=(300, 3))
  r[0, 2] = 1e4  # a far outlier must not blow up the bin count
  image = _read_png(plots.axis_histograms(tmp_path / "hist.png", t, r))
  assert image.shape[1] > image.shape[0]  # a 2x3 grid is wider than tall


def test_axis_histograms_rejects_bad_shapes(tmp_path):
  with pytest.raises(
    ValueError,
    match=r"rotation_errors_deg must have shape \(N, 3\) like "
    r"translation_errors \(N=8\), got \(8, 2\)",
  ):
    plots.axis_histograms(tmp_path / "h.png", np.zeros((8, 3)), np.zeros((8, 2)))
  with pytest.raises(ValueError, match=r"translation_errors must have shape \(N, 3\), got \(8,\)"):
    plots.axis_histograms(tmp_path / "h.png", np.zeros(8), np.zeros((8, 3)))


# --- training_curves ----------------------------------------------------------------------------


def _records() -> list[dict]:
  """metrics.jsonl-like lines: train every 5 steps, eval every 20, one NaN loss."""
  records = []
  for step in range(5, 101, 5):
    records.append(
      {
        "step": step,
        "loss": 2.0 / step**0.5,
        "accuracy": 1.0 - 1.0 / step,
        "grad_norm": 1.0,
        "frames_per_s": 30.0,
      }
    )
    if step % 20 == 0:
      records.append(
        {"step": step, "eval_loss": 2.2 / step**0.5, "eval_accuracy": 0.9 - 1.0 / step}
      )
  records[3]["loss"] = math.nan
  return records


def test_training_curves_realistic_records(tmp_path):
  image = _read_png(plots.training_curves(tmp_path / "curves.png", _records()))
  assert image.shape[1] > image.shape[0]  # loss and accuracy panels side by side


def test_training_curves_eval_only_metric_gets_a_panel(tmp_path):
  records = [{"step": s, "eval_class_accuracy": 0.1 * s} for s in range(1, 5)]
  _read_png(plots.training_curves(tmp_path / "eval_only.png", records))


def test_training_curves_many_panels(tmp_path):
  records = [
    {
      "step": s,
      "loss": 1.0 / s,
      "accuracy": 0.5,
      "translation_error_m": 3.0 / s,
      "eval_rotation_error_deg": 2.0 / s,
      "eval_class_accuracy": 0.7,
    }
    for s in range(1, 6)
  ]
  _read_png(plots.training_curves(tmp_path / "five.png", records))


def test_training_curves_requires_step(tmp_path):
  records = _records()
  del records[2]["step"]
  with pytest.raises(ValueError, match=r"records\[2\] has no numeric 'step'"):
    plots.training_curves(tmp_path / "c.png", records)


def test_training_curves_nothing_drawable(tmp_path):
  records = [{"step": 1, "grad_norm": 1.0, "s_t": 0.0}, {"step": 2, "loss": math.nan}]
  with pytest.raises(ValueError, match=r"no drawable metric.*grad_norm.*s_t"):
    plots.training_curves(tmp_path / "c.png", records)
  with pytest.raises(ValueError, match=r"no drawable metric.*keys seen: \[\]"):
    plots.training_curves(tmp_path / "c.png", [])


# --- confusion_matrix ---------------------------------------------------------------------------


def test_confusion_matrix_24_classes(tmp_path):
  rng = np.random.default_rng(6)
  matrix = rng.integers(0, 5, size=(24, 24)) + np.diag(np.full(24, 40))
  image = _read_png(plots.confusion_matrix(tmp_path / "cm24.png", matrix))
  assert image.shape[0] > 0 and image.shape[1] > 0


def test_confusion_matrix_8_classes_with_labels_and_zero_row(tmp_path):
  rng = np.random.default_rng(7)
  matrix = rng.integers(0, 10, size=(8, 8))
  matrix[3] = 0  # a class absent from the eval split: its row stays 0, no division warning
  labels = [f"class_{i}" for i in range(8)]
  with np.errstate(all="raise"):
    out = plots.confusion_matrix(tmp_path / "cm8.png", matrix, labels=labels)
  _read_png(out)
  _read_png(
    plots.confusion_matrix(tmp_path / "cm8_counts.png", matrix, labels=labels, normalize=False)
  )


def test_confusion_matrix_many_classes(tmp_path):
  matrix = np.eye(40) * 10
  _read_png(plots.confusion_matrix(tmp_path / "cm40.png", matrix))


def test_confusion_matrix_rejects_bad_inputs(tmp_path):
  with pytest.raises(ValueError, match=r"matrix must have shape \(K, K\), got \(3, 4\)"):
    plots.confusion_matrix(tmp_path / "cm.png", np.ones((3, 4)))
  with pytest.raises(ValueError, match=r"matrix must have shape \(K, K\), got \(9,\)"):
    plots.confusion_matrix(tmp_path / "cm.png", np.ones(9))
  with pytest.raises(ValueError, match=r"matrix is empty \(K=0\)"):
    plots.confusion_matrix(tmp_path / "cm.png", np.ones((0, 0)))
  with pytest.raises(ValueError, match=r"labels must have length K=3 .*got 2"):
    plots.confusion_matrix(tmp_path / "cm.png", np.ones((3, 3)), labels=["a", "b"])
