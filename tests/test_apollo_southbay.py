"""The apollo_southbay TFDS builder on tiny PCD fixtures, and the PCD reader it uses."""

import json
import math
import pathlib
import re

import numpy as np
import pytest
import tensorflow_datasets as tfds
from pypcd4 import Encoding, PointCloud
from scipy.spatial.transform import Rotation

import pcd_fixtures
from pcd_fixtures import ENCODINGS, save_pcd
from slicetr_jax import geometry
from slicetr_jax.data import builders
from slicetr_jax.data.real import apollo_southbay as aps
from slicetr_jax.data.real import pcd
from slicetr_jax.data.real.bad_input import BadInputError

S45 = math.sin(math.pi / 4)
# UTM-sized translations: float32 would keep only ~0.5 m of them.
T0 = np.array([587123.25, 4141567.75, 10.5])
ORIGIN = np.array([587000.0, 4142000.0, 0.0])  # T0 rounded to whole kilometers


def scan(seed: int, n: int = 80) -> np.ndarray:
  return pcd_fixtures.random_scan(seed, n, extent=40, max_intensity=255)


def pose_line(index, t, q, stamp=1507765412.05):
  return " ".join(str(v) for v in (index, stamp, *t, *q))


def session(directory: pathlib.Path, frames: dict, lines: list[str]) -> pathlib.Path:
  """Writes pcds/<i>.pcd (cycling the three encodings) and poses/gt_poses.txt."""
  pcd_fixtures.write_scans(directory / "pcds", frames, "{}.pcd")
  (directory / "poses").mkdir(parents=True, exist_ok=True)
  (directory / "poses" / "gt_poses.txt").write_text("\n".join(lines) + "\n")
  return directory


def yaw_q(yaw):
  return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def config(name, routes, **kwargs):
  return aps.ApolloSouthBayConfig(name=name, routes=routes, description="test", **kwargs)


def prepare(cfg, manual, data_dir, policy="strict"):
  return builders.prepare_manual(aps.builder(cfg, data_dir, bad_input=policy), manual)


# --- PCD reading ---------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_read_points_every_encoding(tmp_path, encoding):
  points = scan(1, 57)
  save_pcd(tmp_path / "a.pcd", points, encoding)
  got = pcd.read_points(tmp_path / "a.pcd")
  assert got.dtype == np.float32 and got.shape == (57, 4)
  np.testing.assert_allclose(got, points, atol=1e-4)  # ascii keeps 10 decimals


def test_read_points_other_fields_and_types(tmp_path):
  xyz = np.random.default_rng(2).normal(size=(20, 3))
  ring, i = np.arange(20, dtype=np.uint16), np.arange(20, dtype=np.uint8) * 10
  PointCloud.from_points(
    [xyz[:, 0], xyz[:, 1], xyz[:, 2], ring, i],
    ("x", "y", "z", "ring", "i"),
    (np.float64, np.float64, np.float64, np.uint16, np.uint8),
  ).save(tmp_path / "b.pcd", encoding=Encoding.BINARY_COMPRESSED)
  got = pcd.read_points(tmp_path / "b.pcd")
  np.testing.assert_allclose(got[:, :3], xyz, rtol=1e-6)
  np.testing.assert_array_equal(got[:, 3], i)  # 'i' counts as intensity; 'ring' is ignored
  PointCloud.from_xyz_points(xyz).save(tmp_path / "c.pcd", encoding=Encoding.ASCII)
  np.testing.assert_array_equal(pcd.read_points(tmp_path / "c.pcd")[:, 3], 0.0)


