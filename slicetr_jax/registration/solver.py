"""Scan-to-map registration: Gauss-Newton on SE(3) against a :class:`VoxelMap`'s Gaussians.

    scans = jax.vmap(prepare_scan)(points, valid)           # (B, N, 3) centroids + masks
    out = register(vmap, scans, priors, RegistrationConfig())  # priors: (B, 4, 4) world poses

Per level, coarse to fine, a ``lax.while_loop`` of damped Gauss-Newton steps, perturbed about
the sensor: each scan point meets the Gaussian of its voxel (and optionally its neighbours',
VGICP's correspondences), weighted by a Geman-McClure kernel whose width follows the level's
resolution. Start hypotheses (yaw offsets, headings, a translation grid around the prior, and
the candidates of the optional bird's-eye global search) all run the coarsest level; the best
by fitness and structure fitness goes on. A batch runs by ``vmap`` or ``lax.map``, with static
shapes.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from slicetr_jax import geometry
from slicetr_jax.registration import voxel_map as vm
from slicetr_jax.registration.scan import prepare_scan

_HIGHEST = jax.lax.Precision.HIGHEST
# Condition numbers are capped here (a matrix with no information at all gets the cap).
MAX_CONDITION = 1e12
# A level settles when its last step is under this many times the tolerances (see _solve_level).
SETTLED = 10.0


@dataclasses.dataclass(frozen=True)
class RegistrationConfig:
  """How scans are prepared and registered (hashable: it is a static argument of the jit).

  Attributes:
    num_points: scan centroids kept per frame (N).
    voxel: the scan's down-sampling voxel, meters.
    covariance_voxel: voxel of the scan's own covariances, meters.
    source_covariances: GICP (the scan's covariances join the map's) rather than
      point-to-distribution (the map's alone).
    max_range, min_range: scan points kept, meters from the sensor.
    iterations: Gauss-Newton steps at most, per map level (coarse to fine); one entry is used
      for every level.
    neighbors: voxels each point meets, per map level (one entry: every level): 1 (its own),
      7 (and the face neighbours) or 27.
    kernel_width: the Geman-McClure kernel's width, as a share of the level's resolution
      (a point-to-plane distance, meters = kernel_width * resolution).
    damping: Levenberg's relative damping of the normal equations.
    rotation_tolerance, translation_tolerance: a level has converged when a step is smaller
      (radians, meters).
    inlier_distance: a point is an inlier when its point-to-plane distance to a Gaussian of the
      finest level is below this, meters; ``fitness`` is the inlier share.
    min_fitness, min_structure_fitness: the least fitness and structure fitness (that of the
      points above the local ground: walls, poles, trees) for ``converged``.
    yaw_hypotheses: K starts at yaw offsets 2 pi k / K around the prior (2 absorbs the
      network's heading flips).
    yaw_grid: small yaw offsets (radians) tried around each of those, e.g. (-0.17, 0.0, 0.17).
    translation_grid: offsets (meters) of a square grid of starts in x and y around the prior
      (e.g. (-2.0, 0.0, 2.0): 9 starts per yaw); empty: the prior's position only.
    search_radius: > 0 turns on the global search before the solver: the scan's bird's-eye
      structure, turned to ``search_yaws`` headings, is correlated (by FFT) with the map's over
      every shift within this many meters of the prior, and the ``search_candidates`` best
      (heading, shift) pairs join the starts. For priors meters and tens of degrees off (the
      network's), where no local solver converges.
    search_max_tilt: the search levels the scan by the prior's roll and pitch when its tilt
      is under this (radians), else takes the sensor as level (an untrained network's tilt).
    bev_range: scan points within this many meters of the sensor make its bird's-eye grid.
    batching: how a batch runs: 'vmap' (one program over the frames: each loop runs until
      the batch's slowest frame is done) or 'map' (``lax.map``, frame after frame: each stops
      on its own; on a CPU 35-40% faster at batch 8, docs/registration.md); 'auto': 'map' on a
      CPU, 'vmap' on an accelerator.
  """

  num_points: int = 2048
  voxel: float = 0.5
  covariance_voxel: float = 1.0
  source_covariances: bool = False
  max_range: float = 120.0
  min_range: float = 1.0
  iterations: tuple[int, ...] = (20,)
  neighbors: tuple[int, ...] = (1,)
  kernel_width: float = 2.0
  damping: float = 1e-3
  rotation_tolerance: float = 1e-5
  translation_tolerance: float = 1e-4
  inlier_distance: float = 0.2
  min_fitness: float = 0.5
  min_structure_fitness: float = 0.5
  yaw_hypotheses: int = 1
  yaw_grid: tuple[float, ...] = (-0.26, -0.13, 0.13, 0.26)
  translation_grid: tuple[float, ...] = ()
  search_radius: float = 0.0
  search_yaws: int = 36
  search_candidates: int = 4
  search_max_tilt: float = 0.35
  bev_range: float = 50.0
  batching: str = "auto"

  def __post_init__(self):
    def fail(field, expected):
      raise ValueError(f"RegistrationConfig.{field}={getattr(self, field)!r}: expected {expected}")

    if self.num_points < 1:
      fail("num_points", "an integer >= 1")
    for field in ("voxel", "covariance_voxel", "max_range", "kernel_width", "inlier_distance"):
      if not getattr(self, field) > 0:
        fail(field, "> 0")
    if not 0 <= self.min_range < self.max_range:
      fail("min_range", f"in [0, max_range={self.max_range})")
    if not self.iterations or any(int(i) < 1 for i in self.iterations):
      fail("iterations", "one or more integers >= 1 (per map level)")
    if not self.neighbors or any(k not in (1, 7, 27) for k in self.neighbors):
      fail("neighbors", "one or more of 1, 7 or 27 (per map level)")
    if self.yaw_hypotheses < 1:
      fail("yaw_hypotheses", "an integer >= 1")
    if not 0 <= self.min_fitness <= 1:
      fail("min_fitness", "in [0, 1]")
    if not self.search_radius >= 0:
      fail("search_radius", ">= 0 meters (0: no global search)")
    if self.search_yaws < 1 or not 1 <= self.search_candidates <= self.search_yaws:
      fail("search_candidates", f"in [1, search_yaws={self.search_yaws}]")
    if not self.bev_range > 0:
      fail("bev_range", "> 0")
    if self.batching not in ("auto", "vmap", "map"):
      fail("batching", "'auto', 'vmap' or 'map'")

  def per_level(self, field: str, levels: int) -> tuple[int, ...]:
    """``iterations`` or ``neighbors`` for a map of ``levels`` levels."""
    value = tuple(int(v) for v in getattr(self, field))
    if len(value) == 1:
      return value * levels
    if len(value) != levels:
      raise ValueError(
        f"RegistrationConfig.{field}={value}: one entry, or one per map level ({levels})"
      )
    return value

  def hypotheses(self) -> np.ndarray:
    """(H, 3) start offsets [dx, dy, dyaw] around the prior, the prior itself first."""
    small = sorted(set(self.yaw_grid) | {0.0}, key=abs)
    yaws = [
      2 * math.pi * k / self.yaw_hypotheses + d for k in range(self.yaw_hypotheses) for d in small
    ]
    grid = sorted(set(self.translation_grid) | {0.0}, key=abs) if self.translation_grid else [0.0]
    offsets = [(dx, dy, yaw) for yaw in yaws for dx, dy in itertools.product(grid, grid)]
    offsets.sort(key=lambda o: (abs(o[2]), abs(o[0]) + abs(o[1])))
    return np.asarray(offsets, np.float32)


def _offsets(neighbors: int) -> np.ndarray:
  if neighbors == 1:
    return np.zeros((1, 3), np.float32)
  cube = np.asarray(list(itertools.product((-1, 0, 1), repeat=3)), np.float32)
  if neighbors == 27:
    return cube
  return cube[np.abs(cube).sum(axis=1) <= 1]


def _skew(v: jax.Array) -> jax.Array:
  """(..., 3) -> (..., 3, 3) cross-product matrices."""
  z = jnp.zeros_like(v[..., 0])
  return jnp.stack(
    [
      jnp.stack([z, -v[..., 2], v[..., 1]], -1),
      jnp.stack([v[..., 2], z, -v[..., 0]], -1),
      jnp.stack([-v[..., 1], v[..., 0], z], -1),
    ],
    -2,
  )


def _exp_so3(w: jax.Array) -> jax.Array:
  """Rodrigues: (3,) rotation vector -> (3, 3)."""
  theta2 = jnp.sum(w * w)
  theta = jnp.sqrt(theta2 + 1e-30)
  small = theta2 < 1e-10
  a = jnp.where(small, 1 - theta2 / 6, jnp.sin(theta) / theta)
  b = jnp.where(small, 0.5 - theta2 / 24, (1 - jnp.cos(theta)) / (theta2 + 1e-30))
  k = _skew(w)
  return jnp.eye(3, dtype=w.dtype) + a * k + b * (k @ k)


def _matches(
  level: vm.Level,
  scan: Mapping[str, jax.Array],
  rot: jax.Array,
  trans: jax.Array,
  offsets: jax.Array,
  config: RegistrationConfig,
):
  """The points in the map frame and their Gaussians: q (N, 3), e (N, K, 3) residuals,
  info (N, K, 3, 3), found (N, K)."""
  q = jnp.matmul(scan["xyz"], rot.T, precision=_HIGHEST) + trans
  probes = q[:, None, :] + offsets * level.resolution
  index, found = vm.lookup(level, probes)
  found &= scan["valid"][:, None]
  e = q[:, None, :] - level.means[index]
  if config.source_covariances:
    cov = level.covs[index] + jnp.where(
      scan["has_cov"][:, None, None, None], (rot @ scan["covs"] @ rot.T)[:, None], 0.0
    )
    info = jnp.linalg.inv(cov)
  else:
    info = level.infos[index]
  return q, e, info, found, index


def _normal_equations(q, e, info, found, width2):
  """Robust Gauss-Newton normal equations H (6, 6), g (6,) for a perturbation [rotation,
  translation] about the sensor (``q``: the points relative to it, world axes), and the
  robust cost."""
  s = jnp.einsum("nki,nkij,nkj->nk", e, info, e)
  w = jnp.where(found, (width2 / (width2 + s)) ** 2, 0.0)
  wi = w[..., None, None] * info
  big_w = wi.sum(axis=1)  # (N, 3, 3)
  u = jnp.einsum("nkij,nkj->ni", wi, e)  # (N, 3)
  jac = jnp.concatenate(
    [-_skew(q), jnp.broadcast_to(jnp.eye(3, dtype=q.dtype), q.shape[:1] + (3, 3))], axis=-1
  )  # (N, 3, 6)
  h = jnp.einsum("nia,nij,njb->ab", jac, big_w, jac, precision=_HIGHEST)
  g = jnp.einsum("nia,ni->a", jac, u, precision=_HIGHEST)
  cost = jnp.sum(jnp.where(found, width2 * s / (width2 + s), 0.0))
  return h, g, cost


def _solve_level(
  level,
  scan,
  rot,
  trans,
  iterations: int,
  neighbors: int,
  config: RegistrationConfig,
  tolerance_scale: float = 1.0,
):
  """Damped Gauss-Newton at one level: (rot, trans, steps taken, converged). A coarser level
  only has to hand over to the next, so its tolerances are ``tolerance_scale`` times looser."""
  offsets = jnp.asarray(_offsets(neighbors))
  # The kernel's width as a Mahalanobis distance: a point-to-plane distance of
  # kernel_width * resolution over the plane's normal deviation sqrt(PLANE_EPS).
  width2 = (config.kernel_width * level.resolution) ** 2 / vm.PLANE_EPS
  max_step = level.resolution

  def body(state):
    rot, trans, it, _ = state
    q, e, info, found, _ = _matches(level, scan, rot, trans, offsets, config)
    h, g, _ = _normal_equations(q - trans, e, info, found, width2)
    damped = h + config.damping * jnp.diag(jnp.diag(h)) + 1e-9 * jnp.eye(6, dtype=h.dtype)
    delta = -jnp.linalg.solve(damped, g)
    delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
    # A step never jumps further than a voxel or 0.2 rad: the linearization holds that far.
    w, v = delta[:3], delta[3:]
    w = w * jnp.minimum(1.0, 0.2 / (jnp.linalg.norm(w) + 1e-12))
    v = v * jnp.minimum(1.0, max_step / (jnp.linalg.norm(v) + 1e-12))
    step = _exp_so3(w)
    rot, trans = step @ rot, trans + v  # turned about the sensor, then moved
    # The step relative to the tolerances: the loop stops below 1; a level that ran out of
    # iterations still counts as converged below SETTLED (a small limit cycle, not a drift).
    ratio = jnp.maximum(
      jnp.linalg.norm(w) / (config.rotation_tolerance * tolerance_scale),
      jnp.linalg.norm(v) / (config.translation_tolerance * tolerance_scale),
    )
    return rot, trans, it + 1, ratio

  def cond(state):
    _, _, it, ratio = state
    return (it < iterations) & (ratio >= 1.0)

  rot, trans, it, ratio = jax.lax.while_loop(
    cond, body, (rot, trans, jnp.int32(0), jnp.float32(jnp.inf))
  )
  return rot, trans, it, ratio < SETTLED


def _quality(
  vmap, level, scan, rot, trans, inlier_distance: float, neighbors: int, config: RegistrationConfig
):
  """fitness (inlier share of the valid points), structure fitness (that of the structure
  points, :func:`_levelled_structure`: ground matches anywhere, walls only where they belong), RMSE
  of the inliers' point-to-plane distance, the 6x6 information matrix of the inliers
  ([rotation about the sensor, translation]), and the condition number of its translation
  part with the rotation marginalized out."""
  offsets = jnp.asarray(_offsets(neighbors))
  q, e, info, found, index = _matches(level, scan, rot, trans, offsets, config)
  dist = jnp.abs(jnp.einsum("nki,nki->nk", e, level.normals[index]))
  dist = jnp.where(found, dist, jnp.inf)
  best = jnp.min(dist, axis=1)
  inlier = best < inlier_distance
  n_valid = jnp.maximum(jnp.sum(scan["valid"]), 1)
  fitness = jnp.sum(inlier) / n_valid
  tall = _levelled_structure(vmap, scan, rot, config)[-1]
  structure_fitness = jnp.sum(inlier & tall) / jnp.maximum(jnp.sum(tall), 1)
  rmse = jnp.sqrt(jnp.sum(jnp.where(inlier, best**2, 0.0)) / jnp.maximum(jnp.sum(inlier), 1))
  width2 = (config.kernel_width * level.resolution) ** 2 / vm.PLANE_EPS
  h, _, _ = _normal_equations(q - trans, e, info, found & (dist < inlier_distance), width2)
  # The translation's own information, with the rotation marginalized out (Schur complement):
  # its condition number is large where the scene lets the scan slide (a straight corridor).
  rr, rt, tt = h[:3, :3], h[:3, 3:], h[3:, 3:]
  marginal = tt - rt.T @ jnp.linalg.solve(rr + 1e-9 * jnp.eye(3, dtype=h.dtype), rt)
  eig = jnp.linalg.eigvalsh(0.5 * (marginal + marginal.T))
  condition = jnp.where(
    eig[-1] > 0, eig[-1] / jnp.maximum(eig[0], eig[-1] / MAX_CONDITION), MAX_CONDITION
  )
  return fitness, structure_fitness, rmse, h, condition


def _start(prior_rot, prior_trans, offset):
  """A hypothesis: the prior turned by offset[2] about the world's z at the sensor, moved by
  offset[:2]."""
  move = jnp.stack([offset[0], offset[1], jnp.zeros_like(offset[0])])
  return geometry.rotation_z(offset[2]) @ prior_rot, prior_trans + move


def _bev_search(
  vmap: vm.VoxelMap,
  scan: Mapping[str, jax.Array],
  rot0: jax.Array,
  trans0: jax.Array,
  config: RegistrationConfig,
) -> tuple[jax.Array, jax.Array]:
  """The global search: (C, 3, 3) rotations and (C, 3) local translations of the best
  (heading, shift) pairs, C = ``search_candidates``.

  The scan, levelled by the prior's roll and pitch, keeps its structure points (more than the
  map's ``bev_height`` above the lowest point of their 3 x 3 cell neighbourhood, as the map's
  bird's-eye grid was made); for each heading they are rasterized at the sensor's prior
  position, and one FFT correlation with the map's grid scores every shift at once.
  """
  r = vmap.bev_resolution
  half = int(math.ceil(config.bev_range / r))
  size = 2 * half + 1  # S: the scan grid
  reach = int(math.ceil(config.search_radius / r))  # W: shifts -W..W cells
  crop = size + 2 * reach  # L: the map crop
  yaw0, level, xyz, tall = _levelled_structure(vmap, scan, rot0, config)

  corner = jnp.floor(trans0[:2] / r).astype(jnp.int32) - half  # the scan grid's map cell
  padded = jnp.pad(vmap.bev, half + reach)
  window = jax.lax.dynamic_slice(padded, (corner[0] + half, corner[1] + half), (crop, crop))
  window_f = jnp.fft.rfft2(window)
  yaws = yaw0 + 2 * math.pi * jnp.arange(config.search_yaws) / config.search_yaws

  def score(yaw):
    c, s_ = jnp.cos(yaw), jnp.sin(yaw)
    world = trans0[:2] + jnp.stack(
      [c * xyz[:, 0] - s_ * xyz[:, 1], s_ * xyz[:, 0] + c * xyz[:, 1]], axis=1
    )
    cell = jnp.floor(world / r).astype(jnp.int32) - corner
    inside = tall & jnp.all((cell >= 0) & (cell < size), axis=1)
    cell = jnp.where(inside[:, None], cell, 0)
    grid = jnp.zeros((crop, crop)).at[cell[:, 0], cell[:, 1]].max(inside.astype(jnp.float32))
    corr = jnp.fft.irfft2(jnp.conj(jnp.fft.rfft2(grid)) * window_f, s=(crop, crop))
    corr = corr[: 2 * reach + 1, : 2 * reach + 1]
    best = jnp.argmax(corr)
    return corr.reshape(-1)[best], jnp.stack([best // (2 * reach + 1), best % (2 * reach + 1)])

  scores, shifts = jax.vmap(score)(yaws)
  top = jnp.argsort(-scores)[: config.search_candidates]
  shift = (shifts[top] - reach).astype(jnp.float32) * r
  rots = geometry.rotation_z(yaws[top]) @ level
  transes = jnp.concatenate(
    [trans0[:2] + shift, jnp.broadcast_to(trans0[2:], (len(top), 1))], axis=1
  )
  return rots, transes


def _levelled_structure(
  vmap: vm.VoxelMap, scan: Mapping[str, jax.Array], rot: jax.Array, config: RegistrationConfig
):
  """``rot``'s yaw, its roll and pitch alone (3, 3), the scan levelled by them (N, 3), and
  (N,) which points are structure: within ``bev_range``, and more than the map's
  ``bev_height`` above the lowest point of their 3 x 3 bird's-eye neighbourhood (the test
  that made the map's bird's-eye grid)."""
  r = vmap.bev_resolution
  half = int(math.ceil(config.bev_range / r))
  size = 2 * half + 1
  yaw = jnp.arctan2(rot[1, 0], rot[0, 0])
  level = geometry.rotation_z(-yaw) @ rot
  xyz = jnp.matmul(scan["xyz"], level.T, precision=_HIGHEST)
  near = scan["valid"] & (jnp.linalg.norm(xyz[:, :2], axis=1) < config.bev_range)
  own = jnp.clip(jnp.floor(xyz[:, :2] / r).astype(jnp.int32) + half, 0, size - 1)
  ground = (
    jnp.full((size, size), jnp.inf)
    .at[own[:, 0], own[:, 1]]
    .min(jnp.where(near, xyz[:, 2], jnp.inf))
  )
  ground = jax.lax.reduce_window(ground, jnp.inf, jax.lax.min, (3, 3), (1, 1), "SAME")
  return yaw, level, xyz, near & (xyz[:, 2] > ground[own[:, 0], own[:, 1]] + vmap.bev_height)


def register_one(
  vmap: vm.VoxelMap, scan: Mapping[str, jax.Array], prior: jax.Array, config: RegistrationConfig
) -> dict[str, jax.Array]:
  """Registers one prepared scan (:func:`prepare_scan`) from a (4, 4) world prior.

  Returns:
    ``matrix`` (4, 4) and ``pose`` (6,) world poses; ``fitness``, ``rmse`` (m),
    ``iterations`` (all levels), ``converged``, ``information`` (6, 6), ``condition`` (of the
    translation's marginal information: large where the scan can slide, as in a corridor),
    ``hypothesis`` (the index of the winning start).
  """
  origin = jnp.asarray(vmap.origin, jnp.float32)
  prior = jnp.asarray(prior, jnp.float32)
  finite = jnp.all(jnp.isfinite(prior))
  prior = jnp.where(finite, prior, jnp.eye(4, dtype=jnp.float32))
  rot0, trans0 = prior[:3, :3], prior[:3, 3] - origin
  iters = config.per_level("iterations", len(vmap.levels))
  neighbors = config.per_level("neighbors", len(vmap.levels))
  coarse = vmap.levels[0]
  fine_resolution = vmap.levels[-1].resolution

  starts = jnp.asarray(config.hypotheses())
  rots, transes = jax.vmap(_start, in_axes=(None, None, 0))(rot0, trans0, starts)
  if config.search_radius > 0:
    level = jnp.where(
      rot0[2, 2] > math.cos(config.search_max_tilt),
      rot0,
      geometry.rotation_z(jnp.arctan2(rot0[1, 0], rot0[0, 0])),
    )
    found_rots, found_transes = _bev_search(vmap, scan, level, trans0, config)
    rots = jnp.concatenate([rots, found_rots])
    transes = jnp.concatenate([transes, found_transes])
  if rots.shape[0] > 1:

    def coarse_run(r, t):
      r, t, it, _ = _solve_level(
        coarse, scan, r, t, iters[0], neighbors[0], config, coarse.resolution / fine_resolution
      )
      fit, structure_fit, rmse, _, _ = _quality(
        vmap, coarse, scan, r, t, coarse.resolution / 4, neighbors[0], config
      )
      return r, t, it, fit + structure_fit - 1e-3 * rmse

    rs, ts, its, scores = jax.vmap(coarse_run)(rots, transes)
    best = jnp.argmax(scores)
    rot, trans, total = rs[best], ts[best], jnp.sum(its)
    first = 1
  else:
    best, rot, trans, total, first = jnp.int32(0), rots[0], transes[0], jnp.int32(0), 0
  done = jnp.bool_(True)
  for level, cap, k in zip(vmap.levels[first:], iters[first:], neighbors[first:]):
    rot, trans, it, done = _solve_level(
      level, scan, rot, trans, cap, k, config, level.resolution / fine_resolution
    )
    total = total + it
  fine = vmap.levels[-1]
  fitness, structure_fitness, rmse, info, condition = _quality(
    vmap, fine, scan, rot, trans, config.inlier_distance, neighbors[-1], config
  )
  good = jnp.all(jnp.isfinite(rot)) & jnp.all(jnp.isfinite(trans)) & finite
  rot = jnp.where(good, rot, rot0)
  trans = jnp.where(good, trans, trans0)
  fitness = jnp.where(good, fitness, 0.0)
  structure_fitness = jnp.where(good, structure_fitness, 0.0)
  matrix = jnp.eye(4, dtype=jnp.float32).at[:3, :3].set(rot).at[:3, 3].set(trans + origin)
  return {
    "matrix": matrix,
    "pose": geometry.matrix_to_pose(matrix),
    "fitness": fitness,
    "structure_fitness": structure_fitness,
    "rmse": jnp.where(good, rmse, 0.0),
    "iterations": total,
    "converged": good
    & done
    & (fitness >= config.min_fitness)
    & (structure_fitness >= config.min_structure_fitness),
    "information": jnp.where(good, info, 0.0),
    "condition": jnp.where(good, condition, MAX_CONDITION),
    "hypothesis": best.astype(jnp.int32),
  }


def register(
  vmap: vm.VoxelMap,
  scans: Mapping[str, jax.Array],
  priors: jax.Array,
  config: RegistrationConfig = RegistrationConfig(),
) -> dict[str, jax.Array]:
  """:func:`register_one` over a batch: ``scans`` (B, N, ...) from ``vmap(prepare_scan)``,
  ``priors`` (B, 4, 4) world poses, or (B, 6) pose vectors. Outputs gain a leading B."""
  priors = jnp.asarray(priors, jnp.float32)
  if priors.ndim == 2 and priors.shape[-1] == 6:
    priors = geometry.pose_to_matrix(priors)
  if priors.ndim != 3 or priors.shape[1:] != (4, 4):
    raise ValueError(f"register expects priors (B, 4, 4) or (B, 6), got {priors.shape}")
  batching = config.batching
  if batching == "auto":
    batching = "map" if jax.default_backend() == "cpu" else "vmap"
  if batching == "map":
    return jax.lax.map(lambda a: register_one(vmap, a[0], a[1], config), (scans, priors))
  return jax.vmap(register_one, in_axes=(None, 0, 0, None))(vmap, scans, priors, config)


def prepare(
  points: jax.Array, valid: jax.Array, config: RegistrationConfig
) -> dict[str, jax.Array]:
  """:func:`prepare_scan` over a batch (B, P, C) / (B, P) with ``config``'s settings."""
  return jax.vmap(
    lambda p, v: prepare_scan(
      p,
      v,
      num_points=config.num_points,
      voxel=config.voxel,
      covariance_voxel=config.covariance_voxel,
      max_range=config.max_range,
      min_range=config.min_range,
      covariances=config.source_covariances,
    )
  )(points, valid)


def _prepare_and_register(vmap, points, valid, priors, config):
  return register(vmap, prepare(points, valid, config), priors, config)


prepare_and_register = jax.jit(_prepare_and_register, static_argnames=("config",))
prepare_and_register.__doc__ = """Jitted :func:`prepare` then :func:`register`: points (B, P, C),
valid (B, P), priors (B, 4, 4) or (B, 6) world poses."""
