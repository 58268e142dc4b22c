"""Tests for slicetr_jax.data.synthetic: exact rays, culling, determinism, scans, drives."""

import dataclasses
import math

import numpy as np
import pytest

from slicetr_jax.data import synthetic as S
from slicetr_jax.data.synthetic import Material

SMALL = S.TownConfig(blocks_per_side=(2, 2), outskirts_depth=20.0)
# Ray casting is deterministic: no noise, no dropout, so ranges can be checked exactly.
EXACT_LIGHT = dataclasses.replace(S.LIGHT, range_noise=0.0, dropout=0.0, intensity_noise=0.0)


@pytest.fixture(scope="module")
def town():
  return S.make_town(S.TownConfig(), seed=0)


@pytest.fixture(scope="module")
def small_town():
  return S.make_town(SMALL, seed=3)


@pytest.fixture(scope="module")
def poses(town):
  return S.drive(town, seed=1, num_frames=300)


def _scene(town, boxes=None, cylinders=None, ellipsoids=None, ground=None):
  """`town` with its solids and ground replaced (missing kinds are emptied)."""
  return dataclasses.replace(
    town,
    boxes=boxes or S.Boxes.empty(),
    cylinders=cylinders or S.Cylinders.empty(),
    ellipsoids=ellipsoids or S.Ellipsoids.empty(),
    ground=ground or S.Ground.flat(-1000.0),
  )


def _unit(v):
  v = np.asarray(v, np.float64)
  return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# Exact ray intersections against closed forms.


