"""The perth_wa TFDS builder on tiny PCD fixtures: layouts, degrees, column mapping, bad input."""

import json
import math
import pathlib
import re

import jax
import numpy as np
import pytest
import tensorflow_datasets as tfds

import pcd_fixtures
from pcd_fixtures import save_pcd
from slicetr_jax import geometry
from slicetr_jax.data import builders
from slicetr_jax.data.real import perth_wa as pwa
from slicetr_jax.data.real.bad_input import BadInputError

# A UTM-sized Perth position (zone 50): float32 would keep only ~0.5 m of it.
T0 = np.array([391234.5, 6466789.25, 20.0])
ORIGIN = np.array([391000.0, 6467000.0, 0.0])


def scan(seed: int, n: int = 60) -> np.ndarray:
  return pcd_fixtures.random_scan(seed, n, extent=30, max_intensity=1)


def write_scans(directory: pathlib.Path, frames: dict, name="{:06d}.pcd") -> None:
  pcd_fixtures.write_scans(directory, frames, name)


def config(name="test", **kwargs):
  return pwa.PerthWAConfig(name=name, description="test", **kwargs)


def prepare(cfg, manual, data_dir, policy="strict"):
  return builders.prepare_manual(pwa.builder(cfg, data_dir, bad_input=policy), manual)


# frame -> (points, translation offset, roll, pitch, yaw in degrees)
TRAIN = {
  0: (scan(0), 0.0, 0.0, 0.0, 0.0),
  1: (scan(1), 1.0, 10.0, -5.0, 90.0),
  2: (scan(2, 120), 2.0, 0.0, 0.0, 180.0),
}
TEST = {100: (scan(3), 0.5, -3.0, 2.0, -45.0), 105: (scan(4), 7.0, 0.0, 0.0, 270.0)}


def t_of(d):
  return T0 + [d, -d, 0.1 * d]


@pytest.fixture(scope="module")
def manual(tmp_path_factory) -> pathlib.Path:
  """The default layout: train/pcds + poses.txt (whitespace, no header), test/frames +
  poses.csv (a header, commas)."""
  root = tmp_path_factory.mktemp("perth")
  write_scans(root / "train" / "pcds", {f: v[0] for f, v in TRAIN.items()})
  (root / "train" / "poses.txt").write_text(
    "".join(
      f"{f} {' '.join(map(str, t_of(d)))} {r} {p} {y}\n" for f, (_, d, r, p, y) in TRAIN.items()
    )
  )
  write_scans(root / "test" / "frames", {f: v[0] for f, v in TEST.items()})
  (root / "test" / "poses.csv").write_text(
    "frame,x,y,z,roll,pitch,yaw\n"
    + "".join(
      f"{f},{','.join(map(str, t_of(d)))},{r},{p},{y}\n" for f, (_, d, r, p, y) in TEST.items()
    )
  )
  return root


@pytest.fixture(scope="module")
def built(manual, tmp_path_factory):
  b = prepare("default", manual, tmp_path_factory.mktemp("tfds"))
  return b, b.as_data_source()


def test_counts_ids_points(built):
  _, source = built
  assert {k: len(v) for k, v in source.items()} == {"train": 3, "test": 2}
  got = {(int(e["sequence_id"]), int(e["frame_id"])): e for src in source.values() for e in src}
  assert set(got) == {(0, 0), (0, 1), (0, 2), (1, 100), (1, 105)}
  e = got[(0, 2)]
  assert e["num_points"] == 120 and not e["empty"] and e["points"].dtype == np.float32
  np.testing.assert_allclose(e["points"], TRAIN[2][0], atol=1e-4)


def test_degrees_to_pose(built):
  b, source = built
  np.testing.assert_array_equal(pwa.world_origin(b), ORIGIN)
  for split, table in (("train", TRAIN), ("test", TEST)):
    for e in source[split]:
      _, d, roll, pitch, yaw = table[int(e["frame_id"])]
      np.testing.assert_allclose(e["pose"][:3], t_of(d) - ORIGIN, atol=1e-3)
      error = e["pose"][3:] - np.radians([roll, pitch, yaw])
      np.testing.assert_allclose(np.angle(np.exp(1j * error)), 0.0, atol=1e-5)  # modulo 2 pi
      np.testing.assert_allclose(e["pose_matrix"], geometry.pose_to_matrix(e["pose"]), atol=1e-3)
  # A hand case: yaw 90° maps the sensor's x axis onto the world's y.
  e = next(e for e in source["train"] if int(e["frame_id"]) == 1)
  rotation = np.asarray(geometry.euler_to_matrix([0.0, 0.0, math.pi / 2]))
  np.testing.assert_allclose(rotation @ [1, 0, 0], [0, 1, 0], atol=1e-6)
  assert abs(e["pose"][5] - math.pi / 2) < 1e-5


