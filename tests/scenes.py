"""Test frames: random point sets, and a small ray-cast street scene for tests that need structured
frames without the data issue."""

import numpy as np

NMAX = 512  # hypothesis frames are padded to one size, so one compile serves them all


def random_frame(seed: int, n: int, safe: bool = False, max_r: float = 90.0) -> np.ndarray:
  """(n, 4) float32 points around the sensor. ``safe`` puts every azimuth in the middle of an
  azimuth cell (10°/64 grid, offset by half a 10°/256 cell), far from every rounding edge."""
  rng = np.random.default_rng(seed)
  if safe:
    az = np.deg2rad(rng.integers(0, 64 * 36, n) * (10 / 64) + 10 / 512)
  else:
    az = rng.uniform(0, 2 * np.pi, n)
  rho = rng.uniform(0.5, max_r, n)
  return np.stack(
    [rho * np.cos(az), rho * np.sin(az), rng.uniform(-3, 3, n), rng.uniform(0, 1, n)], axis=1
  ).astype(np.float32)


def pad(points: np.ndarray, nmax: int = NMAX) -> tuple[np.ndarray, np.ndarray]:
  out = np.zeros((nmax, points.shape[1]), np.float32)
  out[: len(points)] = points
  valid = np.zeros(nmax, bool)
  valid[: len(points)] = True
  return out, valid


def street_frame(seed: int, beams: int = 16, columns: int = 512) -> np.ndarray:
  """(N, 3) float32 points of one scan, N ≈ beams · columns, ranges under 60 m.

  A sensor 1.7 m above flat ground between two walls at y = +a and y = -b (a < b, so left and
  right differ), with a cross street ahead: the orientation cues of a real drive.
  """
  rng = np.random.default_rng(seed)
  left, right = rng.uniform(4, 8), rng.uniform(8, 14)
  gap_start, gap_width = rng.uniform(8, 25), rng.uniform(6, 10)
  az = np.linspace(0, 2 * np.pi, columns, endpoint=False) + rng.uniform(0, 2 * np.pi / columns)
  el = np.deg2rad(np.linspace(-24, 2, beams))
  az, el = np.meshgrid(az, el)
  d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
  with np.errstate(divide="ignore", invalid="ignore"):
    t = np.where(d[:, 2] < 0, -1.7 / d[:, 2], np.inf)  # ground
    for wall, side in ((left, 1), (right, -1)):
      tw = np.where(side * d[:, 1] > 0, wall / np.abs(d[:, 1]), np.inf)
      x, z = tw * d[:, 0], 1.7 + tw * d[:, 2]
      hit = (z < 12) & ~((x > gap_start) & (x < gap_start + gap_width))
      t = np.minimum(t, np.where(hit, tw, np.inf))
  points = d[t < 60] * t[t < 60, None]
  return (points + rng.normal(0, 0.02, points.shape)).astype(np.float32)