def test_ray_box_closed_forms():
  # Axis-aligned box x in [9, 11]: a ray at angle a in the xy plane enters at x = 9.
  a = np.linspace(-0.4, 0.4, 9)
  d = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
  t, n = S.ray_box(np.zeros(3), d, [10.0, 0.0, 0.0], [1.0, 5.0, 5.0], 0.0)
  np.testing.assert_allclose(t, 9 / np.cos(a), rtol=1e-13)
  np.testing.assert_allclose(n, np.tile([-1.0, 0.0, 0.0], (9, 1)), atol=1e-15)
  # A box turned by yaw, hit head-on through each of its four side faces from distance 7.
  yaw, half = 0.6, np.array([2.0, 1.0, 1.5])
  centre = np.array([3.0, -4.0, 1.0])
  for k, (axis, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1)]):
    face_n = sign * np.array(
      [[math.cos(yaw), math.sin(yaw), 0], [-math.sin(yaw), math.cos(yaw), 0]][axis]
    )
    offset = 0.3 * np.array([-face_n[1], face_n[0], 0.0]) + [0, 0, 0.4]  # off-centre on the face
    origin = centre + face_n * (half[axis] + 7.0) + offset
    t, n = S.ray_box(origin, -face_n * 2.0, centre, half, yaw)  # non-unit direction: t halves
    np.testing.assert_allclose(t, 3.5, rtol=1e-13)
    np.testing.assert_allclose(n, face_n, atol=1e-12)
  # From above onto the roof, a miss beside it, and rays starting inside.
  t, n = S.ray_box([3.0, -4.0, 10.0], [0, 0, -1], centre, half, yaw)
  np.testing.assert_allclose([t, *n], [10 - 2.5, 0, 0, 1], atol=1e-12)
  assert np.isinf(S.ray_box([0, 10, 0], [1, 0, 0], centre, half, yaw)[0])
  assert np.isinf(S.ray_box(centre, [1, 0, 0], centre, half, yaw)[0])
  # Parallel to a slab and exactly on its boundary plane: no NaN.
  t, _ = S.ray_box([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [5.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.0)
  assert t == 4.0


def test_ray_cylinder_closed_forms():
  # Cylinder of radius 1 around (5, 0), z in [0, 3]; horizontal rays at z = 1 and angle a.
  a = np.linspace(-0.19, 0.19, 7)  # asin(1/5) = 0.201: all hit the side
  d = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
  t, n = S.ray_cylinder([0.0, 0.0, 1.0], d, [5.0, 0.0], 1.0, 0.0, 3.0)
  expected = 5 * np.cos(a) - np.sqrt(1 - 25 * np.sin(a) ** 2)
  np.testing.assert_allclose(t, expected, rtol=1e-12)
  hit = t[:, None] * d + [0.0, 0.0, 1.0]
  np.testing.assert_allclose(n[:, :2], hit[:, :2] - [5.0, 0.0], atol=1e-12)  # radius 1
  np.testing.assert_allclose(n[:, 2], 0.0)
  # Just beside, above the top, and down onto the top cap.
  beside = [math.cos(0.21), math.sin(0.21), 0]
  assert np.isinf(S.ray_cylinder([0, 0, 1], beside, [5, 0], 1, 0, 3)[0])
  assert np.isinf(S.ray_cylinder([0, 0, 3.2], [1, 0, 0], [5, 0], 1, 0, 3)[0])
  t, n = S.ray_cylinder([5.5, 0.2, 10.0], [0, 0, -1], [5, 0], 1, 0, 3)
  np.testing.assert_allclose([t, *n], [7.0, 0, 0, 1], atol=1e-12)
  # A slanted ray into the side: z at the hit = 1 + t·dz.
  d = _unit([4.0, 0.0, 1.0])
  t, _ = S.ray_cylinder([0.0, 0.0, 0.0], d, [5.0, 0.0], 1.0, 0.0, 3.0)
  np.testing.assert_allclose(t, 4 / d[0], rtol=1e-12)


def test_ray_sphere_and_ellipsoid_closed_forms():
  # Sphere of radius 2 at (0, 10, 0), rays at angle a off the line of centres.
  a = np.linspace(-0.19, 0.19, 7)  # asin(0.2) = 0.201
  d = np.stack([np.sin(a), np.cos(a), np.zeros_like(a)], 1)
  t, n = S.ray_ellipsoid(np.zeros(3), d, [0.0, 10.0, 0.0], [2.0, 2.0, 2.0])
  np.testing.assert_allclose(t, 10 * np.cos(a) - np.sqrt(4 - 100 * np.sin(a) ** 2), rtol=1e-12)
  np.testing.assert_allclose(n, (t[:, None] * d - [0, 10, 0]) / 2, atol=1e-12)
  assert np.isinf(
    S.ray_ellipsoid(np.zeros(3), [math.sin(0.21), math.cos(0.21), 0], [0, 10, 0], [2, 2, 2])[0]
  )
  # Ellipsoid with semi-axes 1, 2, 3 at the origin, hit along each axis from distance 10.
  for axis, radius in enumerate((1.0, 2.0, 3.0)):
    origin = np.zeros(3)
    origin[axis] = 10.0
    t, n = S.ray_ellipsoid(origin, -origin / 10, np.zeros(3), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(t, 10 - radius, rtol=1e-13)
    np.testing.assert_allclose(n, origin / 10, atol=1e-13)
  assert np.isinf(S.ray_ellipsoid(np.zeros(3), [1, 0, 0], np.zeros(3), [1, 2, 3])[0])  # inside


def test_ray_ground_closed_forms():
  # Flat ground at z = -1.7, rays from the origin at elevations e < 0: t = 1.7 / sin|e|.
  e = np.radians(np.linspace(-24.8, -0.5, 30))
  az = np.linspace(0, 2 * np.pi, 30)
  d = np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)], 1)
  t, n = S.ray_ground(np.zeros((1, 3)), d, S.Ground.flat(-1.7), np.inf)
  np.testing.assert_allclose(t, 1.7 / np.sin(-e), rtol=1e-9)
  np.testing.assert_allclose(n, np.tile([0, 0, 1.0], (30, 1)))
  # A plane z = 0.05 x rising ahead: hit where 2 + t dz = 0.05 t dx; upward rays may hit too.
  plane = S.Ground.flat(0.0, tilt=(0.05, 0.0))
  e = np.radians(np.linspace(-20, 2.0, 23))
  d = np.stack([np.cos(e), np.zeros_like(e), np.sin(e)], 1)
  t, n = S.ray_ground(np.array([[0.0, 0.0, 2.0]]), d, plane, 1000.0)
  np.testing.assert_allclose(t, 2 / (0.05 * d[:, 0] - d[:, 2]), rtol=1e-9)
  np.testing.assert_allclose(n, np.tile(_unit([-0.05, 0, 1]), (23, 1)), atol=1e-15)
  # Out of range, away from the slope, and from below: misses.
  assert np.isinf(S.ray_ground([[0, 0, 2.0]], d[:1], plane, 5.0)[0]).all()
  assert np.isinf(S.ray_ground([[0, 0, 2.0]], [[-1.0, 0, 0]], plane, 1e4)[0]).all()
  assert np.isinf(S.ray_ground([[0, 0, -2.0]], [[0, 0, -1.0]], plane, 1e4)[0]).all()