def test_clean_tally_and_data_source_by_name(built):
  b, _ = built
  assert json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())["counts"] == {}
  source = tfds.data_source("perth_wa/default", split="test", data_dir=b.data_dir_root)
  assert len(source) == 2


def test_custom_layout_and_named_columns(tmp_path):
  """Other folders, a CSV with a header in another order with an extra column, radians,
  zero-padded frame numbers in a file-name column, only the test split."""
  root = tmp_path / "m"
  write_scans(root / "Test" / "clouds", {7: scan(7), 8: scan(8)}, name="scan_{:04d}.xyz.pcd")
  (root / "Test" / "gt.csv").write_text(
    "# exported by someone\n"
    "stamp, Yaw, Pitch, Roll, tz, ty, tx, file\n"
    "1.0, 0.5, 0.0, 0.0, 3, 2, 1, clouds/0007.xyz.pcd\n"
    "2.0, -1.0, 0.1, 0.2, 6, 5, 4, 0008.xyz.pcd\n"
  )
  cfg = config(
    "custom",
    test_dir="Test",
    frames_subdir="clouds",
    frame_ext=".xyz.pcd",
    poses_file="gt.csv",
    angles_in="rad",
    splits=("test",),
    origin=(0, 0, 0),
    pose_columns={
      "frame": "file",
      "x": "TX",
      "y": "ty",
      "z": "tz",
      "roll": "roll",
      "pitch": "pitch",
      "yaw": "yaw",
    },
  )
  # Files named scan_0007.xyz.pcd: not integers, so this layout needs plain names.
  with pytest.raises(BadInputError, match="scan_0007.xyz.pcd"):
    prepare(cfg, root, tmp_path / "tfds")
  for path in (root / "Test" / "clouds").iterdir():
    path.rename(path.with_name(path.name.removeprefix("scan_")))
  source = prepare(cfg, root, tmp_path / "tfds").as_data_source()
  assert list(source) == ["test"]
  got = {int(e["frame_id"]): e["pose"] for e in source["test"]}
  np.testing.assert_allclose(got[7], [1, 2, 3, 0, 0, 0.5], atol=1e-6)
  np.testing.assert_allclose(got[8], [4, 5, 6, 0.2, 0.1, -1.0], atol=1e-6)


def test_index_columns_without_header(tmp_path):
  root = tmp_path / "m"
  write_scans(root / "a" / "pcds", {3: scan(3)})
  (root / "a" / "poses.txt").write_text("0.25,3,90,0,0,30,20,10\n")  # stamp,frame,yaw,..,x
  cfg = config(
    "idx",
    train_dir="a",
    splits=("train",),
    delimiter=",",
    has_header=False,
    origin=(0, 0, 0),
    pose_columns={"frame": 1, "x": 7, "y": 6, "z": 5, "roll": 4, "pitch": 3, "yaw": 2},
  )
  (e,) = list(prepare(cfg, root, tmp_path / "tfds").as_data_source()["train"])
  np.testing.assert_allclose(e["pose"], [10, 20, 30, 0, 0, math.pi / 2], atol=1e-6)


def test_config_validation():
  with pytest.raises(ValueError, match="angles_in"):
    config(angles_in="grad")
  with pytest.raises(ValueError, match="pose_columns"):
    config(pose_columns={"frame": 0, "x": 1})
  with pytest.raises(ValueError, match="pose_columns\\['yaw'\\]"):
    config(pose_columns={**pwa.DEFAULT_COLUMNS, "yaw": -1})
  with pytest.raises(ValueError, match="splits"):
    config(splits=("unlabeled",))
  with pytest.raises(ValueError, match="has no config"):
    pwa.builder("nope")


