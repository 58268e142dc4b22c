"""Host-side use of the registration: maps of datasets, and refining many frames' poses.

vmap = refine.dataset_map(builder, "train")                  # or voxel_map.load(path)
out = refine.refine_frames(vmap, frames, priors, RegistrationConfig(search_radius=120.0))
out["pose"], out["converged"]                                # (N, 6), (N,)
"""

from __future__ import annotations

import pathlib
from typing import Any, Mapping, Sequence

import jax
import ml_collections
import numpy as np
import tqdm

from slicetr_jax import geometry
from slicetr_jax.data import maps, pipeline
from slicetr_jax.registration import voxel_map
from slicetr_jax.registration.solver import RegistrationConfig, prepare_and_register

# What a refinement adds to each frame's result (besides the pose).
OUTPUTS = ("fitness", "structure_fitness", "converged", "rmse", "iterations", "condition")
# The map's own settings in a config's ``refine`` block; the rest are RegistrationConfig's.
MAP_FIELDS = ("map", "map_split", "resolutions", "map_voxel", "max_points", "batch_size")


def default_config() -> ml_collections.ConfigDict:
  """The ``refine`` block of the localization recipes: the map and the solver's settings.

  Defaults are for priors from the network, meters and tens of degrees off: a global search
  over 120 m and every heading, then the coarse-to-fine solver (docs/registration.md).
  """
  c = ml_collections.ConfigDict()
  c.map = ""  # a saved map (.npz); "": built from map_split and cached in the workdir
  c.map_split = "train"  # the frames (at their ground-truth poses) a built map is made of
  c.resolutions = (4.0, 2.0, 1.0, 0.5)
  c.map_voxel = 0.2  # the point map's voxel, before the Gaussians
  c.max_points = 131072  # rows per scan fed to the solver (a 64-beam scan has ~120k)
  c.batch_size = 8
  c.search_radius = 120.0
  c.search_candidates = 6
  return c


def settings(
  refine: Mapping[str, Any] | None,
) -> tuple[ml_collections.ConfigDict, RegistrationConfig]:
  """A ``refine`` block over the defaults (missing fields, or a run saved before the block
  existed, get them), and its :class:`RegistrationConfig`."""
  merged = default_config()
  for key, value in dict(refine or {}).items():
    merged[key] = value
  fields = {k: v for k, v in merged.to_dict().items() if k not in MAP_FIELDS}
  fields = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
  try:
    return merged, RegistrationConfig(**fields)
  except TypeError as e:
    raise ValueError(f"config.refine: {e}") from None


def registration_config(refine: Mapping[str, Any] | None) -> RegistrationConfig:
  """The :class:`RegistrationConfig` of a ``refine`` block (missing fields: the defaults)."""
  return settings(refine)[1]


def map_points(
  builder: Any, split: str = "train", voxel: float = 0.2, show_progress: bool = True
) -> np.ndarray:
  """(M, 4) world points of a localization dataset's split: every frame at its ground-truth
  pose (``pose_matrix``), voxel down-sampled. ``synthetic_town``'s own ``map.npy`` (its
  ``train`` frames without the moving clutter) is used for its ``train`` split."""
  saved = pathlib.Path(builder.data_dir) / "map.npy"
  if split == "train" and saved.exists():
    return np.load(saved)
  source = builder.as_data_source(split=split)
  if len(source) == 0:
    raise ValueError(f"{builder.name}:{split}: no frames to build a map from")
  builder_ = maps.MapBuilder(voxel, chunk_frames=32)
  for i in tqdm.trange(
    len(source), desc=f"map of {split}", unit="frame", disable=not show_progress, leave=False
  ):
    example = source[i]
    if "pose_matrix" not in example:
      raise ValueError(
        f"{builder.name}:{split}: examples have no pose_matrix; a map needs frames with poses"
      )
    builder_.add(np.asarray(example["points"]), np.asarray(example["pose_matrix"]))
  return builder_.result()


