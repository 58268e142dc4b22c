"""Tests of the kitti_odometry TFDS builder, on the real fixture and on tiny fabricated ones."""

import json
import pathlib

import numpy as np
import pytest
import tensorflow_datasets as tfds

from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input, kitti, kitti_odometry

# A fabricated Velodyne -> cam0 calibration: a 90 degree turn about z plus an offset.
_TR = np.array(
  [[0.0, -1.0, 0.0, 0.1], [1.0, 0.0, 0.0, 0.2], [0.0, 0.0, 1.0, 0.3], [0.0, 0.0, 0.0, 1.0]]
)


def _cam_translation(frame: int) -> np.ndarray:
  """The cam0 position of fabricated frame ``frame``: pure translations, no rotation."""
  return np.array([1.0 * frame, 0.5, 2.0 * frame])


def _write_sequence(
  root: pathlib.Path, seq: str, scans: dict[int, np.ndarray | bytes], num_poses: int
) -> None:
  """Writes sequences/seq/{velodyne/*.bin, calib.txt} and poses/seq.txt under ``root``."""
  velodyne = root / "sequences" / seq / "velodyne"
  velodyne.mkdir(parents=True)
  for frame, scan in scans.items():
    path = velodyne / f"{frame:06d}.bin"
    if isinstance(scan, bytes):
      path.write_bytes(scan)
    else:
      np.asarray(scan, "<f4").tofile(path)
  calib = root / "sequences" / seq / "calib.txt"
  calib.write_text(
    "P0: " + " ".join(["0"] * 12) + "\nTr: " + " ".join(f"{v:.12e}" for v in _TR[:3].ravel()) + "\n"
  )
  (root / "poses").mkdir(exist_ok=True)
  lines = []
  for frame in range(num_poses):
    pose = np.eye(4)[:3]
    pose[:, 3] = _cam_translation(frame)
    lines.append(" ".join(f"{v:.6e}" for v in pose.ravel()))
  (root / "poses" / f"{seq}.txt").write_text("\n".join(lines) + "\n")


def _scan(n: int, seed: int) -> np.ndarray:
  return np.random.default_rng(seed).normal(size=(n, 4)).astype(np.float32)


def _config(**splits) -> kitti_odometry.KittiOdometryConfig:
  return kitti_odometry.KittiOdometryConfig(name="custom", splits=splits)


def _prepare(manual_dir, data_dir, config="seq00", policy="strict"):
  b = kitti_odometry.builder(config, data_dir, bad_input=policy)
  return builders.prepare_manual(b, manual_dir)


def _read(b, split: str) -> list[dict]:
  source = b.as_data_source()[split]
  return sorted(
    (source[i] for i in range(len(source))),
    key=lambda e: (int(e["sequence_id"]), int(e["frame_id"])),
  )


# The real fixture: 4 scans of sequence 00, all 4,541 poses.


@pytest.fixture(scope="module")
def real_skip(kitti_dir, tmp_path_factory):
  data_dir = tmp_path_factory.mktemp("kitti_real")
  b = _prepare(kitti_dir, data_dir, policy="skip")
  return b, data_dir


def test_real_strict_raises_on_poses_without_scans(kitti_dir, tmp_path):
  b = kitti_odometry.builder("seq00", tmp_path)
  with pytest.raises(bad_input.BadInputError, match=r"4537 of 4541 poses have no scan") as e:
    builders.prepare_manual(b, kitti_dir)
  # manual_dir is resolved (the data folder may be reached through a symlink).
  assert str((kitti_dir / "poses" / "00.txt").resolve()) in str(e.value)
  assert "frames 2, 3, 4 and 4534 more" in str(e.value)


def test_real_skip_builds_four_frames(real_skip, kitti_dir):
  b, data_dir = real_skip
  source = tfds.data_source("kitti_odometry/seq00", split="train", data_dir=str(data_dir))
  examples = {int(source[i]["frame_id"]): source[i] for i in range(len(source))}
  assert sorted(examples) == [0, 1, 5, 15]
  assert bad_input.read(b.data_dir)["counts"] == {"pose_without_scan": 4537}
  for frame, ex in examples.items():
    expected = kitti.read_velodyne_bin(kitti_dir / "sequences/00/velodyne" / f"{frame:06d}.bin")
    np.testing.assert_array_equal(ex["points"], expected)
    assert ex["num_points"] == len(expected) and not ex["empty"]
    assert ex["sequence_id"] == 0


