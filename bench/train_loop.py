"""End-to-end training throughput: train.py itself (input pipeline, host-to-device transfer,
on-device slicing, logging) with and without prefetching, against the bare step.

    python bench/train_loop.py [--recipe=pretext:tiny] [--steps=200] [--rounds=3]

Every row comes from one run on one machine, the rows alternated round by round:

- **bare step**: ``bench/train_step.py``'s median step time for the recipe's preset, with the
  recipe's slicing sort (a fresh subprocess, with the huge-page tunable that ``train.py`` sets
  for itself);
- **train.py, prefetch N**: a real ``train.py`` run of ``--steps`` steps in a temporary
  workdir, with evaluation and checkpoints pushed past the end. The figure is the median of
  the frames/s that train.py logs (it leaves out compilation, evaluation and saving).

The gap between the two is what the loop around the step costs.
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


def train_py_fps(recipe: str, steps: int, prefetch: int, workdir: pathlib.Path) -> float:
  """Median logged frames/s of a train.py run, skipping the first log window (warm-up)."""
  command = [
    sys.executable,
    str(ROOT / "train.py"),
    f"--config={recipe}",
    f"--workdir={workdir}",
    f"--config.num_steps={steps}",
    f"--config.prefetch={prefetch}",
    f"--config.eval_every={steps + 1}",
    f"--config.checkpoint_every={steps + 1}",
    "--config.log_every=10",
    "--config.tensorboard=False",
  ]
  # train.py sits in ROOT, which Python puts first on its path: the checkout's package runs.
  subprocess.run(command, check=True, capture_output=True, text=True)
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  fps = [r["frames_per_s"] for r in records if "frames_per_s" in r][1:]
  return statistics.median(fps)


def bare_step_fps(preset: str, sort: str, task: str) -> float:
  """The bare train step's frames/s, from bench/train_step.py in a subprocess: it re-executes
  itself with the huge-page tunable train.py sets, or the comparison would measure glibc's page
  faults, not the loop."""
  with tempfile.TemporaryDirectory() as tmp:
    out = pathlib.Path(tmp) / "step.json"
    subprocess.run(
      [
        sys.executable,
        str(ROOT / "bench" / "train_step.py"),
        f"--presets={preset}",
        f"--sort={sort}",
        f"--task={task}",
        "--steps=20",
        "--warmup=3",
        f"--out={out}",
      ],
      check=True,
      capture_output=True,
      text=True,
    )
    return json.loads(out.read_text())["presets"][preset]["derived"]["train_fps"]


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--recipe", default="pretext:tiny")
  parser.add_argument("--steps", type=int, default=200)
  parser.add_argument("--prefetch", default="0,2", help="prefetch depths to compare")
  parser.add_argument("--rounds", type=int, default=3, help="alternated rounds of every run")
  args = parser.parse_args()
  sys.path.insert(0, str(ROOT))
  from slicetr_jax.training import recipe as recipe_lib  # noqa: E402 (after the path)

  config = recipe_lib.load(args.recipe, ROOT / "configs")
  sort = config.slicing.sort
  depths = [int(d) for d in args.prefetch.split(",")]
  names = ["bare step (bench/train_step.py)"] + [f"train.py, prefetch {d}" for d in depths]
  runs: dict[str, list[float]] = {name: [] for name in names}
  # Rounds alternate the runs, so that a drift in the machine's speed hits all of them alike.
  for _ in range(args.rounds):
    runs[names[0]].append(bare_step_fps(config.model, sort, config.task))
    for name, depth in zip(names[1:], depths):
      with tempfile.TemporaryDirectory() as tmp:
        runs[name].append(train_py_fps(args.recipe, args.steps, depth, pathlib.Path(tmp)))
  print(
    f"# {args.recipe}: batch {config.batch_size}, Nmax {config.max_points}, slicing sort "
    f"{sort}, {args.steps} steps, {args.rounds} alternated rounds; {os.cpu_count()} cores"
  )
  bare = statistics.median(runs[names[0]])
  print("| run | frames/s (median) | per round | of the bare step |\n| --- | ---: | --- | ---: |")
  for name, values in runs.items():
    fps = statistics.median(values)
    each = ", ".join(f"{v:.1f}" for v in values)
    print(f"| {name} | {fps:.1f} | {each} | {fps / bare:.0%} |")


if __name__ == "__main__":
  main()