def test_read_points_errors_name_the_file(tmp_path):
  (tmp_path / "garbage.pcd").write_bytes(np.random.default_rng(0).bytes(300))
  with pytest.raises(ValueError, match=re.escape(str(tmp_path / "garbage.pcd"))):
    pcd.read_points(tmp_path / "garbage.pcd")
  save_pcd(tmp_path / "whole.pcd", scan(3, 10), Encoding.BINARY)
  (tmp_path / "short.pcd").write_bytes((tmp_path / "whole.pcd").read_bytes()[:-16])  # a row off
  with pytest.raises(ValueError, match="short.pcd.*header declares 10 points, the data holds 9"):
    pcd.read_points(tmp_path / "short.pcd")
  with pytest.raises(FileNotFoundError, match="nowhere.pcd"):
    pcd.read_points(tmp_path / "nowhere.pcd")


# --- conversions ---------------------------------------------------------------------------


def test_quaternion_hand_cases():
  # qz = sin 45°, qw = cos 45°: +90° about z, x -> y.
  np.testing.assert_allclose(
    aps.quaternion_to_matrix([0, 0, S45, S45]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12
  )
  # qx = sin 45°: +90° about x, y -> z.
  np.testing.assert_allclose(
    aps.quaternion_to_matrix([S45, 0, 0, S45]), [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12
  )
  np.testing.assert_allclose(aps.quaternion_to_matrix([0, 0, 0, 2.0]), np.eye(3))  # normalized
  matrix = np.eye(4)
  matrix[:3, :3] = aps.quaternion_to_matrix([0, 0, S45, S45])
  np.testing.assert_allclose(
    np.asarray(geometry.matrix_to_pose(matrix)), [0, 0, 0, 0, 0, np.pi / 2], atol=1e-6
  )


def test_quaternion_matches_scipy():
  q = np.random.default_rng(0).normal(size=(16, 4))
  np.testing.assert_allclose(
    aps.quaternion_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12
  )  # scipy: scalar last, Hamilton


# --- a clean build -------------------------------------------------------------------------


FRAMES = {
  # (route, kind, session) -> {index: (points, translation offset, yaw)}
  ("ColumbiaPark", "TrainData", "2018-10-03"): {
    1: (scan(10), 0.0, 0.0),
    2: (scan(11), 1.0, 0.5),
    3: (scan(12), 2.0, np.pi / 2),
  },
  ("ColumbiaPark", "TestData", "2018-10-11"): {
    1: (scan(20), 0.5, -0.3),
    7: (scan(21, 150), 1.5, 3.0),
  },
  ("SunnyvaleBigloop", "TestData", "2018-10-03"): {4: (scan(30, 60), 9.0, 1.0)},
}


@pytest.fixture(scope="module")
def manual(tmp_path_factory) -> pathlib.Path:
  """ColumbiaPark in the release's nesting (kind first), SunnyvaleBigloop route first."""
  root = tmp_path_factory.mktemp("apollo")
  for (route, kind, date), frames in FRAMES.items():
    where = root / kind / route / date if route == "ColumbiaPark" else root / route / kind / date
    session(
      where,
      {i: f[0] for i, f in frames.items()},
      [pose_line(i, T0 + [d, 2 * d, 0.1 * d], yaw_q(yaw)) for i, (_, d, yaw) in frames.items()],
    )
  # MapData is not read by default: a broken one must not matter.
  (root / "MapData" / "ColumbiaPark" / "2018-09-21" / "1" / "pcds").mkdir(parents=True)
  return root


@pytest.fixture(scope="module")
def built(manual, tmp_path_factory):
  b = prepare(
    config("two", ("ColumbiaPark", "SunnyvaleBigloop")), manual, tmp_path_factory.mktemp("tfds")
  )
  return b, b.as_data_source()


def test_counts_ids_and_points(built):
  _, source = built
  assert {k: len(v) for k, v in source.items()} == {"train": 3, "test": 3}
  got = {
    (split, int(e["sequence_id"]), int(e["frame_id"])): e
    for split, src in source.items()
    for e in src
  }
  # sequence_id = 1000 route + 100 split + session.
  assert set(got) == {
    ("train", 1000, 1),
    ("train", 1000, 2),
    ("train", 1000, 3),
    ("test", 1100, 1),
    ("test", 1100, 7),
    ("test", 5100, 4),
  }
  e = got[("test", 1100, 7)]
  np.testing.assert_allclose(
    e["points"], FRAMES["ColumbiaPark", "TestData", "2018-10-11"][7][0], atol=1e-4
  )
  assert e["points"].dtype == np.float32 and e["num_points"] == 150 and not e["empty"]


def test_poses_relative_to_the_origin(built):
  b, source = built
  np.testing.assert_array_equal(aps.world_origin(b), ORIGIN)
  for (route, kind, _), frames in FRAMES.items():
    split = {"TrainData": "train", "TestData": "test"}[kind]
    seq = aps.sequence_id(route, split, 0)
    for e in source[split]:
      if int(e["sequence_id"]) != seq:
        continue
      _, d, yaw = frames[int(e["frame_id"])]
      t = T0 + [d, 2 * d, 0.1 * d] - ORIGIN
      # Millimeters: the origin is subtracted before the float32 rounding.
      np.testing.assert_allclose(e["pose_matrix"][:3, 3], t, atol=1e-3)
      np.testing.assert_allclose(e["pose"][:3], t, atol=1e-3)
      np.testing.assert_allclose(
        e["pose"][3:], [0, 0, math.atan2(math.sin(yaw), math.cos(yaw))], atol=1e-5
      )
      np.testing.assert_allclose(e["pose_matrix"], geometry.pose_to_matrix(e["pose"]), atol=1e-3)


def test_clean_build_tally(built):
  b, _ = built
  tally = json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())
  assert tally["policy"] == "strict" and tally["counts"] == {}


def test_cli_named_config_and_data_source(manual, tmp_path, capsys):
  data_dir = tmp_path / "tfds"
  assert (
    aps.main([f"--manual_dir={manual}", "--config=SunnyvaleBigloop", f"--data_dir={data_dir}"]) == 0
  )
  out = capsys.readouterr().out
  assert "apollo_southbay/SunnyvaleBigloop" in out and "test 1" in out
  assert "bad input (policy 'strict'): none" in out
  source = tfds.data_source("apollo_southbay/SunnyvaleBigloop", split="test", data_dir=data_dir)
  assert len(source) == 1 and int(source[0]["frame_id"]) == 4


def test_configs():
  assert set(aps.CONFIGS) == set(aps.ROUTES) | {"all"}
  assert aps.CONFIGS["SunnyvaleBigloop"].split_routes() == {"test": ("SunnyvaleBigloop",)}
  assert aps.CONFIGS["all"].split_routes()["train"] == aps.ROUTES[:-1]
  with pytest.raises(ValueError, match="routes"):
    config("x", ("Nowhere",))
  with pytest.raises(ValueError, match="none of the splits"):
    config("x", ("SunnyvaleBigloop",), splits=("train",))


def test_map_split_and_layouts(tmp_path):
  # Route first, the route's case differing from ROUTES, and an explicit origin.
  base = tmp_path / "m" / "Highway237"
  session(base / "TrainData" / "d", {1: scan(1)}, [pose_line(1, T0, yaw_q(0))])
  session(base / "TestData" / "d", {1: scan(2)}, [pose_line(1, T0, yaw_q(0))])
  session(
    base / "MapData" / "2018-10-05" / "1",
    {5: scan(3), 6: scan(4)},
    [pose_line(5, T0, yaw_q(0)), pose_line(6, T0, yaw_q(0))],
  )
  b = prepare(
    config("map", ("HighWay237",), splits=("train", "test", "map"), origin=T0),
    tmp_path / "m",
    tmp_path / "tfds",
  )
  source = b.as_data_source()
  assert {k: len(v) for k, v in source.items()} == {"train": 1, "test": 1, "map": 2}
  assert {int(e["sequence_id"]) for e in source["map"]} == {2200}
  np.testing.assert_array_equal(source["map"][0]["pose_matrix"][:3, 3], 0.0)


# --- missing layout ------------------------------------------------------------------------


def test_missing_layout_names_the_path(manual, tmp_path):
  cfg = config("one", ("ColumbiaPark",))
  (tmp_path / "empty").mkdir()
  with pytest.raises(
    FileNotFoundError, match=re.escape(f"{tmp_path / 'empty'} does not exist or is empty")
  ):
    prepare(cfg, tmp_path / "empty", tmp_path / "tfds")
  with pytest.raises(
    FileNotFoundError, match=re.escape(str(tmp_path / "TrainData" / "ColumbiaPark"))
  ):
    prepare(cfg, tmp_path, tmp_path / "tfds")  # no route folders
  session(tmp_path / "TrainData" / "ColumbiaPark" / "d", {1: scan(1)}, [pose_line(1, T0, yaw_q(0))])
  with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "TestData"))):
    prepare(cfg, tmp_path, tmp_path / "tfds")  # no TestData
  test_dir = tmp_path / "TestData" / "ColumbiaPark"
  (test_dir / "d" / "pcds").mkdir(parents=True)
  with pytest.raises(
    FileNotFoundError, match=re.escape(str(test_dir / "d" / "poses" / "gt_poses.txt"))
  ):
    prepare(cfg, tmp_path, tmp_path / "tfds")
  (test_dir / "d" / "pcds").rmdir()
  with pytest.raises(FileNotFoundError, match="session folders under " + re.escape(str(test_dir))):
    prepare(cfg, tmp_path, tmp_path / "tfds")
  with pytest.raises(FileNotFoundError, match="nowhere"):
    prepare(cfg, tmp_path / "nowhere", tmp_path / "tfds")


