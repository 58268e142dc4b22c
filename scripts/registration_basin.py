"""The registration's convergence basin and its accuracy targets on the built-in town.

    python scripts/registration_basin.py --out docs/images/registration

For ``synthetic_town/tiny`` ``test`` frames against the map of its ``train`` frames:
- the success rate (within 0.1 m and 0.5°) against the initial translation error (0-20 m, yaw
  exact) and against the initial yaw error (0-180°, position exact), for the local solver,
  the solver with the global search, and small_gicp's GICP (if installed), from the same starts;
- the target trial: starts up to 3 m and 15° of yaw off, success within 0.1 m and 0.3°.
Prints Markdown tables, writes ``basin.png`` and ``basin.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from slicetr_jax import geometry
from slicetr_jax.data import datasets
from slicetr_jax.evaluation import metrics, plots
from slicetr_jax.registration import RegistrationConfig, refine

TRANSLATIONS = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0, 20.0)
YAWS = (0.0, 15.0, 30.0, 45.0, 60.0, 90.0, 120.0, 150.0, 180.0)


def small_gicp_solver():
  """small_gicp's GICP, coarse to fine (8 m to 0.5 m correspondences), or None."""
  try:
    import small_gicp
  except ImportError:
    return None

  def solve(target, frames, priors):
    out = []
    for points, prior in zip(frames, priors):
      source, _ = small_gicp.preprocess_points(
        np.asarray(points[:, :3], np.float64), downsampling_resolution=0.25, num_threads=2
      )
      guess = np.asarray(prior, np.float64)
      for distance in (8.0, 4.0, 2.0, 1.0, 0.5):
        result = small_gicp.align(
          target[0],
          source,
          target[1],
          init_T_target_source=guess,
          registration_type="GICP",
          max_correspondence_distance=distance,
          num_threads=2,
        )
        guess = result.T_target_source
      out.append(guess)
    return np.stack(out)

  return small_gicp, solve


def starts(truth: np.ndarray, translation: float, yaw_deg: float, seed: int) -> np.ndarray:
  """(N, 6) starts: each true pose moved ``translation`` m in a random horizontal direction
  and turned ``yaw_deg`` with a random sign."""
  rng = np.random.default_rng(seed)
  angle = rng.uniform(0, 2 * np.pi, len(truth))
  sign = rng.choice([-1.0, 1.0], len(truth))
  out = truth.copy()
  out[:, 0] += translation * np.cos(angle)
  out[:, 1] += translation * np.sin(angle)
  out[:, 5] = np.asarray(geometry.wrap_angle(out[:, 5] + sign * np.deg2rad(yaw_deg)))
  return out