def test_ray_ground_finds_the_first_root_of_a_wavy_field(town):
  g = town.ground
  rng = np.random.default_rng(0)
  origin = np.array([[10.0, -20.0, float(g.height_at(10.0, -20.0)) + 1.73]])
  e = np.radians(rng.uniform(-25, 1, 400))
  az = rng.uniform(0, 2 * np.pi, 400)
  d = np.stack([np.cos(e) * np.cos(az), np.cos(e) * np.sin(az), np.sin(e)], 1)
  t, n = S.ray_ground(origin, d, g, 400.0)
  hit = np.isfinite(t)
  assert hit.mean() > 0.9
  p = origin + t[hit, None] * d[hit]
  assert np.abs(p[:, 2] - g.height(p)).max() < 1e-6
  np.testing.assert_allclose(n[hit], g.normal(p), atol=1e-12)
  # No earlier root: the ray stays above the ground before the hit.
  s = np.linspace(0, 1, 2000)[None, :-1, None] * t[hit, None, None]
  path = origin + s * d[hit, None, :]
  assert (path[..., 2] - g.height(path) > 0).all()


def test_cast_rays_in_a_scene_matches_closed_forms(small_town):
  # One box ahead, one pole to the left, one sphere to the right, flat ground 1.73 m below.
  scene = _scene(
    small_town,
    boxes=S.Boxes([[20.0, 0, 0]], [[1.0, 3.0, 5.0]], [0.0], [Material.BUILDING], [0.5]),
    cylinders=S.Cylinders([[0.0, 15.0]], [0.5], [-3.0], [6.0], [Material.POLE], [0.6]),
    ellipsoids=S.Ellipsoids([[0.0, -12.0, 1.0]], [[2.0, 2.0, 2.0]], [Material.VEGETATION], [0.4]),
    ground=S.Ground.flat(-1.73),
  )
  d = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], _unit([1, 1, -1]), [-1.0, 0, 0]])
  hits = S.cast_rays(scene, np.zeros(3), d, 100.0)
  expected = [19.0, 14.5, 12 - math.sqrt(3), 1.73 * math.sqrt(3), np.inf]
  np.testing.assert_allclose(hits.t, expected, rtol=1e-12)
  assert hits.material.tolist()[:3] == [Material.BUILDING, Material.POLE, Material.VEGETATION]
  assert hits.material[3] in S.GROUND_MATERIALS and hits.material[4] == -1
  # The range limit: the box at 19 m is out of a 15 m range.
  assert np.isinf(S.cast_rays(scene, np.zeros(3), d[:1], 15.0).t[0])


# ---------------------------------------------------------------------------------------------
# Culling.


@pytest.mark.parametrize("tilt", [0.0, 0.35])
def test_culling_does_not_change_hits(small_town, tilt):
  sensor = S.SensorConfig(beams=16, columns=180, max_range=60.0)
  pose = S.drive(small_town, seed=0, num_frames=20)[-1].copy()
  pose[3:5] += tilt  # a strongly tilted sensor sees the world at elevations its beams lack
  clutter = S.sample_dynamic(small_town, 3.0, seed=0, cars_per_km=30, pedestrians_per_km=60)
  transform = S.pose_matrix(pose)
  d = sensor.directions(0.37).reshape(-1, 3) @ transform[:3, :3].T
  culled = S.cast_rays(small_town, pose[:3], d, 60.0, clutter, cull=True)
  full = S.cast_rays(small_town, pose[:3], d, 60.0, clutter, cull=False)
  np.testing.assert_array_equal(culled.t, full.t)
  np.testing.assert_array_equal(culled.material, full.material)
  np.testing.assert_array_equal(culled.dynamic, full.dynamic)
  np.testing.assert_array_equal(culled.normal, full.normal)
  assert np.isfinite(culled.t).mean() > 0.6 and culled.dynamic.any()
  assert len(np.unique(culled.material[culled.material >= 0])) >= 5


# ---------------------------------------------------------------------------------------------
# Determinism.


def _digest(arrays: dict) -> dict:
  return {
    k: (np.asarray(v).dtype, np.asarray(v).shape, np.asarray(v).tobytes())
    for k, v in arrays.items()
  }