# --- bad input -----------------------------------------------------------------------------


def bad_manual(root: pathlib.Path) -> pathlib.Path:
  """One ColumbiaPark with every kind of bad input; 2 train and 1 test frames survive."""
  nan_scan = scan(2)
  nan_scan[[3, 10, 40], 1] = np.nan
  train = session(
    root / "TrainData" / "ColumbiaPark" / "2018-10-03",
    {1: scan(1), 2: nan_scan, 4: scan(4), 5: scan(5), 6: scan(6)},
    [
      pose_line(1, T0, yaw_q(0)),
      pose_line(2, T0, yaw_q(0)),
      pose_line(3, T0, yaw_q(0)),  # 3: its PCD is garbage
      "5 1507765412.05 1.0 2.0 3.0 0 0 0",  # 8 fields
      pose_line(6, T0, yaw_q(0)),
      pose_line(6, T0, yaw_q(1)),  # twice
      pose_line(7, T0, yaw_q(0)),
      pose_line(8, T0, yaw_q(0)),
    ],
  )  # no PCDs
  (train / "pcds" / "3.pcd").write_bytes(np.random.default_rng(0).bytes(200))
  save_pcd(train / "pcds" / "x.pcd", scan(9))
  session(
    root / "TestData" / "ColumbiaPark" / "2018-10-11",
    {1: scan(11), 2: scan(12)},
    [pose_line(1, T0, yaw_q(0)), pose_line(2, T0, ("abc", 0, 0, 1))],
  )
  return root


