"""Evaluation metrics against values computed by hand on small arrays."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicetr_jax.evaluation import metrics

DEG = np.pi / 180


def poses(rows):
  return np.asarray(rows, np.float64)


def test_angle_errors_wrap():
  assert np.rad2deg(abs(metrics.angle_difference(359 * DEG, 1 * DEG))) == pytest.approx(2.0)
  assert np.rad2deg(abs(metrics.angle_difference(-179 * DEG, 179 * DEG))) == pytest.approx(2.0)
  assert np.rad2deg(metrics.angle_difference(10 * DEG, 730 * DEG)) == pytest.approx(0.0, abs=1e-9)
  true = poses([[0, 0, 0, 0, 0, 1 * DEG]])
  pred = poses([[0, 0, 0, 0, 0, 359 * DEG]])
  m = metrics.localization_metrics(pred, true)
  assert m["mae_yaw_deg"] == pytest.approx(2.0)
  assert m["rotation_angle_deg"] == pytest.approx(2.0, abs=1e-4)


@settings(deadline=None, max_examples=30)
@given(st.floats(-10, 10), st.floats(-np.pi, np.pi))
def test_angle_difference_is_in_range_and_periodic(a, b):
  d = metrics.angle_difference(a, b)
  assert -np.pi <= d < np.pi
  assert (
    metrics.angle_difference(a + 2 * np.pi, b) == pytest.approx(d, abs=1e-9)
    or abs(abs(d) - np.pi) < 1e-9
  )


def test_localization_metrics_hand_computed():
  true = poses([[0, 0, 0, 0, 0, 0], [10, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]])
  # Errors: frame 0 (3, 4, 0) m; frame 1 (0, 0, 1) m and yaw +10°; frame 2 roll -4°.
  pred = poses([[3, 4, 0, 0, 0, 0], [10, 0, 1, 0, 0, 10 * DEG], [0, 0, 0, -4 * DEG, 0, 0]])
  m = metrics.localization_metrics(pred, true)
  assert m["num_frames"] == 3
  assert m["mae_x_m"] == pytest.approx(1.0) and m["max_x_m"] == pytest.approx(3.0)
  assert m["mae_y_m"] == pytest.approx(4 / 3) and m["max_y_m"] == pytest.approx(4.0)
  assert m["rmse_y_m"] == pytest.approx(np.sqrt(16 / 3))
  assert m["median_z_m"] == pytest.approx(0.0) and m["mae_z_m"] == pytest.approx(1 / 3)
  assert m["mae_yaw_deg"] == pytest.approx(10 / 3) and m["max_roll_deg"] == pytest.approx(4.0)
  # Table II: per frame, the mean over axes: (7/3, 1/3, 0) m and (0, 10/3, 4/3)°.
  assert m["trans_mae_m"] == pytest.approx((7 / 3 + 1 / 3) / 3)
  assert m["trans_max_m"] == pytest.approx(7 / 3)
  assert m["rot_mae_deg"] == pytest.approx((10 / 3 + 4 / 3) / 3)
  assert m["rot_max_deg"] == pytest.approx(10 / 3)
  assert m["rotation_error_deg"] == m["rot_mae_deg"]
  # Table III: mean of the per-axis RMSEs.
  assert m["trans_rmse_m"] == pytest.approx((np.sqrt(3) + np.sqrt(16 / 3) + np.sqrt(1 / 3)) / 3)
  assert m["rot_rmse_deg"] == pytest.approx((np.sqrt(16 / 3) + 0 + np.sqrt(100 / 3)) / 3)
  # Euclidean (5, 1, 0) m; geodesic (0, 10, 4)°.
  assert m["translation_error_m"] == pytest.approx(2.0)
  assert m["translation_error_median_m"] == pytest.approx(1.0)
  assert m["translation_error_rmse_m"] == pytest.approx(np.sqrt(26 / 3))
  assert m["translation_error_max_m"] == pytest.approx(5.0)
  assert m["rotation_angle_deg"] == pytest.approx(14 / 3, abs=1e-4)
  assert m["rotation_angle_max_deg"] == pytest.approx(10.0, abs=1e-4)
  # Under 1 m and 2°: only frame 2 (0 m, 4°) is under 5 m / 5°, none under 1 m / 2°.
  assert m["within_1m_2deg"] == 0.0
  assert m["within_5m_5deg"] == pytest.approx(1 / 3)


def test_geodesic_angle_of_a_combined_rotation():
  # Roll 3° and pitch 4° together: the relative rotation's angle, from its matrix.
  rpy = np.array([[3 * DEG, 4 * DEG, 0.0]])
  c = np.cos
  r = np.array(
    [
      [c(4 * DEG), np.sin(4 * DEG) * np.sin(3 * DEG), np.sin(4 * DEG) * c(3 * DEG)],
      [0, c(3 * DEG), -np.sin(3 * DEG)],
      [-np.sin(4 * DEG), c(4 * DEG) * np.sin(3 * DEG), c(4 * DEG) * c(3 * DEG)],
    ]
  )
  expected = np.rad2deg(np.arccos((np.trace(r) - 1) / 2))
  got = np.rad2deg(metrics.rotation_angle(rpy, np.zeros((1, 3))))
  assert got[0] == pytest.approx(expected, abs=1e-4)


def test_grouped_metrics_average_the_groups():
  true = np.zeros((3, 6))
  pred = poses([[1, 0, 0, 0, 0, 0], [3, 0, 0, 0, 0, 0], [0, 2, 0, 0, 0, 0]])
  g = metrics.grouped_localization_metrics(pred, true, [7, 7, 9])
  assert list(g) == ["7", "9", "average"]
  assert g["7"]["rmse_x_m"] == pytest.approx(np.sqrt(5))
  assert g["9"]["rmse_y_m"] == pytest.approx(2.0)
  assert g["average"]["rmse_x_m"] == pytest.approx(np.sqrt(5) / 2)
  assert g["average"]["num_frames"] == 3


def test_classification_metrics_hand_computed():
  true = [0, 0, 0, 1, 2, 2]
  pred = [0, 0, 1, 1, 0, 2]
  m = metrics.classification_metrics(true, pred, ["a", "b", "c", "d"])
  assert m["accuracy"] == pytest.approx(4 / 6)
  assert m["class_accuracy"] == pytest.approx((2 / 3 + 1 + 1 / 2) / 3)  # 'd' is absent
  assert m["per_class"]["d"] == {"accuracy": None, "count": 0}
  assert m["confusion"][0] == [2, 1, 0, 0] and m["confusion"][2] == [1, 0, 1, 0]


@pytest.mark.parametrize(
  "pred, true, match",
  [
    (np.zeros((3, 5)), np.zeros((3, 6)), r"pred must have shape \(N, 6\)"),
    (np.zeros((3, 6)), np.zeros((2, 6)), "same shape"),
    (np.full((2, 6), np.nan), np.zeros((2, 6)), r"non-finite values in rows \[0, 1\]"),
    (np.zeros((0, 6)), np.zeros((0, 6)), "no frames"),
  ],
)
def test_localization_metrics_bad_input(pred, true, match):
  with pytest.raises(ValueError, match=match):
    metrics.localization_metrics(pred, true)


def test_confusion_labels_out_of_range():
  with pytest.raises(ValueError, match=r"pred labels must be in \[0, 3\)"):
    metrics.confusion_matrix([0, 1], [0, 3], 3)
