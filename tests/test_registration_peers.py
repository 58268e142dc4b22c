"""This project's registration against small_gicp on the same scans, map and starts, and the
benchmark that compares them (bench/registration.py, whose helpers these tests reuse)."""

import importlib.util
import math
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("small_gicp")

ROOT = pathlib.Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench" / "registration.py"


def _load_bench():
  spec = importlib.util.spec_from_file_location("bench_registration", BENCH)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


bench = _load_bench()


def _moved(pose, dx, dy, yaw_deg):
  """``pose`` turned by ``yaw_deg`` about the world's z at the sensor, then moved by dx, dy."""
  c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
  out = np.array(pose, np.float64)
  out[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ out[:3, :3]
  out[:2, 3] += (dx, dy)
  return out


# Two test frames of synthetic_town/tiny, each from a known start off its ground truth.
SYNTHETIC_STARTS = ((0, (1.5, -1.0, 8.0)), (2, (-2.0, 1.0, -10.0)))


@pytest.fixture(scope="module")
def synthetic(tfds_dir):
  from slicetr_jax.data import datasets
  from slicetr_jax.data.synthetic import synthetic_town

  source = datasets.open_split(datasets.prepare("synthetic_town/tiny", tfds_dir), "test")
  world = synthetic_town.load_map(tfds_dir)
  frames, truths, priors = [], [], []
  for index, (dx, dy, yaw) in SYNTHETIC_STARTS:
    example = source[index]
    truth = np.asarray(example["pose_matrix"], np.float64)
    frames.append(np.asarray(example["points"], np.float32))
    truths.append(truth)
    priors.append(_moved(truth, dx, dy, yaw))
  return world, frames, truths, priors


def test_synthetic_pair_agrees_with_small_gicp(synthetic):
  world, frames, truths, priors = synthetic
  # Batch 1 at the benchmark's padding, so that its --quick run below reuses this compilation.
  ours = bench.Ours("ours", world, bench.OURS_RESOLUTIONS, bench.OURS_CONFIG, 16384)
  gicp = bench.SmallGicp(world[:, :3], threads=1)
  for frame, truth, prior in zip(frames, truths, priors):
    pose, converged, _ = ours.register_batch([frame], [prior])
    reference, _ = gicp.register(frame, prior)
    assert converged[0]
    for name, a, b in (
      ("ours vs truth", pose[0], truth),
      ("small_gicp vs truth", reference, truth),
      ("ours vs small_gicp", pose[0], reference),
    ):
      cm, deg = bench.pose_error(a, b)
      assert cm < 2.0 and deg < 0.1, f"{name}: {cm:.2f} cm, {deg:.3f} deg"


@pytest.fixture(scope="module")
def kitti_case(kitti_dir):
  del kitti_dir  # skips without the fixtures; bench reads them through data_paths
  inputs = bench.kitti_inputs()
  if inputs is None:
    pytest.skip("KITTI frames 000000, 000001, 000005, 000015 are not all there")
  scans, truths = inputs
  world, _ = bench.kitti_map(scans, truths, refine=True)
  truth, query = truths[bench.KITTI_QUERY], scans[bench.KITTI_QUERY]
  starts = bench.kitti_starts(truth)
  gicp = bench.SmallGicp(world, threads=1)
  reference, _ = gicp.register(query, truth)
  return world, query, starts, gicp, reference


def test_kitti_every_start_agrees_with_small_gicp(kitti_case):
  """On the self-consistent map (000001 and 000015 aligned to 000000), every start of +-3 m and
  +-20 deg lands on one pose, within 2 cm and 0.05 deg of small_gicp's."""
  world, query, starts, gicp, reference = kitti_case
  poses, converged = bench.kitti_ours(
    world, query, starts, bench.KITTI_RESOLUTIONS, bench.KITTI_CONFIG
  )
  assert converged.all()
  cm, deg = bench.spread(poses)
  assert cm < 2.0 and deg < 0.05, f"spread over the starts: {cm:.2f} cm, {deg:.3f} deg"
  for k, pose in enumerate(poses):
    cm, deg = bench.pose_error(pose, reference)
    assert cm < 2.0 and deg < 0.05, f"start {k} vs small_gicp: {cm:.2f} cm, {deg:.3f} deg"
  # The reference is well posed there: small_gicp from the farthest starts lands on it too.
  for k in (0, 4):
    cm, deg = bench.pose_error(gicp.register(query, starts[k])[0], reference)
    assert cm < 2.0 and deg < 0.05, f"small_gicp from start {k}: {cm:.2f} cm, {deg:.3f} deg"


def test_bench_quick_prints_the_table(tfds_dir, compilation_cache):
  env = dict(
    os.environ,
    JAX_COMPILATION_CACHE_DIR=str(compilation_cache),
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
  )
  run = subprocess.run(
    [sys.executable, str(BENCH), "--quick", "--data-dir", str(tfds_dir)],
    capture_output=True,
    text=True,
    timeout=180,
    cwd=ROOT,
    env=env,
  )
  assert run.returncode == 0, run.stderr[-3000:]
  out = run.stdout
  assert "| method | frames/s b1 | frames/s b8 |" in out
  for name in ("slicetr_jax (this project)", "small_gicp GICP", "small_gicp VGICP"):
    assert f"| {name} |" in out, out
  # Open3D has a row, or the output says why not.
  assert "| Open3D point-to-plane ICP |" in out or "Open3D rows skipped" in out, out
