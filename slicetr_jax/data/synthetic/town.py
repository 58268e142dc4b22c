"""The procedural town: a street grid, buildings, street furniture, parked cars, rolling ground.

Layout (all seeded by ``make_town(config, seed)``, bit-for-bit deterministic):

* A grid of ``nx × ny`` blocks (each drawn from ``blocks_per_side``) of random sizes, separated by
  streets of random widths; streets also run around the outside, so every intersection has two
  to four neighbours. Vertical streets (running along y) sit at x = ``X_i``, horizontal ones at
  y = ``Y_j``; intersection ``(i, j)`` is node ``i · (ny + 1) + j`` of the :class:`StreetGraph`.
* Each street has a sidewalk on both sides (inside the neighbouring blocks) and, on some streets,
  a parking lane along both curbs. Traffic keeps right: the driving lane's centre is
  ``lane_offset`` to the right of the centre line.
* Blocks are split into lots (recursive splits); lots hold a building (one box, sometimes with a
  tower box on top, sometimes turned a little), or trees, a wall, bushes. Some blocks are parks
  (trees only) or parking lots (rows of cars). A ring of "outskirts" outside the boundary streets
  (low buildings, woods) keeps the town's edge from looking like an empty plain.
* Along curbs: light poles, street trees (trunk cylinder + crown ellipsoid), sign posts at
  corners, parked cars (a body box and a cabin box each) in the parking lanes.
* The ground is a smooth height field (a gentle plane plus three long sinusoids) whose slope
  is at most ``max_slope`` degrees, so vehicles roll and pitch a little. Solids are sunk into
  it: a building's base is below the lowest ground under its footprint.
* The ground's material depends on position: road, a dashed centre line, sidewalk, terrain.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from slicetr_jax.data.synthetic.primitives import (
  Boxes,
  Cylinders,
  Ellipsoids,
  Ground,
  Material,
  REFLECTIVITY,
)

_PARKING_LANE = 2.2  # m, curb to the parking lane's inner edge
_CURB_GAP = 0.6  # m, curb to the driving lane's outer edge on streets without parking
_MARKING_HALF_WIDTH = 0.075  # m: a 15 cm centre line
_DASH, _DASH_PERIOD = 3.0, 9.0  # m: 3 m dashes every 9 m


def _check_range(
  name: str, value, minimum: float, integer: bool = False, strict: bool = True
) -> None:
  """A (lo, hi) pair with minimum <(=) lo <= hi, else a ValueError naming `name`."""
  where = f"TownConfig.{name}"
  if not isinstance(value, (tuple, list)) or len(value) != 2:
    raise ValueError(f"{where} must be a (low, high) pair, got {value!r}")
  lo, hi = value
  kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
  if any(isinstance(v, bool) or not isinstance(v, kinds) for v in value):
    raise ValueError(f"{where} must hold {'integers' if integer else 'numbers'}, got {value!r}")
  if not (math.isfinite(lo) and math.isfinite(hi)):
    raise ValueError(f"{where} must be finite, got {value!r}")
  if (lo <= minimum) if strict else (lo < minimum):
    raise ValueError(f"{where} low must be {'>' if strict else '>='} {minimum}, got {value!r}")
  if hi < lo:
    raise ValueError(f"{where} must have low <= high, got {value!r}")


def _check_fraction(name: str, value) -> None:
  if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 1:
    raise ValueError(f"TownConfig.{name} must be in [0, 1], got {value!r}")


def _check_scalar(name: str, value, lo: float, hi: float, lo_open: bool = False) -> None:
  bad = (
    isinstance(value, bool)
    or not isinstance(value, (int, float))
    or not math.isfinite(value)
    or value > hi
    or value < lo
    or (lo_open and value == lo)
  )
  if bad:
    bracket = "(" if lo_open else "["
    raise ValueError(f"TownConfig.{name} must be in {bracket}{lo}, {hi}], got {value!r}")


@dataclasses.dataclass(frozen=True)
class TownConfig:
  """Distributions of the procedural town. Lengths in meters, angles in degrees.

  Pairs are (low, high) ranges that values are drawn uniformly from. Hashable.

  Attributes:
    blocks_per_side: number of blocks along x and along y (each drawn separately).
    block_size: side lengths of blocks, curb to curb.
    street_width: curb-to-curb widths of streets.
    sidewalk_width: sidewalk widths (per street, both sides).
    building_height: building heights above the ground.
    setback: distance of building fronts behind the sidewalk.
    lot_size: the size lots are split down to (a lot is at most `high` on a side).
    building_density: probability that a lot of a built block holds a building.
    park_fraction: probability that a block is a park.
    parking_lot_fraction: probability that a block is an open parking lot.
    pole_spacing: distance between light poles along a curb.
    tree_spacing: distance between street trees along a curb.
    tree_fraction: probability that a block side has street trees.
    parking_fraction: probability that a street has parking lanes.
    parked_car_density: probability that a parking slot is taken.
    outskirts_depth: depth of the ring of low buildings and woods outside the boundary streets
      (0: none).
    ground_relief: total amplitude of the ground's waves.
    ground_wavelength: wavelengths of the ground's waves.
    ground_tilt: slope of the ground's plane part, at most.
    max_slope: bound on the ground slope anywhere; waves and tilt are scaled down to meet it.
  """

  blocks_per_side: tuple[int, int] = (3, 6)
  block_size: tuple[float, float] = (40.0, 90.0)
  street_width: tuple[float, float] = (10.0, 16.0)
  sidewalk_width: tuple[float, float] = (2.5, 4.5)
  building_height: tuple[float, float] = (4.0, 30.0)
  setback: tuple[float, float] = (0.0, 6.0)
  lot_size: tuple[float, float] = (10.0, 30.0)
  building_density: float = 0.85
  park_fraction: float = 0.1
  parking_lot_fraction: float = 0.06
  pole_spacing: tuple[float, float] = (20.0, 35.0)
  tree_spacing: tuple[float, float] = (8.0, 15.0)
  tree_fraction: float = 0.5
  parking_fraction: float = 0.6
  parked_car_density: float = 0.6
  outskirts_depth: float = 30.0
  ground_relief: float = 2.5
  ground_wavelength: tuple[float, float] = (150.0, 400.0)
  ground_tilt: float = 1.5
  max_slope: float = 4.0

  def __post_init__(self):
    for f in dataclasses.fields(self):
      # Lists are accepted but stored as tuples, so the config stays hashable.
      if isinstance(getattr(self, f.name), list):
        object.__setattr__(self, f.name, tuple(getattr(self, f.name)))
    _check_range("blocks_per_side", self.blocks_per_side, 1, integer=True, strict=False)
    if self.blocks_per_side[1] > 40:
      raise ValueError(
        f"TownConfig.blocks_per_side high must be <= 40, got {self.blocks_per_side!r}"
      )
    _check_range("block_size", self.block_size, 20.0, strict=False)
    _check_range("street_width", self.street_width, 6.0, strict=False)
    _check_range("sidewalk_width", self.sidewalk_width, 1.5, strict=False)
    _check_range("building_height", self.building_height, 0.0)
    _check_range("setback", self.setback, 0.0, strict=False)
    _check_range("lot_size", self.lot_size, 5.0, strict=False)
    if self.lot_size[1] < 2 * self.lot_size[0]:
      # A lot longer than `high` is split in two pieces of at least `low`.
      raise ValueError(f"TownConfig.lot_size high must be >= 2 * low, got {self.lot_size!r}")
    _check_range("pole_spacing", self.pole_spacing, 2.0, strict=False)
    _check_range("tree_spacing", self.tree_spacing, 2.0, strict=False)
    _check_range("ground_wavelength", self.ground_wavelength, 0.0)
    for name in (
      "building_density",
      "park_fraction",
      "parking_lot_fraction",
      "tree_fraction",
      "parking_fraction",
      "parked_car_density",
    ):
      _check_fraction(name, getattr(self, name))
    if self.park_fraction + self.parking_lot_fraction > 1:
      raise ValueError(
        "TownConfig.park_fraction + parking_lot_fraction must be <= 1, got "
        f"{self.park_fraction} + {self.parking_lot_fraction}"
      )
    _check_scalar("outskirts_depth", self.outskirts_depth, 0.0, 500.0)
    _check_scalar("ground_relief", self.ground_relief, 0.0, 100.0)
    _check_scalar("ground_tilt", self.ground_tilt, 0.0, 30.0)
    _check_scalar("max_slope", self.max_slope, 0.0, 30.0, lo_open=True)


@dataclasses.dataclass(frozen=True, eq=False)
class StreetGraph:
  """Intersections and the street segments between them.

  Attributes:
    nodes: (V, 2) intersection centres.
    edges: (E, 2) int32 node indices (a, b), a < b, of each segment.
    edge_street: (E,) int32 the street each segment lies on.
    street_axis: (S,) int32 0 for streets running along x (y constant), 1 along y.
    street_coord: (S,) the constant coordinate of the centre line.
    street_extent: (S, 2) first and last intersection along the running axis.
    street_width: (S,) curb to curb.
    sidewalk_width: (S,)
    parking: (S,) bool, parking lanes along both curbs.
    lane_offset: (S,) distance from the centre line to the centre of the driving lane (keep
      right), clear of parked cars.
  """

  nodes: np.ndarray
  edges: np.ndarray
  edge_street: np.ndarray
  street_axis: np.ndarray
  street_coord: np.ndarray
  street_extent: np.ndarray
  street_width: np.ndarray
  sidewalk_width: np.ndarray
  parking: np.ndarray
  lane_offset: np.ndarray

  def neighbors(self, edge_mask: np.ndarray | None = None) -> list[list[tuple[int, int]]]:
    """Per node, its (neighbour node, edge index) pairs, over the edges in `edge_mask`."""
    out = [[] for _ in range(len(self.nodes))]
    for e, (a, b) in enumerate(self.edges):
      if edge_mask is None or edge_mask[e]:
        out[a].append((int(b), e))
        out[b].append((int(a), e))
    return out

  def arrays(self, prefix: str) -> dict[str, np.ndarray]:
    return {f"{prefix}.{f.name}": getattr(self, f.name) for f in dataclasses.fields(self)}


@dataclasses.dataclass(frozen=True, eq=False)
class Town:
  """A generated town: primitives (structures of arrays), ground, streets.

  Attributes:
    config: the distributions it was drawn from.
    seed: the seed it was drawn with.
    boxes, cylinders, ellipsoids: the static solids (the map).
    ground: the height field.
    streets: the street graph vehicles drive on.
    bounds: (4,) [x_min, y_min, x_max, y_max] of the built area, outskirts included.
  """

  config: TownConfig
  seed: int
  boxes: Boxes
  cylinders: Cylinders
  ellipsoids: Ellipsoids
  ground: Ground
  streets: StreetGraph
  bounds: np.ndarray

  def arrays(self) -> dict[str, np.ndarray]:
    """Every array of the town by a dotted name (for hashing, saving, comparing)."""
    out = {"bounds": self.bounds}
    out.update(self.boxes.arrays("boxes"))
    out.update(self.cylinders.arrays("cylinders"))
    out.update(self.ellipsoids.arrays("ellipsoids"))
    out.update(self.ground.arrays("ground"))
    out.update(self.streets.arrays("streets"))
    return out

  def ground_material(self, xy: np.ndarray) -> np.ndarray:
    """(...) int32 :class:`Material` of the ground under (..., 2+) points."""
    xy = np.asarray(xy, np.float64)
    x, y = xy[..., 0], xy[..., 1]
    s = self.streets
    mat = np.full(x.shape, int(Material.TERRAIN), np.int32)
    road = np.zeros(x.shape, bool)
    sidewalk = np.zeros(x.shape, bool)
    on_axis = [[], []]  # per axis: (|offset from centre line|, along, street) for markings
    half = s.street_width / 2
    for k in range(len(s.street_axis)):
      along, across = (x, y) if s.street_axis[k] == 0 else (y, x)
      # The road runs to the outer curbs of the first and last cross streets.
      cross = s.street_axis != s.street_axis[k]
      lo = s.street_extent[k, 0] - half[cross].max()
      hi = s.street_extent[k, 1] + half[cross].max()
      dist = np.abs(across - s.street_coord[k])
      inside = (along >= lo) & (along <= hi)
      road |= inside & (dist <= half[k])
      walk_lo, walk_hi = lo - s.sidewalk_width[k], hi + s.sidewalk_width[k]
      sidewalk |= (along >= walk_lo) & (along <= walk_hi) & (dist <= half[k] + s.sidewalk_width[k])
      on_axis[s.street_axis[k]].append((dist, along - s.street_extent[k, 0], inside))
    # A dashed centre line, interrupted where the street crosses another one.
    in_cross_street = [np.zeros(x.shape, bool), np.zeros(x.shape, bool)]
    for k in range(len(s.street_axis)):
      across = y if s.street_axis[k] == 0 else x
      in_cross_street[s.street_axis[k]] |= np.abs(across - s.street_coord[k]) <= half[k]
    marking = np.zeros(x.shape, bool)
    for axis in (0, 1):
      for dist, along, inside in on_axis[axis]:
        dash = np.mod(along, _DASH_PERIOD) < _DASH
        marking |= inside & (dist <= _MARKING_HALF_WIDTH) & dash & ~in_cross_street[1 - axis]
    mat[sidewalk] = Material.SIDEWALK
    mat[road] = Material.ROAD
    mat[marking] = Material.MARKING
    return mat

  def summary(self) -> dict[str, int]:
    """Counts of primitives and streets."""
    return {
      "boxes": len(self.boxes),
      "cylinders": len(self.cylinders),
      "ellipsoids": len(self.ellipsoids),
      "intersections": len(self.streets.nodes),
      "segments": len(self.streets.edges),
    }


class PrimitiveBuilder:
  """Collects primitives as Python lists, then packs them into structures of arrays.

  Each primitive's reflectivity is its material's, jittered with ``rng``. The town and the
  ``synthetic_objects`` builder both place their primitives through it.
  """

  def __init__(self, rng: np.random.Generator):
    self.rng = rng
    self.box, self.cyl, self.ell = [], [], []

  def reflectivity(self, material: Material, spread: float = 0.25) -> float:
    base = REFLECTIVITY[material]
    return float(np.clip(base * (1 + self.rng.uniform(-spread, spread)), 0.02, 0.98))

  def add_box(self, x, y, z0, z1, length, width, yaw, material, spread=0.25):
    """A box of footprint length × width (along yaw, across), from z0 up to z1."""
    self.box.append(
      (
        x,
        y,
        (z0 + z1) / 2,
        length / 2,
        width / 2,
        (z1 - z0) / 2,
        yaw,
        int(material),
        self.reflectivity(material, spread),
      )
    )

  def add_cylinder(self, x, y, radius, z0, z1, material):
    self.cyl.append((x, y, radius, z0, z1, int(material), self.reflectivity(material)))

  def add_ellipsoid(self, x, y, z, rx, ry, rz, material):
    self.ell.append((x, y, z, rx, ry, rz, int(material), self.reflectivity(material)))

  def pack(self) -> tuple[Boxes, Cylinders, Ellipsoids]:
    b = np.array(self.box, np.float64).reshape(-1, 9)
    c = np.array(self.cyl, np.float64).reshape(-1, 7)
    e = np.array(self.ell, np.float64).reshape(-1, 8)
    return (
      Boxes(b[:, 0:3], b[:, 3:6], b[:, 6], b[:, 7].astype(np.int32), b[:, 8]),
      Cylinders(c[:, 0:2], c[:, 2], c[:, 3], c[:, 4], c[:, 5].astype(np.int32), c[:, 6]),
      Ellipsoids(e[:, 0:3], e[:, 3:6], e[:, 6].astype(np.int32), e[:, 7]),
    )


def car_parts(x, y, yaw, length, width, height, ground_z) -> list[tuple[np.ndarray, ...]]:
  """A car as two boxes: the body (from 0.25 m above the ground) and a shorter cabin on top.

  Args: (...) arrays or floats: centre x, y, heading, size, ground height under the centre.

  Returns:
    Two tuples (x, y, z_bottom, z_top, length, width, yaw) of (...) arrays: body, cabin.
  """
  x, y, yaw, length, width, height, g = np.broadcast_arrays(
    *(np.asarray(v, np.float64) for v in (x, y, yaw, length, width, height, ground_z))
  )
  body_top = g + 0.25 + 0.55 * (height - 0.25)
  # The cabin sits a little behind the middle, as on most cars.
  back = -0.08 * length
  return [
    (x, y, g + 0.25, body_top, length, width, yaw),
    (
      x + back * np.cos(yaw),
      y + back * np.sin(yaw),
      body_top,
      g + height,
      0.55 * length,
      0.92 * width,
      yaw,
    ),
  ]


def add_car(
  builder: PrimitiveBuilder,
  ground: Ground,
  x: float,
  y: float,
  yaw: float,
  length: float,
  width: float,
  height: float,
) -> None:
  """Adds a car (:func:`car_parts`: body and cabin boxes) standing on ``ground`` at (x, y)."""
  g = float(ground.height_at(x, y))
  for part in car_parts(x, y, yaw, length, width, height, g):
    builder.add_box(*(float(v) for v in part), Material.CAR)


def add_tree(b: PrimitiveBuilder, ground: Ground, x: float, y: float, scale: float = 1.0) -> None:
  """Adds a tree at (x, y) on ``ground``: a trunk cylinder and an ellipsoid crown, sized by
  ``b.rng`` times ``scale``."""
  rng = b.rng
  g = float(ground.height_at(x, y))
  r_xy = rng.uniform(1.4, 3.0) * scale
  r_z = rng.uniform(1.5, 3.0) * scale
  crown_base = rng.uniform(1.8, 3.2) * scale
  b.add_ellipsoid(
    x, y, g + crown_base + r_z, r_xy, r_xy * rng.uniform(0.85, 1.15), r_z, Material.VEGETATION
  )
  b.add_cylinder(
    x, y, rng.uniform(0.12, 0.28) * scale, g - 0.3, g + crown_base + r_z, Material.TRUNK
  )


def _split_lots(rect, lot_size, rng) -> list[tuple[float, float, float, float]]:
  """Recursively halves (at 35-65 %) the longer side until both are <= lot_size[1]."""
  x0, y0, x1, y1 = rect
  w, h = x1 - x0, y1 - y0
  lo, hi = lot_size
  if max(w, h) <= hi:
    return [rect]
  if w >= h:
    # Clamp so both pieces stay >= lo (hi >= 2 lo makes this always possible).
    cut = x0 + np.clip(rng.uniform(0.35, 0.65) * w, lo, w - lo)
    return _split_lots((x0, y0, cut, y1), lot_size, rng) + _split_lots(
      (cut, y0, x1, y1), lot_size, rng
    )
  cut = y0 + np.clip(rng.uniform(0.35, 0.65) * h, lo, h - lo)
  return _split_lots((x0, y0, x1, cut), lot_size, rng) + _split_lots(
    (x0, cut, x1, y1), lot_size, rng
  )


_SIDES = ("W", "E", "S", "N")


def _side_line(rect, side):
  """(start xy, unit direction along, unit normal into the rect, length) of a rect side."""
  x0, y0, x1, y1 = rect
  if side == "W":
    return np.array([x0, y0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), y1 - y0
  if side == "E":
    return np.array([x1, y0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), y1 - y0
  if side == "S":
    return np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0
  return np.array([x0, y1]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0


def _building(b: PrimitiveBuilder, ground: Ground, cfg: TownConfig, lot, margins, median_height):
  rng = b.rng
  x0, y0, x1, y1 = lot
  mw, me, ms, mn = margins
  fx0, fx1, fy0, fy1 = x0 + mw, x1 - me, y0 + ms, y1 - mn
  w, h = fx1 - fx0, fy1 - fy0
  if w < 5 or h < 5:
    return
  cx, cy = (fx0 + fx1) / 2, (fy0 + fy1) / 2
  yaw = 0.0
  if rng.random() < 0.2:
    # Turned a little, shrunk so the turned footprint still fits the lot.
    yaw = rng.uniform(-0.35, 0.35)
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    scale = min(w / (w * c + h * s), h / (w * s + h * c))
    w, h = w * scale, h * scale
  lo_h, hi_h = cfg.building_height
  height = float(np.clip(median_height * math.exp(rng.normal(0, 0.3)), lo_h, hi_h))
  corners = np.array([[fx0, fy0], [fx0, fy1], [fx1, fy0], [fx1, fy1], [cx, cy]])
  base = float(ground.height(corners).min()) - 1.0  # sunk below the lowest ground it covers
  top = float(ground.height_at(cx, cy)) + height
  b.add_box(cx, cy, base, top, w, h, yaw, Material.BUILDING, spread=0.45)
  if rng.random() < 0.35 and hi_h - height > 3:
    # A tower on part of the roof.
    fw, fh = rng.uniform(0.35, 0.7, 2)
    ox, oy = rng.uniform(-1, 1, 2) * (1 - np.array([fw, fh])) * np.array([w, h]) / 2
    c, s = math.cos(yaw), math.sin(yaw)
    extra = rng.uniform(3.0, min(12.0, hi_h - height))
    b.add_box(
      cx + c * ox - s * oy,
      cy + s * ox + c * oy,
      top - 0.5,
      top + extra,
      w * fw,
      h * fh,
      yaw,
      Material.BUILDING,
      spread=0.45,
    )


def _front_yard(b: PrimitiveBuilder, ground: Ground, lot, side, depth):
  """Bushes or a low wall along the street side of a lot, `depth` deep."""
  rng = b.rng
  start, along, inward, length = _side_line(lot, side)
  yaw = math.atan2(along[1], along[0])
  if rng.random() < 0.5:
    mid = start + along * length / 2 + inward * 0.3
    g = float(ground.height_at(*mid))
    b.add_box(
      mid[0],
      mid[1],
      g - 0.3,
      g + rng.uniform(0.8, 1.8),
      length * rng.uniform(0.6, 0.95),
      0.3,
      yaw,
      Material.WALL,
    )
  elif depth > 1.5:
    for s in np.arange(rng.uniform(0.5, 1.5), length - 0.5, rng.uniform(1.5, 2.5)):
      p = start + along * s + inward * min(depth / 2, 1.0)
      r = rng.uniform(0.5, 1.0)
      g = float(ground.height_at(*p))
      b.add_ellipsoid(p[0], p[1], g + 0.6 * r, r, r, rng.uniform(0.5, 0.9), Material.VEGETATION)


def _fill_block(b: PrimitiveBuilder, ground: Ground, cfg: TownConfig, rect, fronts, kind: str):
  """Buildings or park or parking lot inside `rect`; `fronts` maps sides to sidewalk widths."""
  rng = b.rng
  x0, y0, x1, y1 = rect
  inner = (
    x0 + fronts.get("W", 0.0),
    y0 + fronts.get("S", 0.0),
    x1 - fronts.get("E", 0.0),
    y1 - fronts.get("N", 0.0),
  )
  ix0, iy0, ix1, iy1 = inner
  if ix1 - ix0 < 4 or iy1 - iy0 < 4:
    return
  if kind == "park":
    n = int((ix1 - ix0) * (iy1 - iy0) / 150)
    placed = []
    for _ in range(3 * n):
      p = rng.uniform([ix0 + 2, iy0 + 2], [ix1 - 2, iy1 - 2])
      if all(np.hypot(*(p - q)) > 5 for q in placed):
        placed.append(p)
        add_tree(b, ground, p[0], p[1], scale=rng.uniform(0.9, 1.4))
      if len(placed) >= n:
        break
    return
  if kind == "parking_lot":
    # Rows of cars, nose to the row axis, 2.6 m apart; aisles 6 m wide.
    for y in np.arange(iy0 + 3.0, iy1 - 2.5, 11.0):
      for row_y, yaw in ((y, math.pi / 2), (y + 5.0, -math.pi / 2)):
        if row_y > iy1 - 2.5:
          continue
        for x in np.arange(ix0 + 1.5, ix1 - 1.5, 2.6):
          if rng.random() < 0.7:
            add_car(
              b,
              ground,
              x + rng.normal(0, 0.1),
              row_y + rng.normal(0, 0.2),
              yaw + rng.normal(0, 0.03),
              rng.uniform(3.9, 4.9),
              rng.uniform(1.7, 1.9),
              rng.uniform(1.4, 1.7),
            )
    return
  outskirts = kind == "outskirts"
  lo_h, hi_h = cfg.building_height
  hi_med = min(hi_h, 10.0) if outskirts else hi_h * 0.7
  median_height = math.exp(rng.uniform(math.log(lo_h + 2), math.log(max(lo_h + 2, hi_med))))
  density = 0.35 if outskirts else cfg.building_density
  for lot in _split_lots(inner, cfg.lot_size, rng):
    on_edge = dict(zip(_SIDES, np.isclose(lot, inner)[[0, 2, 1, 3]]))
    if rng.random() < density:
      margins = []
      for side in _SIDES:
        if on_edge[side] and side in fronts:
          margins.append(rng.uniform(*cfg.setback))
        elif on_edge[side]:
          margins.append(rng.uniform(1.0, 4.0))
        else:  # shared with the next lot: attached rows or narrow gaps
          margins.append(0.0 if rng.random() < 0.4 else rng.uniform(0.5, 3.0))
      _building(b, ground, cfg, lot, margins, median_height)
      for side in _SIDES:
        depth = margins[_SIDES.index(side)]
        if on_edge[side] and side in fronts and depth > 2.5 and rng.random() < 0.4:
          _front_yard(b, ground, lot, side, depth)
    else:
      lx0, ly0, lx1, ly1 = lot
      for _ in range(rng.integers(1, 4) if not outskirts else rng.integers(2, 7)):
        p = rng.uniform(
          [lx0 + 1.5, ly0 + 1.5], [max(lx0 + 1.5, lx1 - 1.5), max(ly0 + 1.5, ly1 - 1.5)]
        )
        add_tree(b, ground, p[0], p[1], scale=rng.uniform(0.8, 1.3))
      for side in _SIDES:
        if on_edge[side] and side in fronts and rng.random() < 0.3:
          _front_yard(b, ground, lot, side, 1.0)


def _curb_furniture(
  b: PrimitiveBuilder,
  ground: Ground,
  cfg: TownConfig,
  rect,
  side: str,
  sidewalk: float,
  parking: bool,
):
  """Poles, trees and sign posts on the sidewalk along one block side; cars beside the curb."""
  rng = b.rng
  start, along, inward, length = _side_line(rect, side)
  poles = []
  spacing = rng.uniform(*cfg.pole_spacing)
  for s in np.arange(rng.uniform(0.2, 0.8) * spacing, length - 2.0, spacing):
    p = start + along * s + inward * 0.5
    g = float(ground.height_at(*p))
    b.add_cylinder(
      p[0], p[1], rng.uniform(0.08, 0.15), g - 0.3, g + rng.uniform(6.0, 9.0), Material.POLE
    )
    poles.append(s)
  if rng.random() < 0.5:
    # A sign post near the block corner: a short pole and a plate facing the traffic.
    p = start + along * 1.5 + inward * 0.4
    g = float(ground.height_at(*p))
    top = g + rng.uniform(2.3, 3.0)
    b.add_cylinder(p[0], p[1], 0.04, g - 0.3, top, Material.POLE)
    b.add_box(
      p[0],
      p[1],
      top - 0.15,
      top + 0.5,
      0.05,
      0.65,
      math.atan2(along[1], along[0]),
      Material.SIGN,
      spread=0.1,
    )
  if rng.random() < cfg.tree_fraction:
    spacing = rng.uniform(*cfg.tree_spacing)
    offset = rng.uniform(1.0, max(1.05, sidewalk - 0.6))
    for s in np.arange(rng.uniform(4.0, 4.0 + spacing), length - 4.0, spacing):
      if any(abs(s - q) < 2.0 for q in poles):
        continue
      p = start + along * s + inward * offset
      add_tree(b, ground, p[0], p[1])
  if parking:
    # Right-hand traffic: a car parked at this curb has the curb on its right, so it heads
    # along `inward` turned by +90°.
    yaw = math.atan2(inward[0], -inward[1])
    s = 6.0 + rng.uniform(0, 3)
    while True:
      van = rng.random() < 0.1
      length_ = rng.uniform(5.5, 7.0) if van else rng.uniform(3.9, 4.9)
      width = rng.uniform(2.0, 2.2) if van else rng.uniform(1.7, 1.9)
      height = rng.uniform(2.2, 2.8) if van else rng.uniform(1.4, 1.7)
      if s + length_ > length - 6.0:
        break
      if rng.random() < cfg.parked_car_density:
        p = start + along * (s + length_ / 2) - inward * (width / 2 + rng.uniform(0.15, 0.35))
        add_car(b, ground, p[0], p[1], yaw + rng.normal(0, 0.03), length_, width, height)
      s += length_ + rng.uniform(0.8, 2.5)


def _make_ground(cfg: TownConfig, rng: np.random.Generator) -> Ground:
  m = 3
  direction = rng.uniform(0, 2 * np.pi, m)
  wavelength = rng.uniform(*cfg.ground_wavelength, m)
  k = (2 * np.pi / wavelength)[:, None] * np.stack([np.cos(direction), np.sin(direction)], 1)
  weights = rng.uniform(0.5, 1.0, m)
  amplitudes = cfg.ground_relief * weights / weights.sum()
  tilt_dir = rng.uniform(0, 2 * np.pi)
  tilt = (
    math.tan(math.radians(cfg.ground_tilt))
    * rng.uniform(0.3, 1.0)
    * np.array([math.cos(tilt_dir), math.sin(tilt_dir)])
  )
  ground = Ground(0.0, tilt, k, amplitudes, rng.uniform(0, 2 * np.pi, m))
  limit = math.tan(math.radians(cfg.max_slope))
  if ground.slope_bound > limit:
    scale = limit / ground.slope_bound * (1 - 1e-9)
    ground = Ground(0.0, tilt * scale, k, amplitudes * scale, ground.phases)
  return ground


def make_town(config: TownConfig = TownConfig(), seed: int = 0) -> Town:
  """Draws a town. The same (config, seed) gives the same arrays, bit for bit.

  Args:
    config: the distributions.
    seed: any non-negative int.

  Returns:
    The :class:`Town`, centred on the origin.
  """
  if not isinstance(config, TownConfig):
    raise ValueError(f"make_town expects a TownConfig, got {type(config).__name__}")
  if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
    raise ValueError(f"make_town expects a non-negative int seed, got {seed!r}")
  seed = int(seed)
  # One stream per stage, so that e.g. a new tree distribution leaves the grid unchanged.
  grid_rng, ground_rng, block_rng, curb_rng = (np.random.default_rng([seed, k]) for k in range(4))
  cfg = config

  nx, ny = (
    int(v) for v in grid_rng.integers(cfg.blocks_per_side[0], cfg.blocks_per_side[1] + 1, 2)
  )
  sizes_x, sizes_y = grid_rng.uniform(*cfg.block_size, nx), grid_rng.uniform(*cfg.block_size, ny)
  width_x = grid_rng.uniform(*cfg.street_width, nx + 1)  # streets at x = X_i, along y
  width_y = grid_rng.uniform(*cfg.street_width, ny + 1)

  def centre_lines(sizes, widths):
    steps = widths[:-1] / 2 + sizes + widths[1:] / 2
    pos = np.concatenate([[0.0], np.cumsum(steps)])
    return pos - (pos[0] + pos[-1]) / 2

  xs, ys = centre_lines(sizes_x, width_x), centre_lines(sizes_y, width_y)
  n_streets = (ny + 1) + (nx + 1)  # horizontal (along x) first, then vertical
  axis = np.array([0] * (ny + 1) + [1] * (nx + 1), np.int32)
  coord = np.concatenate([ys, xs])
  extent = np.array([[xs[0], xs[-1]]] * (ny + 1) + [[ys[0], ys[-1]]] * (nx + 1))
  width = np.concatenate([width_y, width_x])
  sidewalk = grid_rng.uniform(*cfg.sidewalk_width, n_streets)
  parking = grid_rng.random(n_streets) < cfg.parking_fraction
  free = width / 2 - np.where(parking, _PARKING_LANE, _CURB_GAP)
  lane_offset = np.maximum(free / 2, 1.0)

  nodes = np.array([[x, y] for x in xs for y in ys])
  node = lambda i, j: i * (ny + 1) + j
  edges, edge_street = [], []
  for i in range(nx + 1):
    for j in range(ny + 1):
      if i < nx:
        edges.append((node(i, j), node(i + 1, j)))
        edge_street.append(j)  # along x, on horizontal street j
      if j < ny:
        edges.append((node(i, j), node(i, j + 1)))
        edge_street.append(ny + 1 + i)
  streets = StreetGraph(
    nodes,
    np.array(edges, np.int32),
    np.array(edge_street, np.int32),
    axis,
    coord,
    extent,
    width,
    sidewalk,
    parking,
    lane_offset,
  )

  ground = _make_ground(cfg, ground_rng)

  blocks = PrimitiveBuilder(block_rng)
  curbs = PrimitiveBuilder(curb_rng)
  street_of = {
    "W": lambda i, j: ny + 1 + i,
    "E": lambda i, j: ny + 2 + i,
    "S": lambda i, j: j,
    "N": lambda i, j: j + 1,
  }
  for i in range(nx):
    for j in range(ny):
      rect = (
        xs[i] + width_x[i] / 2,
        ys[j] + width_y[j] / 2,
        xs[i + 1] - width_x[i + 1] / 2,
        ys[j + 1] - width_y[j + 1] / 2,
      )
      u = block_rng.random()
      kind = (
        "park"
        if u < cfg.park_fraction
        else "parking_lot"
        if u < cfg.park_fraction + cfg.parking_lot_fraction
        else "built"
      )
      fronts = {side: float(sidewalk[street_of[side](i, j)]) for side in _SIDES}
      _fill_block(blocks, ground, cfg, rect, fronts, kind)
      for side in _SIDES:
        k = street_of[side](i, j)
        _curb_furniture(curbs, ground, cfg, rect, side, fronts[side], bool(parking[k]))

  # The outskirts: strips along the outer side of the boundary streets, and corner squares.
  d = cfg.outskirts_depth
  west, east = xs[0] - width_x[0] / 2, xs[-1] + width_x[-1] / 2
  south, north = ys[0] - width_y[0] / 2, ys[-1] + width_y[-1] / 2
  if d > 0:
    strips = [
      ((west - d, south, west, north), "E", ny + 1),
      ((east, south, east + d, north), "W", ny + 1 + nx),
      ((west, south - d, east, south), "N", 0),
      ((west, north, east, north + d), "S", ny),
    ]
    for rect, side, k in strips:
      fronts = {side: float(sidewalk[k])}
      _fill_block(blocks, ground, cfg, rect, fronts, "outskirts")
      _curb_furniture(curbs, ground, cfg, rect, side, fronts[side], bool(parking[k]))
    for cx, cy in ((west - d, south - d), (east, south - d), (west - d, north), (east, north)):
      _fill_block(blocks, ground, cfg, (cx, cy, cx + d, cy + d), {}, "park")

  b1, c1, e1 = blocks.pack()
  b2, c2, e2 = curbs.pack()
  bounds = np.array([west - d, south - d, east + d, north + d])
  return Town(cfg, seed, b1.concat(b2), c1.concat(c2), e1.concat(e2), ground, streets, bounds)
