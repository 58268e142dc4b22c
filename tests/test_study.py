"""scripts/study.py and scripts/study_tables.py: the run table, collection, and the page's
generated blocks, on made-up run outputs (no training)."""

import json
import pathlib
import sys

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import study  # noqa: E402
import study_tables  # noqa: E402

LOCALIZE_KEYS = [
  k
  for table in (
    study_tables.TABLE2,
    study_tables.TABLE2_MAX,
    study_tables.TABLE3,
    study_tables.SUMMARY,
  )
  for k, _ in table
]


def localize_metrics(scale: float, step: int = 1200) -> dict:
  overall = {
    k: scale * (i + 1) / 100 if k.startswith("within") else scale * (i + 1)
    for i, k in enumerate(LOCALIZE_KEYS)
  }
  return {"task": "localize", "step": step, "metrics": {"overall": overall}}


def pretext_metrics(accuracy: float) -> dict:
  names = [f"{i:04d}" for i in range(24)]
  confusion = np.eye(24, dtype=int) * 50
  confusion[3, 7] = 30  # the most confused pair: 30 of 80
  return {
    "task": "pretext",
    "step": 12600,
    "metrics": {
      "accuracy": accuracy,
      "chance": 1 / 24,
      "num_frames": 60,
      "confusion": confusion.tolist(),
      "per_class": {n: {"accuracy": 0.5 + i / 100, "count": 60} for i, n in enumerate(names)},
    },
  }


@pytest.fixture
def runs(tmp_path, monkeypatch) -> pathlib.Path:
  """A collected study: every run the page's blocks read, with made-up numbers."""
  root = tmp_path / "runs"

  def put(run, name, data):
    (root / run).mkdir(parents=True, exist_ok=True)
    (root / run / f"{name}.json").write_text(json.dumps(data))

  for run in ("pretext", "pretext_quickstart"):
    put(run, "test", pretext_metrics(0.838 if run == "pretext" else 0.41))
    put(run, "test_far", pretext_metrics(0.86))
    put(
      run,
      "train",
      {
        "steps": 12600,
        "wall": "38m 33s",
        "frames_per_s": 50.2,
        "last_eval": {"eval_accuracy": 0.8},
      },
    )
  for s in study.SEEDS:
    for arm, scale in (("pretrained", 1.0), ("scratch", 3.0), ("quickstart", 2.0)):
      if arm == "quickstart" and s:
        continue
      for split in ("test", "test_far"):
        put(f"localize_{arm}_s{s}", split, localize_metrics(scale + s / 10))
      put(
        f"localize_{arm}_s{s}",
        "test.headings",
        {
          "frames": 60,
          "true_near_0": 20,
          "true_near_180": 40,
          "pred_near_180": 60,
          "pred_near_0": 0,
        },
      )
      put(
        f"localize_{arm}_s{s}",
        "train",
        {
          "steps": 1200,
          "wall": "1h 04m 32s",
          "frames_per_s": 48.6,
          "last_eval": {},
          "eval_curve": [
            {"step": t, "eval_translation_error_m": scale * 1000 / t} for t in (600, 750, 900, 1200)
          ],
        },
      )
    for arm, acc in (("pretrained", 0.8), ("scratch", 0.6)):
      put(
        f"classify_{arm}_s{s}",
        "test",
        {"metrics": {"accuracy": acc + s / 100, "class_accuracy": acc - 0.1}},
      )
    for prefix in study_tables.ABLATIONS:
      if prefix.startswith("ablation_"):
        put(f"{prefix}_s{s}", "test", localize_metrics(5.0))
  # The scale point: a better pretext accuracy, a worse Trans MAE than the quickstart's.
  put("scale_pretext", "test", pretext_metrics(0.62))
  put("scale_pretext", "test_far", pretext_metrics(0.5))
  put("scale_pretext", "train", {"steps": 2940, "wall": "58m 10s", "frames_per_s": 6.7})
  put("scale_localize_s0", "test", localize_metrics(2.5))
  put("scale_localize_s0", "test_far", localize_metrics(4.0))
  put(
    "scale_localize_s0",
    "test.headings",
    {"frames": 60, "true_near_0": 20, "true_near_180": 40, "pred_near_180": 41, "pred_near_0": 19},
  )
  put("scale_localize_s0", "train", {"steps": 1200, "wall": "22m 05s", "frames_per_s": 7.2})
  monkeypatch.setattr(study_tables, "RUNS", root)
  return root


def page(*blocks: str) -> str:
  return "\n".join(f"intro\n<!-- study:{b} -->\nold {b}\n<!-- /study -->\n" for b in blocks)


