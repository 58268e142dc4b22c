"""Scan-to-map registration: this project's solver beside small_gicp and Open3D, on the same
scans, the same map and the same starts.

    python bench/registration.py [--trials 60] [--max-translation 3] [--max-yaw-deg 15]
                                 [--kitti] [--json OUT] [--quick] [--data-dir DIR]

Synthetic: the ``test`` frames of ``synthetic_town/tiny`` against its ``map.npy``, each started
from its ground truth moved by up to max-translation (uniform over the disk) and a yaw uniform in
+-max-yaw-deg (about the world's z at the sensor), from a fixed seed. The methods run round
robin per chunk of 8 starts (the first method of a chunk rotates), so that a slow spell of this
shared machine hits them all alike:

- this project's solver (``slicetr_jax.registration``), batch 1 and one jitted batch of 8,
  timed after a warm-up compile; host padding (``fit_frames``) is inside the timing;
- small_gicp, GICP coarse to fine (max correspondence 8 -> 0.5 m against a KD-tree of the map
  down-sampled at 0.25 m) and VGICP (Gaussian voxel maps of 4, 2, 1, 0.5 m);
- Open3D point-to-plane ICP, multi-scale (voxels 1, 0.5, 0.25 m; 8 -> 0.5 m), when it imports.

A peer's batch 1 is one frame after another with ``num_threads=2``. Its "batch 8" is 8 frames
handed to 2 worker processes (one thread each): small_gicp's and Open3D's Python calls hold the
GIL, so threads of one process do not overlap, and the machine has 2 cores. Each peer's time
includes its scan's preprocessing (down-sampling, covariances or normals); the maps of every
method are built once, outside the timing.

KITTI (``--kitti``): map = frames 000000, 000001 and 000015 of sequence 00, query = 000005,
10 starts from ground truth moved by up to 3 m and 20 deg of yaw. Two maps: the frames at their
ground-truth poses, and the same frames with 000001 and 000015 first aligned to 000000 by
small_gicp (the fixture's poses disagree with its scans by up to ~1.2 m / 1.6 deg, which leaves
a doubled map with several minima). Reported per method: the spread of the final poses over the
starts, the largest difference from small_gicp GICP started at ground truth, and the distance
from KITTI's ground truth.
"""

from __future__ import annotations

# Top-level imports stay light: the worker processes of the peers' batch 8 re-import this file
# (multiprocessing's spawn), and need neither JAX nor the datasets.
import argparse
import concurrent.futures
import ctypes
import json
import math
import multiprocessing
import os
import pathlib
import statistics
import sys
import time

# small_gicp and Open3D parallelize with OpenMP, whose threads spin while they wait by default:
# on a shared 2-core machine one busy core then makes num_threads=2 about 5x slower than 1.
# Passive waiting (set before either library loads; the environment wins) keeps 2 threads at
# least as fast as 1.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402

