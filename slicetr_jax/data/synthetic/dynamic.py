"""Dynamic clutter: moving cars and pedestrians that are in the scans but not in the map.

A population is fixed by its seed (which street, lane, speed, size, colour each object has); the
time `t` only moves it, so consecutive frames see the same objects in consecutive places.
Cars drive in the right-hand lanes (both directions) at 5-12 m/s, pedestrians walk the
sidewalks at about 1.2 m/s; both wrap around at the ends of their street. They pass through
each other and through intersections without care: they are clutter, not traffic.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from slicetr_jax.data.synthetic.primitives import Boxes, Cylinders, Material, REFLECTIVITY
from slicetr_jax.data.synthetic.town import Town, car_parts


@dataclasses.dataclass(frozen=True, eq=False)
class Dynamic:
  """Moving objects at one instant.

  Attributes:
    boxes: car parts (two boxes per car), material CAR.
    cylinders: pedestrians, material PEDESTRIAN.
    box_velocity: (K, 2) world velocity of each box, m/s.
    cylinder_velocity: (M, 2) world velocity of each cylinder, m/s.
  """

  boxes: Boxes
  cylinders: Cylinders
  box_velocity: np.ndarray
  cylinder_velocity: np.ndarray

  @classmethod
  def empty(cls) -> Dynamic:
    return cls(Boxes.empty(), Cylinders.empty(), np.zeros((0, 2)), np.zeros((0, 2)))

  def __len__(self) -> int:
    return len(self.boxes) + len(self.cylinders)

  def arrays(self) -> dict[str, np.ndarray]:
    out = {"box_velocity": self.box_velocity, "cylinder_velocity": self.cylinder_velocity}
    out.update(self.boxes.arrays("boxes"))
    out.update(self.cylinders.arrays("cylinders"))
    return out


def _positions(
  town: Town,
  street: np.ndarray,
  sign: np.ndarray,
  offset: np.ndarray,
  phase: np.ndarray,
  speed: np.ndarray,
  t: float,
):
  """World xy, heading and velocity of objects moving along streets, wrapping at the ends."""
  s = town.streets
  lo, hi = s.street_extent[street, 0], s.street_extent[street, 1]
  along = lo + np.mod(phase + sign * speed * t, hi - lo)
  across = s.street_coord[street]
  axis = s.street_axis[street]
  # Right of the direction of motion: -y when moving +x, +x when moving +y.
  right = np.where(axis == 0, -sign, sign)
  x = np.where(axis == 0, along, across + right * offset)
  y = np.where(axis == 0, across + right * offset, along)
  yaw = np.where(
    axis == 0, np.where(sign > 0, 0.0, np.pi), np.where(sign > 0, np.pi / 2, -np.pi / 2)
  )
  v = np.stack(
    [np.where(axis == 0, sign * speed, 0.0), np.where(axis == 0, 0.0, sign * speed)], axis=-1
  )
  return x, y, yaw, v


def _far_from(xy: np.ndarray, avoid: np.ndarray | None, clearance: float) -> np.ndarray:
  if avoid is None:
    return np.ones(len(xy), bool)
  avoid = np.atleast_2d(np.asarray(avoid, np.float64))
  if avoid.ndim != 2 or avoid.shape[1] < 2:
    raise ValueError(f"sample_dynamic: avoid must be (2,) or (M, 2+), got {avoid.shape}")
  d = np.linalg.norm(xy[:, None, :] - avoid[None, :, :2], axis=-1)
  return (d > clearance).all(axis=1)


def sample_dynamic(
  town: Town,
  t: float,
  seed: int,
  *,
  cars_per_km: float = 10.0,
  pedestrians_per_km: float = 30.0,
  avoid: np.ndarray | None = None,
  clearance: float = 6.0,
) -> Dynamic:
  """The moving objects of population `seed` at time `t`.

  Args:
    town: the town they move in.
    t: time in seconds (any float; positions are continuous in t).
    seed: fixes the population: the same seed at two times gives the same objects, moved.
    cars_per_km: moving cars per kilometre of street (both directions together).
    pedestrians_per_km: pedestrians per kilometre of street (both sidewalks together).
    avoid: (2,) or (M, 2+) positions (e.g. the ego vehicle's, from its pose) that no object may
      be within `clearance` meters of: objects there are left out at this instant.
    clearance: meters.

  Returns:
    The :class:`Dynamic` objects; their counts depend on `avoid` but not on `t` otherwise.
  """
  for name, value in (
    ("cars_per_km", cars_per_km),
    ("pedestrians_per_km", pedestrians_per_km),
    ("clearance", clearance),
  ):
    if not np.isfinite(value) or value < 0:
      raise ValueError(f"sample_dynamic: {name} must be finite and >= 0, got {value!r}")
  if not np.isfinite(t):
    raise ValueError(f"sample_dynamic: t must be finite, got {t!r}")
  s = town.streets
  rng = np.random.default_rng([int(seed), 0xD1])
  length = s.street_extent[:, 1] - s.street_extent[:, 0]

  # Cars: a lane each, constant speed.
  n = rng.poisson(cars_per_km * length / 1000)
  street = np.repeat(np.arange(len(length)), n)
  k = len(street)
  sign = rng.choice([-1.0, 1.0], k)
  speed = rng.uniform(5.0, 12.0, k)
  phase = rng.uniform(0, 1, k) * length[street]
  lateral = s.lane_offset[street] + rng.normal(0, 0.15, k)
  size = np.stack([rng.uniform(3.9, 4.9, k), rng.uniform(1.7, 1.9, k), rng.uniform(1.4, 1.7, k)])
  refl = np.clip(REFLECTIVITY[Material.CAR] * (1 + rng.uniform(-0.25, 0.25, k)), 0.02, 0.98)
  x, y, yaw, v = _positions(town, street, sign, lateral, phase, speed, t)
  keep = _far_from(np.stack([x, y], 1), avoid, clearance)
  parts = car_parts(x, y, yaw, *size, town.ground.height_at(x, y))
  cols = [np.concatenate([p[i][keep] for p in parts]) for i in range(7)]
  px, py, z0, z1, ln, wd, yw = cols
  boxes = Boxes(
    np.stack([px, py, (z0 + z1) / 2], 1),
    np.stack([ln / 2, wd / 2, (z1 - z0) / 2], 1),
    yw,
    np.full(len(px), int(Material.CAR), np.int32),
    np.tile(refl[keep], 2),
  )
  box_velocity = np.tile(v[keep], (2, 1))

  # Pedestrians: on either sidewalk of their street.
  n = rng.poisson(pedestrians_per_km * length / 1000)
  street = np.repeat(np.arange(len(length)), n)
  m = len(street)
  sign = rng.choice([-1.0, 1.0], m)
  side = rng.choice([-1.0, 1.0], m)  # which sidewalk, relative to the walking direction
  speed = rng.uniform(0.8, 1.6, m)
  phase = rng.uniform(0, 1, m) * length[street]
  walk = np.maximum(s.sidewalk_width[street] - 0.8, 0.0)
  lateral = side * (s.street_width[street] / 2 + 0.4 + rng.uniform(0, 1, m) * walk)
  radius = rng.uniform(0.22, 0.32, m)
  height = rng.uniform(1.5, 1.9, m)
  refl = np.clip(REFLECTIVITY[Material.PEDESTRIAN] * (1 + rng.uniform(-0.4, 0.4, m)), 0.02, 0.98)
  x, y, _, v = _positions(town, street, sign, lateral, phase, speed, t)
  keep = _far_from(np.stack([x, y], 1), avoid, clearance)
  g = town.ground.height_at(x, y)
  cylinders = Cylinders(
    np.stack([x, y], 1)[keep],
    radius[keep],
    (g - 0.1)[keep],
    (g + height)[keep],
    np.full(int(keep.sum()), int(Material.PEDESTRIAN), np.int32),
    refl[keep],
  )
  return Dynamic(boxes, cylinders, box_velocity, v[keep])