def test_real_pose_matches_hand_computation(real_skip, kitti_dir):
  b, _ = real_skip
  frame5 = next(e for e in _read(b, "train") if e["frame_id"] == 5)
  # Independent of the library: parse the text files with numpy, float64.
  tr_line = next(
    line
    for line in (kitti_dir / "sequences/00/calib.txt").read_text().splitlines()
    if line.startswith("Tr:")
  )
  tr = np.vstack([np.array(tr_line.split()[1:], float).reshape(3, 4), [0, 0, 0, 1]])
  p5 = np.vstack([np.loadtxt(kitti_dir / "poses/00.txt")[5].reshape(3, 4), [0, 0, 0, 1]])
  expected = np.linalg.inv(tr) @ p5 @ tr
  np.testing.assert_allclose(frame5["pose_matrix"], expected, atol=1e-4)
  rot = expected[:3, :3]
  rpy = [np.arctan2(rot[2, 1], rot[2, 2]), -np.arcsin(rot[2, 0]), np.arctan2(rot[1, 0], rot[0, 0])]
  np.testing.assert_allclose(frame5["pose"], np.r_[expected[:3, 3], rpy], atol=1e-4)
  assert frame5["pose"][0] > 2.0  # the car drives forward, along the Velodyne's x


# Fabricated fixtures.


def test_configs_map_splits_to_sequences():
  configs = kitti_odometry.CONFIGS
  assert configs["default"].splits == {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07"),
    "test": ("08", "09", "10"),
  }
  assert configs["per_sequence"].splits == {f"seq_{i:02d}": (f"{i:02d}",) for i in range(11)}
  assert configs["seq00"].splits == {"train": ("00",)}
  assert _config(train=(0, "1")).splits == {"train": ("00", "01")}


@pytest.mark.parametrize(
  "splits, match",
  [
    ({"test": ("11",)}, "11, which have no ground-truth poses"),
    ({"train": ("00", "21")}, "21, which have no ground-truth poses"),
    ({"train": ("22",)}, "no sequence 22"),
    ({"train": ("00", "0")}, "twice"),
    ({"train": ()}, "no sequences"),
    ({"train": "00"}, "must list sequences"),
    ({"train/x": ("00",)}, "not an identifier"),
  ],
)
def test_bad_configs_raise(splits, match):
  with pytest.raises(ValueError, match=match):
    kitti_odometry.KittiOdometryConfig(name="custom", splits=splits)


def test_two_splits_counts_and_poses(tmp_path):
  manual = tmp_path / "dataset"
  scans00 = {0: _scan(5, 0), 1: _scan(3, 1), 2: _scan(4, 2)}
  _write_sequence(manual, "00", scans00, num_poses=3)
  _write_sequence(manual, "01", {0: _scan(2, 3), 1: b""}, num_poses=2)  # frame 1 is empty
  b = _prepare(manual, tmp_path / "data", _config(train=("00",), test=("01",)))
  assert {k: v.num_examples for k, v in b.info.splits.items()} == {"train": 3, "test": 2}
  train, test = _read(b, "train"), _read(b, "test")
  assert [(e["sequence_id"], e["frame_id"]) for e in train] == [(0, 0), (0, 1), (0, 2)]
  assert [(e["sequence_id"], e["frame_id"]) for e in test] == [(1, 0), (1, 1)]
  for ex in train:
    frame = int(ex["frame_id"])
    np.testing.assert_array_equal(ex["points"], scans00[frame])
    # inv(Tr) @ [I | t] @ Tr = [I | R^T t] with R = Rz(90 deg): R^T (a, b, c) = (b, -a, c).
    a, b_, c = _cam_translation(frame)
    expected = np.eye(4)
    expected[:3, 3] = [b_, -a, c]
    np.testing.assert_allclose(ex["pose_matrix"], expected, atol=1e-6)
    np.testing.assert_allclose(ex["pose"], [b_, -a, c, 0, 0, 0], atol=1e-6)
  assert test[1]["empty"] and test[1]["num_points"] == 0 and test[1]["points"].shape == (0, 4)
  tally = json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())
  assert tally["policy"] == "strict" and tally["counts"] == {}
  assert tally["split_sizes"] == {"train": 3, "test": 2}


