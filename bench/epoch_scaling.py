"""Epoch time against dataset size: one epoch of ``train.py`` on growing slices of a split.

    python bench/epoch_scaling.py [--recipe=pretext:tiny] [--repeats=3]
        [--splits="train[:25%],train,train+unlabeled+test+test_far"]

Each row is a real ``train.py`` run of exactly one epoch over one split (TFDS slicing syntax
picks the sizes), with evaluation and checkpointing pushed past the end and one log record for
the whole epoch. ``train.py`` times the epoch from the end of the first step, so compilation is
left out; the epoch time here is the frames after the first batch over that rate.

If the epoch time is linear in frames, the time per frame is the same in every row: the last
column, against the largest split, shows how far it strays. Each split runs ``--repeats``
times, interleaved with the others, and the median counts. All rows come from one run on one
machine.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

from _measure import cpu_name  # noqa: E402


def epoch(recipe: str, split: str, workdir: pathlib.Path) -> dict[str, float]:
  """Steps and frames/s of one train.py epoch over ``split`` (compilation left out)."""
  never = 10**9
  command = [
    sys.executable,
    str(ROOT / "train.py"),
    f"--config={recipe}",
    f"--workdir={workdir}",
    f"--config.train_split={split}",
    "--config.num_epochs=1",
    "--config.num_steps=0",
    f"--config.eval_every={never}",
    f"--config.checkpoint_every={never}",
    f"--config.log_every={never}",
    "--config.tensorboard=False",
  ]
  done = subprocess.run(
    command, capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT))
  )
  if done.returncode:
    raise SystemExit(f"epoch_scaling.py: train.py failed on {split}:\n{done.stderr[-2000:]}")
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  last = [r for r in records if "frames_per_s" in r][-1]
  return {"steps": max(r["step"] for r in records), "frames_per_s": last["frames_per_s"]}


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--recipe", default="pretext:tiny")
  parser.add_argument(
    "--splits",
    default="train[:25%],train,train+unlabeled+test+test_far",
    help="comma-separated splits, TFDS slicing allowed, smallest first",
  )
  parser.add_argument(
    "--repeats",
    type=int,
    default=3,
    help="runs per split, interleaved over the splits; the median counts",
  )
  args = parser.parse_args()
  from slicetr_jax.training import recipe as recipe_lib  # after the path

  config = recipe_lib.load(args.recipe, ROOT / "configs")
  batch = config.batch_size

  splits = [s.strip() for s in args.splits.split(",") if s.strip()]
  seconds: dict[str, list[float]] = {split: [] for split in splits}
  steps: dict[str, int] = {}
  for r in range(args.repeats):  # interleaved, so that a drift of the machine hits every split
    for split in splits:
      with tempfile.TemporaryDirectory() as tmp:
        result = epoch(args.recipe, split, pathlib.Path(tmp))
      steps[split] = result["steps"]
      timed = (result["steps"] - 1) * batch  # the first step compiles and is not timed
      seconds[split].append(timed / result["frames_per_s"])
      print(
        f"[{split}] run {r + 1}: {result['steps']} steps, {seconds[split][-1]:.1f} s",
        file=sys.stderr,
        flush=True,
      )
  rows = []
  for split in splits:
    median = statistics.median(seconds[split])
    timed = (steps[split] - 1) * batch
    rows.append(
      (
        split,
        steps[split],
        steps[split] * batch,
        median,
        median / timed * 1e3,
        min(seconds[split]),
        max(seconds[split]),
      )
    )

  per_frame_ref = rows[-1][4]
  print(
    f"# {args.recipe} ({config.dataset}): one epoch per split, batch {batch}, Nmax "
    f"{config.max_points}, slicing sort={config.slicing.sort}; {cpu_name()}, "
    f"{os.cpu_count()} cores"
  )
  print(f"# median of {args.repeats} runs per split, interleaved")
  print("| split | steps | frames | epoch s (after step 1) | range s | ms/frame | vs the largest |")
  print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
  for split, n, frames, median, per_frame, low, high in rows:
    print(
      f"| {split} | {n} | {frames} | {median:.1f} | {low:.1f}-{high:.1f} | {per_frame:.2f} | "
      f"{per_frame / per_frame_ref - 1:+.1%} |"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
