"""The modelnet40 and scanobjectnn TFDS builders on tiny h5 fixtures written here: layout
checks, counts, labels, the up-axis conversion, and bad input under both policies."""

import json
import pathlib

import h5py
import numpy as np
import pytest
import tensorflow_datasets as tfds

from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input, h5_objects, modelnet40, scanobjectnn

POINTS = 32  # per object; the releases have 2048, which only costs time here
FOLDER = modelnet40.FOLDER


def objects(n: int, num_classes: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
  """n objects' (n, POINTS, 3) float32 points and (n,) labels, distinct per seed."""
  rng = np.random.default_rng(seed)
  return (rng.normal(size=(n, POINTS, 3)).astype(np.float32), rng.integers(0, num_classes, n))


def write_h5(path: pathlib.Path, **fields) -> pathlib.Path:
  path.parent.mkdir(parents=True, exist_ok=True)
  with h5py.File(path, "w") as f:
    for key, value in fields.items():
      f[key] = value
  return path


def write_modelnet(root: pathlib.Path, files=None, listing=True) -> dict[str, tuple]:
  """A ModelNet40 manual_dir: 2 train files of 5 objects and 1 test file of 4 (or ``files``:
  name -> (data, label)). Returns name -> (data, label)."""
  folder = root / FOLDER
  folder.mkdir(parents=True)
  (folder / "shape_names.txt").write_text("\n".join(modelnet40.CLASSES) + "\n")
  if files is None:
    files = {
      "ply_data_train0.h5": objects(5, 40, 0),
      "ply_data_train1.h5": objects(5, 40, 1),
      "ply_data_test0.h5": objects(4, 40, 2),
    }
  for name, (data, label) in files.items():
    fields = {"data": data, "normal": np.zeros_like(data)}  # normal: in some copies, ignored
    if label is not None:
      fields["label"] = np.asarray(label).astype(np.uint8).reshape(-1, 1)
    write_h5(folder / name, **fields)
  if listing:
    for split in ("train", "test"):
      names = sorted(n for n in files if n.startswith(f"ply_data_{split}"))
      # As in the release: paths relative to PointNet's checkout.
      (folder / f"{split}_files.txt").write_text("".join(f"data/{FOLDER}/{n}\n" for n in names))
  return files


def read_all(b) -> dict[str, list[dict]]:
  source = tfds.data_source(f"{b.name}/{b.builder_config.name}", data_dir=b.data_dir_root)
  return {split: [source[split][i] for i in range(len(source[split]))] for split in source}


def by_id(examples: list[dict]) -> dict[int, dict]:
  return {int(e["object_id"]): e for e in examples}


def z_up(xyz: np.ndarray) -> np.ndarray:
  """The hand conversion of y-up points: (x, y, z) -> (x, -z, y)."""
  return np.stack([xyz[:, 0], -xyz[:, 2], xyz[:, 1]], axis=1)


# The up-axis conversion.


def test_y_up_to_z_up_is_a_proper_rotation():
  r = h5_objects.Y_UP_TO_Z_UP.astype(np.float64)
  np.testing.assert_allclose(r @ r.T, np.eye(3), atol=0)
  assert np.linalg.det(r) == pytest.approx(1.0)
  np.testing.assert_array_equal(r @ [0, 1, 0], [0, 0, 1])  # y-up's up is z
  np.testing.assert_array_equal(
    h5_objects.to_points(np.array([[1.0, 2.0, 3.0]]), "y"), [[1.0, -3.0, 2.0, 0.0]]
  )
  np.testing.assert_array_equal(
    h5_objects.to_points(np.array([[1.0, 2.0, 3.0]]), "z"), [[1.0, 2.0, 3.0, 0.0]]
  )
  assert h5_objects.to_points(np.zeros((5, 3)), "y").dtype == np.float32


def test_configs_check_their_fields():
  with pytest.raises(ValueError, match="up_axis"):
    modelnet40.ModelNet40Config(name="x", up_axis="x")
  with pytest.raises(ValueError, match="repeated"):
    modelnet40.ModelNet40Config(name="x", class_names=("a", "a"))
  with pytest.raises(ValueError, match="files"):
    scanobjectnn.ScanObjectNNConfig(name="x", folder="main_split", files={"train": "a.h5"})
  with pytest.raises(ValueError, match="bad_input"):
    modelnet40.builder(bad_input="lenient")
  with pytest.raises(ValueError, match="no config"):
    scanobjectnn.builder("pb_t25")


def test_class_names():
  assert len(modelnet40.CLASSES) == len(set(modelnet40.CLASSES)) == 40
  assert modelnet40.CLASSES[0] == "airplane" and modelnet40.CLASSES[-1] == "xbox"
  assert scanobjectnn.CLASSES == (
    "bag",
    "bin",
    "box",
    "cabinet",
    "chair",
    "desk",
    "display",
    "door",
    "shelf",
    "table",
    "bed",
    "pillow",
    "sink",
    "sofa",
    "toilet",
  )
  assert sorted(scanobjectnn.CONFIGS) == ["obj_bg", "obj_only", "pb_t50_rs"]
  assert list(modelnet40.CONFIGS) == ["default"]


# ModelNet40.


def test_modelnet40_builds(tmp_path):
  files = write_modelnet(tmp_path / "manual")
  b = builders.prepare_manual(modelnet40.builder(data_dir=tmp_path / "tfds"), tmp_path / "manual")
  assert b.name == "modelnet40"
  assert b.info.features["label"].names == list(modelnet40.CLASSES)
  examples = read_all(b)
  assert {s: len(e) for s, e in examples.items()} == {"train": 10, "test": 4}
  # object_id: the row in the split's files read in the listed order.
  expected = {
    "train": [files["ply_data_train0.h5"], files["ply_data_train1.h5"]],
    "test": [files["ply_data_test0.h5"]],
  }
  for split, parts in expected.items():
    data = np.concatenate([d for d, _ in parts])
    labels = np.concatenate([l for _, l in parts])
    got = by_id(examples[split])
    assert sorted(got) == list(range(len(data)))
    for i, ex in got.items():
      assert ex["label"] == labels[i]
      assert ex["num_points"] == POINTS and ex["points"].dtype == np.float32
      np.testing.assert_array_equal(ex["points"][:, :3], z_up(data[i]))
      np.testing.assert_array_equal(ex["points"][:, 3], 0.0)
  tally = bad_input.read(b.data_dir)
  assert tally["policy"] == "strict" and tally["counts"] == {}
  assert tally["split_sizes"] == {"train": 10, "test": 4}


def test_modelnet40_up_axis_z_keeps_coordinates(tmp_path):
  files = write_modelnet(tmp_path / "manual", listing=False)  # and the glob, in natural order
  config = modelnet40.ModelNet40Config(name="as_stored", up_axis="z")
  b = builders.prepare_manual(modelnet40.builder(config, tmp_path / "tfds"), tmp_path / "manual")
  got = by_id(read_all(b)["train"])
  data = np.concatenate([files["ply_data_train0.h5"][0], files["ply_data_train1.h5"][0]])
  for i, ex in got.items():
    np.testing.assert_array_equal(ex["points"][:, :3], data[i])


def test_modelnet40_split_files(tmp_path):
  folder = tmp_path / FOLDER
  for name in ("ply_data_train10.h5", "ply_data_train2.h5", "ply_data_test0.h5"):
    write_h5(folder / name, data=np.zeros((1, 1, 3), np.float32))
  (folder / "ply_data_train_0_id2file.json").write_text("[]")  # in the release; not an h5 file
  assert [p.name for p in modelnet40.split_files(folder, "train")] == [
    "ply_data_train2.h5",
    "ply_data_train10.h5",
  ]
  (folder / "train_files.txt").write_text(
    "data/x/ply_data_train10.h5\n\nply_data_train2.h5\nply_data_train10.h5\n"
  )
  assert [p.name for p in modelnet40.split_files(folder, "train")] == [
    "ply_data_train10.h5",
    "ply_data_train2.h5",
  ]  # the listed order, once each
  (folder / "train_files.txt").write_text("data/x/ply_data_train3.h5\n")
  with pytest.raises(FileNotFoundError, match=r"ply_data_train3\.h5.*train_files\.txt line 1"):
    modelnet40.split_files(folder, "train")
  (folder / "train_files.txt").write_text("\n")
  with pytest.raises(FileNotFoundError, match="lists no h5 files"):
    modelnet40.split_files(folder, "train")


def test_modelnet40_missing_layout(tmp_path):
  manual = tmp_path / "manual"
  manual.mkdir()
  make = lambda: modelnet40.builder(data_dir=tmp_path / "tfds")
  with pytest.raises(FileNotFoundError, match="manual_dir .* is not a directory"):
    builders.prepare_manual(make(), tmp_path / "nowhere")
  with pytest.raises(FileNotFoundError, match=f"missing {manual / FOLDER}"):
    builders.prepare_manual(make(), manual)  # empty
  (manual / "README").write_text("not the data")
  with pytest.raises(FileNotFoundError, match=f"missing {manual / FOLDER}"):
    builders.prepare_manual(make(), manual)
  write_modelnet(manual, listing=False)
  (manual / FOLDER / "ply_data_test0.h5").unlink()
  with pytest.raises(FileNotFoundError, match=r"ply_data_test\*\.h5"):
    builders.prepare_manual(make(), manual)
  (manual / FOLDER / "shape_names.txt").unlink()
  with pytest.raises(FileNotFoundError, match=r"shape_names\.txt"):
    builders.prepare_manual(make(), manual)


def test_modelnet40_shape_names_must_match(tmp_path):
  write_modelnet(tmp_path)
  names = tmp_path / FOLDER / "shape_names.txt"
  names.write_text("\n".join(("aeroplane",) + modelnet40.CLASSES[1:]))
  with pytest.raises(ValueError, match=rf"{names}:1: class 0 is 'aeroplane'"):
    builders.prepare_manual(modelnet40.builder(data_dir=tmp_path / "tfds"), tmp_path)
  names.write_text("\n".join(modelnet40.CLASSES[:39]))
  with pytest.raises(ValueError, match="holds 39 class names"):
    builders.prepare_manual(modelnet40.builder(data_dir=tmp_path / "tfds"), tmp_path)


def test_modelnet40_manual_dir_may_be_the_folder(tmp_path):
  write_modelnet(tmp_path)
  b = builders.prepare_manual(modelnet40.builder(data_dir=tmp_path / "tfds"), tmp_path / FOLDER)
  assert b.info.splits["train"].num_examples == 10


def _with(data, row, value):
  data = data.copy()
  data[row] = value
  return data


def bad_files(kind: str) -> tuple[dict, str]:
  """A ModelNet40 fixture whose ply_data_train1.h5 has one problem of ``kind``, and the
  ``where`` the error must name."""
  data, label = objects(5, 40, 1)
  train1 = {
    "missing_field": (data, None),
    "length_mismatch": (data, label[:4]),
    "bad_field": (data[:, :, :2], label),
    "bad_label": (data, _with(label, 2, 40)),
    "nan_rows": (_with(data, 1, np.float32("nan")), label),
    "empty_object": (data[:, :0], label),  # objects without points
  }
  files = {"ply_data_train0.h5": objects(5, 40, 0), "ply_data_test0.h5": objects(4, 40, 2)}
  if kind != "unreadable_file":
    files["ply_data_train1.h5"] = train1[kind]
  row = {"bad_label": 2, "nan_rows": 1, "empty_object": 0}.get(kind)
  return files, "ply_data_train1.h5" + (f": object {row}" if row is not None else "")


@pytest.mark.parametrize(
  "kind",
  [
    "unreadable_file",
    "missing_field",
    "length_mismatch",
    "bad_field",
    "bad_label",
    "nan_rows",
    "empty_object",
  ],
)
def test_modelnet40_bad_input_strict(tmp_path, kind):
  files, where = bad_files(kind)
  write_modelnet(tmp_path, files)
  if kind == "unreadable_file":
    (tmp_path / FOLDER / "ply_data_train1.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    (tmp_path / FOLDER / "train_files.txt").write_text("ply_data_train0.h5\nply_data_train1.h5\n")
  b = modelnet40.builder(data_dir=tmp_path / "tfds")
  with pytest.raises(bad_input.BadInputError) as error:
    builders.prepare_manual(b, tmp_path)
  message = str(error.value)
  assert str(tmp_path / FOLDER / where) in message, message
  assert "--config.bad_input=skip (--bad_input=skip for a builder" in message
  assert not b.is_prepared()


def test_modelnet40_bad_input_skip(tmp_path):
  """Every kind at once under 'skip': left out, counted, and the rest intact."""
  rng = np.random.default_rng(7)
  good, good_label = objects(5, 40, 0)
  mixed, mixed_label = objects(6, 40, 1)
  mixed[1, :3] = np.nan  # 3 NaN rows: dropped
  mixed[2, 5, 1] = np.inf  # 1 more
  mixed_label[3] = 200  # bad_label
  mixed[4] = np.nan  # 32 nan_rows, then an empty_object
  data3 = rng.normal(size=(3, POINTS, 3)).astype(np.float32)
  files = {
    "ply_data_train0.h5": (good, good_label),
    "ply_data_train1.h5": (mixed, mixed_label),
    "ply_data_train3.h5": (data3, None),  # missing_field
    "ply_data_train4.h5": (data3, np.zeros(2)),  # length_mismatch
    "ply_data_train5.h5": (data3[:, :, :2], np.zeros(3)),  # bad_field
    "ply_data_test0.h5": objects(4, 40, 2),
  }
  write_modelnet(tmp_path / "manual", files)
  folder = tmp_path / "manual" / FOLDER
  (folder / "ply_data_train2.h5").write_bytes(b"truncated")  # unreadable_file
  (folder / "train_files.txt").write_text("".join(f"ply_data_train{i}.h5\n" for i in range(6)))
  b = builders.prepare_manual(
    modelnet40.builder(data_dir=tmp_path / "tfds", bad_input="skip"), tmp_path / "manual"
  )
  tally = json.loads((pathlib.Path(b.data_dir) / "bad_input.json").read_text())
  assert tally["policy"] == "skip"
  assert tally["counts"] == {
    "unreadable_file": 1,
    "missing_field": 1,
    "length_mismatch": 1,
    "bad_field": 1,
    "bad_label": 1,
    "nan_rows": 3 + 1 + 32,
    "empty_object": 1,
  }
  assert any("ply_data_train2.h5" in p for p in tally["examples"]["unreadable_file"])
  assert any("ply_data_train1.h5: object 3" in p for p in tally["examples"]["bad_label"])
  assert tally["split_sizes"] == {"train": 5 + 4, "test": 4}
  examples = read_all(b)
  train = by_id(examples["train"])
  # Rows 3 and 4 of the second file are left out; their ids stay reserved.
  assert sorted(train) == [0, 1, 2, 3, 4, 5, 6, 7, 10]
  assert train[6]["num_points"] == POINTS - 3 and train[7]["num_points"] == POINTS - 1
  np.testing.assert_array_equal(train[6]["points"][:, :3], z_up(mixed[1, 3:]))
  assert all(np.isfinite(e["points"]).all() for e in examples["train"])
  assert len(examples["test"]) == 4


def test_modelnet40_cli(tmp_path, capsys):
  write_modelnet(tmp_path / "manual")
  assert (
    modelnet40.main(
      [f"--manual_dir={tmp_path / 'manual'}", f"--data_dir={tmp_path / 'd'}", "--bad_input=skip"]
    )
    == 0
  )
  out = capsys.readouterr().out
  assert "modelnet40/default is in" in out and "train 10" in out and "test 4" in out
  assert "bad input (policy 'skip'): none" in out
  # Bad input under 'strict' (the default): one line naming the file, and exit status 1.
  bad = write_h5(
    tmp_path / "manual" / FOLDER / "ply_data_test0.h5",
    data=objects(4, 40, 2)[0],
    label=np.full((4, 1), 99, np.uint8),
  )
  assert (
    modelnet40.main([f"--manual_dir={tmp_path / 'manual'}", f"--data_dir={tmp_path / 'd2'}"]) == 1
  )
  last = capsys.readouterr().err.splitlines()[-1]  # after TFDS's progress bars
  assert last.startswith(f"error: modelnet40: {bad}: object 0: label 99") and "'skip'" in last


# ScanObjectNN.


def write_scanobjectnn(
  root: pathlib.Path, folder="main_split", train=None, test=None, config="pb_t50_rs"
) -> dict[str, tuple]:
  """A ScanObjectNN manual_dir (``root/h5_files/<folder>/``) for one config: 5 train objects,
  4 test ones, with the release's ``mask`` field."""
  files = scanobjectnn.CONFIGS[config].files
  splits = {"train": train or objects(5, 15, 3), "test": test or objects(4, 15, 4)}
  for split, (data, label) in splits.items():
    write_h5(
      root / "h5_files" / folder / files[split],
      data=data,
      label=np.asarray(label, np.int64),
      mask=np.zeros(data.shape[:2], np.int64),
    )
  return splits


def test_scanobjectnn_builds(tmp_path):
  splits = write_scanobjectnn(tmp_path / "manual")
  b = builders.prepare_manual(scanobjectnn.builder(data_dir=tmp_path / "tfds"), tmp_path / "manual")
  assert b.name == "scanobjectnn" and b.builder_config.name == "pb_t50_rs"
  assert b.info.features["label"].names == list(scanobjectnn.CLASSES)
  examples = read_all(b)
  assert {s: len(e) for s, e in examples.items()} == {"train": 5, "test": 4}
  for split, (data, label) in splits.items():
    got = by_id(examples[split])
    assert sorted(got) == list(range(len(data)))
    for i, ex in got.items():
      assert ex["label"] == label[i]
      np.testing.assert_array_equal(ex["points"][:, :3], z_up(data[i]))
      np.testing.assert_array_equal(ex["points"][:, 3], 0.0)
  assert bad_input.read(b.data_dir)["counts"] == {}


def test_scanobjectnn_obj_only_from_h5_files_itself(tmp_path):
  splits = write_scanobjectnn(tmp_path, "main_split_nobg", config="obj_only")
  b = builders.prepare_manual(
    scanobjectnn.builder("obj_only", tmp_path / "tfds"), tmp_path / "h5_files"
  )
  got = by_id(read_all(b)["test"])
  assert sorted(got) == [0, 1, 2, 3]
  assert [got[i]["label"] for i in range(4)] == list(splits["test"][1])


def test_scanobjectnn_missing_layout(tmp_path):
  make = lambda config: scanobjectnn.builder(config, tmp_path / "tfds")
  (tmp_path / "other").mkdir()
  with pytest.raises(FileNotFoundError, match=f"missing {tmp_path / 'h5_files'}"):
    builders.prepare_manual(make("pb_t50_rs"), tmp_path)
  write_scanobjectnn(tmp_path, config="obj_bg")
  with pytest.raises(FileNotFoundError, match=f"missing {tmp_path / 'h5_files/main_split_nobg'}"):
    builders.prepare_manual(make("obj_only"), tmp_path)
  with pytest.raises(
    FileNotFoundError, match=r"main_split/training_objectdataset_augmentedrot_scale75\.h5"
  ):
    builders.prepare_manual(make("pb_t50_rs"), tmp_path)
  (tmp_path / "h5_files/main_split/test_objectdataset.h5").unlink()
  with pytest.raises(FileNotFoundError, match=r"main_split/test_objectdataset\.h5 \(the test"):
    builders.prepare_manual(make("obj_bg"), tmp_path)


def test_scanobjectnn_bad_input(tmp_path):
  data, label = objects(5, 15, 3)
  label[4] = -1
  data[0, 0] = np.nan
  write_scanobjectnn(tmp_path / "manual", train=(data, label))
  folder = tmp_path / "manual/h5_files/main_split"
  with pytest.raises(
    bad_input.BadInputError,
    match=rf"training_objectdataset_augmentedrot_scale75\.h5: object 0: 1 of "
    f"{POINTS} points",
  ):
    builders.prepare_manual(scanobjectnn.builder(data_dir=tmp_path / "strict"), tmp_path / "manual")
  b = builders.prepare_manual(
    scanobjectnn.builder(data_dir=tmp_path / "skip", bad_input="skip"), tmp_path / "manual"
  )
  tally = bad_input.read(b.data_dir)
  assert tally["counts"] == {"nan_rows": 1, "bad_label": 1}
  assert "object 4: label -1" in tally["examples"]["bad_label"][0]
  assert {s: v.num_examples for s, v in b.info.splits.items()} == {"train": 4, "test": 4}
  train = by_id(read_all(b)["train"])
  assert sorted(train) == [0, 1, 2, 3] and train[0]["num_points"] == POINTS - 1
  # A split whose only file is unreadable is left empty, which TFDS cannot write: an error
  # that says why, under 'skip' too.
  write_scanobjectnn(tmp_path / "manual")
  test_file = folder / "test_objectdataset_augmentedrot_scale75.h5"
  test_file.write_bytes(test_file.read_bytes()[:500])  # truncated
  with pytest.raises(bad_input.BadInputError, match=rf"{test_file}: h5py cannot read it"):
    builders.prepare_manual(
      scanobjectnn.builder(data_dir=tmp_path / "strict2"), tmp_path / "manual"
    )
  with pytest.raises(
    ValueError,
    match=r"the test split has no examples \(read from files .*test_object"
    r"dataset_augmentedrot_scale75\.h5\)(.|\n)*1 unreadable_file",
  ):
    builders.prepare_manual(
      scanobjectnn.builder(data_dir=tmp_path / "skip2", bad_input="skip"), tmp_path / "manual"
    )


def test_scanobjectnn_cli(tmp_path, capsys):
  write_scanobjectnn(tmp_path / "manual", "main_split", config="obj_bg")
  assert (
    scanobjectnn.main(
      [f"--manual_dir={tmp_path / 'manual'}", "--config=obj_bg", f"--data_dir={tmp_path / 'd'}"]
    )
    == 0
  )
  assert "scanobjectnn/obj_bg is in" in capsys.readouterr().out