def test_same_seed_same_bytes_different_seed_different(small_town):
  again = S.make_town(SMALL, seed=3)
  assert _digest(again.arrays()) == _digest(small_town.arrays())
  other = S.make_town(SMALL, seed=4)
  assert other.arrays()["boxes.center"].tobytes() != small_town.arrays()["boxes.center"].tobytes()

  a, b = S.drive(small_town, 5, 40), S.drive(small_town, 5, 40)
  assert a.tobytes() == b.tobytes() and not np.array_equal(a, S.drive(small_town, 6, 40))

  da, db = (S.sample_dynamic(small_town, 1.5, 2) for _ in range(2))
  assert _digest(da.arrays()) == _digest(db.arrays())

  sensor = dataclasses.replace(S.LIGHT, columns=120)
  s1 = S.scan(small_town, a[0], sensor, rng=7, dynamic=da)
  s2 = S.scan(small_town, a[0], sensor, rng=np.random.default_rng(7), dynamic=db)
  assert s1.dtype == np.float32 and s1.tobytes() == s2.tobytes()
  assert s1.tobytes() != S.scan(small_town, a[0], sensor, rng=8, dynamic=da).tobytes()


# ---------------------------------------------------------------------------------------------
# Scans.


def test_hdl64_scan_on_a_street_looks_like_a_velodyne(town, poses):
  points, labels = S.scan(town, poses[150], S.HDL64, rng=0, return_labels=True)
  assert points.dtype == np.float32 and points.shape[1] == 4
  assert 60_000 <= len(points) <= 120_000
  assert np.isfinite(points).all()
  r = np.linalg.norm(points[:, :3], axis=1)
  assert r.max() <= S.HDL64.max_range and r.min() >= S.HDL64.min_range
  ground = np.isin(labels.material, S.GROUND_MATERIALS)
  assert 0.3 < ground.mean() < 0.9
  assert {Material.ROAD, Material.SIDEWALK, Material.BUILDING} <= set(labels.material.tolist())
  sector = (np.degrees(np.arctan2(points[:, 1], points[:, 0])) % 360 // 10).astype(int)
  assert np.bincount(sector, minlength=36).min() > 100
  assert points[:, 3].min() >= 0 and points[:, 3].max() <= 1
  # Bright paint and dark asphalt: intensity follows the material.
  mean = {m: points[labels.material == m, 3].mean() for m in (Material.ROAD, Material.BUILDING)}
  assert mean[Material.ROAD] < 0.5 * mean[Material.BUILDING]
  # The ego vehicle's roof shadows part of the lowest beams, behind the sensor.
  low = labels.beam >= S.HDL64.beams - 3
  assert (points[low, 0] > 0).mean() > 0.55
  # Ranges: labels hold the noise-free range; the noise is ~2 cm.
  assert 0.01 < np.std(r - labels.range) < 0.03


def test_intensity_falls_with_incidence(small_town):
  scene = _scene(small_town, ground=S.Ground.flat(-1.73))
  sensor = dataclasses.replace(EXACT_LIGHT, ego_box=None)
  points, labels = S.scan(scene, np.zeros(6), sensor, rng=0, return_labels=True)
  # Flat ground everywhere in this scene; steeper beams (nearer rings) meet it more squarely.
  rings = [points[labels.beam == b, 3].mean() for b in (31, 20, 10)]
  assert rings[0] > rings[1] > rings[2] > 0


def test_noise_free_points_lie_on_the_surfaces(town, poses):
  from slicetr_jax import geometry

  pose = poses[100]
  points = S.scan(town, pose, EXACT_LIGHT, rng=3)
  # Through the library's (float32, jnp) transform: the conventions agree end to end.
  world = np.asarray(geometry.transform_points(geometry.pose_to_matrix(pose), points))
  world = world[:, :3].astype(np.float64)
  sdf = _signed_distances(town, world, pose[:2], EXACT_LIGHT.max_range)
  assert np.abs(sdf).min(axis=1).max() < 1e-3  # on some surface (float32 world coords)
  assert (-sdf).max() < 1e-3  # and inside none: the nearest hit was taken


def _signed_distances(town, p, centre, reach):
  """(N, K) signed distances of points to every solid near `centre`, and to the ground."""
  out = []
  b = town.boxes
  sel = np.hypot(*(b.center[:, :2] - centre).T) < reach + np.hypot(*b.half_size[:, :2].T)
  rel = p[:, None, :] - b.center[sel]
  cos, sin = np.cos(b.yaw[sel]), np.sin(b.yaw[sel])
  local = np.stack(
    [cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1], rel[..., 2]], -1
  )
  q = np.abs(local) - b.half_size[sel]
  out.append(np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0))
  c = town.cylinders
  sel = np.hypot(*(c.center - centre).T) < reach + c.radius
  dr = np.hypot(*(p[:, None, :2] - c.center[sel]).transpose(2, 0, 1)) - c.radius[sel]
  dz = np.maximum(c.z_min[sel] - p[:, None, 2], p[:, None, 2] - c.z_max[sel])
  out.append(np.hypot(np.maximum(dr, 0), np.maximum(dz, 0)) + np.minimum(np.maximum(dr, dz), 0))
  e = town.ellipsoids
  sel = np.hypot(*(e.center[:, :2] - centre).T) < reach + e.radii[:, :2].max(1)
  u = (p[:, None, :] - e.center[sel]) / e.radii[sel]
  # First-order distance |F| / |∇F| of F = |u|² - 1: exact to O(d²) near the surface.
  out.append(((u**2).sum(-1) - 1) / np.linalg.norm(2 * u / e.radii[sel], axis=-1))
  g = town.ground
  out.append(((p[:, 2] - g.height(p)) / np.sqrt(1 + (g.gradient(p) ** 2).sum(-1)))[:, None])
  return np.concatenate(out, axis=1)


