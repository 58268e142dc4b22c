"""Shared fixtures. Real data comes from ``$SLICETR_DATA_DIR`` (default ``<checkout>/../shared/data``).

The built-in datasets are built once per test session into a folder every xdist worker shares
(under a file lock), and large compilations go to a persistent cache there, so the training
runs of several files compile each step once.
"""

import contextlib
import fcntl
import pathlib

import jax
import pytest

from data_paths import ENV_VAR, data_dir
from slicetr_jax.training import host_memory

KITTI_SCANS = ("000000", "000001", "000005", "000015")


@pytest.fixture(scope="session")
def kitti_dir() -> pathlib.Path:
  """The KITTI odometry fixture folder (sequences/, poses/); skips the test when absent."""
  path = data_dir() / "kitti"
  if not (path / "sequences" / "00" / "velodyne").is_dir():
    pytest.skip(f"KITTI fixtures not found under {path} (set {ENV_VAR})")
  return path


@contextlib.contextmanager
def _locked(path: pathlib.Path):
  with open(path, "w") as f:
    fcntl.flock(f, fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def shared_dir(tmp_path_factory, worker_id) -> pathlib.Path:
  """A folder all xdist workers of this session share."""
  root = tmp_path_factory.getbasetemp()
  return root.parent if worker_id != "master" else root


@pytest.fixture(scope="session", autouse=True)
def compilation_cache(shared_dir):
  """Programs that take over a second to compile are kept on disk for the whole session."""
  jax.config.update("jax_compilation_cache_dir", str(shared_dir / "jax_cache"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
  from jax.experimental.compilation_cache import compilation_cache as cc

  cc.reset_cache()  # in case something compiled before the cache was set
  return shared_dir / "jax_cache"


@pytest.fixture(scope="session")
def tfds_dir(shared_dir) -> pathlib.Path:
  """A TFDS data_dir holding ``synthetic_town/tiny`` and ``synthetic_objects/tiny``."""
  from slicetr_jax.data import datasets

  path = shared_dir / "tfds"
  with _locked(shared_dir / "tfds.lock"):
    if not (path / "READY").exists():
      datasets.prepare("synthetic_town/tiny", path)
      datasets.prepare("synthetic_objects/tiny", path)
      (path / "READY").touch()
  return path


# The slowest files first (longest first), so that the two xdist workers finish together:
# `--dist loadfile` hands out whole files in the order of this list, and a long file handed out
# last would run alone at the end. Ordered by the files' time in a fresh clone's `.ci/run` of
# 2026-12-23 (14:50 UTC, 2-core EPYC; the sums of `--durations=80`), the learning test's new
# 40 s in place of its 110 s: test_train 262 s (the two datasets' 35-s build included),
# test_model about 130 s, then 93 s down to 23 s.
SLOW_FIRST = (
  "test_train.py",
  "test_model.py",
  "test_training.py",
  "test_distributed.py",
  "test_pointloc.py",
  "test_train_tasks.py",
  "test_registration.py",
  "test_eval.py",
  "test_model_options.py",
  "test_refine_eval.py",
  "test_registration_peers.py",
  "test_reliability.py",
  "test_slicing.py",
  "test_notebook.py",
)


def pytest_configure(config):
  # pytest-xdist (3.6 on) hands out loadfile's files by their number of tests, most first,
  # unless told not to: that order, not SLOW_FIRST's, ran until 2026-12-18.
  if hasattr(config.option, "loadscopereorder"):
    config.option.loadscopereorder = False


def pytest_collection_finish(session):
  host_memory.freeze_gc()  # the test modules are imported, and with them JAX, Flax, TFDS...


def pytest_collection_modifyitems(items):
  rank = {name: i for i, name in enumerate(SLOW_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: keeps file order