def test_every_block_is_printed_from_the_runs(runs):
  blocks = [b for b in study_tables.BLOCKS if b != "pointloc"]  # no PointLoc runs here
  text, kept = study_tables.rewrite(page(*blocks))
  assert kept == [] and "old " not in text and text.count("<!-- /study -->") == len(blocks)
  assert "**83.8%** on `test`" in text and "between 50% and 73%" in text
  assert "`0003` is read as `0007` 38% of the time" in text  # 30 / 80
  # Table II row of the pretrained arm: mean ± std over seeds 1.0, 1.1, 1.2 times the column.
  assert "| Ours (pretrained) | 1.10 ± 0.08 | 2.20 ± 0.16 |" in text
  assert "Trans MAE 8.00, 8.80 and 9.60 m" in text and "do not overlap." in text
  assert "3 of 3 baseline seeds predict one heading" in text and "20 at a yaw near 0°" in text
  assert "pretext 12,600 steps, 41% pretext accuracy (the README's quickstart)" in text
  assert "| Ours (pre-trained, fine-tuned) | 81.0 ± 0.8% | 70.0 ± 0.0% |" in text
  assert "| rotation loss | vector cosine (CosineEmbeddingLoss) | pretrained | 40.0 ± 0.0 |" in text
  assert (
    "- rotation loss, vector cosine (CosineEmbeddingLoss): Trans MAE 40.0 ± 0.0 m (seeds "
    "40.0 to 40.0) against the pretrained arm's 8.80 ± 0.65 m: worse, beyond both"
  ) in text
  assert (
    "vector cosine loss: Trans MAE 40.0 ± 0.0 m (seeds 40.0 to 40.0) against the vector "
    "cosine arm's 40.0 ± 0.0 m: within the seed spreads." in text
  )
  assert "| localize_pretrained_s0 | 1200 | 1h 04m 32s | 48.6 |" in text
  assert (
    "From step 750 to step 1,200, seed 0's eval error (in training) went\nfrom 1.3 to 0.8 m" in text
  )
  assert (
    "| small (D = 512, 4 heads; Adam 3e-4) | 62.0% | 50.0% | 20.00 | 55.0 | 2.5 | "
    "62.5% | 1h 20m 15s (58m 10s + 22m 05s) |"
  ) in text
  assert (
    "At different budgets (pretext, localization steps: 2,940 + 1,200, 12,600 + 1,200; "
    "one seed), the `small` preset moves pretext accuracy from 41.0% to 62.0% (toward the "
    "paper's ~95%) and the Trans MAE from 16.00 to 20.00 m (away from the paper's 5.23 m)."
  ) in text
  assert (
    "The tiny run predicts 60 of the 60 headings near ±180° (truth: 40); on `test_far` its "
    "Trans MAE is 16.0 m. The small run predicts 41 of the 60 headings"
  ) in text
  assert "PointLoc" not in text  # no pointloc runs collected: no row
  assert study_tables.rewrite(text)[0] == text  # a re-run of the same runs changes nothing


def test_a_block_whose_runs_are_missing_is_left_and_named(runs):
  (runs / "classify_scratch_s2" / "test.json").unlink()
  text, kept = study_tables.rewrite(page("transfer", "per_seed"))
  assert "old transfer" in text and "old per_seed" not in text
  assert len(kept) == 1 and kept[0].startswith("transfer (missing ")
  assert kept[0].endswith("runs/classify_scratch_s2/test.json)")
  with pytest.raises(SystemExit, match="unknown block 'nope'"):
    study_tables.rewrite(page("nope"))


def test_the_ablation_table_shows_the_rows_it_has_and_names_the_others(runs):
  for s in study.SEEDS:
    (runs / f"ablation_rotnorm_l2_s{s}" / "test.json").unlink()
  (runs / "ablation_input_scaled_s1" / "test.json").unlink()  # one seed short: no row
  text, kept = study_tables.rewrite(page("ablation"))
  assert kept == [] and "| rotation loss | vector cosine" in text
  assert "| input channels |" in text and "L2-normalized" not in text and "xyz / 10 m" not in text
  assert "Not run yet: `ablation_rotnorm_l2_s{0,1,2}`, `ablation_input_scaled_s{0,1,2}`" in text


def test_a_worse_pretrained_arm_is_called_so(runs):
  for s in study.SEEDS:  # pretrained 10x the baseline's errors
    for split in ("test", "test_far"):
      (runs / f"localize_pretrained_s{s}" / f"{split}.json").write_text(
        json.dumps(localize_metrics(30.0 + s / 10))
      )
  text, _ = study_tables.rewrite(page("per_seed", "verdict"))
  assert "do not overlap: every baseline seed is better." in text
  assert "**no, on `test`**" in text and "m (+871%)**" in text