def dataset_map(
  builder: Any,
  split: str = "train",
  *,
  resolutions: Sequence[float] = (4.0, 2.0, 1.0, 0.5),
  voxel: float = 0.2,
  cache: str | pathlib.Path | None = None,
  show_progress: bool = True,
) -> voxel_map.VoxelMap:
  """The voxel map of a dataset split, read from ``cache`` when it holds one of the same
  dataset, split and resolutions, else built (and saved there)."""
  resolutions = tuple(float(r) for r in resolutions)
  meta = {
    "dataset": f"{builder.name}/{builder.builder_config.name}",
    "split": split,
    "resolutions": list(resolutions),
    "voxel": voxel,
  }
  if cache is not None and pathlib.Path(cache).exists():
    vmap, header = voxel_map.load_with_header(cache)
    if header.get("metadata") == meta:
      return vmap
  vmap = voxel_map.build(map_points(builder, split, voxel, show_progress), resolutions)
  if cache is not None:
    voxel_map.save(cache, vmap, **meta)
  return vmap


def _padded(frames: Sequence[np.ndarray], max_points: int) -> tuple[np.ndarray, np.ndarray]:
  """Frames to (B, P, 3) float32 and (B, P) valid, P the longest frame (<= max_points, more
  rows keep an even stride: ``pipeline.pad_or_subsample``). Non-finite rows stay, marked
  invalid."""
  rows = min(max(len(f) for f in frames), max_points)
  points, valid = [], []
  for i, frame in enumerate(frames):
    frame = np.asarray(frame, np.float32)
    if frame.ndim != 2 or frame.shape[1] < 3:
      raise ValueError(f"frame {i}: expected points of shape (N, C>=3), got {frame.shape}")
    p, v = pipeline.pad_or_subsample(frame[:, :3], rows)
    points.append(p)
    valid.append(v & np.all(np.isfinite(p), axis=1))
  return np.stack(points), np.stack(valid)


def _bucket(n: int) -> int:
  """Rows rounded up to a power of two (at least 4,096), so batches share compilations."""
  return max(4096, 1 << (int(n) - 1).bit_length())


def refine_frames(
  vmap: voxel_map.VoxelMap,
  frames: Sequence[np.ndarray],
  priors: np.ndarray,
  config: RegistrationConfig = RegistrationConfig(),
  *,
  batch_size: int = 8,
  max_points: int = 131072,
  show_progress: bool = True,
  desc: str = "refine",
) -> dict[str, np.ndarray]:
  """Registers every frame against the map, from its prior pose.

  Args:
    vmap: the map.
    frames: N frames (P_i, C>=3), sensor frame.
    priors: (N, 6) pose vectors or (N, 4, 4) transforms, world frame.
    config: the solver's settings.
    batch_size: frames per compiled call (the last batch is padded by repeating a frame).
    max_points: rows per frame at most.

  Returns:
    ``pose`` (N, 6) float32 refined poses, ``matrix`` (N, 4, 4), and per frame
    :data:`OUTPUTS`. A frame that did not converge keeps the refined pose, flagged by
    ``converged`` False; where the solve itself failed (fitness 0), the pose is the prior.
  """
  priors = np.asarray(priors, np.float32)
  if priors.ndim == 2 and priors.shape[1] == 6:
    priors = np.asarray(geometry.pose_to_matrix(priors))
  if priors.ndim != 3 or priors.shape[1:] != (4, 4) or len(priors) != len(frames):
    raise ValueError(
      f"refine_frames: priors must be (N, 6) or (N, 4, 4) with N = {len(frames)} "
      f"frames, got {priors.shape}"
    )
  if not len(frames):
    raise ValueError("refine_frames: no frames")
  outs = []
  with tqdm.tqdm(
    total=len(frames), desc=desc, unit="frame", disable=not show_progress, leave=False
  ) as bar:
    for start in range(0, len(frames), batch_size):
      chunk = list(frames[start : start + batch_size])
      prior = priors[start : start + batch_size]
      real = len(chunk)
      chunk += [chunk[-1]] * (batch_size - real)
      prior = np.concatenate([prior, np.repeat(prior[-1:], batch_size - real, axis=0)])
      points, valid = _padded(chunk, max_points)
      rows = min(_bucket(points.shape[1]), max(max_points, 1))
      if rows > points.shape[1]:
        pad = rows - points.shape[1]
        points = np.pad(points, ((0, 0), (0, pad), (0, 0)))
        valid = np.pad(valid, ((0, 0), (0, pad)))
      out = prepare_and_register(vmap, points, valid, prior, config)
      outs.append({k: np.asarray(v)[:real] for k, v in jax.device_get(out).items()})
      bar.update(real)
  return {k: np.concatenate([o[k] for o in outs]) for k in ("pose", "matrix") + OUTPUTS}
