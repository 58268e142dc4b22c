"""Evaluation (``runner.evaluate``, what eval.py runs), batch inference and the reports, on
untrained checkpoints of the tiny recipes, in this process."""

import csv
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from checkpoints import make_checkpoint
from slicetr_jax import losses, tasks
from slicetr_jax.data import datasets, pipeline
from slicetr_jax.evaluation import inference, metrics, runner
from slicetr_jax.training import checkpoint, recipe
from slicetr_jax.training.state import TrainState

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="module")
def env(tfds_dir, tmp_path_factory):
  town = datasets.prepare("synthetic_town/tiny", tfds_dir)
  train = datasets.open_split(town, "train")
  stats = losses.TranslationStats.from_poses(
    np.stack([train[i]["pose"] for i in range(len(train))])
  )
  runs = tmp_path_factory.mktemp("runs")
  task_meta = {
    "localize": dict(translation_mean=stats.mean, translation_std=stats.std),
    "classify": dict(num_classes=8),
    "pretext": {},
  }
  configs = {}
  for name, extra in task_meta.items():
    config = recipe.load(f"{name}:tiny", CONFIGS)
    config.data_dir = str(tfds_dir)
    config.num_pairs = 1  # what is scored does not depend on the depth; it compiles faster
    make_checkpoint(runs / name, config, step=7, **extra)
    configs[name] = config
  # A training log, for the curves.
  (runs / "localize" / "metrics.jsonl").write_text(
    "\n".join(
      json.dumps(r)
      for r in [
        {"step": 5, "loss": 2.0, "translation_error_m": 40.0},
        {
          "step": 7,
          "loss": 1.5,
          "translation_error_m": 35.0,
          "eval_loss": 1.8,
          "eval_translation_error_m": 38.0,
        },
      ]
    )
    + "\n"
  )
  return {"data_dir": tfds_dir, "runs": runs, "town": town, "configs": configs}


def run_eval(env, task, splits=None, batch_size=None):
  """``runner.evaluate`` with the config saved in the checkpoint (``eval.py --workdir`` alone)."""
  return runner.evaluate(
    None, env["runs"] / task, splits, batch_size=batch_size, show_progress=False
  )


def test_localize_report_scores_every_frame_in_the_paper_layouts(env):
  scores = run_eval(env, "localize", ["test", "test_far"], batch_size=16)
  assert set(scores) == {"test", "test_far"}
  for split, frames in (("test", 60), ("test_far", 60)):
    out = env["runs"] / "localize" / "eval" / split
    saved = json.loads((out / "metrics.json").read_text())
    assert (saved["split"], saved["step"], saved["examples"]) == (split, 7, frames)
    m = saved["metrics"]["overall"]
    assert m["num_frames"] == frames  # 60 = 3 batches of 16 and a padded one of 12: none lost
    # The CSV holds every frame; its errors give the same figures as metrics.json.
    rows = list(csv.DictReader(open(out / "predictions.csv")))
    assert len(rows) == frames
    true = np.array([[float(r[f"true_{a}"]) for a in "x y z roll pitch yaw".split()] for r in rows])
    pred = np.array([[float(r[f"pred_{a}"]) for a in "x y z roll pitch yaw".split()] for r in rows])
    again = metrics.localization_metrics(pred, true)
    assert again["translation_error_m"] == pytest.approx(m["translation_error_m"], rel=1e-4)
    assert again["mae_yaw_deg"] == pytest.approx(m["mae_yaw_deg"], rel=1e-4, abs=1e-4)
    report = (out / "report.md").read_text()
    assert "Table II" in report and "Table III" in report and "within 5 m and 5°" in report
    for png in ("trajectory.png", "error_cdf.png", "axis_errors.png", "training_curves.png"):
      assert (out / png).read_bytes()[:4] == b"\x89PNG", png
  # test holds three training drives: one Table III row each, and their average.
  per_sequence = json.loads(
    (env["runs"] / "localize" / "eval" / "test" / "metrics.json").read_text()
  )["metrics"]["per_sequence"]
  assert len(per_sequence) == 4 and "average" in per_sequence
  assert scores["test"]["per_sequence"] == per_sequence  # what evaluate returns is what it wrote


