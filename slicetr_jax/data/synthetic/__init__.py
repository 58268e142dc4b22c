"""The built-in LiDAR world: a procedural town, a spinning LiDAR, drives, moving clutter.

The project's default data, generated on the host with NumPy, needing no download. Its two
TFDS builders live beside it: :mod:`.synthetic_town` (drives through the town, for
localization) and :mod:`.synthetic_objects` (single objects, for classification). This package
does not import them (see :mod:`slicetr_jax.data`).

The world model:

* **Town** (:mod:`.town`): a seeded street grid of blocks with buildings (turned boxes, some
  with towers), light poles and trunks (vertical cylinders), tree crowns and bushes
  (ellipsoids), walls, parked cars (two boxes each) along the curbs, and a rolling ground
  height field with slopes of a few degrees. Every primitive has a material and a
  reflectivity; the ground's material (road, dashed centre line, sidewalk, terrain) follows
  the street layout. The town is the *map*: fixed, and the same for every drive.
* **Sensor** (:mod:`.sensor`): a spinning multi-beam LiDAR (presets :data:`HDL64` and the
  CPU-friendly :data:`LIGHT`) ray cast exactly against the primitives (slab method for boxes,
  quadratics for cylinders and ellipsoids, a safeguarded march for the height field), with
  range noise, dropout, an incidence-dependent intensity and the ego vehicle's shadow.
  Points are returned in the sensor frame (x forward, y left, z up).
* **Drives** (:mod:`.trajectory`): 10 Hz sensor poses along the streets, in the right-hand
  lane, rounding corners, at 5-12 m/s; z, roll and pitch follow the ground. A `region` keeps a
  drive to one part of the town (for a split that training sees little of).
* **Clutter** (:mod:`.dynamic`): moving cars and pedestrians, functions of time, that appear
  in scans but not in the map.

Conventions: a pose is [x, y, z, roll, pitch, yaw] (meters, radians), R = Rz(yaw)·Ry(pitch)·
Rx(roll), mapping sensor coordinates to world coordinates, as in :mod:`slicetr_jax.geometry`.

Example::

  town = make_town(TownConfig(), seed=0)
  poses = drive(town, seed=1, num_frames=100, mount_height=LIGHT.mount_height)
  for k, pose in enumerate(poses):
    clutter = sample_dynamic(town, t=k / 10, seed=1, avoid=pose[:2])
    points = scan(town, pose, LIGHT, rng=k, dynamic=clutter)   # (N, 4) float32
"""

from slicetr_jax.data.synthetic.dynamic import Dynamic, sample_dynamic
from slicetr_jax.data.synthetic.primitives import (
  GROUND_MATERIALS,
  REFLECTIVITY,
  Boxes,
  Cylinders,
  Ellipsoids,
  Ground,
  Material,
  euler_matrix,
  pose_matrix,
  ray_box,
  ray_cylinder,
  ray_ellipsoid,
  ray_ground,
)
from slicetr_jax.data.synthetic.sensor import (
  HDL64,
  LIGHT,
  RayHits,
  ScanLabels,
  SensorConfig,
  cast_rays,
  ego_mask,
  scan,
)
from slicetr_jax.data.synthetic.town import StreetGraph, Town, TownConfig, make_town
from slicetr_jax.data.synthetic.trajectory import drive

__all__ = [
  "Boxes",
  "Cylinders",
  "Dynamic",
  "Ellipsoids",
  "GROUND_MATERIALS",
  "Ground",
  "HDL64",
  "LIGHT",
  "Material",
  "REFLECTIVITY",
  "RayHits",
  "ScanLabels",
  "SensorConfig",
  "StreetGraph",
  "Town",
  "TownConfig",
  "cast_rays",
  "drive",
  "ego_mask",
  "euler_matrix",
  "make_town",
  "pose_matrix",
  "ray_box",
  "ray_cylinder",
  "ray_ellipsoid",
  "ray_ground",
  "sample_dynamic",
  "scan",
]
