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


# The slowest files first (longest first), so that the two xdist workers finish together:
# `--dist loadfile` hands out whole files in collection order, and a long file collected last
# would run alone at the end.
SLOW_FIRST = ("test_train.py", "test_train_tasks.py", "test_model.py", "test_eval.py",
              "test_model_options.py",
              "test_distributed.py", "test_training.py", "test_notebook.py")


def pytest_collection_modifyitems(items):
  rank = {name: i for i, name in enumerate(SLOW_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps file order