def test_skip_leaves_out_and_counts(tmp_path):
  b = prepare(
    config("bad", ("ColumbiaPark",)), bad_manual(tmp_path / "m"), tmp_path / "tfds", policy="skip"
  )
  source = b.as_data_source()
  assert {k: len(v) for k, v in source.items()} == {"train": 2, "test": 1}
  frames = {int(e["frame_id"]): e for e in source["train"]}
  assert set(frames) == {1, 2} and frames[2]["num_points"] == 77  # 3 NaN rows dropped
  assert not np.isnan(frames[2]["points"]).any()
  tally = json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())
  assert tally["policy"] == "skip"
  assert tally["counts"] == {
    "nan_rows": 3,
    "unreadable_pcd": 1,
    "scan_without_pose": 1,
    "bad_pose_line": 2,
    "pose_without_scan": 2,
    "duplicate_pose": 1,
    "bad_frame_name": 1,
  }
  assert "frame 7, 8" in tally["examples"]["pose_without_scan"][0]


def single_problem(root: pathlib.Path, kind: str) -> str:
  """A one-frame ColumbiaPark (train and test) with one problem; returns where it is."""
  train = root / "TrainData" / "ColumbiaPark" / "d"
  session(root / "TestData" / "ColumbiaPark" / "d", {1: scan(1)}, [pose_line(1, T0, yaw_q(0))])
  points, lines = {1: scan(2)}, [pose_line(1, T0, yaw_q(0))]
  poses = train / "poses" / "gt_poses.txt"
  where = {
    "scan_without_pose": train / "pcds" / "2.pcd",
    "pose_without_scan": f"{poses}:2",
    "bad_pose_line": f"{poses}:2",
    "duplicate_pose": f"{poses}:2",
    "bad_frame_name": train / "pcds" / "first.pcd",
    "unreadable_pcd": train / "pcds" / "1.pcd",
    "nan_rows": train / "pcds" / "1.pcd",
  }[kind]
  if kind == "scan_without_pose":
    points[2] = scan(3)
  elif kind == "pose_without_scan":
    lines.append(pose_line(9, T0, yaw_q(0)))
  elif kind == "bad_pose_line":
    lines.append("2 1507765412.05 1.0 2.0 3.0 0 0 0 1 extra")
  elif kind == "duplicate_pose":
    lines.append(pose_line(1, T0, yaw_q(0)))
  elif kind == "nan_rows":
    points[1][5, 0] = np.nan
  session(train, points, lines)
  if kind == "bad_frame_name":
    save_pcd(train / "pcds" / "first.pcd", scan(4))
  elif kind == "unreadable_pcd":
    (train / "pcds" / "1.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n\x00\xff garbage")
  return str(where)