def test_layout_errors_name_the_path(tmp_path):
  root = tmp_path / "m"
  root.mkdir()
  with pytest.raises(FileNotFoundError, match=re.escape(f"{root} does not exist or is empty")):
    prepare("default", root, tmp_path / "tfds")
  (root / "README").write_text("nothing here yet")
  with pytest.raises(FileNotFoundError, match=re.escape(str(root / "train"))):
    prepare("default", root, tmp_path / "tfds")
  (root / "train").mkdir()
  with pytest.raises(
    FileNotFoundError, match=re.escape(f"{root / 'train' / 'pcds'} or {root / 'train' / 'frames'}")
  ):
    prepare("default", root, tmp_path / "tfds")
  write_scans(root / "train" / "pcds", {0: scan(0)})
  with pytest.raises(FileNotFoundError, match=re.escape(str(root / "train" / "poses.csv"))):
    prepare("default", root, tmp_path / "tfds")
  (root / "train" / "poses.txt").write_text("0 1 2 3 0 0 0\n")
  with pytest.raises(FileNotFoundError, match=re.escape(str(root / "test"))):
    prepare("default", root, tmp_path / "tfds")
  # A poses file that does not fit the config is a config error whatever the policy.
  named = config("named", splits=("train",), pose_columns={**pwa.DEFAULT_COLUMNS, "x": "x"})
  with pytest.raises(ValueError, match="no header line"):
    prepare(named, root, tmp_path / "tfds", policy="skip")
  (root / "train" / "poses.txt").write_text("frame tx y z roll pitch yaw\n0 1 2 3 0 0 0\n")
  with pytest.raises(
    ValueError, match=re.escape(f"{root / 'train' / 'poses.txt'}:1: no column 'x'")
  ):
    prepare(named, root, tmp_path / "tfds", policy="skip")


def bad_manual(root: pathlib.Path) -> pathlib.Path:
  """Every kind of bad input; train keeps frames 0 and 1, test frame 10."""
  nan_scan = scan(1)
  nan_scan[[0, 7], 2] = np.nan
  write_scans(
    root / "train" / "pcds",
    {0: scan(0), 1: nan_scan, 2: scan(2), 3: scan(3), 4: scan(4), 5: scan(5)},
  )
  (root / "train" / "pcds" / "000002.pcd").write_bytes(b"\x00garbage\xff" * 20)
  save_pcd(root / "train" / "pcds" / "frame_a.pcd", scan(9))
  (root / "train" / "poses.txt").write_text(
    "0 1 2 3 0 0 0\n"
    "1 1 2 3 0 0 10\n"
    "2 1 2 3 0 0 0\n"  # its scan is garbage
    "4 1 2 3 0 0\n"  # 6 fields
    "5 1 2 3 0 0 0\n"
    "5 1 2 3 0 0 5\n"  # twice
    "9 1 2 3 0 0 0\n"
  )  # no scan; frame 3 has no pose
  write_scans(root / "test" / "pcds", {10: scan(10), 11: scan(11)})
  (root / "test" / "poses.txt").write_text("10 1 2 3 0 0 0\n11 1 2 nan 0 0 0\n12 1 2 3 0 0 0\n")
  return root


def test_skip_leaves_out_and_counts(tmp_path):
  b = prepare("default", bad_manual(tmp_path / "m"), tmp_path / "tfds", policy="skip")
  source = b.as_data_source()
  assert {k: len(v) for k, v in source.items()} == {"train": 2, "test": 1}
  frames = {int(e["frame_id"]): e for e in source["train"]}
  assert set(frames) == {0, 1} and frames[1]["num_points"] == 58
  tally = json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())
  assert tally["policy"] == "skip"
  assert tally["counts"] == {
    "nan_rows": 2,
    "unreadable_pcd": 1,
    "scan_without_pose": 1,
    "bad_pose_line": 2,
    "pose_without_scan": 2,
    "duplicate_pose": 1,
    "bad_frame_name": 1,
  }


