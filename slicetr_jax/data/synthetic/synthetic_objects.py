"""TFDS builder ``synthetic_objects``: partial LiDAR scans of single objects, for classification.

    python -m slicetr_jax.data.synthetic.synthetic_objects --config=tiny \\
        [--data_dir=~/tensorflow_datasets]
    source = tfds.data_source("synthetic_objects/tiny", data_dir=...)["train"]

Modelled on ScanObjectNN (its ``OBJ_ONLY`` variant): real-world scans of single objects, partial
and self-occluded, without background. Here the objects are those of the built-in town
(:mod:`slicetr_jax.data.synthetic`), drawn by the town's own rules, and the scanner is its
spinning LiDAR.

Classes (:data:`CLASSES`, the ``label`` feature's names, in this order): ``car`` (a body and a
cabin box; one in ten a van), ``pedestrian`` (a cylinder), ``light_pole`` (a 6-9 m cylinder),
``traffic_sign`` (a thin post and a retroreflective plate), ``tree`` (a trunk and an ellipsoid
crown), ``bush`` (a low ellipsoid), ``wall`` (a long thin low box), ``building`` (a box,
sometimes with a tower on its roof).

How an example is made:

1. One instance of its class is drawn from a seeded generator: size, proportions, yaw, and
   per-primitive reflectivity jittered around its material's. It stands alone on z = 0 with
   its footprint centred on the origin.
2. The sensor (:data:`PANDAR64` by default) is put at its mount height, facing the object from
   a random azimuth, at a random distance (``ObjectSpec.distance``, 4-20 m) from the object's
   bounding circle, and scans once (:func:`synthetic.scan`: range noise, dropout, intensity).
   Only the object's returns are kept: the scene has no ground within range, and returns
   whose noise-free hit lies below z = 0 are dropped, exactly what a ground plane at z = 0
   would occlude (the town sinks trunks and bases into the ground), so it is as if ground
   returns were removed.
3. A view with fewer than ``ObjectSpec.min_points`` returns (a pole seen from far, a wall end
   on) is redrawn from a new viewpoint, deterministically from the seed, at most
   ``max_attempts`` times, then generation fails with an error: nothing is silently dropped.

Features: ``points`` (N, 4) float32 x, y, z, intensity in the object frame (x, y from the
footprint centre, z up from the base, meters: not unit-normalized, which the training step
does on the device); ``label`` (a ``ClassLabel`` of :data:`CLASSES`); ``object_id`` (unique
over both splits); ``num_points`` (N >= ``min_points``).

Splits: ``train`` and ``test``, ``*_per_class`` instances of every class each, drawn from
different seeds, so no instance is in both.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from typing import Iterator

import numpy as np
import tensorflow_datasets as tfds
import tqdm

from slicetr_jax.data import builders, synthetic
from slicetr_jax.data.synthetic import town as town_lib
from slicetr_jax.data.synthetic.primitives import Material

CLASSES = ("car", "pedestrian", "light_pole", "traffic_sign", "tree", "bush", "wall", "building")
NUM_CLASSES = len(CLASSES)

# HDL64's beams and columns with a Hesai Pandar64's field of view (+15° to -25°). HDL64's top
# beam at +2° would see a tree 8 m away only below 2 m, its trunk: poles and trees would be the
# same thin line.
PANDAR64 = dataclasses.replace(synthetic.HDL64, elevation_max=15.0, elevation_min=-25.0)
SENSORS = {"PANDAR64": PANDAR64, "HDL64": synthetic.HDL64, "LIGHT": synthetic.LIGHT}

_SEED_BASE = {"train": 4000, "test": 5000}
# A Town needs a ground. This one is out of range and above the sensor, where ray casting does
# not even look for it (rays that start below the ground miss): about a fifth of a scan saved.
_NO_GROUND = synthetic.Ground.flat(1.0e4)
# The ground the town's helpers stand objects on, at z = 0 (they need one to place them).
_FLAT = synthetic.Ground.flat(0.0)
_EMPTY_STREETS = town_lib.StreetGraph(
  np.zeros((0, 2)),
  np.zeros((0, 2), np.int32),
  np.zeros(0, np.int32),
  np.zeros(0, np.int32),
  np.zeros(0),
  np.zeros((0, 2)),
  np.zeros(0),
  np.zeros(0),
  np.zeros(0, bool),
  np.zeros(0),
)


def _is_int(value) -> bool:
  return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
  """What one builder config generates.

  Attributes:
    sensor: 'PANDAR64', 'HDL64' or 'LIGHT' (see :data:`SENSORS`).
    seed: the world; train and test draw their instances from different streams of it.
    train_per_class, test_per_class: instances of every class in each split.
    distance: (low, high) distance from the sensor to the object's bounding circle, meters.
    min_points: views with fewer returns are redrawn.
    max_attempts: viewpoints tried per instance before generation fails.
  """

  sensor: str = "PANDAR64"
  seed: int = 0
  train_per_class: int = 40
  test_per_class: int = 10
  distance: tuple[float, float] = (4.0, 20.0)
  min_points: int = 32
  max_attempts: int = 16

  def __post_init__(self):
    def fail(field, expected):
      raise ValueError(f"ObjectSpec.{field}: expected {expected}, got {getattr(self, field)!r}")

    if self.sensor not in SENSORS:
      fail("sensor", f"one of {sorted(SENSORS)}")
    if not _is_int(self.seed) or self.seed < 0:
      fail("seed", "an integer >= 0")
    for field in ("train_per_class", "test_per_class", "min_points", "max_attempts"):
      if not _is_int(getattr(self, field)) or getattr(self, field) < 1:
        fail(field, "an integer >= 1")
    if isinstance(self.distance, list):
      object.__setattr__(self, "distance", tuple(self.distance))  # stays hashable
    d = self.distance
    max_distance = SENSORS[self.sensor].max_range / 2
    ok = (
      isinstance(d, tuple)
      and len(d) == 2
      and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in d)
      and 1.0 <= d[0] <= d[1] <= max_distance
    )
    if not ok:
      fail("distance", f"a (low, high) pair with 1 <= low <= high <= {max_distance} meters")

  @property
  def sensor_config(self) -> synthetic.SensorConfig:
    # The ego vehicle's box shadows only what is behind and below the sensor, never the object
    # it faces, and testing every ray against it would cost about half of each scan.
    return dataclasses.replace(SENSORS[self.sensor], ego_box=None)


class SyntheticObjectsConfig(tfds.core.BuilderConfig):
  """A BuilderConfig carrying an :class:`ObjectSpec`."""

  def __init__(self, *, spec: ObjectSpec, **kwargs):
    super().__init__(**kwargs)
    self.spec = spec


CONFIGS = {
  # The CPU recipe's data (classify:tiny): 320 + 80 scans, built in seconds here.
  "tiny": SyntheticObjectsConfig(
    name="tiny", description="8 classes x (40 train, 10 test) scans.", spec=ObjectSpec()
  ),
  "default": SyntheticObjectsConfig(
    name="default",
    description="8 classes x (500 train, 100 test) scans.",
    spec=ObjectSpec(train_per_class=500, test_per_class=100),
  ),
}


# Object builders. Each draws one instance with `b.rng` into the town's primitive builder `b`
# (which jitters reflectivities), centred on the origin, standing on z = 0, by the rules and
# ranges the town uses for the same thing (town.py, dynamic.py).


def _car(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  van = rng.random() < 0.1  # as in the town's parking lanes
  length = rng.uniform(5.5, 7.0) if van else rng.uniform(3.9, 4.9)
  width = rng.uniform(2.0, 2.2) if van else rng.uniform(1.7, 1.9)
  height = rng.uniform(2.2, 2.8) if van else rng.uniform(1.4, 1.7)
  town_lib.add_car(b, _FLAT, 0.0, 0.0, rng.uniform(0, 2 * math.pi), length, width, height)


def _pedestrian(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  b.add_cylinder(
    0.0, 0.0, rng.uniform(0.22, 0.32), -0.1, rng.uniform(1.5, 1.9), Material.PEDESTRIAN
  )


def _light_pole(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  b.add_cylinder(0.0, 0.0, rng.uniform(0.08, 0.15), -0.3, rng.uniform(6.0, 9.0), Material.POLE)


def _traffic_sign(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  top = rng.uniform(2.3, 3.0)
  b.add_cylinder(0.0, 0.0, 0.04, -0.3, top, Material.POLE)
  b.add_box(
    0.0,
    0.0,
    top - 0.15,
    top + 0.5,
    0.05,
    0.65,
    rng.uniform(0, 2 * math.pi),
    Material.SIGN,
    spread=0.1,
  )


def _tree(b: town_lib.PrimitiveBuilder) -> None:
  town_lib.add_tree(b, _FLAT, 0.0, 0.0, scale=b.rng.uniform(0.8, 1.4))  # park trees' scales


def _bush(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  r = rng.uniform(0.5, 1.0)
  b.add_ellipsoid(
    0.0, 0.0, 0.6 * r, r, r * rng.uniform(0.8, 1.2), rng.uniform(0.5, 0.9), Material.VEGETATION
  )


def _wall(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  b.add_box(
    0.0,
    0.0,
    -0.3,
    rng.uniform(0.8, 1.8),
    rng.uniform(4.0, 15.0),
    0.3,
    rng.uniform(0, 2 * math.pi),
    Material.WALL,
  )


def _building(b: town_lib.PrimitiveBuilder) -> None:
  rng = b.rng
  # Lot-sized but not block-sized, so that one view still shows a good part of it.
  length, width, height = rng.uniform(8.0, 20.0), rng.uniform(6.0, 16.0), rng.uniform(4.0, 20.0)
  yaw = rng.uniform(0, 2 * math.pi)
  b.add_box(0.0, 0.0, -1.0, height, length, width, yaw, Material.BUILDING, spread=0.45)
  if rng.random() < 0.35:
    # A tower on part of the roof, as in the town.
    fl, fw = rng.uniform(0.35, 0.7, 2)
    ox, oy = rng.uniform(-1, 1, 2) * (1 - np.array([fl, fw])) * np.array([length, width]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    b.add_box(
      c * ox - s * oy,
      s * ox + c * oy,
      height - 0.5,
      height + rng.uniform(3.0, 8.0),
      length * fl,
      width * fw,
      yaw,
      Material.BUILDING,
      spread=0.45,
    )


_BUILDERS = (_car, _pedestrian, _light_pole, _traffic_sign, _tree, _bush, _wall, _building)
assert len(_BUILDERS) == NUM_CLASSES


def make_object(label: int | str, rng: np.random.Generator) -> synthetic.Town:
  """One random instance of a class, alone in a scene of its own.

  Args:
    label: a class index or name (:data:`CLASSES`).
    rng: draws the instance.

  Returns:
    A :class:`synthetic.Town` holding only the object, its footprint centred on the origin and
    its base on z = 0, no ground within any sensor's range, and ``bounds`` the square around
    the object's bounding circle.
  """
  if isinstance(label, str):
    if label not in CLASSES:
      raise ValueError(f"synthetic_objects has no class {label!r}; expected one of {CLASSES}")
    label = CLASSES.index(label)
  if not _is_int(label) or not 0 <= label < NUM_CLASSES:
    raise ValueError(f"label must be in [0, {NUM_CLASSES}), got {label!r}")
  b = town_lib.PrimitiveBuilder(rng)
  _BUILDERS[label](b)
  boxes, cylinders, ellipsoids = b.pack()
  radius = max(
    float(np.max(np.hypot(*xy.T) + r, initial=0.0))
    for xy, r, _, _ in (p.bounding_cylinders() for p in (boxes, cylinders, ellipsoids))
  )
  return synthetic.Town(
    town_lib.TownConfig(),
    0,
    boxes,
    cylinders,
    ellipsoids,
    _NO_GROUND,
    _EMPTY_STREETS,
    np.array([-radius, -radius, radius, radius]),
  )


def scan_object(
  scene: synthetic.Town,
  sensor: synthetic.SensorConfig,
  distance: tuple[float, float],
  rng: np.random.Generator,
) -> np.ndarray:
  """One scan of a :func:`make_object` scene from a random viewpoint.

  Args:
    scene: the object.
    sensor: the LiDAR, put at its mount height.
    distance: (low, high) range of the distance from the sensor to the object's bounding
      circle, meters.
    rng: draws the viewpoint, then the scan's noise.

  Returns:
    (N, 4) float32 x, y, z, intensity of the object's returns in the object (= scene) frame.
  """
  azimuth = rng.uniform(0, 2 * math.pi)
  d = float(scene.bounds[2]) + rng.uniform(*distance)
  # Facing the object; roll and pitch zero, as on flat ground.
  pose = np.array(
    [d * math.cos(azimuth), d * math.sin(azimuth), sensor.mount_height, 0.0, 0.0, azimuth + math.pi]
  )
  points, labels = synthetic.scan(scene, pose, sensor, rng=rng, return_labels=True)
  transform = synthetic.pose_matrix(pose)
  xyz = points[:, :3].astype(np.float64)
  # The noise-free hit, along the same ray: below z = 0 a ground would have occluded it.
  unit = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
  true_z = unit @ transform[2, :3] * labels.range + transform[2, 3]
  keep = true_z >= 0.0
  world = xyz[keep] @ transform[:3, :3].T + transform[:3, 3]
  return np.concatenate([world, points[keep, 3:]], axis=1).astype(np.float32)


def generate(spec: ObjectSpec, split: str, progress: bool = False) -> Iterator[tuple[str, dict]]:
  """The examples of one split, class by class (see the module docstring).

  Args:
    spec: what to generate.
    split: 'train' or 'test'.
    progress: show a progress bar.

  Yields:
    (key, example) pairs, example holding the builder's features.

  Raises:
    ValueError: for an unknown split (on the first ``next``).
    RuntimeError: when an instance has fewer than ``spec.min_points`` returns in every one of
      ``spec.max_attempts`` viewpoints.
  """
  if split not in _SEED_BASE:
    raise ValueError(
      f"synthetic_objects has no split {split!r}; expected one of {sorted(_SEED_BASE)}"
    )
  sensor = spec.sensor_config
  per_class = {"train": spec.train_per_class, "test": spec.test_per_class}
  # Train takes ids [0, n_train), test the ones after: unique over both splits.
  first_id = 0 if split == "train" else NUM_CLASSES * spec.train_per_class
  n = per_class[split]
  bar = tqdm.tqdm(
    total=NUM_CLASSES * n, desc=f"synthetic_objects {split}", unit=" objects", disable=not progress
  )
  redrawn = 0
  for label in range(NUM_CLASSES):
    for index in range(n):
      stream = [_SEED_BASE[split], spec.seed, label, index]
      scene = make_object(label, np.random.default_rng(stream))
      for attempt in range(spec.max_attempts):
        points = scan_object(
          scene, sensor, spec.distance, np.random.default_rng(stream + [1, attempt])
        )
        if len(points) >= spec.min_points:
          break
        redrawn += 1
      else:
        bar.close()
        raise RuntimeError(
          f"synthetic_objects: {split} {CLASSES[label]} #{index} had fewer than min_points = "
          f"{spec.min_points} returns in all {spec.max_attempts} viewpoints tried (the last "
          f"{len(points)}); lower min_points or distance, or raise max_attempts"
        )
      object_id = first_id + label * n + index
      bar.update()
      bar.set_postfix(redrawn=redrawn, refresh=False)
      yield (
        f"{object_id:08d}",
        {
          "points": points,
          "label": label,
          "object_id": object_id,
          "num_points": len(points),
        },
      )
  bar.close()


class SyntheticObjects(tfds.core.GeneratorBasedBuilder):
  """Partial LiDAR scans of single objects of the built-in world (see the module docstring)."""

  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = "tiny"

  def _info(self) -> tfds.core.DatasetInfo:
    return builders.object_info(self, __doc__, CLASSES)

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download: the objects are generated
    return {split: self._generate_examples(split=split) for split in ("train", "test")}

  def _generate_examples(self, split: str):
    return generate(self.builder_config.spec, split, progress=True)


def builder(
  config: str | SyntheticObjectsConfig = "tiny", data_dir: str | os.PathLike | None = None
) -> SyntheticObjects:
  """The builder for a config name (``'tiny'``, ``'default'``) or a custom config."""
  return builders.make(SyntheticObjects, CONFIGS, config, data_dir)


def main(argv: list[str]) -> int:
  return builders.main(SyntheticObjects, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
