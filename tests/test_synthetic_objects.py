"""The synthetic_objects TFDS builder: splits, classes, the object frame, determinism, bad input."""

import collections
import filecmp
import pathlib

import numpy as np
import pytest
import tensorflow_datasets as tfds

from slicetr_jax.data.synthetic import synthetic_objects as so

SPEC = so.ObjectSpec(train_per_class=3, test_per_class=2)
# Largest bounding-circle radius each class's ranges allow (synthetic_objects' builders), meters.
# A building's is its box's and its tower's together, up to 13.5 m (the box alone: 12.8 m).
RADIUS = {
  "car": 3.7,
  "pedestrian": 0.32,
  "light_pole": 0.15,
  "traffic_sign": 0.33,
  "tree": 4.9,
  "bush": 1.2,
  "wall": 7.6,
  "building": 13.6,
}


def micro(name="micro", spec=SPEC):
  return so.SyntheticObjectsConfig(name=name, description="test", spec=spec)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
  b = so.builder(micro(), tmp_path_factory.mktemp("tfds"))
  b.download_and_prepare()
  source = tfds.data_source("synthetic_objects/micro", data_dir=pathlib.Path(b.data_dir).parents[2])
  return b, {split: [source[split][i] for i in range(len(source[split]))] for split in source}


def test_classes():
  assert so.NUM_CLASSES == len(so.CLASSES) == len(set(so.CLASSES)) == 8
  assert set(RADIUS) == set(so.CLASSES)
  assert all(isinstance(c, str) for c in so.CLASSES)


def test_counts_per_split_and_class(built):
  b, examples = built
  assert b.info.features["label"].names == list(so.CLASSES)
  assert {split: len(exs) for split, exs in examples.items()} == {"train": 24, "test": 16}
  for split, per_class in (("train", 3), ("test", 2)):
    counts = collections.Counter(int(e["label"]) for e in examples[split])
    assert counts == {label: per_class for label in range(so.NUM_CLASSES)}


def test_features(built):
  _, examples = built
  for ex in examples["train"] + examples["test"]:
    points = ex["points"]
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
    assert ex["num_points"] == len(points) >= SPEC.min_points
    assert np.isfinite(points).all()
    assert 0 <= ex["label"] < so.NUM_CLASSES
    assert ((points[:, 3] >= 0) & (points[:, 3] <= 1)).all()  # intensity


def test_points_are_in_the_object_frame(built):
  """x, y about the footprint centre, within the object's size; z up from its base."""
  _, examples = built
  for ex in examples["train"] + examples["test"]:
    points, name = ex["points"], so.CLASSES[ex["label"]]
    radius = np.hypot(points[:, 0], points[:, 1])
    assert radius.max() <= RADIUS[name] + 0.1, name  # 0.1: range noise, rounding
    assert np.hypot(*points[:, :2].mean(axis=0)) <= RADIUS[name], name
    assert points[:, 2].min() >= -0.1, name  # nothing of the ground, nothing below it
  # Meters, not unit-normalized: a building's scan spans more than a few meters.
  building = [e for e in examples["train"] if so.CLASSES[e["label"]] == "building"]
  assert all(np.ptp(e["points"][:, :3], axis=0).max() > 4.0 for e in building)


def test_classes_differ_in_shape(built):
  """Bounding boxes separate classes: the task is learnable."""
  _, examples = built
  boxes = collections.defaultdict(list)
  for ex in examples["train"] + examples["test"]:
    p = ex["points"]
    boxes[so.CLASSES[ex["label"]]].append((np.ptp(p[:, 0]), np.ptp(p[:, 1]), p[:, 2].max()))
  boxes = {name: np.array(v) for name, v in boxes.items()}
  height = lambda name: boxes[name][:, 2]
  width = lambda name: np.hypot(boxes[name][:, 0], boxes[name][:, 1])
  assert height("light_pole").min() > height("bush").max() + 1.0
  assert height("light_pole").min() > height("car").max()
  assert width("light_pole").max() < width("bush").min()
  assert width("pedestrian").max() < width("car").min()
  assert height("wall").max() < height("building").min()