def success(pose: np.ndarray, truth: np.ndarray, degrees: float = 0.5) -> np.ndarray:
  e = metrics.pose_errors(np.asarray(pose, np.float64), truth)
  return (e.translation_norm < 0.1) & (np.rad2deg(e.rotation_angle) < degrees)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", default="docs/images/registration")
  parser.add_argument("--data_dir", default=None)
  parser.add_argument("--frames", type=int, default=30, help="test frames per basin point")
  parser.add_argument("--trials", type=int, default=300, help="starts of the 3 m / 15° trial")
  args = parser.parse_args(argv)
  out = pathlib.Path(args.out)
  out.mkdir(parents=True, exist_ok=True)
  builder = datasets.prepare("synthetic_town/tiny", args.data_dir)
  vmap = refine.dataset_map(builder, "train")
  test = builder.as_data_source(split="test")
  every = [test[i] for i in range(len(test))]
  pick = np.linspace(0, len(every) - 1, args.frames).astype(int)
  frames = [every[i]["points"] for i in pick]
  truth = np.stack([every[i]["pose"] for i in pick]).astype(np.float64)
  methods = {
    "local": RegistrationConfig(),
    "global search": RegistrationConfig(search_radius=30.0, search_candidates=6),
  }
  peer = small_gicp_solver()
  if peer is not None:
    lib, solve = peer
    world = np.asarray(np.load(pathlib.Path(builder.data_dir) / "map.npy")[:, :3], np.float64)
    target = lib.preprocess_points(world, downsampling_resolution=0.25, num_threads=2)
  rates = {"translation": {}, "yaw": {}}
  seconds = {}
  for axis, values in (("translation", TRANSLATIONS), ("yaw", YAWS)):
    for v in values:
      begin = starts(
        truth,
        v if axis == "translation" else 0.0,
        v if axis == "yaw" else 0.0,
        seed=int(v * 10) + (axis == "yaw"),
      )
      for name, cfg in methods.items():
        t0 = time.perf_counter()
        pose = refine.refine_frames(vmap, frames, begin, cfg, show_progress=False)["pose"]
        seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
        rates[axis].setdefault(name, []).append(float(success(pose, truth).mean()))
      if peer is not None:
        t0 = time.perf_counter()
        matrices = solve(target, frames, np.asarray(geometry.pose_to_matrix(begin)))
        seconds["small_gicp GICP"] = seconds.get("small_gicp GICP", 0.0) + time.perf_counter() - t0
        pose = np.asarray(geometry.matrix_to_pose(matrices.astype(np.float32)))
        rates[axis].setdefault("small_gicp GICP", []).append(float(success(pose, truth).mean()))
      print(
        f"{axis} {v:g}: " + ", ".join(f"{k} {r[-1]:.0%}" for k, r in rates[axis].items()),
        file=sys.stderr,
      )
  plots.convergence_basin(
    out / "basin.png",
    np.asarray(TRANSLATIONS),
    {k: np.asarray(v) for k, v in rates["translation"].items()},
    np.asarray(YAWS),
    {k: np.asarray(v) for k, v in rates["yaw"].items()},
    title=f"Convergence basin: synthetic_town/tiny test, {args.frames} frames per point",
  )
  # The target trial: starts up to 3 m and 15° of yaw off, every test frame several times.
  rng = np.random.default_rng(2026)
  idx = rng.integers(0, len(every), args.trials)
  t_frames = [every[i]["points"] for i in idx]
  t_truth = np.stack([every[i]["pose"] for i in idx]).astype(np.float64)
  radius = 3.0 * np.sqrt(rng.uniform(0, 1, args.trials))
  angle = rng.uniform(0, 2 * np.pi, args.trials)
  t_start = t_truth.copy()
  t_start[:, 0] += radius * np.cos(angle)
  t_start[:, 1] += radius * np.sin(angle)
  t_start[:, 5] += np.deg2rad(rng.uniform(-15, 15, args.trials))
  t0 = time.perf_counter()
  result = refine.refine_frames(vmap, t_frames, t_start, methods["local"], show_progress=True)
  trial_s = time.perf_counter() - t0
  e = metrics.pose_errors(result["pose"].astype(np.float64), t_truth)
  trial = {
    "trials": args.trials,
    "success_0.1m_0.3deg": float(success(result["pose"], t_truth, 0.3).mean()),
    "median_translation_cm": float(100 * np.median(e.translation_norm)),
    "median_rotation_deg": float(np.rad2deg(np.median(e.rotation_angle))),
    "converged": float(result["converged"].mean()),
    "false_converged": int(np.sum(result["converged"] & ~success(result["pose"], t_truth))),
    "ms_per_frame_with_compile": 1e3 * trial_s / args.trials,
  }
  (out / "basin.json").write_text(
    json.dumps(
      {
        "translation_m": TRANSLATIONS,
        "yaw_deg": YAWS,
        "rates": rates,
        "trial": trial,
        "seconds": seconds,
      },
      indent=1,
    )
    + "\n"
  )
  names = list(rates["translation"])
  print("| initial translation error (m) | " + " | ".join(names) + " |")
  print("| ---: |" + " ---: |" * len(names))
  for i, v in enumerate(TRANSLATIONS):
    print(f"| {v:g} | " + " | ".join(f"{rates['translation'][n][i]:.0%}" for n in names) + " |")
  print()
  print("| initial yaw error (°) | " + " | ".join(names) + " |")
  print("| ---: |" + " ---: |" * len(names))
  for i, v in enumerate(YAWS):
    print(f"| {v:g} | " + " | ".join(f"{rates['yaw'][n][i]:.0%}" for n in names) + " |")
  print()
  print(
    f"3 m / 15° trial, {args.trials} starts: within 0.1 m and 0.3° "
    f"{trial['success_0.1m_0.3deg']:.1%}; median {trial['median_translation_cm']:.2f} cm, "
    f"{trial['median_rotation_deg']:.4f}°; converged {trial['converged']:.1%}, of them "
    f"wrong {trial['false_converged']}"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main())