def test_truncated_scan(tmp_path):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(3, 0), 1: _scan(3, 1).tobytes()[:-5]}, num_poses=2)
  bad = manual / "sequences/00/velodyne/000001.bin"
  with pytest.raises(bad_input.BadInputError, match="multiple of 16") as e:
    _prepare(manual, tmp_path / "strict")
  assert str(bad) in str(e.value)
  b = _prepare(manual, tmp_path / "skip", policy="skip")
  assert [int(e["frame_id"]) for e in _read(b, "train")] == [0]
  assert bad_input.read(b.data_dir)["counts"] == {"truncated_scan": 1}


def test_nan_rows(tmp_path):
  manual = tmp_path / "dataset"
  scan = _scan(6, 0)
  scan[1, 2] = np.nan
  scan[4, 0] = np.nan
  _write_sequence(manual, "00", {0: scan, 1: _scan(2, 1)}, num_poses=2)
  with pytest.raises(bad_input.BadInputError, match="2 of 6 rows hold NaN") as e:
    _prepare(manual, tmp_path / "strict")
  assert str(manual / "sequences/00/velodyne/000000.bin") in str(e.value)
  b = _prepare(manual, tmp_path / "skip", policy="skip")
  frame0 = _read(b, "train")[0]
  np.testing.assert_array_equal(frame0["points"], scan[[0, 2, 3, 5]])
  assert frame0["num_points"] == 4
  assert bad_input.read(b.data_dir)["counts"] == {"nan_rows": 2}


def test_scan_without_pose(tmp_path):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 1: _scan(2, 1), 2: _scan(2, 2)}, num_poses=2)
  with pytest.raises(bad_input.BadInputError, match="frame 2 has no pose") as e:
    _prepare(manual, tmp_path / "strict")
  assert str(manual / "sequences/00/velodyne/000002.bin") in str(e.value)
  assert f"{manual / 'poses/00.txt'} has 2 lines" in str(e.value)
  b = _prepare(manual, tmp_path / "skip", policy="skip")
  assert [int(e["frame_id"]) for e in _read(b, "train")] == [0, 1]
  assert bad_input.read(b.data_dir)["counts"] == {"scan_without_pose": 1}


def test_pose_without_scan(tmp_path):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 2: _scan(2, 2)}, num_poses=5)
  with pytest.raises(
    bad_input.BadInputError, match=r"3 of 5 poses have no scan .* \(frames 1, 3, 4\)"
  ) as e:
    _prepare(manual, tmp_path / "strict")
  assert str(manual / "poses/00.txt") in str(e.value)
  b = _prepare(manual, tmp_path / "skip", policy="skip")
  assert [int(e["frame_id"]) for e in _read(b, "train")] == [0, 2]
  assert bad_input.read(b.data_dir)["counts"] == {"pose_without_scan": 3}


def test_odd_scan_names(tmp_path):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 1: _scan(2, 1)}, num_poses=2)
  _scan(2, 5).tofile(manual / "sequences/00/velodyne/1.bin")  # frame 1 again
  _scan(2, 6).tofile(manual / "sequences/00/velodyne/extra.bin")
  with pytest.raises(
    bad_input.BadInputError, match=r"/1\.bin: a second scan of frame 1, beside 000001\.bin"
  ):
    _prepare(manual, tmp_path / "strict")
  b = _prepare(manual, tmp_path / "skip", policy="skip")
  assert len(_read(b, "train")) == 2
  assert bad_input.read(b.data_dir)["counts"] == {"bad_scan_name": 1, "duplicate_scan": 1}


@pytest.mark.parametrize("policy", ["strict", "skip"])
def test_bad_poses_line_is_an_error_under_both_policies(tmp_path, policy):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 1: _scan(2, 1)}, num_poses=2)
  poses = manual / "poses/00.txt"
  lines = poses.read_text().splitlines()
  poses.write_text(lines[0] + "\n" + lines[1].rsplit(" ", 1)[0] + "\n")  # 11 numbers
  with pytest.raises(ValueError, match=f"{poses}:2: found 11 values"):
    _prepare(manual, tmp_path / "data", policy=policy)


