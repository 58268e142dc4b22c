"""The study of docs/results.md: every run it reports, trained, evaluated and collected.

    python scripts/study.py run [--group G ...] [--out /tmp/slicetr_study]   # train + eval
    python scripts/study.py collect [--out ...]        # -> docs/results/runs/<run>/*.json
    python scripts/study.py list                       # the runs, their groups and commands
    python scripts/study_tables.py                     # rewrite the page's tables from them

Every run is a ``train.py`` command and an ``eval.py`` command on the built-in world
(``synthetic_town/tiny``, ``synthetic_objects/tiny``) unless a real dataset is named. A run
resumes from its workdir, and one whose evaluation exists for its last step is skipped, so
rerunning continues where it stopped. ``collect`` copies each run's small outputs (the
``metrics.json`` of every evaluated split, the training summary, and the heading counts of its
predictions) into ``docs/results/runs/``, which is committed beside the page:
``study_tables.py`` prints every table of the page from those files alone.

Groups: ``reproduction`` (pretext, and localization pretrained / from scratch, 3 seeds),
``pretraining`` (the quickstart's shorter pre-training), ``transfer`` (Table I: classification
fine-tuned / from scratch, 3 seeds), ``ablation`` (the interpretations, 3 seeds each) and
``pointloc`` (Table II's PointLoc row, 3 seeds) and ``scale`` (the ``pretraining`` group's
budget with the ``small`` preset: one step up in scale).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import pathlib
import re
import shutil
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slicetr_jax.training import monitor  # noqa: E402

RUNS_DIR = ROOT / "docs" / "results" / "runs"
SEEDS = (0, 1, 2)
# The pretext run every fine-tuned arm starts from.
PRETEXT = "pretext"


@dataclasses.dataclass(frozen=True)
class Run:
  """One train.py run and the splits eval.py scores it on."""

  name: str
  group: str
  config: str
  overrides: tuple[str, ...] = ()
  splits: tuple[str, ...] = ("test",)
  init_from: str | None = None  # another run's name

  def train_argv(self, out: pathlib.Path) -> list[str]:
    argv = [sys.executable, "train.py", f"--config={self.config}", f"--workdir={out / self.name}"]
    argv += [f"--config.{o}" for o in self.overrides]
    if self.init_from:
      argv.append(f"--config.init_from={out / self.init_from}")
    return argv

  def eval_argv(self, out: pathlib.Path) -> list[str]:
    return [
      sys.executable,
      "eval.py",
      f"--workdir={out / self.name}",
      f"--split={','.join(self.splits)}",
    ]


def _seeded(
  name: str,
  group: str,
  config: str,
  overrides: tuple[str, ...] = (),
  splits: tuple[str, ...] = ("test", "test_far"),
  init_from: str | None = PRETEXT,
) -> list[Run]:
  return [
    Run(f"{name}_s{s}", group, config, (f"seed={s}",) + overrides, splits, init_from) for s in SEEDS
  ]


# The interpretations (docs/results.md, "Interpretations"), 3 seeds each, the localize:tiny
# budget. The head and loss options fine-tune from the pretext backbone (against
# localize_pretrained); the input options change what the backbone reads, so a backbone
# pre-trained on xyz would not fit them: they train from scratch (against localize_scratch).
# The small preset's learning rate: at the recipes' 1e-3, its pretext run went unstable after
# ~1,000 steps (gradient norm from ~100 to 5,000-12,000, accuracy back to chance).
SMALL = ("model=small", "slicing.points_per_slice=512", "optimizer.learning_rate=3e-4")

ABLATIONS = {
  "rotloss_vector": (("pose_loss.rotation=vector_cosine",), PRETEXT),
  # A unit-vector output needs the length-blind loss (ModelConfig refuses it with per_angle).
  "rotnorm_l2": (("pose_head.rotation_norm=l2", "pose_loss.rotation=vector_cosine"), PRETEXT),
  "input_spherical": (("input.channels=spherical",), None),
  "input_scaled": (("input.scale=10.0",), None),
}

RUNS: list[Run] = [
  Run(PRETEXT, "reproduction", "pretext:tiny", ("num_epochs=300",), ("test", "test_far")),
  *_seeded("localize_pretrained", "reproduction", "localize:tiny"),
  *_seeded("localize_scratch", "reproduction", "localize:tiny", init_from=None),
  Run("pretext_quickstart", "pretraining", "pretext:tiny", (), ("test", "test_far")),
  Run(
    "localize_quickstart_s0",
    "pretraining",
    "localize:tiny",
    ("seed=0",),
    ("test", "test_far"),
    "pretext_quickstart",
  ),
  *_seeded("classify_pretrained", "transfer", "classify:tiny", splits=("test",)),
  *_seeded("classify_scratch", "transfer", "classify:tiny", splits=("test",), init_from=None),
  *[
    r
    for name, (o, init) in ABLATIONS.items()
    for r in _seeded(f"ablation_{name}", "ablation", "localize:tiny", o, init_from=init)
  ],
  *_seeded("pointloc", "pointloc", "pointloc:tiny", init_from=None),
  # One step up in scale: the quickstart's budget (the `pretraining` group) with the `small`
  # preset (D = 512, 4 heads) in place of `tiny`, and its learning rate (SMALL).
  Run("scale_pretext", "scale", "pretext:tiny", SMALL, ("test", "test_far")),
  Run(
    "scale_localize_s0",
    "scale",
    "localize:tiny",
    ("seed=0",) + SMALL,
    ("test", "test_far"),
    "scale_pretext",
  ),
]


def by_name() -> dict[str, Run]:
  return {r.name: r for r in RUNS}


def _latest_step(workdir: pathlib.Path) -> int | None:
  steps = [int(p.name) for p in (workdir / "checkpoints").glob("*") if p.name.isdigit()]
  return max(steps) if steps else None


def _evaluated(run: Run, out: pathlib.Path) -> bool:
  step = _latest_step(out / run.name)
  for split in run.splits:
    path = out / run.name / "eval" / split / "metrics.json"
    if step is None or not path.exists() or json.loads(path.read_text())["step"] != step:
      return False
  return True


def _finished(workdir: pathlib.Path) -> bool:
  log = workdir.with_suffix(".log")
  return log.exists() and bool(re.search(r"^steps\s+(\d+) / \1\b", log.read_text(), re.M))


def _call(argv: list[str], log: pathlib.Path) -> None:
  with open(log, "a") as f:
    f.write(f"== {' '.join(argv)}\n")
    f.flush()
    code = subprocess.call(argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
  if code:
    raise SystemExit(f"study: {' '.join(argv[1:3])} failed with exit status {code}; see {log}")


def run(runs: list[Run], out: pathlib.Path) -> None:
  out.mkdir(parents=True, exist_ok=True)
  for i, r in enumerate(runs, 1):
    if _evaluated(r, out) and _finished(out / r.name):
      print(f"[{i}/{len(runs)}] {r.name}: done")
      continue
    if r.init_from and not _finished(out / r.init_from):
      raise SystemExit(
        f"study: {r.name} fine-tunes from {r.init_from}, which has not finished; "
        f"run its group ({by_name()[r.init_from].group}) first"
      )
    started = time.perf_counter()
    print(f"[{i}/{len(runs)}] {r.name}: {' '.join(r.train_argv(out)[1:])}", flush=True)
    log = out / f"{r.name}.log"
    if not _finished(out / r.name):
      _call(r.train_argv(out), log)
    _call(r.eval_argv(out), log)
    print(f"  {time.perf_counter() - started:.0f} s", flush=True)


def _headings(predictions: pathlib.Path) -> dict:
  """How the true headings split (near 0° or near ±180°) and how many predictions fall in the
  majority's half: a network that collapses to one heading scores all of one half."""
  with open(predictions) as f:
    rows = list(csv.DictReader(f))
  near_pi = lambda yaw: abs(math.remainder(float(yaw), 2 * math.pi)) > math.pi / 2
  true = [near_pi(r["true_yaw"]) for r in rows]
  pred = [near_pi(r["pred_yaw"]) for r in rows]
  return {
    "frames": len(rows),
    "true_near_180": sum(true),
    "true_near_0": len(rows) - sum(true),
    "pred_near_180": sum(pred),
    "pred_near_0": len(rows) - sum(pred),
  }