# The data-path helper lives in tests/, not in the package.
sys.path.append(str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

import data_paths  # noqa: E402

CHUNK = 8  # the batch of the batched runs, and the interleaving unit
SUCCESS_M, SUCCESS_DEG = 0.1, 0.3
PEER_VOXEL = 0.25  # small_gicp's down-sampling of map and scans, meters
GICP_SCHEDULE = (8.0, 4.0, 2.0, 1.0, 0.5)  # max correspondence distance per stage, meters
VGICP_LEVELS = (4.0, 2.0, 1.0, 0.5)
O3D_SCHEDULE = ((1.0, 8.0), (1.0, 4.0), (0.5, 2.0), (0.5, 1.0), (0.25, 0.5))  # (voxel, max dist)
STAGE_ITERATIONS = 20
# This project's solver as the benchmark runs it (the library's defaults) and the map's levels.
OURS_RESOLUTIONS = (4.0, 2.0, 1.0, 0.5)
OURS_CONFIG = {}
# The settings that meet the KITTI agreement target (2 cm, 0.05 deg from small_gicp) on the
# consistent map: a 0.25 m level and a finer, larger scan.
KITTI_RESOLUTIONS = (4.0, 2.0, 1.0, 0.5, 0.25)
KITTI_CONFIG = dict(OURS_CONFIG, voxel=0.25, num_points=4096)
KITTI_MAP_FRAMES = (0, 1, 15)
KITTI_QUERY = 5


# ---- geometry ----


def perturb(
  pose: np.ndarray, rng: np.random.Generator, max_translation: float, max_yaw: float
) -> np.ndarray:
  """``pose`` (4, 4) turned about the world's z at the sensor by a yaw uniform in +-max_yaw
  (radians) and moved horizontally by up to max_translation (meters), uniform over the disk."""
  radius = max_translation * math.sqrt(rng.uniform())
  heading = rng.uniform(0, 2 * math.pi)
  dx, dy = radius * math.cos(heading), radius * math.sin(heading)
  yaw = rng.uniform(-max_yaw, max_yaw)
  c, s = math.cos(yaw), math.sin(yaw)
  out = np.array(pose, np.float64)
  out[:3, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ out[:3, :3]
  out[:2, 3] += (dx, dy)
  return out


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
  """(translation cm, rotation deg) between two (4, 4) poses; the angle from atan2, exact for
  small angles where arccos of the trace rounds to zero."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  r = b[:3, :3].T @ a[:3, :3]
  axis = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
  angle = math.atan2(float(np.linalg.norm(axis)), (float(np.trace(r)) - 1.0) / 2.0)
  return float(np.linalg.norm(a[:3, 3] - b[:3, 3])) * 100.0, math.degrees(angle)


def spread(poses) -> tuple[float, float]:
  """The largest pairwise (cm, deg) difference among poses."""
  pairs = [pose_error(a, b) for i, a in enumerate(poses) for b in poses[i + 1 :]] or [(0.0, 0.0)]
  return max(p[0] for p in pairs), max(p[1] for p in pairs)


# ---- Open3D (its wheel links libusb-1.0, which this machine may lack) ----


def import_open3d():
  """(open3d module or None, a note). Where ``libusb-1.0.so.0`` is missing, loads the copy the
  ``libusb-package`` wheel bundles (globally, so Open3D's own library finds it) and retries."""
  try:
    import open3d
  except ImportError as first:
    if "libusb" not in str(first):
      return None, f"open3d not importable: {first}"
    try:
      import libusb_package

      ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
      import open3d
    except (ImportError, OSError) as second:
      return None, (
        f"open3d not importable: {first}; the libusb-package fallback failed too "
        f"({second}); pip install libusb-package"
      )
    note = "libusb from the libusb-package wheel"
  else:
    note = "system libusb"
  open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
  return open3d, f"open3d {open3d.__version__} ({note})"


# ---- the peers: one object per method, built once from the map ----


class SmallGicp:
  """small_gicp GICP, coarse to fine against one KD-tree of the map."""

  name = "small_gicp GICP"

  def __init__(self, map_xyz: np.ndarray, threads: int):
    import small_gicp

    self.sg, self.threads = small_gicp, threads
    self.target, self.tree = small_gicp.preprocess_points(
      np.asarray(map_xyz, np.float64), PEER_VOXEL, num_neighbors=10, num_threads=threads
    )

  def register(self, points: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, bool]:
    source, _ = self.sg.preprocess_points(
      np.asarray(points[:, :3], np.float64), PEER_VOXEL, num_neighbors=10, num_threads=self.threads
    )
    pose, result = np.asarray(prior, np.float64), None
    for distance in GICP_SCHEDULE:
      result = self.sg.align(
        self.target,
        source,
        self.tree,
        init_T_target_source=pose,
        registration_type="GICP",
        max_correspondence_distance=distance,
        num_threads=self.threads,
        max_iterations=STAGE_ITERATIONS,
      )
      pose = result.T_target_source
    return np.asarray(pose), bool(result.converged)


class SmallVgicp(SmallGicp):
  """small_gicp VGICP: one Gaussian voxel map per level, coarse to fine."""

  name = "small_gicp VGICP"

  def __init__(self, map_xyz: np.ndarray, threads: int):
    super().__init__(map_xyz, threads)
    self.levels = []
    for resolution in VGICP_LEVELS:
      level = self.sg.GaussianVoxelMap(resolution)
      level.insert(self.target)  # the down-sampled map, with its covariances
      self.levels.append((resolution, level))

  def register(self, points: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, bool]:
    source, _ = self.sg.preprocess_points(
      np.asarray(points[:, :3], np.float64), PEER_VOXEL, num_neighbors=10, num_threads=self.threads
    )
    pose, result = np.asarray(prior, np.float64), None
    for resolution, level in self.levels:
      result = self.sg.align(
        level,
        source,
        init_T_target_source=pose,
        max_correspondence_distance=resolution,
        num_threads=self.threads,
        max_iterations=STAGE_ITERATIONS,
      )
      pose = result.T_target_source
    return np.asarray(pose), bool(result.converged)


class Open3dIcp:
  """Open3D point-to-plane ICP, multi-scale: the map down-sampled per scale with normals."""

  name = "Open3D point-to-plane ICP"

  def __init__(self, map_xyz: np.ndarray, threads: int):
    del threads  # Open3D's OpenMP threads follow OMP_NUM_THREADS
    self.o3d, _ = import_open3d()
    if self.o3d is None:
      raise RuntimeError("open3d is not importable")
    o3d = self.o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(map_xyz, np.float64)))
    self.targets = {}
    for voxel in sorted({v for v, _ in O3D_SCHEDULE}):
      target = cloud.voxel_down_sample(voxel)
      target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
      self.targets[voxel] = target
    self.estimation = o3d.pipelines.registration.TransformationEstimationPointToPlane()
    self.criteria = o3d.pipelines.registration.ICPConvergenceCriteria(
      max_iteration=STAGE_ITERATIONS
    )

  def register(self, points: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, bool]:
    o3d = self.o3d
    cloud = o3d.geometry.PointCloud(
      o3d.utility.Vector3dVector(np.asarray(points[:, :3], np.float64))
    )
    sources = {voxel: cloud.voxel_down_sample(voxel) for voxel in self.targets}
    pose, result = np.asarray(prior, np.float64), None
    for voxel, distance in O3D_SCHEDULE:
      result = o3d.pipelines.registration.registration_icp(
        sources[voxel], self.targets[voxel], distance, pose, self.estimation, self.criteria
      )
      pose = np.asarray(result.transformation)
    return pose, bool(result.fitness >= 0.3)


PEERS = {"gicp": SmallGicp, "vgicp": SmallVgicp, "open3d": Open3dIcp}

_WORKER: dict = {}


def _worker_init(names, map_xyz):
  os.environ["OMP_NUM_THREADS"] = "1"  # before Open3D loads its OpenMP runtime
  for name in names:
    _WORKER[name] = PEERS[name](map_xyz, threads=1)


def _worker_register(name, points, prior):
  return _WORKER[name].register(points, prior)


class Ours:
  """This project's solver, jitted over a batch."""

  def __init__(self, name, map_points, resolutions, config_kwargs, max_points):
    from slicetr_jax import registration as reg
    from slicetr_jax.evaluation.inference import fit_frames

    self.name, self.reg, self.fit_frames = name, reg, fit_frames
    self.vmap = reg.build(map_points, resolutions=resolutions)
    self.config = reg.RegistrationConfig(**config_kwargs)
    self.max_points = max_points

  def register_batch(self, frames, priors) -> tuple[np.ndarray, np.ndarray, dict]:
    import jax

    batch = self.fit_frames(frames, self.max_points)
    out = self.reg.prepare_and_register(
      self.vmap, batch["points"], batch["valid"], np.asarray(priors, np.float32), self.config
    )
    out = jax.device_get(out)
    return np.asarray(out["matrix"], np.float64), np.asarray(out["converged"]), out


# ---- synthetic ----


def load_synthetic(data_dir, trials, max_translation, max_yaw_deg, seed=0):
  from slicetr_jax.data import datasets
  from slicetr_jax.data.synthetic import synthetic_town

  builder = datasets.prepare("synthetic_town/tiny", data_dir)
  source = datasets.open_split(builder, "test")
  world = np.load(pathlib.Path(builder.data_dir) / synthetic_town.MAP_FILE)
  rng = np.random.default_rng(seed)
  frames, truths, priors = [], [], []
  for k in range(trials):
    example = source[k % len(source)]
    truth = np.asarray(example["pose_matrix"], np.float64)
    frames.append(np.asarray(example["points"], np.float32))
    truths.append(truth)
    priors.append(perturb(truth, rng, max_translation, math.radians(max_yaw_deg)))
  return world, frames, truths, priors


def run_synthetic(args, open3d_ok) -> dict:
  world, frames, truths, priors = load_synthetic(
    args.data_dir, args.trials, args.max_translation, args.max_yaw_deg
  )
  max_points = 1 << int(math.ceil(math.log2(max(len(f) for f in frames))))
  ours = [Ours("slicetr_jax (this project)", world, OURS_RESOLUTIONS, OURS_CONFIG, max_points)]
  if not args.quick:
    ours.append(
      Ours(
        "slicetr_jax, KITTI settings (0.25 m level, voxel 0.25, N=4096)",
        world,
        KITTI_RESOLUTIONS,
        KITTI_CONFIG,
        max_points,
      )
    )
  peer_names = ["gicp", "vgicp"] + (["open3d"] if open3d_ok else [])
  peers = {name: PEERS[name](world[:, :3], threads=2) for name in peer_names}
  pool = concurrent.futures.ProcessPoolExecutor(
    max_workers=2,
    mp_context=multiprocessing.get_context("spawn"),
    initializer=_worker_init,
    initargs=(peer_names, world[:, :3]),
  )

  methods = [m.name for m in ours] + [peers[n].name for n in peer_names]
  record = {name: {"b1": [], "b8": [], "poses": [None] * len(frames)} for name in methods}
  chunks = [list(range(i, min(i + CHUNK, len(frames)))) for i in range(0, len(frames), CHUNK)]
  full = chunks[0]  # warm-up: compiles, caches, the pool's workers and their maps
  for m in ours:
    m.register_batch([frames[i] for i in full[:1]], [priors[i] for i in full[:1]])
    if len(full) == CHUNK:
      m.register_batch([frames[i] for i in full], [priors[i] for i in full])
  for name in peer_names:
    peers[name].register(frames[0], priors[0])
    list(pool.map(_worker_register, [name] * 2, frames[:2], priors[:2]))

  def run_ours(m, chunk):
    rec = record[m.name]
    for i in chunk:
      start = time.perf_counter()
      pose, _, _ = m.register_batch([frames[i]], [priors[i]])
      rec["b1"].append(time.perf_counter() - start)
      rec["poses"][i] = pose[0]
    if len(chunk) == CHUNK:
      start = time.perf_counter()
      m.register_batch([frames[i] for i in chunk], [priors[i] for i in chunk])
      rec["b8"].append(time.perf_counter() - start)

  def run_peer(name, chunk):
    rec = record[peers[name].name]
    for i in chunk:
      start = time.perf_counter()
      rec["poses"][i], _ = peers[name].register(frames[i], priors[i])
      rec["b1"].append(time.perf_counter() - start)
    if len(chunk) == CHUNK:
      start = time.perf_counter()
      list(
        pool.map(
          _worker_register,
          [name] * len(chunk),
          [frames[i] for i in chunk],
          [priors[i] for i in chunk],
        )
      )
      rec["b8"].append(time.perf_counter() - start)

  runners = [(lambda c, m=m: run_ours(m, c)) for m in ours] + [
    (lambda c, n=n: run_peer(n, c)) for n in peer_names
  ]
  for k, chunk in enumerate(chunks):
    for j in range(len(runners)):
      runners[(j + k) % len(runners)](chunk)
  pool.shutdown()

  rows = []
  for name in methods:
    rec = record[name]
    errors = np.array([pose_error(p, t) for p, t in zip(rec["poses"], truths)])
    success = (errors[:, 0] < SUCCESS_M * 100) & (errors[:, 1] < SUCCESS_DEG)
    rows.append(
      {
        "method": name,
        "fps_b1": len(rec["b1"]) / sum(rec["b1"]),
        "fps_b8": CHUNK * len(rec["b8"]) / sum(rec["b8"]) if rec["b8"] else None,
        "ms_median_b1": 1e3 * statistics.median(rec["b1"]),
        "t_median_cm": float(np.median(errors[:, 0])),
        "t_p90_cm": float(np.percentile(errors[:, 0], 90)),
        "r_median_deg": float(np.median(errors[:, 1])),
        "r_p90_deg": float(np.percentile(errors[:, 1], 90)),
        "success": float(success.mean()),
      }
    )
  return {"trials": len(frames), "max_points": max_points, "rows": rows}


# ---- KITTI ----


def kitti_inputs():
  """(scans by frame, velodyne ground-truth poses by frame), or None without the fixtures."""
  from slicetr_jax.data.real import kitti

  paths = {int(p.stem): p for p in data_paths.kitti_fixture_scans()}
  root = data_paths.data_dir() / "kitti"
  if not all(i in paths for i in KITTI_MAP_FRAMES + (KITTI_QUERY,)):
    return None
  tr = kitti.read_velodyne_to_cam(root / "sequences" / "00" / "calib.txt")
  cam = kitti.read_poses(root / "poses" / "00.txt")
  scans = {i: kitti.read_velodyne_bin(p) for i, p in paths.items()}
  poses = {i: np.linalg.inv(tr) @ cam[i] @ tr for i in paths}
  return scans, poses


def kitti_map(scans, poses, refine: bool) -> tuple[np.ndarray, dict]:
  """The map's world points (frames at ``poses``, or with 000001 and 000015 first aligned to
  000000 by small_gicp GICP from those poses) and the poses used."""
  used = {i: poses[i] for i in KITTI_MAP_FRAMES}
  if refine:
    import small_gicp

    anchor = KITTI_MAP_FRAMES[0]
    target, tree = small_gicp.preprocess_points(
      scans[anchor][:, :3].astype(np.float64), PEER_VOXEL, num_threads=2
    )
    for i in KITTI_MAP_FRAMES[1:]:
      source, _ = small_gicp.preprocess_points(
        scans[i][:, :3].astype(np.float64), PEER_VOXEL, num_threads=2
      )
      relative = np.linalg.inv(poses[anchor]) @ poses[i]
      for distance in (2.0, 1.0, 0.5):
        relative = small_gicp.align(
          target,
          source,
          tree,
          init_T_target_source=relative,
          registration_type="GICP",
          max_correspondence_distance=distance,
          num_threads=2,
          max_iterations=30,
        ).T_target_source
      used[i] = poses[anchor] @ relative
  world = np.concatenate(
    [
      scans[i][:, :3].astype(np.float64) @ used[i][:3, :3].T + used[i][:3, 3]
      for i in KITTI_MAP_FRAMES
    ]
  )
  return world, used


def kitti_starts(truth, count=10, max_translation=3.0, max_yaw_deg=20.0, seed=5):
  rng = np.random.default_rng(seed)
  return [perturb(truth, rng, max_translation, math.radians(max_yaw_deg)) for _ in range(count)]


def kitti_ours(world, query, starts, resolutions, config_kwargs):
  """This project's solver from every start (one batch): poses and converged flags."""
  m = Ours("", world, resolutions, config_kwargs, 1 << int(math.ceil(math.log2(len(query)))))
  poses, converged, _ = m.register_batch([query] * len(starts), starts)
  return list(poses), converged


def run_kitti(args, open3d_ok) -> dict | None:
  inputs = kitti_inputs()
  if inputs is None:
    return None
  scans, truths = inputs
  truth, query = truths[KITTI_QUERY], scans[KITTI_QUERY]
  starts = kitti_starts(truth)
  ours_variants = [
    ("slicetr_jax, defaults", OURS_RESOLUTIONS, OURS_CONFIG),
    ("slicetr_jax, KITTI settings", KITTI_RESOLUTIONS, KITTI_CONFIG),
  ]
  if not args.quick:
    ours_variants += [
      (
        "slicetr_jax, + source_covariances",
        OURS_RESOLUTIONS,
        dict(OURS_CONFIG, source_covariances=True),
      ),
      ("slicetr_jax, + kernel_width=1", OURS_RESOLUTIONS, dict(OURS_CONFIG, kernel_width=1.0)),
      (
        "slicetr_jax, + voxel 0.25, N=8192",
        OURS_RESOLUTIONS,
        dict(OURS_CONFIG, voxel=0.25, num_points=8192),
      ),
      ("slicetr_jax, + 0.25 m level", KITTI_RESOLUTIONS, OURS_CONFIG),
    ]
  rows = []
  for refine in (False, True):
    world, _ = kitti_map(scans, truths, refine)
    map_name = "refined poses" if refine else "KITTI poses"
    gicp = SmallGicp(world, threads=2)
    reference, _ = gicp.register(query, truth)
    results = []
    for name, resolutions, kwargs in ours_variants:
      poses, converged = kitti_ours(world, query, starts, resolutions, kwargs)
      results.append((name, poses, int(np.sum(converged))))
    peer_names = ["gicp", "vgicp"] + (["open3d"] if open3d_ok else [])
    for name in peer_names:
      peer = gicp if name == "gicp" else PEERS[name](world, threads=2)
      out = [peer.register(query, s) for s in starts]
      results.append(
        (peer.name, [p for p, _ in out], None if name == "open3d" else sum(c for _, c in out))
      )
    for name, poses, converged in results:
      s_cm, s_deg = spread(poses)
      to_ref = np.array([pose_error(p, reference) for p in poses])
      to_gt = np.array([pose_error(p, truth) for p in poses])
      rows.append(
        {
          "map": map_name,
          "method": name,
          "starts": len(poses),
          "converged": converged,
          "spread_cm": s_cm,
          "spread_deg": s_deg,
          "vs_small_gicp_cm": float(to_ref[:, 0].max()),
          "vs_small_gicp_deg": float(to_ref[:, 1].max()),
          "vs_gt_cm": float(np.median(to_gt[:, 0])),
          "vs_gt_deg": float(np.median(to_gt[:, 1])),
          "target": bool(
            s_cm < 2 and s_deg < 0.05 and to_ref[:, 0].max() < 2 and to_ref[:, 1].max() < 0.05
          ),
        }
      )
  return {"starts": len(starts), "rows": rows}


# ---- the report ----


def fmt(value, spec):
  return "—" if value is None else format(value, spec)


def print_synthetic(result, args):
  print(
    f"\n## Synthetic: synthetic_town/tiny test, {result['trials']} starts (up to "
    f"{args.max_translation:g} m, yaw +-{args.max_yaw_deg:g} deg), scans padded to "
    f"{result['max_points']}; success: within {SUCCESS_M * 100:g} cm and {SUCCESS_DEG:g} deg\n"
  )
  print(
    "| method | frames/s b1 | frames/s b8 | ms/frame (median, b1) | t median cm | t p90 cm "
    "| r median ° | r p90 ° | success |"
  )
  print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
  for r in result["rows"]:
    print(
      f"| {r['method']} | {r['fps_b1']:.1f} | {fmt(r['fps_b8'], '.1f')} | "
      f"{r['ms_median_b1']:.0f} | {r['t_median_cm']:.2f} | {r['t_p90_cm']:.2f} | "
      f"{r['r_median_deg']:.3f} | {r['r_p90_deg']:.3f} | {100 * r['success']:.0f}% |"
    )


def print_kitti(result):
  print(
    f"\n## KITTI 00: query {KITTI_QUERY:06d} against frames "
    f"{', '.join(f'{i:06d}' for i in KITTI_MAP_FRAMES)}, {result['starts']} starts (+-3 m, "
    "+-20 deg yaw); reference: small_gicp GICP from ground truth on the same map; target: "
    "spread and difference below 2 cm and 0.05 deg\n"
  )
  print(
    "| map | method | converged | spread cm | spread ° | vs small_gicp cm (max) | ° (max) "
    "| vs KITTI GT cm (median) | ° | target |"
  )
  print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
  for r in result["rows"]:
    converged = "—" if r["converged"] is None else f"{r['converged']}/{r['starts']}"
    print(
      f"| {r['map']} | {r['method']} | {converged} | {r['spread_cm']:.2f} | "
      f"{r['spread_deg']:.3f} | {r['vs_small_gicp_cm']:.2f} | {r['vs_small_gicp_deg']:.3f} | "
      f"{r['vs_gt_cm']:.1f} | {r['vs_gt_deg']:.3f} | {'yes' if r['target'] else 'no'} |"
    )


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--trials", type=int, default=60)
  parser.add_argument(
    "--max-translation", type=float, default=3.0, help="meters, horizontal distance"
  )
  parser.add_argument("--max-yaw-deg", type=float, default=15.0)
  parser.add_argument("--kitti", action="store_true", help="also the KITTI agreement runs")
  parser.add_argument("--json", type=pathlib.Path, help="write the numbers here")
  parser.add_argument(
    "--quick",
    action="store_true",
    help=f"{CHUNK} trials and only the main settings (for the tests)",
  )
  parser.add_argument("--data-dir", help="TFDS data_dir of synthetic_town/tiny (built if absent)")
  args = parser.parse_args()
  if args.quick:
    args.trials = CHUNK
  if args.trials < 1:
    parser.error("--trials must be >= 1")

  import jax
  import importlib.metadata

  open3d, open3d_note = import_open3d()
  try:
    import small_gicp  # noqa: F401
  except ImportError as e:
    print(f"small_gicp is needed (pip install small-gicp): {e}", file=sys.stderr)
    return 2
  from _measure import cpu_name  # bench/ is on sys.path when a script of it runs

  print("# Registration: slicetr_jax against small_gicp and Open3D")
  print(
    f"# {cpu_name()}, {os.cpu_count()} cores, load average "
    f"{', '.join(f'{x:.1f}' for x in os.getloadavg())} at the start; jax {jax.__version__} "
    f"on {jax.devices()[0].platform}; small_gicp {importlib.metadata.version('small_gicp')}; "
    f"{open3d_note}; OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}"
  )
  if open3d is None:
    print("# Open3D rows skipped: " + open3d_note)
  results = {
    "meta": {
      "cpu": cpu_name(),
      "cores": os.cpu_count(),
      "jax": jax.__version__,
      "open3d": open3d_note,
      "argv": sys.argv[1:],
    }
  }
  results["synthetic"] = run_synthetic(args, open3d is not None)
  print_synthetic(results["synthetic"], args)
  if args.kitti:
    results["kitti"] = run_kitti(args, open3d is not None)
    if results["kitti"] is None:
      print(
        f"\n# KITTI skipped: no fixtures under {data_paths.data_dir()}/kitti "
        f"(set {data_paths.ENV_VAR})"
      )
    else:
      print_kitti(results["kitti"])
  if args.json:
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