@pytest.mark.parametrize(
  "missing",
  ["sequences/00/calib.txt", "sequences/00/velodyne", "poses/00.txt", "sequences", "poses"],
)
def test_missing_layout_names_the_path(tmp_path, missing):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0)}, num_poses=1)
  path = manual / missing
  if path.is_dir():
    for child in sorted(path.rglob("*"), reverse=True):
      child.unlink() if child.is_file() else child.rmdir()
    path.rmdir()
  else:
    path.unlink()
  with pytest.raises(FileNotFoundError, match=f"missing {path} "):
    _prepare(manual, tmp_path / "data", policy="skip")


def test_missing_sequence_of_the_default_config(tmp_path):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0)}, num_poses=1)
  with pytest.raises(FileNotFoundError, match=f"missing {manual / 'sequences' / '01'} "):
    _prepare(manual, tmp_path / "data", "default")


def test_missing_manual_dir(tmp_path):
  with pytest.raises(FileNotFoundError, match=str(tmp_path / "nowhere")):
    _prepare(tmp_path / "nowhere", tmp_path / "data")
  # An empty one: TFDS's own check raises an AssertionError, which the CLI would not catch.
  (tmp_path / "empty").mkdir()
  with pytest.raises(FileNotFoundError, match=f"missing {tmp_path / 'empty' / 'sequences'} "):
    _prepare(tmp_path / "empty", tmp_path / "data")


def test_bad_policy_and_config():
  with pytest.raises(ValueError, match="'strict', 'skip'"):
    kitti_odometry.builder("seq00", bad_input="lenient")
  with pytest.raises(ValueError, match="no config 'seq99'"):
    kitti_odometry.builder("seq99")


def test_main_prints_sizes_and_tally(tmp_path, capsys):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 2: _scan(2, 2)}, num_poses=3)
  assert (
    kitti_odometry.main(
      [
        f"--manual_dir={manual}",
        "--config=seq00",
        f"--data_dir={tmp_path / 'data'}",
        "--bad_input=skip",
      ]
    )
    == 0
  )
  out = capsys.readouterr().out
  assert "kitti_odometry/seq00 is in" in out and "train 2" in out
  assert "bad input (policy 'skip'): 1 pose_without_scan" in out


def test_main_reports_bad_input_without_a_traceback(tmp_path, capsys):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 2: _scan(2, 2)}, num_poses=3)
  assert (
    kitti_odometry.main(
      [f"--manual_dir={manual}", "--config=seq00", f"--data_dir={tmp_path / 'data'}"]
    )
    == 1
  )
  assert "1 of 3 poses have no scan" in capsys.readouterr().err


def test_non_finite_pose_line(tmp_path):
  # float() takes 'nan': the pose must not be stored as a NaN label.
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0), 1: _scan(2, 1), 2: _scan(2, 2)}, num_poses=3)
  poses = manual / "poses/00.txt"
  lines = poses.read_text().splitlines()
  lines[1] = "nan " + lines[1].split(" ", 1)[1]
  poses.write_text("\n".join(lines) + "\n")
  with pytest.raises(bad_input.BadInputError, match=f"{poses}:2: .*NaN or inf"):
    _prepare(manual, tmp_path / "strict")
  b = _prepare(manual, tmp_path / "skip", policy="skip")
  assert [int(e["frame_id"]) for e in _read(b, "train")] == [0, 2]
  assert all(np.isfinite(e["pose"]).all() for e in _read(b, "train"))
  assert bad_input.read(b.data_dir)["counts"] == {"bad_pose_line": 1}


@pytest.mark.parametrize("name", ["poses/00.txt", "sequences/00/calib.txt"])
def test_text_file_not_utf8_is_named(tmp_path, name):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0)}, num_poses=1)
  path = manual / name
  path.write_bytes(path.read_bytes() + "# \xb0\n".encode("latin-1"))
  with pytest.raises(ValueError, match=f"{path}: not UTF-8 text"):
    _prepare(manual, tmp_path / "data")


def test_non_finite_tr_is_an_error(tmp_path):
  manual = tmp_path / "dataset"
  _write_sequence(manual, "00", {0: _scan(2, 0)}, num_poses=1)
  calib = manual / "sequences/00/calib.txt"
  calib.write_text("Tr: nan " + " ".join(["0"] * 11) + "\n")
  with pytest.raises(ValueError, match=f"{calib}: 'Tr' holds NaN or inf"):
    _prepare(manual, tmp_path / "data", policy="skip")