def wall_seconds(wall: str) -> int:
  """'1h 04m 34s' or '3m 10s' -> seconds."""
  h = re.search(r"(\d+)h", wall)
  m, s = re.search(r"(\d+)m (\d+)s", wall).groups()
  return (int(h.group(1)) * 3600 if h else 0) + int(m) * 60 + int(s)


def wall_text(seconds: int) -> str:
  h, rest = divmod(int(seconds), 3600)
  return f"{h}h {rest // 60:02d}m {rest % 60:02d}s" if h else f"{rest // 60}m {rest % 60:02d}s"


def _train_summary(log: pathlib.Path, workdir: pathlib.Path) -> dict:
  text = log.read_text() if log.exists() else ""
  times = re.findall(r"^time\s+((?:\d+h )?\d+m \d+s)(?:, ([\d.]+) frames/s)?", text, re.M)
  records = monitor.read_metrics(workdir)  # each step once, also across resumes
  last_eval = next((r for r in reversed(records) if any(k.startswith("eval_") for k in r)), {})
  # A resumed run's log holds one summary per session: the wall time is their sum.
  wall = wall_text(sum(wall_seconds(t) for t, _ in times)) if times else None
  fps = times[-1][1] if times else None
  return {
    "steps": records[-1]["step"] if records else None,
    "wall": wall,
    "frames_per_s": float(fps) if fps else None,
    "last_eval": {k: v for k, v in last_eval.items() if k.startswith("eval_")},
    "eval_curve": [
      {
        "step": r["step"],
        **{
          k: v
          for k, v in r.items()
          if k in ("eval_loss", "eval_accuracy", "eval_translation_error_m")
        },
      }
      for r in records
      if "eval_loss" in r
    ],
  }