def test_pretext_report_scores_all_24_permutations(env):
  run_eval(env, "pretext")
  out = env["runs"] / "pretext" / "eval" / "test"
  m = json.loads((out / "metrics.json").read_text())["metrics"]
  confusion = np.array(m["confusion"])
  assert confusion.shape == (24, 24)
  assert (confusion.sum(axis=1) == 60).all()  # every frame under every permutation
  assert m["accuracy"] == pytest.approx(np.trace(confusion) / confusion.sum())
  assert m["chance"] == pytest.approx(1 / 24)
  assert (out / "confusion.png").read_bytes()[:4] == b"\x89PNG"
  assert "| 0123 | 60 |" in (out / "report.md").read_text()


def test_classify_report_has_overall_and_mean_class_accuracy(env):
  run_eval(env, "classify")
  out = env["runs"] / "classify" / "eval" / "test"
  m = json.loads((out / "metrics.json").read_text())["metrics"]
  assert m["num_examples"] == 80
  assert set(m["per_class"]) == {
    "car",
    "pedestrian",
    "light_pole",
    "traffic_sign",
    "tree",
    "bush",
    "wall",
    "building",
  }
  rows = list(csv.DictReader(open(out / "predictions.csv")))
  hits = [r["label"] == r["predicted"] for r in rows]
  assert m["accuracy"] == pytest.approx(np.mean(hits))
  per_class = [
    np.mean([h for h, r in zip(hits, rows) if r["label_name"] == c])
    for c in m["per_class"]
    if m["per_class"][c]["count"]
  ]
  assert m["class_accuracy"] == pytest.approx(np.mean(per_class))
  report = (out / "report.md").read_text()
  assert "mean per-class accuracy" in report and "| car |" in report


def test_predict_poses_matches_the_eval_step(env):
  config = env["configs"]["localize"]
  variables, infer = inference.load(env["runs"] / "localize", config)
  assert infer.step == 7 and infer.task == "localize"
  source = datasets.open_split(env["town"], "test")
  examples = [source[i] for i in range(5)]
  poses = inference.predict_poses(
    variables, infer, [e["points"] for e in examples], batch_size=4
  )  # 4 + a padded batch of 1
  assert poses.shape == (5, 6) and poses.dtype == np.float32
  assert np.all((poses[:, 3:] >= -np.pi) & (poses[:, 3:] < np.pi))
  # The training code's eval step on the same frames, padded as the input pipeline pads them.
  fitted = [pipeline.pad_or_subsample(e["points"], config.max_points) for e in examples]
  batch = {
    "points": np.stack([p for p, _ in fitted]),
    "valid": np.stack([v for _, v in fitted]),
    "pose": np.stack([e["pose"] for e in examples]),
  }
  state = TrainState(
    step=0,
    params=variables["params"],
    batch_stats=variables["batch_stats"],
    opt_state=None,
    rng=None,
  )
  step_metrics = jax.jit(
    lambda s, b: tasks.get("localize").eval_step(
      s,
      b,
      None,
      model_config=infer.model_config,
      slice_config=infer.slice_config,
      stats=infer.stats,
    )
  )(state, batch)
  ours = metrics.localization_metrics(poses, batch["pose"])
  assert ours["translation_error_m"] == pytest.approx(
    float(step_metrics["translation_error_m"]), rel=1e-4
  )
  for axis in ("x", "y", "z"):
    assert ours[f"mae_{axis}_m"] == pytest.approx(float(step_metrics[f"mae_{axis}_m"]), rel=1e-4)
  for angle in ("roll", "pitch", "yaw"):
    assert ours[f"mae_{angle}_deg"] == pytest.approx(
      float(step_metrics[f"mae_{angle}_deg"]), rel=1e-3, abs=1e-3
    )
  # A frame's pose does not depend on its batch, nor on intensity being given.
  alone = inference.predict_poses(variables, infer, [examples[2]["points"][:, :3]], batch_size=1)
  np.testing.assert_allclose(alone[0], poses[2], rtol=1e-5, atol=1e-5)


