"""The synthetic_town TFDS builder: splits, the map, determinism, bad input, the pipeline."""

import filecmp
import pathlib

import numpy as np
import pytest
import tensorflow_datasets as tfds
from scipy.spatial import cKDTree

from slicetr_jax import geometry
from slicetr_jax.data import pipeline, synthetic
from slicetr_jax.data.synthetic import synthetic_town as st

SPEC = st.WorldSpec(
  train_sessions=2,
  frames_per_session=10,
  test_every=5,
  far_frames=5,
  unlabeled_frames=5,
  map_voxel=0.05,
)


def micro(name="micro", spec=SPEC):
  return st.SyntheticTownConfig(name=name, description="test", spec=spec)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("tfds")
  b = st.builder(micro(), data_dir)
  b.download_and_prepare()
  return b, b.as_data_source()


def test_splits_and_features(built):
  b, source = built
  assert {k: len(v) for k, v in source.items()} == {
    "train": 16,
    "test": 4,
    "test_far": 5,
    "unlabeled": 5,
  }
  ex = source["train"][0]
  assert ex["points"].dtype == np.float32 and ex["points"].shape[1] == 4
  assert ex["pose"].shape == (6,) and ex["pose_matrix"].shape == (4, 4)
  assert ex["num_points"] == len(ex["points"]) > 5000 and not ex["empty"]
  # The simulator's float64 pose_matrix follows geometry's convention, R = Rz·Ry·Rx.
  np.testing.assert_allclose(ex["pose_matrix"], geometry.pose_to_matrix(ex["pose"]), atol=1e-4)


def test_splits_are_disjoint_by_frame_and_test_is_interleaved(built):
  _, source = built
  frames = {
    split: [(int(e["sequence_id"]), int(e["frame_id"])) for e in src]
    for split, src in source.items()
  }
  everything = [f for fs in frames.values() for f in fs]
  assert len(everything) == len(set(everything))
  assert all(f % 5 == 4 for _, f in frames["test"])
  assert not any(f % 5 == 4 for _, f in frames["train"])
  assert {s for s, _ in frames["test"]} == {s for s, _ in frames["train"]}  # same drives


def test_test_far_drives_where_training_does_not(built):
  _, source = built
  x = lambda split: np.array([e["pose"][0] for e in source[split]])
  assert x("test_far").min() > x("train").max() - 20.0  # at most a street's width of overlap
  assert np.median(x("test_far")) > np.median(x("train")) + 50.0


def test_held_out_frames_land_on_the_map(built):
  """test frames are not in the map; registered by their poses they still lie on it."""
  b, source = built
  world_map = st.load_map(pathlib.Path(b.data_dir).parents[2], micro())
  assert world_map.shape[1] == 4 and len(world_map) > 10_000
  tree = cKDTree(world_map[:, :3])
  for ex in source["test"]:
    median = lambda pose: np.median(
      tree.query(ex["points"][:, :3] @ pose[:3, :3].T + pose[:3, 3])[0]
    )
    T = ex["pose_matrix"].astype(np.float64)
    # A few cm: 2 cm range noise, and a map sampled only where 16 training scans hit.
    assert median(T) < 0.06
    wrong = synthetic.pose_matrix(ex["pose"] + np.array([0, 0.3, 0.2, 0, 0, 0]))  # 30 cm, 20 cm
    assert median(wrong) > 2 * median(T)


def test_same_spec_same_bytes(built, tmp_path):
  b, _ = built
  again = st.builder(micro(), tmp_path)
  again.download_and_prepare()
  for path in pathlib.Path(b.data_dir).glob("*.array_record*"):
    assert filecmp.cmp(path, pathlib.Path(again.data_dir) / path.name, shallow=False), path.name
  assert filecmp.cmp(
    pathlib.Path(b.data_dir) / st.MAP_FILE,
    pathlib.Path(again.data_dir) / st.MAP_FILE,
    shallow=False,
  )


def test_pipeline_reads_the_builder_through_tfds_data_source(built):
  b, _ = built
  source = tfds.data_source("synthetic_town/micro", data_dir=pathlib.Path(b.data_dir).parents[2])
  assert len(source["train"]) == 16
  loader = pipeline.make_loader(
    source["train"],
    pipeline.PipelineConfig(
      batch_size=4, max_points=16384, num_epochs=1, shard_index=0, shard_count=1
    ),
  )
  batches = list(loader)
  assert len(batches) == 4
  assert all(b["points"].shape == (4, 16384, 4) and b["valid"].shape == (4, 16384) for b in batches)


def test_zero_return_frames_are_stored_and_flagged(tmp_path, monkeypatch):
  scan = synthetic.scan

  def blind_on_frame_3(town, pose, sensor, rng, dynamic, return_labels):
    points, labels = scan(town, pose, sensor, rng=rng, dynamic=dynamic, return_labels=True)
    if abs(pose[0] - blind_on_frame_3.pose_x) < 1e-9:
      return points[:0], type(labels)(
        *(getattr(labels, f)[:0] for f in labels.__dataclass_fields__)
      )
    return points, labels

  spec = st.WorldSpec(
    train_sessions=1, frames_per_session=6, far_frames=2, unlabeled_frames=2, clutter=False
  )
  town = synthetic.make_town(synthetic.TownConfig(), seed=0)
  x_min, y_min, x_max, y_max = town.bounds
  near = (x_min, y_min, x_max - 0.3 * (x_max - x_min), y_max)
  blind_on_frame_3.pose_x = synthetic.drive(
    town, 1000, 6, mount_height=synthetic.LIGHT.mount_height, region=near
  )[3, 0]
  monkeypatch.setattr(synthetic, "scan", blind_on_frame_3)
  b = st.builder(micro("micro_blind", spec), tmp_path)
  b.download_and_prepare()
  examples = {int(e["frame_id"]): e for e in b.as_data_source()["train"]}
  assert examples[3]["empty"] and examples[3]["num_points"] == 0
  assert examples[3]["points"].shape == (0, 4)
  assert not examples[2]["empty"]
  points, valid = pipeline.pad_or_subsample(examples[3]["points"], 64)
  assert not valid.any()


def test_bad_input(tmp_path, monkeypatch):
  with pytest.raises(ValueError, match="no config 'huge'"):
    st.builder("huge", tmp_path)
  with pytest.raises(ValueError, match="WorldSpec.sensor"):
    st.WorldSpec(sensor="VLP16")
  with pytest.raises(ValueError, match="WorldSpec.test_every"):
    st.WorldSpec(test_every=1)
  with pytest.raises(ValueError, match="WorldSpec.far_fraction"):
    st.WorldSpec(far_fraction=0.9)
  blocker = tmp_path / "a_file"
  blocker.write_text("not a directory")
  with pytest.raises(NotADirectoryError, match="not a directory"):
    st.builder("tiny", blocker / "data")
  monkeypatch.setattr(st.os, "access", lambda path, mode: False)  # root can write anywhere
  with pytest.raises(PermissionError, match="not writable"):
    st.builder("tiny", tmp_path / "data")
  monkeypatch.undo()
  with pytest.raises(FileNotFoundError, match="prepare synthetic_town/tiny first"):
    st.load_map(tmp_path / "empty", "tiny")


def test_registered_configs():
  assert {"tiny", "default"} <= set(st.CONFIGS)
  assert st.CONFIGS["default"].spec.sensor == "HDL64"
  default = st.CONFIGS["default"].spec
  frames = (
    default.train_sessions * default.frames_per_session
    + default.far_sessions * default.far_frames
    + default.unlabeled_sessions * default.unlabeled_frames
  )
  assert frames >= 5000  # "thousands of frames"
