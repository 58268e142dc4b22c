"""Stage 2: registering scans against the map, from the regressed pose to centimeters.

    vmap = registration.build(map_points)                       # or registration.load(path)
    out = registration.prepare_and_register(vmap, points, valid, priors, RegistrationConfig())
    out["pose"], out["fitness"], out["converged"]
    out = registration.refine_frames(vmap, frames, priors)     # any number of (N_i, 3|4) frames

- :mod:`~slicetr_jax.registration.voxel_map`: the multi-resolution voxel map of Gaussians, its
  file and its ``searchsorted`` lookup.
- :mod:`~slicetr_jax.registration.scan`: scan down-sampling to a fixed size, with covariances.
- :mod:`~slicetr_jax.registration.solver`: the Gauss-Newton solver, hypotheses, the global
  search, quality.
- :mod:`~slicetr_jax.registration.refine`: maps of datasets, refining many frames (host side).
- :mod:`~slicetr_jax.registration.build_map`: the command that builds a dataset's map.
"""

from slicetr_jax.registration.refine import dataset_map, refine_frames
from slicetr_jax.registration.scan import prepare_scan
from slicetr_jax.registration.solver import (
  RegistrationConfig,
  prepare,
  prepare_and_register,
  register,
  register_one,
)
from slicetr_jax.registration.voxel_map import Level, VoxelMap, build, load, lookup, save

__all__ = [
  "Level",
  "RegistrationConfig",
  "VoxelMap",
  "build",
  "dataset_map",
  "load",
  "lookup",
  "prepare",
  "prepare_and_register",
  "prepare_scan",
  "refine_frames",
  "register",
  "register_one",
  "save",
]
