"""The registration stage: the voxel map and its file, scan preparation, the solver (recovery
of known transforms on ray-cast town scans, batch = single frame, the global search), the
information matrix on a corridor, and bad input."""

import dataclasses
import json
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicetr_jax import geometry, registration as reg
from slicetr_jax.data import datasets, maps
from slicetr_jax.evaluation import metrics
from slicetr_jax.registration import refine, voxel_map

# One solver configuration for most tests (each configuration compiles once per batch shape).
CONFIG = reg.RegistrationConfig(num_points=1024)
ROWS = 16384  # the tiny town's LIGHT scans have about 12,500 points


def _pad(frames, rows=ROWS):
  points = np.zeros((len(frames), rows, 3), np.float32)
  valid = np.zeros((len(frames), rows), bool)
  for i, f in enumerate(frames):
    points[i, : len(f)] = f[:rows, :3]
    valid[i, : len(f)] = np.all(np.isfinite(f[:rows, :3]), axis=1)
  return points, valid


def _errors(out, true_pose):
  e = metrics.pose_errors(np.asarray(out["pose"], np.float64), np.asarray(true_pose, np.float64))
  return e.translation_norm, np.rad2deg(e.rotation_angle)


@pytest.fixture(scope="module")
def town(tfds_dir):
  builder = datasets.prepare("synthetic_town/tiny", tfds_dir)
  vmap = refine.dataset_map(builder, "train")
  test = builder.as_data_source(split="test")
  frames = [test[i] for i in (0, 7, 21, 33)]
  return {
    "builder": builder,
    "map": vmap,
    "points": [f["points"] for f in frames],
    "pose": np.stack([f["pose"] for f in frames]).astype(np.float64),
  }


def _matrices(poses):
  """(B, 6) pose vectors as the (B, 4, 4) float32 transforms the solver also takes."""
  return np.asarray(geometry.pose_to_matrix(poses), np.float32)


def _perturbed(pose, dx, dy, dyaw):
  p = np.array(pose, np.float64)
  p[:, 0] += dx
  p[:, 1] += dy
  p[:, 5] += dyaw
  return p.astype(np.float32)


@pytest.fixture(scope="module")
def town_solved(town):
  """The four town frames from starts 2.5 m and 12° off, as one batch and one by one."""
  offsets = np.array([[2.5, 0.0, 0.21], [-1.5, 2.0, -0.21], [0.0, -2.5, 0.15], [1.8, 1.8, -0.1]])
  priors = np.stack([_perturbed(town["pose"][i : i + 1], *o)[0] for i, o in enumerate(offsets)])
  points, valid = _pad(town["points"])
  # Batches of four start from (4, 4, 4) transforms, as refine_frames passes them: one program.
  batch = jax.device_get(
    reg.prepare_and_register(town["map"], points, valid, _matrices(priors), CONFIG)
  )
  single = [
    jax.device_get(
      reg.prepare_and_register(
        town["map"], points[i : i + 1], valid[i : i + 1], priors[i : i + 1], CONFIG
      )
    )
    for i in range(len(priors))
  ]
  vmapped = jax.device_get(
    reg.prepare_and_register(
      town["map"], points, valid, priors, dataclasses.replace(CONFIG, batching="vmap")
    )
  )
  return batch, single, priors, vmapped


def test_the_solver_recovers_known_transforms_of_ray_cast_scans(town, town_solved):
  out, _, priors, _ = town_solved
  t0, r0 = _errors({"pose": priors}, town["pose"])
  assert np.all(t0 > 1.5) and np.all(r0 > 5)  # the starts are really off
  t, r = _errors(out, town["pose"])
  assert np.all(t < 0.05), t
  assert np.all(r < 0.2), r
  assert np.all(out["converged"])
  assert np.all(out["fitness"] > 0.6) and np.all(out["structure_fitness"] > 0.5)
  assert np.all(out["rmse"] < 0.1)
  assert out["information"].shape == (4, 6, 6)
  np.testing.assert_allclose(
    out["information"], np.swapaxes(out["information"], 1, 2), rtol=1e-4, atol=1e-2
  )
  assert np.all(np.linalg.eigvalsh(out["information"].astype(np.float64)) > -1e-3)


def test_batch_results_equal_single_frame_results(town_solved):
  batch, single, _, vmapped = town_solved  # frame after frame (the CPU's default), and vmap
  for out in (batch, vmapped):
    for i, one in enumerate(single):
      np.testing.assert_allclose(out["matrix"][i], one["matrix"][0], atol=2e-5)
      for key in ("fitness", "structure_fitness", "converged", "iterations"):
        np.testing.assert_allclose(out[key][i], one[key][0], atol=1e-6, err_msg=key)