def test_cli(tmp_path, capsys):
  bad_manual(tmp_path / "m")
  assert (
    pwa.main(
      [f"--manual_dir={tmp_path / 'm'}", f"--data_dir={tmp_path / 'tfds'}", "--bad_input=skip"]
    )
    == 0
  )
  out = capsys.readouterr().out
  assert "perth_wa/default" in out and "train 2" in out and "test 1" in out
  assert "bad input (policy 'skip'): 1 bad_frame_name, 2 bad_pose_line" in out
  assert pwa.main([f"--manual_dir={tmp_path / 'm'}", f"--data_dir={tmp_path / 'strict'}"]) == 1
  assert re.search(r"error: perth_wa: .*poses\.txt:4: 6 fields", capsys.readouterr().err)
  with pytest.raises(SystemExit):
    pwa.main([])  # --manual_dir is required


def test_a_split_left_empty_is_an_error(tmp_path):
  single_problem(tmp_path / "m", "bad_pose_line")
  (tmp_path / "m" / "test" / "poses.txt").write_text("0 1 2 3 0 0 zero\n")
  # Not taken as a header: it has numbers.
  with pytest.raises(ValueError, match="the test split has no examples; .*: 2 bad_pose_line\n"):
    prepare("default", tmp_path / "m", tmp_path / "tfds", policy="skip")


def single_problem(root: pathlib.Path, kind: str) -> str:
  """Train and test with one frame each and one problem in train; returns where it is."""
  write_scans(root / "test" / "pcds", {0: scan(0)})
  (root / "test" / "poses.txt").write_text("0 1 2 3 0 0 0\n")
  scans, lines = {0: scan(1)}, ["0 1 2 3 0 0 0"]
  poses, pcds = root / "train" / "poses.txt", root / "train" / "pcds"
  where = {
    "scan_without_pose": pcds / "000001.pcd",
    "pose_without_scan": f"{poses}:2",
    "bad_pose_line": f"{poses}:2",
    "duplicate_pose": f"{poses}:2",
    "bad_frame_name": pcds / "1b.pcd",
    "unreadable_pcd": pcds / "000000.pcd",
    "nan_rows": pcds / "000000.pcd",
  }[kind]
  if kind == "scan_without_pose":
    scans[1] = scan(2)
  elif kind == "pose_without_scan":
    lines.append("7 1 2 3 0 0 0")
  elif kind == "bad_pose_line":
    lines.append("1 1 2 3 0 zero 0")
  elif kind == "duplicate_pose":
    lines.append("0 1 2 3 0 0 0")
  elif kind == "nan_rows":
    scans[0][3, 3] = np.nan
  write_scans(pcds, scans)
  poses.write_text("\n".join(lines) + "\n")
  if kind == "bad_frame_name":
    save_pcd(pcds / "1b.pcd", scan(3))
  elif kind == "unreadable_pcd":
    (pcds / "000000.pcd").write_bytes(np.random.default_rng(5).bytes(100))
  return str(where)


@pytest.mark.parametrize("kind", pcd_fixtures.BAD_INPUT_KINDS)
def test_strict_raises_naming_the_place(tmp_path, kind):
  where = single_problem(tmp_path / "m", kind)
  with pytest.raises(BadInputError, match=re.escape(where) + r"\b"):
    prepare("default", tmp_path / "m", tmp_path / "tfds")


def test_unreadable_scan_file_is_counted(tmp_path):
  # A scan that is not a regular file (a dangling link into an unmounted drive) is bad input
  # like any unreadable scan: counted under 'skip', BadInputError under 'strict'.
  single_problem(tmp_path / "m", "scan_without_pose")
  (tmp_path / "m" / "train" / "poses.txt").write_text("0 1 2 3 0 0 0\n1 1 2 3 0 0 0\n")
  link = tmp_path / "m" / "train" / "pcds" / "000001.pcd"
  link.unlink()
  link.symlink_to(tmp_path / "unmounted" / "000001.pcd")
  with pytest.raises(BadInputError, match=re.escape(str(link))):
    prepare("default", tmp_path / "m", tmp_path / "strict")
  b = prepare("default", tmp_path / "m", tmp_path / "skip", policy="skip")
  assert [int(e["frame_id"]) for e in b.as_data_source()["train"]] == [0]
  assert json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())["counts"] == {
    "unreadable_pcd": 1
  }


def test_poses_file_not_utf8_is_named(tmp_path):
  single_problem(tmp_path / "m", "nan_rows")  # any clean layout; NaN rows are not reached
  poses = tmp_path / "m" / "test" / "poses.txt"
  poses.write_bytes("# yaw in \xb0\n0 1 2 3 0 0 0\n".encode("latin-1"))  # an Excel export
  with pytest.raises(ValueError, match=re.escape(f"{poses}: not UTF-8 text")):
    prepare("default", tmp_path / "m", tmp_path / "tfds", policy="skip")


