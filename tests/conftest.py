"""Shared fixtures. Real data comes from ``$SLICETR_DATA_DIR`` (default ``<checkout>/../shared/data``)."""

import pathlib

import pytest

from slicetr_jax.data.paths import ENV_VAR, data_dir

KITTI_SCANS = ("000000", "000001", "000005", "000015")


@pytest.fixture(scope="session")
def kitti_dir() -> pathlib.Path:
  """The KITTI odometry fixture folder (sequences/, poses/); skips the test when absent."""
  path = data_dir() / "kitti"
  if not (path / "sequences" / "00" / "velodyne").is_dir():
    pytest.skip(f"KITTI fixtures not found under {path} (set {ENV_VAR})")
  return path
