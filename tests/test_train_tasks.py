"""Training runs of the fine-tuning tasks: localization and classification, from a pretext
checkpoint, and a real dataset selected by name (in this process: ``train_and_evaluate``)."""

import numpy as np
import pytest

from checkpoints import make_checkpoint
from slicetr_jax.data import datasets, pipeline
from slicetr_jax.training import checkpoint, loop, monitor
from train_runs import config, metrics, train


@pytest.fixture(scope="module")
def pretext_run(tfds_dir, tmp_path_factory):
  """An (untrained) pretext checkpoint to fine-tune from: init_from only needs its layout, the
  SHALLOW runs' one pair."""
  workdir = tmp_path_factory.mktemp("pretext")
  make_checkpoint(workdir, config("pretext:tiny", tfds_dir))
  return workdir


def test_localize_fine_tunes_from_the_pretext_run(tfds_dir, pretext_run, tmp_path, capsys):
  summary = train("localize:tiny", tfds_dir, tmp_path, init_from=str(pretext_run), num_steps=10)
  assert "backbone from" in capsys.readouterr().err
  last = metrics(tmp_path)[-1]
  assert last["step"] == 10 and np.isfinite(last["loss"])
  assert last["translation_error_m"] > 0 and 0 <= last["eval_rotation_error_deg"] <= 180
  assert "translation_error_m" in monitor.format_summary(summary)
  meta = checkpoint.read_meta(checkpoint.manager(tmp_path))
  assert meta["task"] == "localize" and "init_from" in meta
  assert len(meta["translation_mean"]) == 3 and min(meta["translation_std"]) > 0


def test_classify_trains_on_the_built_in_objects(tfds_dir, pretext_run, tmp_path):
  train("classify:tiny", tfds_dir, tmp_path, init_from=str(pretext_run), num_steps=10)
  last = metrics(tmp_path)[-1]
  assert last["step"] == 10 and 0 <= last["eval_accuracy"] <= 1
  assert 0 <= last["eval_class_accuracy"] <= 1
  assert checkpoint.read_meta(checkpoint.manager(tmp_path))["num_classes"] == 8


def test_a_task_refuses_a_dataset_without_its_feature(tfds_dir, tmp_path):
  with pytest.raises(loop.ConfigError, match="task 'classify' needs a 'label' feature"):
    loop.build(config("classify:tiny", tfds_dir, dataset="synthetic_town/tiny"), tmp_path)


def test_localize_selects_a_real_dataset_by_name(tfds_dir, kitti_dir, tmp_path):
  # The shared fixture has 4 scans but all 4,541 poses: the strict default refuses it, before
  # anything compiles; under skip the same dataset name gives its 4 frames.
  with pytest.raises(loop.ConfigError, match="4537 of 4541 poses have no scan"):
    loop.build(
      config(
        "localize:tiny",
        tmp_path / "tfds",
        dataset="kitti_odometry/seq00",
        manual_dir=str(kitti_dir),
      ),
      tmp_path / "strict",
    )
  builder = datasets.prepare("kitti_odometry/seq00", tmp_path / "tfds", kitti_dir, "skip")
  batch = next(
    iter(
      pipeline.make_loader(
        datasets.open_split(builder, "train"),
        pipeline.PipelineConfig(batch_size=4, max_points=2048),
      )
    )
  )
  assert batch["points"].shape == (4, 2048, 4) and batch["pose"].shape == (4, 6)
