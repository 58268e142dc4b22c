"""Drives through the town: sensor poses along the streets at a LiDAR's frame rate.

A drive is a random walk on the street graph (straight on twice as likely as each turn, no
U-turns except at dead ends of a region), driven in the right-hand lane. The lane centre line
is rounded at turns by circular arcs, so position and heading are continuous; a slow sideways
weave (a few decimetres) keeps it from being a perfect line. The speed is drawn per segment
from ``speed``, turns are taken at the low end of it, and acceleration is limited. Poses put
the sensor ``mount_height`` above the ground, heading along the path, with the roll and pitch
that make the vehicle's up axis the ground normal under it.
"""

from __future__ import annotations

import math

import numpy as np

from slicetr_jax import geometry
from slicetr_jax.data.synthetic.town import Town


def _right(u: np.ndarray) -> np.ndarray:
  return np.array([u[1], -u[0]])


def _region_edges(town: Town, region) -> np.ndarray:
  """(E,) bool: segments whose two ends lie in `region` (all when None)."""
  g = town.streets
  if region is None:
    return np.ones(len(g.edges), bool)
  region = np.asarray(region, np.float64)
  if (
    region.shape != (4,)
    or not np.isfinite(region).all()
    or not (region[0] < region[2] and region[1] < region[3])
  ):
    raise ValueError(
      "drive: region must be (x_min, y_min, x_max, y_max) with min < max, got "
      f"{region.tolist() if region.size < 10 else region.shape}"
    )
  inside = (
    (g.nodes[:, 0] >= region[0] - 1e-6)
    & (g.nodes[:, 0] <= region[2] + 1e-6)
    & (g.nodes[:, 1] >= region[1] - 1e-6)
    & (g.nodes[:, 1] <= region[3] + 1e-6)
  )
  mask = inside[g.edges[:, 0]] & inside[g.edges[:, 1]]
  if not mask.any():
    raise ValueError(
      f"drive: region {region.tolist()} contains no street segment (both ends "
      "of a segment must lie inside; intersections are at town.streets.nodes)"
    )
  return mask


def _route(
  town: Town, rng: np.random.Generator, length: float, edge_mask: np.ndarray, start: int | None
) -> tuple[list[int], list[int]]:
  """Node and edge sequence of a random walk at least `length` meters long."""
  g = town.streets
  adjacency = g.neighbors(edge_mask)
  if start is None:
    candidates = [v for v in range(len(g.nodes)) if adjacency[v]]
    node = int(rng.choice(candidates))
  else:
    if not isinstance(start, (int, np.integer)) or not 0 <= start < len(g.nodes):
      raise ValueError(f"drive: start must be a node index in [0, {len(g.nodes)}), got {start!r}")
    node = int(start)
    if not adjacency[node]:
      raise ValueError(f"drive: start node {node} has no street segment in the region")
  nodes, edges = [node], []
  nxt, e = adjacency[node][rng.integers(len(adjacency[node]))]
  total = 0.0
  while True:
    edges.append(e)
    total += float(np.linalg.norm(g.nodes[nxt] - g.nodes[node]))
    prev, node = node, nxt
    nodes.append(node)
    if total >= length:
      return nodes, edges
    options = [(v, e) for v, e in adjacency[node] if v != prev] or [(prev, edges[-1])]
    heading = g.nodes[node] - g.nodes[prev]
    weights = []
    for v, _ in options:
      out = g.nodes[v] - g.nodes[node]
      straight = np.dot(heading, out) > 0.9 * np.linalg.norm(heading) * np.linalg.norm(out)
      weights.append(2.0 if straight else 1.0)
    weights = np.array(weights) / np.sum(weights)
    nxt, e = options[rng.choice(len(options), p=weights)]