def test_an_empty_block_is_filled_and_its_neighbours_kept(runs):
  text = (
    "a\n<!-- study:per_seed -->\n<!-- /study -->\nkept prose\n<!-- study:pointloc -->\n"
    "<!-- /study -->\nb\n"
  )
  new, kept = study_tables.rewrite(text)
  assert len(kept) == 1 and kept[0].startswith("pointloc (missing ")  # no PointLoc runs here
  assert "kept prose" in new and new.count("<!-- /study -->") == 2 and "Per seed:" in new
  assert study_tables.rewrite(new)[0] == new


def test_pointloc_joins_table_ii_and_is_compared_with_both_arms(runs):
  for s in study.SEEDS:
    for split in ("test", "test_far"):
      (runs / f"pointloc_s{s}").mkdir(exist_ok=True)
      (runs / f"pointloc_s{s}" / f"{split}.json").write_text(json.dumps(localize_metrics(2.0)))
  text, kept = study_tables.rewrite(page("localize_test", "pointloc"))
  assert kept == [] and "| PointLoc (Wang et al.) |" in text
  assert "above the pretrained arm's" in text and "below the from-scratch arm's" in text


def test_an_unknown_run_name_is_refused(capsys):
  with pytest.raises(SystemExit):
    study.main(["list", "--only=localize_scratch_s9"])
  assert "no run named localize_scratch_s9" in capsys.readouterr().err


def test_the_committed_page_marks_only_known_blocks():
  names = study_tables.MARK.findall(study_tables.PAGE.read_text())
  assert names and {n for _, n, _, _ in names} <= set(study_tables.BLOCKS)


def test_collect_copies_what_the_tables_need(tmp_path):
  out, dest = tmp_path / "out", tmp_path / "runs"
  r = study.Run("localize_scratch_s0", "reproduction", "localize:tiny", ("seed=0",), ("test",))
  work = out / r.name
  (work / "checkpoints" / "1200").mkdir(parents=True)
  (work / "eval" / "test").mkdir(parents=True)
  (work / "eval" / "test" / "metrics.json").write_text(json.dumps(localize_metrics(1.0)))
  (work / "eval" / "test" / "predictions.csv").write_text(
    "sequence_id,frame_id,true_yaw,pred_yaw\n0,0,0.1,3.1\n0,1,3.0,-3.1\n0,2,-3.1,3.1\n"
  )
  (work / "metrics.jsonl").write_text(json.dumps({"step": 1200, "loss": 1.0}) + "\n")
  # Two sessions (a resume): the wall time is their sum, frames/s the last one's.
  (out / f"{r.name}.log").write_text(
    "steps       600 / 1200\ntime        1h 59m 50s, 40.0 "
    "frames/s\nsteps       1200 / 1200\ntime        4m 32s, 48.6 "
    "frames/s\n"
  )
  assert study.collect([r], out, dest) == 1
  assert json.loads((dest / r.name / "test.json").read_text()) == localize_metrics(1.0)
  assert json.loads((dest / r.name / "test.headings.json").read_text()) == {
    "frames": 3,
    "true_near_180": 2,
    "true_near_0": 1,
    "pred_near_180": 3,
    "pred_near_0": 0,
  }
  train = json.loads((dest / r.name / "train.json").read_text())
  assert (train["steps"], train["wall"], train["frames_per_s"]) == (1200, "2h 04m 22s", 48.6)
  assert train["command"] == (
    "python train.py --config=localize:tiny --workdir=$OUT/localize_scratch_s0 --config.seed=0"
  )
  # An evaluation older than the last checkpoint is not collected.
  (work / "checkpoints" / "1300").mkdir()
  assert study.collect([r], out, tmp_path / "again") == 0


def test_the_run_table_is_consistent():
  names = study.by_name()
  assert len(names) == len(study.RUNS)  # unique names
  for r in study.RUNS:
    assert r.init_from is None or r.init_from in names, r
    assert r.config.split(":")[0] in ("pretext", "localize", "classify", "pointloc")


def test_the_scale_point_says_when_its_budget_is_the_quickstarts(runs):
  train = json.loads((runs / "pretext_quickstart" / "train.json").read_text())
  (runs / "pretext_quickstart" / "train.json").write_text(json.dumps({**train, "steps": 2940}))
  text = study_tables.scale_block()
  assert text.count("\n| ") == 4  # header rule, tiny, small, paper
  assert (
    "At the same budget (2,940 pretext steps, then 1,200 localization steps, one seed), the "
    "`small` preset"
  ) in text


@pytest.mark.parametrize(
  "before,after,target,higher,word",
  [
    (0.72, 0.84, 0.95, True, "toward"),
    (0.72, 0.96, 0.95, True, "past"),
    (0.72, 0.60, 0.95, True, "away from"),
    (12.7, 4.0, 5.23, False, "past"),
    (12.7, 8.0, 5.23, False, "toward"),
    (12.7, 20.0, 5.23, False, "away from"),
  ],
)
def test_a_move_is_named_against_the_papers_figure(before, after, target, higher, word):
  assert study_tables._toward(before, after, target, higher) == word
