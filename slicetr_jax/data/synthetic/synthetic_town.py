"""TFDS builder ``synthetic_town``: the built-in LiDAR world as ``array_record``, no TensorFlow.

    python -m slicetr_jax.data.synthetic.synthetic_town --config=tiny \\
        [--data_dir=~/tensorflow_datasets]
    source = tfds.data_source("synthetic_town/tiny", data_dir=...)["train"]

Splits, modelled on Perth-WA:

- ``train``: frames of several drives through the training part of the town;
- ``test``: every ``test_every``-th frame of those same drives, interleaved, never in ``train``;
- ``test_far``: drives through the far part of the town (x beyond ``1 - far_fraction`` of its
  width), where training drives never go;
- ``unlabeled``: extra drives anywhere, for the pretext task.

Every frame is a separate scan, so the splits are disjoint by frame. Beside the records the
builder writes ``map.npy``: the static returns of the ``train`` frames registered with their
ground-truth poses and voxel down-sampled (dynamic clutter is left out, as Perth-WA filters
non-static objects). :func:`load_map` reads it.

Features: ``points`` (N, 4) float32 x, y, z, intensity in the sensor frame; ``pose`` (6,)
[x, y, z, roll, pitch, yaw] and ``pose_matrix`` (4, 4) sensor-to-world; ``sequence_id``,
``frame_id``; ``num_points`` and ``empty`` (a frame with no returns is stored and flagged).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
from typing import Iterator

import numpy as np
import tensorflow_datasets as tfds

from slicetr_jax.data import builders, maps, synthetic

MAP_FILE = "map.npy"
_SEED_BASE = {"train": 1000, "test_far": 2000, "unlabeled": 3000}


@dataclasses.dataclass(frozen=True)
class WorldSpec:
  """What one builder config generates.

  Attributes:
    sensor: 'LIGHT' or 'HDL64' (``slicetr_jax.data.synthetic`` presets).
    town_seed: the town; every split drives through the same one.
    train_sessions, frames_per_session: drives of the train/test part, and their length.
    test_every: every k-th frame of a training drive goes to ``test``.
    far_sessions, far_frames: drives of ``test_far``.
    unlabeled_sessions, unlabeled_frames: drives of ``unlabeled``.
    far_fraction: the share of the town's width, at its +x end, kept for ``test_far``.
    clutter: add moving cars and pedestrians to every scan.
    map_voxel: voxel edge of the map, meters.
  """

  sensor: str = "LIGHT"
  town_seed: int = 0
  train_sessions: int = 3
  frames_per_session: int = 100
  test_every: int = 5
  far_sessions: int = 1
  far_frames: int = 60
  unlabeled_sessions: int = 1
  unlabeled_frames: int = 100
  far_fraction: float = 0.3
  clutter: bool = True
  map_voxel: float = 0.2

  def __post_init__(self):
    def fail(field, expected):
      raise ValueError(f"WorldSpec.{field}: expected {expected}, got {getattr(self, field)!r}")

    if self.sensor not in ("LIGHT", "HDL64"):
      fail("sensor", "'LIGHT' or 'HDL64'")
    for field in (
      "train_sessions",
      "frames_per_session",
      "far_sessions",
      "far_frames",
      "unlabeled_sessions",
      "unlabeled_frames",
    ):
      value = getattr(self, field)
      if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        fail(field, "an integer >= 1")
    if not isinstance(self.test_every, int) or not 2 <= self.test_every <= self.frames_per_session:
      fail("test_every", f"an integer in [2, frames_per_session = {self.frames_per_session}]")
    if not 0.05 <= self.far_fraction <= 0.5:
      fail("far_fraction", "a fraction in [0.05, 0.5]")
    if not self.map_voxel > 0:
      fail("map_voxel", "> 0 meters")

  @property
  def sensor_config(self) -> synthetic.SensorConfig:
    return getattr(synthetic, self.sensor)


class SyntheticTownConfig(tfds.core.BuilderConfig):
  """A BuilderConfig carrying a :class:`WorldSpec`."""

  def __init__(self, *, spec: WorldSpec, **kwargs):
    super().__init__(**kwargs)
    self.spec = spec


CONFIGS = {
  # The CPU quickstart and the tests' data: about 520 LIGHT frames, built in seconds here.
  "tiny": SyntheticTownConfig(
    name="tiny", description="LIGHT sensor, 3 training drives of 100 frames.", spec=WorldSpec()
  ),
  # Thousands of HDL-64E-like frames: 6,500 scans, about 25 minutes on one CPU core.
  "default": SyntheticTownConfig(
    name="default",
    description="HDL64 sensor, 8 training drives of 500 frames.",
    spec=WorldSpec(
      sensor="HDL64",
      train_sessions=8,
      frames_per_session=500,
      far_sessions=2,
      far_frames=250,
      unlabeled_sessions=4,
      unlabeled_frames=500,
    ),
  ),
}


class SyntheticTown(tfds.core.GeneratorBasedBuilder):
  """The built-in procedural LiDAR town (see the module docstring)."""

  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = "tiny"

  def _info(self) -> tfds.core.DatasetInfo:
    return builders.localization_info(self, __doc__)

  def _split_generators(self, dl_manager):
    del dl_manager  # nothing to download: the world is generated
    spec = self.builder_config.spec
    town = synthetic.make_town(synthetic.TownConfig(), seed=spec.town_seed)
    x_min, y_min, x_max, y_max = (float(v) for v in town.bounds)
    split_x = x_max - spec.far_fraction * (x_max - x_min)
    near, far = (x_min, y_min, split_x, y_max), (split_x, y_min, x_max, y_max)
    drives = {
      "train": [(s, near, spec.frames_per_session) for s in range(spec.train_sessions)],
      "test_far": [(s, far, spec.far_frames) for s in range(spec.far_sessions)],
      "unlabeled": [(s, None, spec.unlabeled_frames) for s in range(spec.unlabeled_sessions)],
    }
    map_path = pathlib.Path(self.data_dir) / MAP_FILE  # the in-progress dir, renamed on success
    return {
      "train": self._frames(
        town,
        "train",
        drives["train"],
        keep=lambda f: f % spec.test_every != spec.test_every - 1,
        map_path=map_path,
      ),
      "test": self._frames(
        town, "train", drives["train"], keep=lambda f: f % spec.test_every == spec.test_every - 1
      ),
      "test_far": self._frames(town, "test_far", drives["test_far"]),
      "unlabeled": self._frames(town, "unlabeled", drives["unlabeled"]),
    }

  def _generate_examples(self, **kwargs):
    return self._frames(**kwargs)

  def _frames(
    self, town, drive_kind: str, drives, keep=lambda f: True, map_path: pathlib.Path | None = None
  ) -> Iterator[tuple[str, dict]]:
    spec = self.builder_config.spec
    sensor = spec.sensor_config
    world_map = maps.MapBuilder(spec.map_voxel, chunk_frames=32) if map_path else None
    for session, region, num_frames in drives:
      sequence_id = _SEED_BASE[drive_kind] + session
      poses = synthetic.drive(
        town,
        seed=sequence_id,
        num_frames=num_frames,
        mount_height=sensor.mount_height,
        region=region,
      )
      for frame_id, pose in enumerate(poses):
        if not keep(frame_id):
          continue
        dynamic = (
          synthetic.sample_dynamic(town, t=frame_id / 10.0, seed=sequence_id, avoid=pose[:2])
          if spec.clutter
          else None
        )
        points, labels = synthetic.scan(
          town,
          pose,
          sensor,
          rng=np.random.default_rng([sequence_id, frame_id]),
          dynamic=dynamic,
          return_labels=True,
        )
        matrix = synthetic.pose_matrix(pose)
        if world_map is not None and len(points):
          world_map.add(points[~labels.dynamic], matrix)  # clutter is not part of the map
        yield (
          f"{sequence_id:05d}_{frame_id:06d}",
          {
            "points": points.astype(np.float32),
            "pose": pose.astype(np.float32),
            "pose_matrix": matrix.astype(np.float32),
            "sequence_id": sequence_id,
            "frame_id": frame_id,
            "num_points": len(points),
            "empty": len(points) == 0,
          },
        )
    if world_map is not None:
      map_path.parent.mkdir(parents=True, exist_ok=True)
      np.save(map_path, world_map.result())


def builder(
  config: str | SyntheticTownConfig = "tiny", data_dir: str | os.PathLike | None = None
) -> SyntheticTown:
  """The builder for a config name (``'tiny'``, ``'default'``) or a custom config."""
  return builders.make(SyntheticTown, CONFIGS, config, data_dir)


def load_map(data_dir: str | os.PathLike, config: str | SyntheticTownConfig = "tiny") -> np.ndarray:
  """The (M, 4) float32 map of a prepared config: x, y, z, intensity in the world frame."""
  path = pathlib.Path(builder(config, data_dir).data_dir) / MAP_FILE
  if not path.exists():
    name = config if isinstance(config, str) else config.name
    raise FileNotFoundError(
      f"no map at {path}: prepare synthetic_town/{name} first (python -m "
      f"slicetr_jax.data.synthetic.synthetic_town --config={name})"
    )
  return np.load(path)


def main(argv: list[str]) -> int:
  return builders.main(SyntheticTown, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