class _Path:
  """A planar curve of line segments and circular arcs, evaluated by arc length."""

  def __init__(self):
    self.pieces = []  # ("line", a, u, length, speed) | ("arc", c, radius, phi0, sweep, speed)
    self.lengths = []

  def line(self, a, b, speed):
    length = float(np.linalg.norm(b - a))
    if length > 1e-9:
      self.pieces.append(("line", a, (b - a) / length, length, speed))
      self.lengths.append(length)

  def arc(self, centre, radius, phi0, sweep, speed):
    self.pieces.append(("arc", centre, radius, phi0, sweep, speed))
    self.lengths.append(abs(sweep) * radius)

  def evaluate(self, s: np.ndarray):
    """Positions (n, 2), headings (n,), target speeds (n,) at arc lengths s."""
    ends = np.cumsum(self.lengths)
    k = np.minimum(np.searchsorted(ends, s, "right"), len(ends) - 1)
    local = s - (ends - np.array(self.lengths))[k]
    xy, heading, speed = np.zeros((len(s), 2)), np.zeros(len(s)), np.zeros(len(s))
    for i in np.unique(k):
      m = k == i
      piece = self.pieces[i]
      if piece[0] == "line":
        _, a, u, _, v = piece
        xy[m] = a + local[m, None] * u
        heading[m] = math.atan2(u[1], u[0])
      else:
        _, c, radius, phi0, sweep, v = piece
        direction = math.copysign(1.0, sweep)
        phi = phi0 + direction * local[m] / radius
        xy[m] = c + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        heading[m] = phi + direction * np.pi / 2
      speed[m] = v
    return xy, heading, speed

  @property
  def length(self) -> float:
    return float(np.sum(self.lengths))


def _build_path(
  town: Town,
  nodes: list[int],
  edges: list[int],
  rng: np.random.Generator,
  speed: tuple[float, float],
  turn_radius: float,
) -> _Path:
  g = town.streets
  p = [g.nodes[v] for v in nodes]
  u = [(p[k + 1] - p[k]) / np.linalg.norm(p[k + 1] - p[k]) for k in range(len(edges))]
  off = [float(g.lane_offset[g.edge_street[e]]) for e in edges]
  seg_speed = rng.uniform(*speed, len(edges))
  path = _Path()
  cursor = p[0] + off[0] * _right(u[0])
  for k in range(1, len(edges)):
    u_in, u_out, node = u[k - 1], u[k], p[k]
    dot = float(np.dot(u_in, u_out))
    cross = float(u_in[0] * u_out[1] - u_in[1] * u_out[0])
    if dot > 0.999:  # straight on
      continue
    if dot < -0.999:  # U-turn at a dead end: a half circle around the node
      a = node + off[k - 1] * _right(u_in)
      path.line(cursor, a, seg_speed[k - 1])
      r = off[k - 1]
      path.arc(node, r, math.atan2(*(_right(u_in)[::-1])), math.pi, speed[0])
      cursor = node + r * _right(u_out)
      continue
    # A turn: round the corner where the two offset lanes meet.
    a_in, a_out = node + off[k - 1] * _right(u_in), node + off[k] * _right(u_out)
    # Solve a_in + x u_in = a_out + y u_out for the corner.
    x = np.linalg.solve(np.stack([u_in, -u_out], axis=1), a_out - a_in)[0]
    corner = a_in + x * u_in
    beta = math.atan2(cross, dot)
    len_in = float(np.linalg.norm(p[k] - p[k - 1]))
    len_out = float(np.linalg.norm(p[k + 1] - p[k]))
    tangent = min(turn_radius * math.tan(abs(beta) / 2), 0.4 * min(len_in, len_out))
    radius = tangent / math.tan(abs(beta) / 2)
    t_in, t_out = corner - tangent * u_in, corner + tangent * u_out
    side = np.array([-u_in[1], u_in[0]]) if cross > 0 else _right(u_in)
    centre = t_in + radius * side
    path.line(cursor, t_in, seg_speed[k - 1])
    rel = t_in - centre
    path.arc(centre, radius, math.atan2(rel[1], rel[0]), beta, speed[0])
    cursor = t_out
  path.line(cursor, p[-1] + off[-1] * _right(u[-1]), seg_speed[-1])
  return path


def _check_pair(name, value, lo, hi):
  ok = (
    isinstance(value, (tuple, list))
    and len(value) == 2
    and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
    and lo < value[0] <= value[1] < hi
  )
  if not ok:
    raise ValueError(
      f"drive: {name} must be (low, high) with {lo} < low <= high < {hi}, got {value!r}"
    )