def test_dynamic_clutter_is_seen_and_moves(town, poses):
  pose, sensor = poses[60], S.LIGHT
  kw = dict(seed=4, cars_per_km=20, pedestrians_per_km=40)
  a0, b0 = S.sample_dynamic(town, 6.0, **kw), S.sample_dynamic(town, 7.0, **kw)
  # Same population, moved by velocity · 1 s (where no wrap-around at a street end happened).
  for now, later, v in (
    (a0.boxes.center[:, :2], b0.boxes.center[:, :2], a0.box_velocity),
    (a0.cylinders.center, b0.cylinders.center, a0.cylinder_velocity),
  ):
    moved = later - now
    straight = np.abs(np.linalg.norm(moved, axis=1) - np.linalg.norm(v, axis=1)) < 1e-9
    assert straight.mean() > 0.8
    np.testing.assert_allclose(moved[straight], v[straight], atol=1e-9)
  # `avoid` leaves out what is near the ego vehicle.
  a, b = (S.sample_dynamic(town, t, avoid=pose[:2], **kw) for t in (6.0, 7.0))
  assert (np.linalg.norm(a.boxes.center[:, :2] - pose[:2], axis=1) > 6.0).all()
  assert (np.linalg.norm(a.cylinders.center - pose[:2], axis=1) > 6.0).all()
  assert len(a) < len(a0)
  static = S.scan(town, pose, sensor, rng=0)
  pa, la = S.scan(town, pose, sensor, rng=0, dynamic=a, return_labels=True)
  pb, lb = S.scan(town, pose, sensor, rng=0, dynamic=b, return_labels=True)
  assert la.dynamic.sum() > 10 and lb.dynamic.sum() > 10
  assert set(la.material[la.dynamic].tolist()) <= {Material.CAR, Material.PEDESTRIAN}
  assert not np.array_equal(pa, pb) and not np.array_equal(pa, static)
  # The clutter is not part of the map: the static scan has none of it.
  assert not S.scan(town, pose, sensor, rng=0, return_labels=True)[1].dynamic.any()


# ---------------------------------------------------------------------------------------------
# Drives.