@pytest.mark.parametrize("kind", pcd_fixtures.BAD_INPUT_KINDS)
def test_strict_raises_naming_the_place(tmp_path, kind):
  where = single_problem(tmp_path / "m", kind)
  with pytest.raises(BadInputError, match=re.escape(where) + r"\b"):
    prepare(config("one", ("ColumbiaPark",)), tmp_path / "m", tmp_path / "tfds")


def test_eval_reports_table3_per_route(built, tmp_path):
  from slicetr_jax import tasks
  from slicetr_jax.data import datasets
  from slicetr_jax.evaluation import report

  b, source = built
  test = source["test"]
  poses = np.stack([e["pose"] for e in test]).astype(np.float64)
  ids = np.array([e["sequence_id"] for e in test])
  pred = poses.copy()
  pred[:, 0] += np.where(ids // 1000 == 1, 1.0, 3.0)  # ColumbiaPark off by 1 m, Sunnyvale 3 m
  result = {
    "prediction": pred,
    "pose": poses,
    "sequence_id": ids,
    "frame_id": np.array([e["frame_id"] for e in test]),
  }
  localize = tasks.get("localize")
  scores = localize.score(result, groups=datasets.report_groups(b))
  rows = scores["per_sequence"]
  assert list(rows) == ["ColumbiaPark", "SunnyvaleBigloop", "average"]
  assert rows["ColumbiaPark"]["rmse_x_m"] == pytest.approx(1.0, abs=1e-4)
  assert rows["SunnyvaleBigloop"]["rmse_x_m"] == pytest.approx(3.0, abs=1e-4)
  assert rows["average"]["rmse_x_m"] == pytest.approx(2.0, abs=1e-4)
  text = report.write(
    tmp_path,
    task=localize,
    result=result,
    scores=scores,
    header={"dataset": "apollo_southbay/two", "split": "test"},
  ).read_text()
  assert "| ColumbiaPark |" in text and "| SunnyvaleBigloop |" in text and "| average |" in text