def drive(
  town: Town,
  seed: int,
  num_frames: int,
  *,
  frame_rate: float = 10.0,
  speed: tuple[float, float] = (5.0, 12.0),
  mount_height: float = 1.73,
  region: tuple[float, float, float, float] | None = None,
  start: int | None = None,
  turn_radius: float = 8.0,
  weave: float = 0.15,
  max_accel: float = 1.5,
) -> np.ndarray:
  """Sensor poses of one drive (a "session") through `town`.

  Args:
    town: where to drive.
    seed: picks the route, speeds, start point and weave; same seed, same bytes.
    num_frames: T, the number of poses.
    frame_rate: poses per second (10 Hz for a spinning LiDAR).
    speed: (low, high) cruise speeds in m/s, drawn per street segment; turns at `low`.
    mount_height: sensor height above the ground (use ``SensorConfig.mount_height``).
    region: (x_min, y_min, x_max, y_max): drive only on segments whose two intersections lie
      inside (e.g. a far corner of the town for a ``test_far`` split). None: everywhere.
    start: the intersection index (into ``town.streets.nodes``) the route starts from; None
      draws one (inside `region`).
    turn_radius: radius of the arcs at turns, meters (shrunk on short segments).
    weave: amplitude of the slow sideways weave in the lane, meters.
    max_accel: limit on speeding up and braking, m/s².

  Returns:
    (T, 6) float64 poses [x, y, z, roll, pitch, yaw] (sensor to world), yaw in [-π, π).
  """
  if (
    isinstance(num_frames, bool)
    or not isinstance(num_frames, (int, np.integer))
    or (num_frames < 1)
  ):
    raise ValueError(f"drive: num_frames must be an int >= 1, got {num_frames!r}")
  _check_pair("speed", speed, 0.0, 100.0)
  for name, value, positive in (
    ("frame_rate", frame_rate, True),
    ("mount_height", mount_height, True),
    ("turn_radius", turn_radius, True),
    ("max_accel", max_accel, True),
    ("weave", weave, False),
  ):
    if not (
      isinstance(value, (int, float))
      and not isinstance(value, bool)
      and math.isfinite(value)
      and (value > 0 if positive else value >= 0)
    ):
      raise ValueError(
        f"drive: {name} must be a finite number {'>' if positive else '>='} 0, got {value!r}"
      )
  rng = np.random.default_rng([int(seed), 0x7A])
  edge_mask = _region_edges(town, region)
  duration = (num_frames - 1) / frame_rate
  block = float(np.max(town.streets.street_extent[:, 1] - town.streets.street_extent[:, 0]))
  nodes, edges = _route(town, rng, duration * speed[1] + block + 100.0, edge_mask, start)
  path = _build_path(town, nodes, edges, rng, speed, turn_radius)

  # Speed along the path, with acceleration limits both ways (v² changes by <= 2 a ds).
  ds = 0.5
  s_grid = np.arange(0.0, path.length, ds)
  _, _, v = path.evaluate(s_grid)
  for i in range(1, len(v)):
    v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * max_accel * ds))
  for i in range(len(v) - 2, -1, -1):
    v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * max_accel * ds))
  time = np.concatenate([[0.0], np.cumsum(2 * ds / (v[1:] + v[:-1]))])
  # Start somewhere along the first segment.
  t0 = np.interp(
    rng.uniform(0, 0.8)
    * float(np.linalg.norm(town.streets.nodes[nodes[1]] - town.streets.nodes[nodes[0]])),
    s_grid,
    time,
  )
  s = np.interp(t0 + np.arange(num_frames) / frame_rate, time, s_grid)
  xy, heading, _ = path.evaluate(s)

  # The weave: two slow sinusoids of arc length, to the right of the lane centre.
  wavelength = rng.uniform(40.0, 120.0, 2)
  phase = rng.uniform(0, 2 * np.pi, 2)
  amp = weave * np.array([0.6, 0.4])
  k = 2 * np.pi / wavelength
  lateral = np.sin(np.outer(s, k) + phase) @ amp
  slope = np.cos(np.outer(s, k) + phase) @ (amp * k)
  xy = xy + lateral[:, None] * np.stack([np.sin(heading), -np.cos(heading)], axis=1)
  yaw = heading - np.arctan(slope)  # drifting right turns the heading clockwise

  # Attitude from the ground: the vehicle's up axis is the ground normal.
  grad = town.ground.gradient(xy)
  forward = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
  left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
  s_f, s_l = (grad * forward).sum(1), (grad * left).sum(1)
  pitch = -np.arctan(s_f)
  roll = np.arcsin(s_l / np.sqrt(1 + (grad**2).sum(1)))
  z = town.ground.height(xy) + mount_height
  yaw = geometry.wrap_angle(yaw)
  return np.stack([xy[:, 0], xy[:, 1], z, roll, pitch, yaw], axis=1)