# --- relative poses (the paper's chained ground truth) and the widespread split ---------------


def absolute_walk(frames, seed=0) -> dict[int, np.ndarray]:
  """A drive at UTM scale: frame -> (4, 4) float64 pose, each a few meters and degrees on."""
  rng, pose, out = np.random.default_rng(seed), np.eye(4), {}
  pose[:3, 3] = T0
  for frame in frames:
    step = np.eye(4)
    with jax.enable_x64(True):
      step[:3, :3] = geometry.euler_to_matrix(np.radians(rng.uniform(-4, 4, 3)))
    step[:3, 3] = rng.uniform(-3, 3, 3) + [5, 0, 0]
    pose = pose @ step
    out[frame] = pose
  return out


def pose_line(frame: int, matrix: np.ndarray) -> str:
  with jax.enable_x64(True):
    pose = np.asarray(geometry.matrix_to_pose(matrix), np.float64)
  values = [*pose[:3], *np.degrees(pose[3:])]
  return f"{frame} " + " ".join(f"{v:.12f}" for v in values) + "\n"


RELATIVE_TRAIN, RELATIVE_TEST = (0, 1, 2, 4, 5, 7), (3, 6)  # test frames skipped in the drive


def relative_manual(
  root: pathlib.Path,
  poses: dict[int, np.ndarray],
  relative: bool,
  start: np.ndarray = np.eye(4),
  per_split: bool = False,
) -> pathlib.Path:
  """Writes ``poses`` as absolute lines, or as T_i = T_g(i-1)^-1 T_g(i) chained over the whole
  recording (or over each split when ``per_split``) from ``start``."""
  for split, frames in (("train", RELATIVE_TRAIN), ("test", RELATIVE_TEST)):
    write_scans(root / split / "pcds", {f: scan(f) for f in frames})
  order = {"train": RELATIVE_TRAIN, "test": RELATIVE_TEST}
  chains = (
    [order["train"], order["test"]]
    if per_split
    else [tuple(sorted(RELATIVE_TRAIN + RELATIVE_TEST))]
  )
  lines: dict[int, str] = {}
  for chain in chains:
    previous = start
    for frame in chain:
      lines[frame] = pose_line(
        frame, np.linalg.solve(previous, poses[frame]) if relative else poses[frame]
      )
      previous = poses[frame]
  for split, frames in order.items():
    (root / split / "poses.txt").write_text("".join(lines[f] for f in frames))
  return root


def frame_poses(b, split):
  return {int(e["frame_id"]): e["pose_matrix"] for e in b.as_data_source()[split]}


@pytest.mark.parametrize("per_split", [False, True])
def test_relative_poses_chain_to_the_absolute_ones_they_came_from(tmp_path, per_split):
  poses = absolute_walk(sorted(RELATIVE_TRAIN + RELATIVE_TEST))
  start = np.eye(4)  # the paper's T_0 of the first loop
  if per_split:  # each split's chain starts from a T_0 of its own: the first pose's nearest km
    start = np.eye(4)
    start[:3, 3] = np.round(T0, -3)
  absolute = prepare("default", relative_manual(tmp_path / "a", poses, False), tmp_path / "ta")
  cfg = config(
    "rel",
    poses_are="relative",
    chain="split" if per_split else "recording",
    initial_pose=(*start[:3, 3], 0, 0, 0) if per_split else None,
  )
  chained = prepare(
    cfg, relative_manual(tmp_path / "r", poses, True, start, per_split), tmp_path / "tr"
  )
  np.testing.assert_array_equal(pwa.world_origin(chained), pwa.world_origin(absolute))
  for split in ("train", "test"):
    got, want = frame_poses(chained, split), frame_poses(absolute, split)
    assert (
      sorted(got) == sorted(want) == sorted(dict(train=RELATIVE_TRAIN, test=RELATIVE_TEST)[split])
    )
    for frame in want:  # millimeters at UTM scale: the chain is float64
      np.testing.assert_allclose(got[frame][:3, 3], want[frame][:3, 3], atol=1e-3)
      np.testing.assert_allclose(got[frame][:3, :3], want[frame][:3, :3], atol=1e-6)
  # The named config is the recording-wide chain from the identity.
  assert (pwa.CONFIGS["relative"].poses_are, pwa.CONFIGS["relative"].chain) == (
    "relative",
    "recording",
  )


