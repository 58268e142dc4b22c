"""The two-stage evaluation: ``eval.py --refine`` (``runner.evaluate(refine=True)``) and
``--scans DIR --map FILE``, on an untrained localize checkpoint, whose poses are meters off:
the registration's global search has to find every frame."""

import csv
import json
import pathlib

import numpy as np
import pytest

from checkpoints import make_checkpoint
from slicetr_jax import losses
from slicetr_jax.data import datasets
from slicetr_jax.evaluation import runner
from slicetr_jax.registration import build_map, voxel_map
from slicetr_jax.training import recipe

ROOT = pathlib.Path(__file__).resolve().parents[1]
SPLIT = "test[:8]"


@pytest.fixture(scope="module")
def run(tfds_dir, tmp_path_factory):
  town = datasets.prepare("synthetic_town/tiny", tfds_dir)
  train = datasets.open_split(town, "train")
  stats = losses.TranslationStats.from_poses(
    np.stack([train[i]["pose"] for i in range(len(train))])
  )
  workdir = tmp_path_factory.mktemp("refine") / "localize"
  config = recipe.load("localize:tiny", ROOT / "configs")
  config.data_dir = str(tfds_dir)
  config.num_pairs = 1  # what registration refines does not depend on the depth; compiles faster
  config.refine.num_points = 1024
  config.refine.search_radius = 160.0  # an untrained network's poses: anywhere in the town
  make_checkpoint(workdir, config, step=3, translation_mean=stats.mean, translation_std=stats.std)
  scores = runner.evaluate(None, workdir, [SPLIT], refine=True, show_progress=False)[SPLIT]
  return {
    "workdir": workdir,
    "scores": scores,
    "town": town,
    "tfds_dir": tfds_dir,
    "out": workdir / "eval" / SPLIT,
  }


def test_refine_reports_both_stages_side_by_side(run):
  scores = run["scores"]
  before, after = scores["regressed"]["overall"], scores["overall"]
  assert before["num_frames"] == after["num_frames"] == 8
  assert before["within_1m_2deg"] == 0.0  # an untrained network is meters off
  assert after["within_0.1m_0.5deg"] >= 7 / 8  # the map brings them to centimeters
  assert scores["registration"]["converged"] >= 7 / 8
  report = (run["out"] / "report.md").read_text()
  for text in (
    "## Two stages",
    "| regressed |",
    "| refined |",
    "0.1 m and 0.5°",
    "frames converged",
    "refinement_cdf.png",
  ):
    assert text in report, text
  assert (run["out"] / "refinement_cdf.png").stat().st_size > 10_000
  saved = json.loads((run["out"] / "metrics.json").read_text())["metrics"]
  assert saved["regressed"]["overall"]["trans_mae_m"] == pytest.approx(before["trans_mae_m"])
  assert (run["workdir"] / "eval" / "map.npz").exists()  # built once, cached


def test_predictions_carry_both_poses_and_the_registration(run):
  with open(run["out"] / "predictions.csv") as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == 8
  for row in rows:
    refined = float(row["refined_translation_error_m"])
    if int(row["converged"]):  # a converged frame is a good one
      assert refined < 0.1 and float(row["refined_rotation_angle_deg"]) < 0.5
      assert float(row["structure_fitness"]) > 0.3
    else:  # and one that did not keeps its regressed pose
      assert row["refined_x"] == row["pred_x"]
    assert float(row["translation_error_m"]) > 1.0


def test_scans_are_refined_against_a_map_file(run, tmp_path):
  path = tmp_path / "town.npz"
  assert (
    build_map.main(
      ["--dataset=synthetic_town/tiny", f"--data_dir={run['tfds_dir']}", f"--out={path}"]
    )
    == 0
  )
  assert voxel_map.read_header(path)["metadata"]["split"] == "train"
  test = datasets.open_split(run["town"], "test")
  scans = tmp_path / "scans"
  scans.mkdir()
  for i in range(2):
    test[i]["points"].astype(np.float32).tofile(scans / f"{i:06d}.bin")
  out = runner.localize_scans(None, run["workdir"], scans, tmp_path / "poses.csv", map_path=path)
  with open(out) as f:
    rows = list(csv.DictReader(f))
  assert [r["file"] for r in rows] == ["000000.bin", "000001.bin"]
  for i, row in enumerate(rows):
    truth = test[i]["pose"]
    refined = np.array([float(row[f"refined_{a}"]) for a in ("x", "y", "z")])
    regressed = np.array([float(row[a]) for a in ("x", "y", "z")])
    assert int(row["converged"]) == 1
    assert np.linalg.norm(refined - truth[:3]) < 0.1 < np.linalg.norm(regressed - truth[:3])


def test_inference_localize_runs_both_stages(run):
  from slicetr_jax.evaluation import inference
  from slicetr_jax.registration import refine

  variables, infer = inference.load(run["workdir"])
  test = datasets.open_split(run["town"], "test")
  frames = [test[i]["points"] for i in range(3)]
  vmap = voxel_map.load(run["workdir"] / "eval" / "map.npz")
  settings = refine.registration_config({"num_points": 1024, "search_radius": 160.0})
  out = inference.localize(variables, infer, frames, vmap, settings)
  truth = np.stack([test[i]["pose"] for i in range(3)])
  np.testing.assert_allclose(
    out["regressed"], inference.predict_poses(variables, infer, frames), atol=1e-5
  )
  assert np.all(np.linalg.norm(out["regressed"][:, :3] - truth[:, :3], axis=1) > 1.0)
  good = out["converged"]
  assert good.sum() >= 2
  assert np.all(np.linalg.norm(out["pose"][good, :3] - truth[good, :3], axis=1) < 0.1)
  np.testing.assert_array_equal(out["pose"][~good], out["regressed"][~good])


def test_a_map_of_any_split_is_built_from_its_poses(run, tmp_path):
  from slicetr_jax.registration import refine

  vmap = refine.dataset_map(
    run["town"], "test_far", cache=tmp_path / "far.npz", show_progress=False
  )
  header = voxel_map.read_header(tmp_path / "far.npz")
  assert header["metadata"]["split"] == "test_far"
  far = datasets.open_split(run["town"], "test_far")
  # The map covers test_far's drive: its first sensor position lies inside the map's grid.
  local = np.asarray(far[0]["pose"][:3], np.float64) - np.asarray(vmap.origin)
  dims = np.asarray(vmap.levels[0].dims) * vmap.levels[0].resolution
  assert np.all(local[:2] > 0) and np.all(local[:2] < dims[:2])
  again = refine.dataset_map(run["town"], "test_far", cache=tmp_path / "far.npz")  # cached
  np.testing.assert_array_equal(np.asarray(again.levels[-1].keys), np.asarray(vmap.levels[-1].keys))


def test_refine_needs_a_pose_task_and_a_readable_map(run, tmp_path):
  bad = tmp_path / "bad.npz"
  bad.write_bytes(b"not a map")
  with pytest.raises(ValueError, match="bad.npz: not a readable map file"):
    runner.evaluate(None, run["workdir"], [SPLIT], map_path=bad, show_progress=False)