def test_train_and_test_instances_are_disjoint(built):
  _, examples = built
  ids = {split: {int(e["object_id"]) for e in exs} for split, exs in examples.items()}
  assert len(ids["train"]) == 24 and len(ids["test"]) == 16
  assert not ids["train"] & ids["test"]
  clouds = {split: {e["points"].tobytes() for e in exs} for split, exs in examples.items()}
  assert not clouds["train"] & clouds["test"]


def test_same_spec_same_bytes(built, tmp_path):
  b, _ = built
  again = so.builder(micro(), tmp_path)
  again.download_and_prepare()
  paths = sorted(pathlib.Path(b.data_dir).glob("*.array_record*"))
  assert len(paths) == 2
  for path in paths:
    assert filecmp.cmp(path, pathlib.Path(again.data_dir) / path.name, shallow=False), path.name


def test_too_few_points_are_redrawn_deterministically(monkeypatch):
  calls = []
  scan_object = so.scan_object

  def counting(*args):
    calls.append(1)
    return scan_object(*args)

  monkeypatch.setattr(so, "scan_object", counting)
  spec = so.ObjectSpec(train_per_class=1, test_per_class=1, min_points=150)
  first = list(so.generate(spec, "test"))
  assert len(calls) > so.NUM_CLASSES  # some views were redrawn ...
  assert len(first) == so.NUM_CLASSES  # ... and none dropped
  assert all(len(ex["points"]) >= 150 for _, ex in first)
  second = list(so.generate(spec, "test"))
  assert [k for k, _ in first] == [k for k, _ in second]
  for (_, a), (_, b) in zip(first, second):
    np.testing.assert_array_equal(a["points"], b["points"])


def test_redraws_are_bounded():
  spec = so.ObjectSpec(train_per_class=1, test_per_class=1, min_points=10**6, max_attempts=2)
  with pytest.raises(RuntimeError, match=r"train car #0 .* min_points = 1000000 .* all 2 "):
    next(so.generate(spec, "train"))


def test_bad_input(tmp_path):
  with pytest.raises(ValueError, match="no config 'huge'"):
    so.builder("huge", tmp_path)
  bad = [
    ({"sensor": "VLP16"}, "sensor"),
    ({"train_per_class": 0}, "train_per_class"),
    ({"test_per_class": 2.5}, "test_per_class"),
    ({"seed": -1}, "seed"),
    ({"min_points": 0}, "min_points"),
    ({"max_attempts": True}, "max_attempts"),
    ({"distance": (0.5, 10.0)}, "distance"),
    ({"distance": (8.0, 4.0)}, "distance"),
    ({"distance": (4.0, 500.0)}, "distance"),
    ({"distance": 10.0}, "distance"),
  ]
  for kwargs, field in bad:
    with pytest.raises(ValueError, match=f"ObjectSpec.{field}"):
      so.ObjectSpec(**kwargs)
  with pytest.raises(ValueError, match="no class 'boat'"):
    so.make_object("boat", np.random.default_rng(0))
  with pytest.raises(ValueError, match="label must be in"):
    so.make_object(8, np.random.default_rng(0))
  with pytest.raises(ValueError, match="no split 'validation'"):
    next(so.generate(SPEC, "validation"))


def test_make_object_stands_on_the_origin():
  for label in range(so.NUM_CLASSES):
    scene = so.make_object(label, np.random.default_rng(label))
    radius = scene.bounds[2]
    assert 0 < radius <= RADIUS[so.CLASSES[label]]
    tops = [p.bounding_cylinders()[3] for p in (scene.boxes, scene.cylinders, scene.ellipsoids)]
    assert np.concatenate(tops).max() > 0


def test_registered_configs(tmp_path):
  assert set(so.CONFIGS) == {"tiny", "default"}
  tiny, default = so.CONFIGS["tiny"].spec, so.CONFIGS["default"].spec
  assert (tiny.train_per_class, tiny.test_per_class) == (40, 10)
  assert (default.train_per_class, default.test_per_class) == (500, 100)
  assert so.builder("tiny", tmp_path).builder_config.name == "tiny"