def test_the_global_search_finds_a_pose_far_outside_the_local_basin(town):
  cfg = reg.RegistrationConfig(num_points=1024, search_radius=30.0, search_candidates=4)
  prior = _perturbed(town["pose"][:1], 18.0, -12.0, np.deg2rad(150.0))
  points, valid = _pad(town["points"][:1])
  local = jax.device_get(reg.prepare_and_register(town["map"], points, valid, prior, CONFIG))
  found = jax.device_get(reg.prepare_and_register(town["map"], points, valid, prior, cfg))
  t, r = _errors(found, town["pose"][:1])
  assert t[0] < 0.05 and r[0] < 0.2 and found["converged"][0]
  t_local, _ = _errors(local, town["pose"][:1])
  assert t_local[0] > 1.0  # the local solver alone does not get there
  assert not local["converged"][0]  # and says so


def test_bad_input_is_flagged_and_leaves_the_rest_of_the_batch_alone(town, town_solved):
  good = town["points"][0]
  nan_rows = good.copy()
  nan_rows[::3, :3] = np.nan
  start = _perturbed(town["pose"][:1], 2.5, 0.0, 0.21)[0]
  # Two batches of four (the shape the other tests compiled): a good frame first in each.
  frames = [
    good,
    np.zeros((0, 4), np.float32),
    np.full((50, 4), np.nan, np.float32),
    good,
    good,
    nan_rows,
    good,
    good,
  ]
  priors = np.repeat(start[None], len(frames), axis=0)
  priors[3, :2] += 10_000.0  # a start far outside the map
  priors[6, :3] = np.nan  # a non-finite prior
  out = {}
  for half in (slice(0, 4), slice(4, 8)):
    points, valid = _pad(frames[half])
    part = jax.device_get(
      reg.prepare_and_register(town["map"], points, valid, _matrices(priors[half]), CONFIG)
    )
    out = {k: np.concatenate([out[k], v]) if k in out else v for k, v in part.items()}
  for key, value in out.items():
    assert np.all(np.isfinite(value)), key
  for i in (1, 2, 3, 6):  # empty, all-NaN, far away, NaN prior
    assert not out["converged"][i] and out["fitness"][i] == 0.0, i
  alone = jax.device_get(
    reg.prepare_and_register(
      town["map"], *_pad([good] * 4), _matrices(np.repeat(start[None], 4, axis=0)), CONFIG
    )
  )
  for i in (0, 4, 7):  # the good frames: as if the bad ones were not there
    np.testing.assert_allclose(out["matrix"][i], alone["matrix"][0], atol=2e-5)
    assert out["converged"][i]
  t, r = _errors({"pose": out["pose"][5:6]}, town["pose"][:1])  # NaN rows are dropped
  assert out["converged"][5] and t[0] < 0.05 and r[0] < 0.2
  np.testing.assert_allclose(out["matrix"][3][:3, 3], priors[3, :3], atol=1e-2)  # kept the prior


def test_a_scan_with_no_overlap_is_flagged(town):
  # A scan of empty space: a ring of points at 30 m, with the map nowhere near it.
  az = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
  ring = np.stack(
    [30 * np.cos(az), 30 * np.sin(az), np.full_like(az, 5.0), np.zeros_like(az)], 1
  ).astype(np.float32)
  prior = _perturbed(town["pose"][:1], 0, 0, 0)
  prior[0, 2] += 40.0  # floating above the town: nothing of the map within reach
  points, valid = _pad([ring])
  out = jax.device_get(reg.prepare_and_register(town["map"], points, valid, prior, CONFIG))
  assert not out["converged"][0] and out["fitness"][0] == 0.0
  assert np.all(np.isfinite(out["pose"]))


def _walls(length, rng, end_wall):
  """Points on a ground plane and two walls along x (a corridor), and optionally a wall
  across it at x = length / 2. Shifted off the round numbers: a plane exactly on the voxel
  faces splits between voxels by rounding, which single-voxel correspondences miss."""
  n = 4000
  x = rng.uniform(-length / 2, length / 2, n)
  parts = [
    np.stack([x, rng.uniform(-4, 4, n), np.zeros(n)], 1),
    np.stack([x, np.full(n, -4.0), rng.uniform(0, 4, n)], 1),
    np.stack([x, np.full(n, 4.0), rng.uniform(0, 4, n)], 1),
  ]
  if end_wall:
    parts.append(np.stack([np.full(n, length / 2), rng.uniform(-4, 4, n), rng.uniform(0, 4, n)], 1))
  return (np.concatenate(parts) + [0.37, 0.29, -1.61]).astype(np.float32)