def test_scans_folder_to_csv(env, tmp_path):
  source = datasets.open_split(env["town"], "test")
  scans = tmp_path / "scans"
  scans.mkdir()
  frames = [source[i]["points"] for i in range(3)]
  for i, frame in enumerate(frames):
    (scans / f"{i:06d}.bin").write_bytes(np.asarray(frame, "<f4").tobytes())
  runner.localize_scans(None, env["runs"] / "localize", scans, tmp_path / "poses.csv")
  rows = list(csv.DictReader(open(tmp_path / "poses.csv")))
  assert [r["file"] for r in rows] == ["000000.bin", "000001.bin", "000002.bin"]
  variables, infer = inference.load(env["runs"] / "localize", env["configs"]["localize"])
  expected = inference.predict_poses(variables, infer, frames)
  got = np.array([[float(r[k]) for k in ("x", "y", "z", "roll", "pitch", "yaw")] for r in rows])
  np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)
  # A truncated scan is refused, naming the file.
  (scans / "000003.bin").write_bytes(b"\0" * 20)
  with pytest.raises(ValueError, match="000003.bin.*multiple of 16"):
    runner.localize_scans(None, env["runs"] / "localize", scans)


def test_load_errors_name_what_is_wrong(env, tmp_path):
  with pytest.raises(ValueError, match="holds a localize run of model 'tiny'"):
    inference.load(env["runs"] / "localize", env["configs"]["pretext"])
  with pytest.raises(FileNotFoundError, match="no checkpoint in"):
    inference.load(tmp_path, env["configs"]["pretext"])
  with pytest.raises(FileNotFoundError, match="no step 3 .* holds steps 7"):
    inference.load(env["runs"] / "pretext", env["configs"]["pretext"], step=3)
  with pytest.raises(ValueError, match=r"frame 1: rows \[2\] hold non-finite"):
    inference.fit_frames([np.zeros((4, 4)), np.array([[0, 0, 0]] * 2 + [[np.nan, 0, 0]])], 16)
  with pytest.raises(ValueError, match=r"frame 0: expected points of shape \(N, 3\) or \(N, 4\)"):
    inference.fit_frames([np.zeros((4, 5))], 16)


def test_score_pretext_confusion_from_predictions():
  pred = np.tile(np.arange(24), (3, 1))
  pred[0, 5] = 6  # one miss
  scores = tasks.get("pretext").score({"prediction": pred})
  assert scores["accuracy"] == pytest.approx(71 / 72)
  assert scores["confusion"][5][6] == 1 and scores["num_frames"] == 3


def test_eval_on_a_workdir_alone_uses_the_saved_config_and_an_override_wins(env, tmp_path):
  saved = inference.saved_config(env["runs"] / "pretext")
  assert saved.task == "pretext" and saved.data_dir == str(env["data_dir"])
  config = recipe.load("pretext:tiny", CONFIGS)
  config.data_dir, config.num_pairs = str(env["data_dir"]), 1  # the run's network
  config.eval_split = "test_far"
  scores = runner.evaluate(config, env["runs"] / "pretext", out_dir=tmp_path, show_progress=False)
  assert list(scores) == ["test_far"] and (tmp_path / "test_far" / "metrics.json").exists()


def test_a_checkpoint_without_a_saved_config_asks_for_the_recipe(tmp_path):
  mngr = checkpoint.manager(tmp_path)
  state = TrainState(
    step=jnp.int32(1),
    params={},
    batch_stats={},
    opt_state={},
    rng=jax.random.key_data(jax.random.key(0)),
  )

  class Position:
    def get_state(self):
      return b"{}"

  checkpoint.save(mngr, state, Position(), {"task": "pretext", "model": "tiny"})
  mngr.wait_until_finished()
  with pytest.raises(ValueError, match="holds no config .*pass the recipe"):
    runner.evaluate(None, tmp_path, show_progress=False)