def test_a_bad_relative_line_breaks_the_rest_of_its_chain(tmp_path):
  poses = absolute_walk(sorted(RELATIVE_TRAIN + RELATIVE_TEST))
  root = relative_manual(tmp_path / "m", poses, True)
  train = (root / "train" / "poses.txt").read_text().splitlines(keepends=True)
  train[3] = "4 1 2 3 0 0\n"  # frame 4: 6 fields
  (root / "train" / "poses.txt").write_text("".join(train))
  with pytest.raises(BadInputError, match=re.escape(f"{root / 'train' / 'poses.txt'}:4")):
    prepare("relative", root, tmp_path / "strict")
  b = prepare("relative", root, tmp_path / "skip", policy="skip")
  assert sorted(frame_poses(b, "train")) == [0, 1, 2] and sorted(frame_poses(b, "test")) == [3]
  tally = json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())
  assert tally["counts"] == {"bad_pose_line": 1, "broken_chain": 3}  # frames 5, 6 and 7
  assert "from frame 5 on have no pose" in tally["examples"]["broken_chain"][0]


def test_widespread_split_from_a_list_or_a_distance(tmp_path):
  root = tmp_path / "m"
  write_scans(root / "train" / "pcds", {f: scan(f) for f in (0, 1, 2)})
  (root / "train" / "poses.txt").write_text("0 0 0 0 0 0 0\n1 10 0 0 0 0 0\n2 20 0 0 0 0 0\n")
  write_scans(root / "test" / "pcds", {f: scan(f) for f in (10, 11, 12)})
  (root / "test" / "poses.txt").write_text(
    "10 5 1 0 0 0 0\n11 20 80 0 0 0 90\n12 300 0 0 0 0 0\n"
  )  # 1 m, 80 m, 280 m away
  b = prepare("default", root, tmp_path / "none")
  assert sorted(b.info.splits) == ["test", "train"]  # no list: no widespread split
  (root / "test" / "widespread.txt").write_text("# far from the training drives\n11\n000012.pcd\n")
  b = prepare("default", root, tmp_path / "list")
  assert sorted(frame_poses(b, pwa.WIDESPREAD)) == [11, 12]
  assert {int(e["sequence_id"]) for e in b.as_data_source()[pwa.WIDESPREAD]} == {1}
  assert len(b.as_data_source()["test"]) == 3  # a subset of test, not taken out of it
  for distance, want in ((50.0, [11, 12]), (100.0, [12])):
    cfg = config(f"d{int(distance)}", widespread_distance=distance)
    assert sorted(frame_poses(prepare(cfg, root, tmp_path / cfg.name), pwa.WIDESPREAD)) == want
  (root / "test" / "widespread.txt").write_text("11\n13\n")  # 13 is no test frame
  with pytest.raises(BadInputError, match=re.escape(f"{root / 'test' / 'widespread.txt'}:2")):
    prepare("default", root, tmp_path / "strict")
  b = prepare("default", root, tmp_path / "skip", policy="skip")
  assert sorted(frame_poses(b, pwa.WIDESPREAD)) == [11]


def test_relative_and_widespread_config_validation():
  with pytest.raises(ValueError, match="poses_are"):
    config(poses_are="incremental")
  with pytest.raises(ValueError, match="chain"):
    config(poses_are="relative", chain="loop")
  with pytest.raises(ValueError, match="initial_pose"):
    config(initial_pose=(0, 0, 0, 0, 0, 0))  # absolute poses have no T_0
  with pytest.raises(ValueError, match="initial_pose"):
    config(poses_are="relative", initial_pose=(0, 0, 0))
  with pytest.raises(ValueError, match="widespread_distance"):
    config(widespread_distance=-1.0)
  with pytest.raises(ValueError, match="needs both splits"):
    config(widespread_distance=50.0, splits=("test",))
  with pytest.raises(ValueError, match="chain='recording'.*needs both splits"):
    config(poses_are="relative", splits=("test",))  # the test poses need the train transforms
  config(poses_are="relative", chain="split", splits=("test",))  # each split its own chain