def test_poses_follow_the_streets_and_the_ground(town, poses):
  g, streets = town.ground, town.streets
  np.testing.assert_allclose(poses[:, 2], g.height(poses[:, :2]) + 1.73, atol=1e-12)
  # The vehicle's up axis is the ground normal; attitude is small but not flat.
  up = S.euler_matrix(poses[:, 3:])[:, :, 2]
  np.testing.assert_allclose(up, g.normal(poses[:, :2]), atol=1e-12)
  assert np.abs(poses[:, 3:5]).max() < math.radians(town.config.max_slope)
  assert np.abs(poses[:, 3]).max() > 1e-3 and np.abs(poses[:, 4]).max() > 1e-3
  # 10 Hz at urban speeds.
  speed = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) * 10
  assert speed.min() > 4.5 and speed.max() < 12.5
  # Always on the road.
  assert np.isin(town.ground_material(poses[:, :2]), [Material.ROAD, Material.MARKING]).all()
  # Away from intersections: heading along the street, in the right-hand lane.
  d_node = np.linalg.norm(poses[:, None, :2] - streets.nodes[None], axis=-1).min(1)
  straight = d_node > 20.0
  assert straight.mean() > 0.4
  yaw = poses[straight, 5]
  quarter = np.round(yaw / (np.pi / 2))
  assert np.abs(yaw - quarter * np.pi / 2).max() < 0.05
  heading = np.stack([np.cos(quarter * np.pi / 2), np.sin(quarter * np.pi / 2)], 1)
  along_x = np.abs(heading[:, 0]) > 0.5
  for p, h, ax in zip(poses[straight, :2], heading, along_x):
    k = np.flatnonzero(streets.street_axis == (0 if ax else 1))
    across = p[1] if ax else p[0]
    s = k[np.argmin(np.abs(streets.street_coord[k] - across))]
    right = np.array([h[1], -h[0]])
    offset = (
      p - (np.array([0, streets.street_coord[s]]) if ax else np.array([streets.street_coord[s], 0]))
    ) @ right
    assert abs(offset - streets.lane_offset[s]) < 0.3


def test_drive_stays_in_its_region(town):
  nodes = town.streets.nodes
  x_cut = np.unique(nodes[:, 0])[-3]  # the last two blocks' worth of columns
  region = (x_cut - 1.0, -1e4, 1e4, 1e4)
  poses = S.drive(town, seed=2, num_frames=400, region=region)
  assert poses[:, 0].min() > x_cut - 10.0  # lane offset and turn arcs only
  start = int(np.flatnonzero(nodes[:, 0] >= x_cut)[0])
  p = S.drive(town, seed=2, num_frames=5, region=region, start=start)
  assert np.linalg.norm(p[0, :2] - nodes[start]) < np.max(town.config.block_size) + 20
  with pytest.raises(ValueError, match="region"):
    S.drive(town, seed=0, num_frames=5, region=(1e5, 1e5, 1e5 + 1, 1e5 + 1))
  with pytest.raises(ValueError, match="start"):
    S.drive(town, seed=0, num_frames=5, start=len(nodes))


# ---------------------------------------------------------------------------------------------
# Bad input.


@pytest.mark.parametrize(
  "field, value",
  [
    ("blocks_per_side", (0, 3)),
    ("blocks_per_side", (4, 3)),
    ("blocks_per_side", (2.5, 3)),
    ("block_size", (10.0, 90.0)),
    ("street_width", (12.0, 8.0)),
    ("building_height", (0.0, 5.0)),
    ("lot_size", (10.0, 15.0)),
    ("building_density", 1.5),
    ("park_fraction", -0.1),
    ("max_slope", 0.0),
    ("ground_relief", float("nan")),
    ("setback", "wide"),
  ],
)
def test_bad_town_config_names_the_field(field, value):
  with pytest.raises(ValueError, match=f"TownConfig.{field}"):
    S.TownConfig(**{field: value})


@pytest.mark.parametrize(
  "field, value",
  [
    ("beams", 0),
    ("beams", 2.0),
    ("columns", -5),
    ("elevation_max", 95.0),
    ("elevation_min", 10.0),
    ("max_range", 0.0),
    ("min_range", 200.0),
    ("mount_height", -1.0),
    ("range_noise", -0.01),
    ("dropout", 1.0),
    ("intensity_noise", float("inf")),
    ("ego_box", (1.0, 0.0, -1, 1, -2, -0.4)),
  ],
)
def test_bad_sensor_config_names_the_field(field, value):
  with pytest.raises(ValueError, match=f"SensorConfig.{field}"):
    S.SensorConfig(**{field: value})


def test_bad_calls_raise(small_town):
  with pytest.raises(ValueError, match="seed"):
    S.make_town(SMALL, seed=-1)
  with pytest.raises(ValueError, match="pose"):
    S.scan(small_town, np.zeros(5), S.LIGHT)
  with pytest.raises(ValueError, match="num_frames"):
    S.drive(small_town, 0, 0)
  with pytest.raises(ValueError, match="speed"):
    S.drive(small_town, 0, 5, speed=(12.0, 5.0))
