"""The voxel map."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicetr_jax import geometry
from slicetr_jax.data.maps import build_map, voxel_downsample

from maps_numpy import voxel_downsample_by_rows


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 300), voxel=st.sampled_from([0.1, 0.5, 2.0]))
def test_voxel_downsample_matches_a_dictionary_of_voxels(seed, n, voxel):
  points = np.random.default_rng(seed).uniform(-5, 5, (n, 4))
  got = voxel_downsample(points, voxel)
  cells = {}
  for p in points:
    cells.setdefault(tuple(np.floor(p[:3] / voxel).astype(int)), []).append(p)
  want = np.array([np.mean(cells[k], axis=0) for k in sorted(cells)], np.float32)
  np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize(
  "scale, voxel",
  [
    (5.0, 0.1),  # every cell holds a few points
    ((80.0, 80.0, 5.0, 1.0), 0.2),  # a scan's extent
    (1e12, 1e-6),  # cells too far apart to pack into one key: sorted as rows
  ],
)
def test_voxel_downsample_is_the_row_sort_bit_for_bit(dtype, scale, voxel):
  points = (np.random.default_rng(0).normal(size=(20_000, 4)) * scale).astype(dtype)
  np.testing.assert_array_equal(
    voxel_downsample(points, voxel), voxel_downsample_by_rows(points, voxel)
  )


def test_bad_input():
  with pytest.raises(ValueError, match="voxel_size"):
    voxel_downsample(np.zeros((3, 3)), 0.0)
  with pytest.raises(ValueError, match=r"\(N, C>=3\)"):
    voxel_downsample(np.zeros((3, 2)), 1.0)
  assert voxel_downsample(np.zeros((0, 4)), 1.0).shape == (0, 4)
  with pytest.raises(ValueError, match="no frames"):
    build_map([], [], 1.0)
  with pytest.raises(ValueError, match=r"\(4, 4\)"):
    build_map([np.zeros((2, 3))], [np.eye(3)], 1.0)


def test_registered_frames_land_on_one_map():
  """Two views of one world point set, each in its own sensor frame, build the same map."""
  rng = np.random.default_rng(0)
  # Points at voxel centres, so float32 pose rounding cannot move one across a voxel face.
  world = np.unique(rng.integers(-40, 40, (500, 3)), axis=0) * 0.5 + 0.25
  poses = [
    np.asarray(geometry.pose_to_matrix(np.array(p, np.float32)), np.float64)
    for p in ([1.0, 2.0, 0.5, 0.01, -0.02, 0.3], [-3.0, 0.0, 0.4, 0.0, 0.03, 2.0])
  ]
  frames = [(world - T[:3, 3]) @ T[:3, :3] for T in poses]  # world -> sensor
  merged = build_map(frames, poses, voxel_size=0.5, chunk_frames=1)
  assert len(merged) == len(world)  # the two copies coincide voxel by voxel
  np.testing.assert_allclose(merged, world[np.lexsort(world.T[::-1])], atol=1e-4)