def test_the_information_matrix_flags_a_corridor():
  rng = np.random.default_rng(0)
  cfg = reg.RegistrationConfig(num_points=1024, min_range=0.0, yaw_grid=())
  conditions = {}
  for name, end_wall in (("corridor", False), ("closed", True)):
    world = _walls(60.0, rng, end_wall)
    vmap = reg.build(world, resolutions=(2.0, 1.0, 0.5))
    scan = world[np.linalg.norm(world[:, :2], axis=1) < 35.0]
    points, valid = _pad([scan])
    out = jax.device_get(reg.prepare_and_register(vmap, points, valid, np.eye(4)[None], cfg))
    conditions[name] = float(out["condition"][0])
    info = out["information"][0].astype(np.float64)
    if not end_wall:  # the weakest direction is the translation along the corridor
      weakest = np.linalg.eigh(info)[1][:, 0]
      assert abs(weakest[3]) > 0.9, weakest
  assert conditions["corridor"] > 20 and conditions["closed"] < 10, conditions


def test_lookup_finds_every_voxel_and_nothing_else():
  rng = np.random.default_rng(1)
  pts = rng.uniform(0, 20, (20000, 3)).astype(np.float32)
  vmap = reg.build(pts, resolutions=(2.0,), min_points=3)
  level = vmap.levels[0]
  local = np.asarray(level.means)  # every mean lies in its own voxel
  index, found = reg.lookup(level, jnp.asarray(local))
  assert np.all(np.asarray(found)) and np.array_equal(np.asarray(index), np.arange(level.size))
  outside = jnp.asarray([[-5.0, 1.0, 1.0], [1e6, 0.0, 0.0], [np.nan, 0.0, 0.0]])
  _, found = reg.lookup(level, outside)
  assert not np.any(np.asarray(found))
  # The Gaussians are the voxels' own statistics (before the plane regularization).
  origin = np.asarray(vmap.origin)
  cell = np.floor((pts - origin) / 2.0).astype(int)
  first = tuple(cell[0])
  members = pts[np.all(cell == first, axis=1)]
  i = int(reg.lookup(level, jnp.asarray(members[:1] - origin))[0][0])
  np.testing.assert_allclose(np.asarray(level.means)[i] + origin, members.mean(0), atol=1e-4)
  assert int(level.counts[i]) == len(members)
  vals = np.linalg.eigvalsh(np.asarray(level.covs)[i].astype(np.float64))
  np.testing.assert_allclose(vals, [voxel_map.PLANE_EPS, 1.0, 1.0], rtol=1e-3)


def test_prepare_scan_is_a_fixed_size_voxel_downsample():
  rng = np.random.default_rng(2)
  pts = rng.uniform(-30, 30, (5000, 3)).astype(np.float32)
  pts[:, 2] *= 0.1
  valid = np.ones(5000, bool)
  valid[-100:] = False
  out = reg.prepare_scan(
    jnp.asarray(pts), jnp.asarray(valid), num_points=8192, voxel=2.0, min_range=0.0
  )
  assert out["xyz"].shape == (8192, 3) and out["valid"].shape == (8192,)
  kept = np.asarray(out["xyz"])[np.asarray(out["valid"])]
  expected = maps.voxel_downsample(pts[:-100], 2.0)  # all voxels fit: the same centroids
  assert len(kept) == len(expected)
  np.testing.assert_allclose(np.sort(kept, axis=0), np.sort(expected, axis=0), atol=1e-4)
  few = reg.prepare_scan(
    jnp.asarray(pts), jnp.asarray(valid), num_points=64, voxel=2.0, min_range=0.0
  )
  assert int(np.sum(few["valid"])) == 64
  again = reg.prepare_scan(
    jnp.asarray(pts), jnp.asarray(valid), num_points=64, voxel=2.0, min_range=0.0
  )
  np.testing.assert_array_equal(np.asarray(few["xyz"]), np.asarray(again["xyz"]))
  # The 64 kept voxels are spread over the scan, not one corner of it.
  xy = np.asarray(few["xyz"])[:, :2]
  assert np.all(xy.min(0) < -15) and np.all(xy.max(0) > 15)