# The page's figures: (run, file under its eval/test/) -> docs/images/results/<name>.
IMAGES = {
  ("pretext", "training_curves.png"): "pretext_curves.png",
  ("pretext", "confusion.png"): "pretext_confusion.png",
  **{
    (f"localize_{arm}_s0", "trajectory.png"): f"trajectory_{arm}_s0.png"
    for arm in ("pretrained", "scratch")
  },
  **{
    (f"localize_{arm}_s0", "training_curves.png"): f"localize_curves_{arm}_s0.png"
    for arm in ("pretrained", "scratch")
  },
  ("localize_pretrained_s0", "error_cdf.png"): "error_cdf_pretrained_s0.png",
}
IMAGES_DIR = ROOT / "docs" / "images" / "results"


def collect(runs: list[Run], out: pathlib.Path, dest: pathlib.Path = RUNS_DIR) -> int:
  """Copies what the tables need of every evaluated run into ``dest``; returns how many."""
  done = 0
  for r in runs:
    if not _evaluated(r, out):
      continue
    target = dest / r.name
    target.mkdir(parents=True, exist_ok=True)
    for split in r.splits:
      source = out / r.name / "eval" / split
      shutil.copyfile(source / "metrics.json", target / f"{split}.json")
      if (source / "predictions.csv").exists() and "true_yaw" in (
        source / "predictions.csv"
      ).open().readline():
        (target / f"{split}.headings.json").write_text(
          json.dumps(_headings(source / "predictions.csv"), indent=1) + "\n"
        )
    summary = _train_summary(out / f"{r.name}.log", out / r.name)
    summary["command"] = " ".join(
      ["python"] + [a.replace(str(out), "$OUT") for a in r.train_argv(out)[1:]]
    )
    (target / "train.json").write_text(json.dumps(summary, indent=1) + "\n")
    if dest == RUNS_DIR:  # the page's own runs: their figures too
      for (name, file), image in IMAGES.items():
        if name == r.name and (out / r.name / "eval" / "test" / file).exists():
          shutil.copyfile(out / r.name / "eval" / "test" / file, IMAGES_DIR / image)
    done += 1
  return done


def main(argv: list[str]) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("action", choices=("run", "collect", "list"))
  parser.add_argument(
    "--out",
    type=pathlib.Path,
    default=pathlib.Path("/tmp/slicetr_study"),
    help="where the runs' workdirs and logs go",
  )
  parser.add_argument("--group", action="append", help="only these groups (default: all)")
  parser.add_argument("--only", action="append", help="only these runs")
  args = parser.parse_args(argv)
  groups = sorted({r.group for r in RUNS})
  if args.group and set(args.group) - set(groups):
    parser.error(f"--group: expected some of {', '.join(groups)}, got {args.group}")
  if args.only and set(args.only) - {r.name for r in RUNS}:
    parser.error(
      f"--only: no run named {', '.join(sorted(set(args.only) - {r.name for r in RUNS}))}"
      "; `study.py list` names them"
    )
  runs = [
    r
    for r in RUNS
    if (not args.group or r.group in args.group) and (not args.only or r.name in args.only)
  ]
  out = args.out.expanduser().resolve()
  if args.action == "list":
    for r in runs:
      print(f"{r.group:<13} {r.name:<32} {' '.join(r.train_argv(pathlib.Path('$OUT'))[1:])}")
  elif args.action == "run":
    run(runs, out)
  else:
    print(f"collected {collect(runs, out)} run(s) into {RUNS_DIR}")
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
