"""Tests for slicetr_jax.data.real.kitti on real KITTI files and on broken ones."""

import re

import numpy as np
import pytest

from slicetr_jax import geometry
from slicetr_jax.data.real import kitti

# The scans shipped as fixtures (see the data folder's README).
KITTI_SCANS = ("000000", "000001", "000005", "000015")


def _velodyne_path(kitti_dir, scan: str):
  return kitti_dir / "sequences" / "00" / "velodyne" / f"{scan}.bin"


# ------------------------------------------------------------------ real data


@pytest.mark.parametrize("scan", KITTI_SCANS)
def test_real_scans(kitti_dir, scan):
  points = kitti.read_velodyne_bin(_velodyne_path(kitti_dir, scan))
  assert points.dtype == np.float32
  assert points.ndim == 2 and points.shape[1] == 4
  assert 120_000 <= points.shape[0] <= 125_000
  assert np.all(np.isfinite(points))
  # An HDL-64E sees up to ~120 m; intensities are stored in [0, 1].
  ranges = np.linalg.norm(points[:, :3], axis=1)
  assert ranges.max() < 150.0 and np.median(ranges) > 2.0
  assert points[:, 3].min() >= 0.0 and points[:, 3].max() <= 1.0


def test_real_poses_and_calib(kitti_dir):
  poses = kitti.read_poses(kitti_dir / "poses" / "00.txt")
  assert poses.dtype == np.float64 and poses.shape == (4541, 4, 4)
  np.testing.assert_array_equal(poses[:, 3], np.tile([0, 0, 0, 1], (4541, 1)))
  np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
  rot = poses[:, :3, :3]
  np.testing.assert_allclose(
    rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5
  )

  calib = kitti.read_calib(kitti_dir / "sequences" / "00" / "calib.txt")
  tr = kitti.read_velodyne_to_cam(kitti_dir / "sequences" / "00" / "calib.txt")
  np.testing.assert_array_equal(calib["Tr"], tr)
  assert tr.shape == (4, 4) and tr.dtype == np.float64
  np.testing.assert_allclose(tr[:3, :3] @ tr[:3, :3].T, np.eye(3), atol=1e-5)
  # Velodyne x (forward) is camera z, Velodyne y (left) is camera -x.
  np.testing.assert_allclose(tr[:3, :3] @ [1, 0, 0], [0, 0, 1], atol=0.02)
  np.testing.assert_allclose(tr[:3, :3] @ [0, 1, 0], [-1, 0, 0], atol=0.02)


def test_real_relative_motion_frame_0_to_1(kitti_dir):
  poses = kitti.read_poses(kitti_dir / "poses" / "00.txt")[:2]
  tr = kitti.read_velodyne_to_cam(kitti_dir / "sequences" / "00" / "calib.txt")
  vel = np.asarray(geometry.kitti_camera_to_velodyne(poses, tr), np.float64)
  relative = np.linalg.inv(vel[0]) @ vel[1]
  x, y, z = relative[:3, 3]
  # The car drives ~0.86 m straight ahead: Velodyne +x.
  assert 0.80 <= x <= 0.92, relative
  assert abs(y) < 0.1 and abs(z) < 0.1, relative
  # The same motion in camera coordinates runs along camera z instead, so the
  # conversion did change the frame.
  relative_cam = np.linalg.inv(poses[0]) @ poses[1]
  cx, cy, cz = relative_cam[:3, 3]
  assert 0.80 <= cz <= 0.92 and abs(cx) < 0.1 and abs(cy) < 0.1, relative_cam
  assert abs(x - cz) < 0.05


# ------------------------------------------------------------------ bad input


def test_truncated_scan_names_file(tmp_path):
  path = tmp_path / "000007.bin"
  np.arange(10 * 4, dtype=np.float32).tofile(path)
  with path.open("ab") as f:
    f.write(b"\x00" * 6)  # 646 bytes: 40 floats and a torn one.
  with pytest.raises(ValueError, match=re.escape(str(path))) as info:
    kitti.read_velodyne_bin(path)
  assert "multiple of 16" in str(info.value)


def test_scan_round_trip_and_missing_file(tmp_path):
  points = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32)
  path = tmp_path / "000000.bin"
  points.tofile(path)
  np.testing.assert_array_equal(kitti.read_velodyne_bin(path), points)
  missing = tmp_path / "nope" / "000001.bin"
  with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
    kitti.read_velodyne_bin(missing)


def test_poses_short_line_names_file_and_line(tmp_path):
  path = tmp_path / "00.txt"
  good = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
  path.write_text(f"{good}\n{good}\n1 0 0 0 0 1 0 0 0 0 1\n{good}\n")
  with pytest.raises(ValueError, match=re.escape(f"{path}:3")) as info:
    kitti.read_poses(path)
  assert "found 11 values" in str(info.value) and "12" in str(info.value)


def test_poses_bad_number_names_file_and_line(tmp_path):
  path = tmp_path / "00.txt"
  path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 x 0 0 1 0\n")
  with pytest.raises(ValueError, match=re.escape(f"{path}:2")) as info:
    kitti.read_poses(path)
  assert "'x'" in str(info.value)


def test_poses_parse_row_major(tmp_path):
  path = tmp_path / "00.txt"
  path.write_text(" ".join(str(v) for v in range(12)) + "\n\n")
  poses = kitti.read_poses(path)
  assert poses.shape == (1, 4, 4) and poses.dtype == np.float64
  np.testing.assert_array_equal(
    poses[0], [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11], [0, 0, 0, 1]]
  )


def test_calib_without_tr_names_file(tmp_path):
  path = tmp_path / "calib.txt"
  path.write_text("P0: " + " ".join(["0"] * 12) + "\nK: 1 2 3\n")
  calib = kitti.read_calib(path)
  assert calib["P0"].shape == (4, 4) and calib["K"].shape == (3,)
  with pytest.raises(ValueError, match=re.escape(str(path))) as info:
    kitti.read_velodyne_to_cam(path)
  assert "Tr" in str(info.value)


def test_calib_malformed_line_names_file_and_line(tmp_path):
  path = tmp_path / "calib.txt"
  path.write_text("P0: 1 2 3\n\nthis line has no key\n")
  with pytest.raises(ValueError, match=re.escape(f"{path}:3")):
    kitti.read_calib(path)