def test_scan_covariances_are_planar_where_the_scan_is_a_surface():
  rng = np.random.default_rng(3)
  plane = np.stack(
    [rng.uniform(2, 12, 4000), rng.uniform(-5, 5, 4000), np.full(4000, -1.5)], 1
  ).astype(np.float32)
  out = reg.prepare_scan(jnp.asarray(plane), num_points=256, voxel=1.0, min_range=0.0)
  covs = np.asarray(out["covs"])[np.asarray(out["has_cov"])]
  assert len(covs) >= 90  # of the 100 voxels of the plane
  normals = np.linalg.eigh(covs.astype(np.float64))[1][:, :, 0]
  assert np.all(np.abs(normals[:, 2]) > 0.99)  # the ground's normal is z


def test_the_map_file_round_trips(tmp_path, town):
  path = voxel_map.save(tmp_path / "town.npz", town["map"], dataset="synthetic_town/tiny")
  loaded = voxel_map.load(path)
  assert loaded.origin == town["map"].origin and loaded.resolutions == town["map"].resolutions
  for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(town["map"])):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert voxel_map.read_header(path)["metadata"] == {"dataset": "synthetic_town/tiny"}
  assert not (tmp_path / "town.npz.tmp").exists()


def test_the_map_file_refuses_corruption(tmp_path, town):
  path = voxel_map.save(tmp_path / "town.npz", town["map"])
  data = path.read_bytes()
  truncated = tmp_path / "truncated.npz"
  truncated.write_bytes(data[: len(data) // 2])
  with pytest.raises(ValueError, match="truncated.npz: not a readable map file"):
    voxel_map.load(truncated)
  # One array changed, the header kept: the checksum catches it.
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  arrays["level3_means"] = arrays["level3_means"] + np.float32(0.01)
  tampered = tmp_path / "tampered.npz"
  np.savez(tampered, **arrays)
  with pytest.raises(ValueError, match="tampered.npz: checksum mismatch"):
    voxel_map.load(tampered)
  header = json.loads(arrays["header"].tobytes())
  header["version"] = 99
  arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
  future = tmp_path / "future.npz"
  np.savez(future, **arrays)
  with pytest.raises(ValueError, match="future.npz: version 99"):
    voxel_map.load(future)
  other = tmp_path / "other.npz"
  np.savez(other, x=np.zeros(3))
  with pytest.raises(ValueError, match="other.npz"):
    voxel_map.load(other)
  with pytest.raises(FileNotFoundError, match="missing.npz"):
    voxel_map.load(tmp_path / "missing.npz")
  assert zipfile.is_zipfile(path)  # the good file is untouched


def test_bad_settings_name_the_field():
  with pytest.raises(ValueError, match="neighbors"):
    reg.RegistrationConfig(neighbors=(5,))
  with pytest.raises(ValueError, match="search_candidates"):
    reg.RegistrationConfig(search_yaws=4, search_candidates=5)
  with pytest.raises(ValueError, match="iterations"):
    reg.RegistrationConfig(iterations=(10, 10)).per_level("iterations", 3)
  with pytest.raises(ValueError, match="strictly decreasing"):
    reg.build(np.zeros((10, 3)), resolutions=(0.5, 1.0))
  with pytest.raises(ValueError, match="config.refine"):
    refine.registration_config({"no_such_field": 1})


def test_hypotheses_start_at_the_prior():
  cfg = reg.RegistrationConfig(yaw_hypotheses=2, yaw_grid=(0.1,), translation_grid=(-2.0, 2.0))
  h = cfg.hypotheses()
  assert h.shape == (2 * 2 * 9, 3)
  np.testing.assert_array_equal(h[0], [0, 0, 0])
  assert np.isclose(np.max(h[:, 2]), np.pi + 0.1)


def test_refine_frames_pads_batches_and_keeps_the_order(town):
  priors = _perturbed(town["pose"][:3], 1.0, -1.0, 0.05)
  frames = town["points"][:3] + town["points"][:2]  # five frames: a full batch and a short one
  priors = np.concatenate([priors, priors[:2]])
  out = refine.refine_frames(
    town["map"], frames, priors, CONFIG, batch_size=4, max_points=ROWS, show_progress=False
  )
  assert out["pose"].shape == (5, 6) and out["converged"].shape == (5,)
  np.testing.assert_allclose(out["matrix"][3:], out["matrix"][:2], atol=2e-5)
  t, r = _errors(out, np.concatenate([town["pose"][:3], town["pose"][:2]]))
  assert np.all(t < 0.05) and np.all(r < 0.2)
  pose_m = np.asarray(geometry.pose_to_matrix(out["pose"]))
  np.testing.assert_allclose(pose_m, out["matrix"], atol=1e-4)
