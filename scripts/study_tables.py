"""Rewrites the generated parts of docs/results.md from the study's collected runs.

    python scripts/study_tables.py            # rewrite the page from docs/results/runs/
    python scripts/study_tables.py --check    # exit 1 if the page differs from what they give
    python scripts/study_tables.py --print    # print the blocks instead

The page marks every generated part ``<!-- study:NAME -->`` ... ``<!-- /study -->``. Each block
is printed from ``docs/results/runs/<run>/`` alone (``scripts/study.py collect`` writes them:
the ``metrics.json`` of each split as ``<split>.json``, ``train.json``, heading counts): a
re-run of the study, collected, can be diffed against the committed page. A block whose runs
are missing is left as it is, and named.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re
import sys
from typing import Callable

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "results.md"
RUNS = ROOT / "docs" / "results" / "runs"
SEEDS = (0, 1, 2)

ARMS = {"pretrained": "Ours (pretrained)", "scratch": "Ours (baseline, from scratch)"}
TABLE2 = [
  ("mae_yaw_deg", "Yaw (°)"),
  ("mae_roll_deg", "Roll (°)"),
  ("mae_pitch_deg", "Pitch (°)"),
  ("rot_mae_deg", "Rot (°)"),
  ("mae_x_m", "X (m)"),
  ("mae_y_m", "Y (m)"),
  ("mae_z_m", "Z (m)"),
  ("trans_mae_m", "Trans (m)"),
]
TABLE2_MAX = [
  ("rot_max_deg", "Rot max (°)"),
  ("max_x_m", "X max (m)"),
  ("max_y_m", "Y max (m)"),
  ("max_z_m", "Z max (m)"),
  ("trans_max_m", "Trans max (m)"),
]
TABLE3 = [
  ("rmse_yaw_deg", "Yaw (°)"),
  ("rmse_roll_deg", "Roll (°)"),
  ("rmse_pitch_deg", "Pitch (°)"),
  ("rot_rmse_deg", "Rot (°)"),
  ("rmse_x_m", "X (m)"),
  ("rmse_y_m", "Y (m)"),
  ("rmse_z_m", "Z (m)"),
  ("trans_rmse_m", "Trans (m)"),
]
SUMMARY = [
  ("translation_error_m", "mean error (m)"),
  ("translation_error_median_m", "median error (m)"),
  ("rotation_angle_deg", "mean rotation (°)"),
  ("within_5m_5deg", "within 5 m, 5°"),
  ("within_1m_2deg", "within 1 m, 2°"),
]
# run prefix -> (option, value, the arm it is compared with)
ABLATIONS = {
  "localize_pretrained": ("(defaults, pretrained)", "per-angle loss, LayerNorm, xyz in m", ""),
  "ablation_rotloss_vector": ("rotation loss", "vector cosine (CosineEmbeddingLoss)", "pretrained"),
  "ablation_rotnorm_l2": (
    "rotation branch",
    "L2-normalized output, vector cosine loss",
    "vector cosine",
  ),
  "localize_scratch": ("(defaults, from scratch)", "per-angle loss, LayerNorm, xyz in m", ""),
  "ablation_input_spherical": (
    "input channels",
    "spherical (azimuth, elevation, range)",
    "scratch",
  ),
  "ablation_input_scaled": ("input scaling", "xyz / 10 m", "scratch"),
}


class Missing(Exception):
  """A block's runs are not (all) collected."""


def _shown(path: pathlib.Path) -> str:
  return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def load(run: str, name: str) -> dict:
  path = RUNS / run / f"{name}.json"
  if not path.exists():
    raise Missing(_shown(path))
  return json.loads(path.read_text())


def overall(run: str, split: str) -> dict:
  return load(run, split)["metrics"]["overall"]


def seeds(prefix: str, split: str) -> list[dict]:
  return [overall(f"{prefix}_s{s}", split) for s in SEEDS]


def cell(values: list[float], percent: bool = False) -> str:
  scale = 100 if percent else 1
  mean, std = np.mean(values) * scale, np.std(values) * scale
  digits = 1 if percent or abs(mean) >= 10 else 2
  return f"{mean:.{digits}f} ± {std:.{digits}f}" + ("%" if percent else "")


def table(rows: dict[str, list[dict]], columns, first: str = "run") -> str:
  out = [
    f"| {first} | " + " | ".join(c for _, c in columns) + " |",
    "| --- |" + " ---: |" * len(columns),
  ]
  for name, runs in rows.items():
    out.append(
      f"| {name} | "
      + " | ".join(cell([r[k] for r in runs], percent=k.startswith("within")) for k, _ in columns)
      + " |"
    )
  return "\n".join(out)


def localize_rows(split: str) -> dict[str, list[dict]]:
  rows = {}
  try:
    rows["PointLoc (Wang et al.)"] = seeds("pointloc", split)
  except Missing:
    pass  # the PointLoc row joins once its runs are collected
  rows.update({name: seeds(f"localize_{arm}", split) for arm, name in ARMS.items()})
  return rows


def localize_tables(split: str) -> str:
  rows = localize_rows(split)
  return "\n\n".join(
    [
      "Table II layout (mean absolute error):",
      table(rows, TABLE2),
      "Table II maxima:",
      table(rows, TABLE2_MAX),
      "Table III layout (RMSE):",
      table(rows, TABLE3),
      "Summary (Euclidean translation, geodesic rotation):",
      table(rows, SUMMARY),
    ]
  )


def pct(x: float) -> str:
  return f"{100 * x:.1f}%"


def pretext_block() -> str:
  test, far = load("pretext", "test")["metrics"], load("pretext", "test_far")["metrics"]
  per = [v["accuracy"] for v in test["per_class"].values()]
  train = load("pretext", "train")
  return (
    f"`eval.py --workdir=...` of the pretext run scores each of the {test['num_frames']} "
    f"`test` frames under all 24 permutations (step {load('pretext', 'test')['step']}).\n"
    f"Accuracy is **{pct(test['accuracy'])}** on `test`, with the per-permutation accuracy "
    f"between {100 * min(per):.0f}% and {100 * max(per):.0f}%, and\n"
    f"**{pct(far['accuracy'])}** on `test_far`. Chance is {pct(test['chance'])}. The eval "
    f"inside training, with random labels,\nreached "
    f"{100 * train['last_eval']['eval_accuracy']:.0f}% at the end."
  )


def confusion_block() -> str:
  m = load("pretext", "test")["metrics"]
  names, confusion = list(m["per_class"]), np.asarray(m["confusion"], float)
  off = confusion / confusion.sum(1, keepdims=True)
  np.fill_diagonal(off, 0)
  true, pred = np.unravel_index(np.argmax(off), off.shape)
  return (
    f"The errors are not random. They concentrate on pairs of permutations that differ by\n"
    f"swapping two quadrants (e.g. `{names[true]}` is read as `{names[pred]}` "
    f"{100 * off[true, pred]:.0f}% of the time):"
  )


def per_seed_block() -> str:
  got = {
    arm: [overall(f"localize_{arm}_s{s}", "test")["trans_mae_m"] for s in SEEDS] for arm in ARMS
  }
  fmt = lambda v: ", ".join(f"{x:.2f}" for x in v[:-1]) + f" and {v[-1]:.2f}"
  order = _apart(got["pretrained"], got["scratch"])
  return (
    f"Per seed: the pretrained runs reach Trans MAE {fmt(got['pretrained'])} m, and the "
    f"baselines\n{fmt(got['scratch'])} m. The arms "
    + {
      "below": "do not overlap.",
      "above": "do not overlap: every baseline seed is better.",
      "overlap": "overlap.",
    }[order]
  )


def _apart(a: list[float], b: list[float]) -> str:
  """'below' when every value of ``a`` is below every one of ``b``, 'above' the other way
  round, else 'overlap'."""
  return "below" if max(a) < min(b) else "above" if min(a) > max(b) else "overlap"


def heading_block() -> str:
  h = load("localize_scratch_s0", "test.headings")
  base = [overall(f"localize_scratch_s{s}", "test")["mae_yaw_deg"] for s in SEEDS]
  pre = [overall(f"localize_pretrained_s{s}", "test")["mae_yaw_deg"] for s in SEEDS]
  collapsed = [
    s
    for s in SEEDS
    if load(f"localize_scratch_s{s}", "test.headings")["pred_near_180"] in (0, h["frames"])
  ]
  learned = [s for s, v in zip(SEEDS, pre) if v < 30]
  lines = [
    "- **Baseline.** "
    + (
      f"{len(collapsed)} of {len(SEEDS)} baseline seeds predict one heading for every frame. "
      if collapsed
      else "No baseline seed predicts a single heading. "
    )
    + f"Their yaw MAE is {', '.join(f'{v:.1f}' for v in base)}°. The test frames drive in two "
    f"opposite directions,\n  {h['true_near_0']} at a yaw near 0° and {h['true_near_180']} near "
    "±180°, and a constant ±180° prediction scores the mean error of the first group.",
    "- **Pretrained.** " + _heading_seeds(pre, learned),
    "- So pre-training makes learning the heading possible; it does not guarantee it."
    if learned
    else "- So pre-training, at this budget, did not teach the heading.",
  ]
  return "\n".join(lines)


def _heading_seeds(yaw_mae: list[float], learned: list[int]) -> str:
  """'Seeds 0 and 1 learn the heading (yaw MAE 9.1°, 13.9°); seed 2 does not (yaw MAE 60.5°).'"""

  def group(seeds: list[int], word: str) -> str:
    names = [str(s) for s in seeds]
    listed = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]
    maes = ", ".join(f"{yaw_mae[s]:.1f}°" for s in seeds)
    return f"{word}{'s' if len(names) > 1 else ''} {listed} {{}} (yaw MAE {maes})"

  rest = [s for s in SEEDS if s not in learned]
  parts = []
  if learned:
    parts.append(
      group(learned, "Seed").format("learn" + ("" if len(learned) > 1 else "s") + " the heading")
    )
  if rest:
    verb = ("do" if len(rest) > 1 else "does") + " not" + ("" if learned else " learn it")
    parts.append(group(rest, "seed" if learned else "Seed").format(verb))
  return "; ".join(parts) + "."


def pretraining_block() -> str:
  rows = [
    ("none (baseline, seed 0)", "localize_scratch_s0", None),
    (
      "pretext {steps:,} steps, {acc} pretext accuracy (the README's quickstart)",
      "localize_quickstart_s0",
      "pretext_quickstart",
    ),
    (
      "pretext {steps:,} steps, {acc} pretext accuracy (this study)",
      "localize_pretrained_s0",
      "pretext",
    ),
  ]
  out = [
    "| backbone | Trans MAE (m) | Euclidean mean (m) | yaw MAE (°) |",
    "| --- | ---: | ---: | ---: |",
  ]
  for label, run, backbone in rows:
    if backbone:
      p = load(backbone, "test")
      label = label.format(steps=p["step"], acc=f"{100 * p['metrics']['accuracy']:.0f}%")
    m = overall(run, "test")
    out.append(
      f"| {label} | {m['trans_mae_m']:.2f} | {m['translation_error_m']:.1f} | "
      f"{m['mae_yaw_deg']:.1f} |"
    )
  return "\n".join(out)


# The paper's figures the scale point is read against (Sec. IV, Table II).
PAPER_PRETEXT_ACCURACY = 0.95
PAPER_TRANS_MAE_M = 5.23
# (preset, what it is, its pretext run, its localization run): one budget, the quickstart's.
SCALE = (
  ("tiny", "D = 64, 2 heads; Adam 1e-3", "pretext_quickstart", "localize_quickstart_s0"),
  ("small", "D = 512, 4 heads; Adam 3e-4", "scale_pretext", "scale_localize_s0"),
)


def _toward(before: float, after: float, target: float, higher_is_better: bool) -> str:
  """How ``after`` stands against ``before``, seen from the paper's ``target``."""
  sign = 1 if higher_is_better else -1
  if sign * (after - target) > 0 >= sign * (before - target):
    return "past"
  if abs(after - target) < abs(before - target):
    return "toward"
  return "away from" if abs(after - target) > abs(before - target) else "no nearer to"


def scale_block() -> str:
  """The `scale` group against the quickstart's runs: the same budget, another network."""
  out = [
    "| preset | pretext accuracy, `test` | `test_far` | Trans MAE (m) | Euclidean mean (m) "
    "| yaw MAE (°) | within 5 m, 5° | training time |",
    "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
  ]
  rows, steps, said = [], set(), []
  for name, what, pretext, localize in SCALE:
    acc = [load(pretext, split)["metrics"]["accuracy"] for split in ("test", "test_far")]
    m = overall(localize, "test")
    train = [load(run, "train") for run in (pretext, localize)]
    walls = [t["wall"] for t in train]
    total = sum(_study().wall_seconds(w) for w in walls)
    out.append(
      f"| {name} ({what}) | {pct(acc[0])} | {pct(acc[1])} | {m['trans_mae_m']:.2f} | "
      f"{m['translation_error_m']:.1f} | {m['mae_yaw_deg']:.1f} | "
      f"{pct(m['within_5m_5deg'])} | {_study().wall_text(total)} "
      f"({walls[0]} + {walls[1]}) |"
    )
    rows.append((acc[0], m["trans_mae_m"]))
    steps.add(tuple(t["steps"] for t in train))
    h = load(localize, "test.headings")
    said.append(
      f"The {name} run predicts {h['pred_near_180']} of the {h['frames']} headings "
      f"near ±180° (truth: {h['true_near_180']}); on `test_far` its Trans MAE is "
      f"{overall(localize, 'test_far')['trans_mae_m']:.1f} m."
    )
  out.append(
    f"| paper (Perth-WA; D = 2048, 16 heads) | ~{PAPER_PRETEXT_ACCURACY:.0%} (validation) "
    f"| | {PAPER_TRANS_MAE_M} | | | | |"
  )
  budget = (
    (
      "At the same budget ({:,} pretext steps, then {:,} localization steps, one seed)".format(
        *steps.pop()
      )
    )
    if len(steps) == 1
    else "At different budgets (pretext, localization steps: "
    + ", ".join(f"{a:,} + {b:,}" for a, b in sorted(steps))
    + "; one seed)"
  )
  (acc0, mae0), (acc1, mae1) = rows
  out.append(
    f"\n{budget}, the `small` preset moves pretext accuracy from {pct(acc0)} to {pct(acc1)} "
    f"({_toward(acc0, acc1, PAPER_PRETEXT_ACCURACY, True)} the paper's "
    f"~{PAPER_PRETEXT_ACCURACY:.0%}) and the Trans MAE from {mae0:.2f} to {mae1:.2f} m "
    f"({_toward(mae0, mae1, PAPER_TRANS_MAE_M, False)} the paper's {PAPER_TRANS_MAE_M} m)."
  )
  out.append(" ".join(said))
  return "\n".join(out)


def compute_block() -> str:
  if not RUNS.is_dir():
    raise Missing(_shown(RUNS))
  names = [p.name for p in sorted(RUNS.iterdir()) if (p / "train.json").exists()]
  order = {n: i for i, n in enumerate(_study_order())}
  names.sort(key=lambda n: order.get(n, len(order)))
  out = ["| run | steps | wall time | frames/s |", "| --- | ---: | ---: | ---: |"]
  total = 0.0
  for name in names:
    t = load(name, "train")
    out.append(
      f"| {name} | {t['steps']} | {t['wall'] or '?'} | "
      f"{t['frames_per_s'] if t['frames_per_s'] is not None else '?'} |"
    )
    total += _study().wall_seconds(t["wall"]) if t["wall"] else 0
  out.append(f"\nIn total: {total / 60:.0f} min of training over {len(names)} runs.")
  return "\n".join(out)


def _study():
  """scripts/study.py, the run table and its log parsing (scripts/ is not a package)."""
  if str(ROOT / "scripts") not in sys.path:
    sys.path.insert(0, str(ROOT / "scripts"))
  import study  # noqa: PLC0415

  return study


def _study_order() -> list[str]:
  return [r.name for r in _study().RUNS]


def transfer_block() -> str:
  out = ["| method | overall accuracy | mean per-class accuracy |", "| --- | ---: | ---: |"]
  for arm, name in (
    ("pretrained", "Ours (pre-trained, fine-tuned)"),
    ("scratch", "Ours (from scratch)"),
  ):
    runs = [load(f"classify_{arm}_s{s}", "test")["metrics"] for s in SEEDS]
    out.append(
      f"| {name} | {cell([r['accuracy'] for r in runs], True)} | "
      f"{cell([r['class_accuracy'] for r in runs], True)} |"
    )
  return "\n".join(out)


def ablation_block() -> str:
  out = [
    "| option | value | against | Trans MAE (m) | Rot MAE (°) | yaw MAE (°) | within 5 m, 5° |",
    "| --- | --- | --- | ---: | ---: | ---: | ---: |",
  ]
  missing, got, said = [], {}, []
  arm = {
    "pretrained": "localize_pretrained",
    "scratch": "localize_scratch",
    "vector cosine": "ablation_rotloss_vector",
  }
  for prefix, (option, value, against) in ABLATIONS.items():
    try:
      runs = got[prefix] = seeds(prefix, "test")
    except Missing:  # a row joins once its 3 seeds are collected; the others are shown
      missing.append(prefix)
      continue
    out.append(
      f"| {option} | {value} | {against} | "
      + " | ".join(
        cell([r[k] for r in runs], percent=k.startswith("within"))
        for k in ("trans_mae_m", "rot_mae_deg", "mae_yaw_deg", "within_5m_5deg")
      )
      + " |"
    )
    if against and arm[against] in got:
      mine = [r["trans_mae_m"] for r in runs]
      theirs = [r["trans_mae_m"] for r in got[arm[against]]]
      verdict = {
        "below": "better, beyond both seed spreads",
        "above": "worse, beyond both seed spreads",
        "overlap": "within the seed spreads",
      }[_apart(mine, theirs)]
      said.append(
        f"- {option}, {value}: Trans MAE {cell(mine)} m (seeds {min(mine):.1f} to "
        f"{max(mine):.1f}) against the {against} arm's {cell(theirs)} m: {verdict}."
      )
  if len(missing) == len(ABLATIONS):
    raise Missing(", ".join(missing))
  if said:
    out += [""] + said
  if missing:
    out.append(
      "\nNot run yet: "
      + ", ".join(f"`{m}_s{{0,1,2}}`" for m in missing)
      + " (`python scripts/study.py run --group=ablation`)."
    )
  return "\n".join(out)


def _mean(prefix: str, split: str, key: str) -> float:
  return float(np.mean([r[key] for r in seeds(prefix, split)]))


def verdict_block() -> str:
  pre = load("pretext", "test")["metrics"]
  far = load("pretext", "test_far")["metrics"]
  got = {arm: seeds(f"localize_{arm}", "test") for arm in ARMS}
  mae = {arm: [r["trans_mae_m"] for r in runs] for arm, runs in got.items()}
  mean = lambda arm, k: float(np.mean([r[k] for r in got[arm]]))
  cut = 1 - np.mean(mae["pretrained"]) / np.mean(mae["scratch"])
  order = _apart(mae["pretrained"], mae["scratch"])
  far_m = np.mean([_mean(f"localize_{a}", "test_far", "translation_error_m") for a in ARMS])
  rmse = np.mean([mean("pretrained", f"rmse_{a}_m") for a in "xyz"])
  rows = [
    (
      "(a) pretext learnable",
      "~95% validation accuracy",
      f"**{pct(pre['accuracy'])}** on `test` ({pct(far['accuracy'])} on `test_far`) over all 24 "
      f"permutations; chance {pct(pre['chance'])}",
      "**yes, qualitatively.** Clearly learnable, but below 95%, with a 2.2 M-parameter model, "
      "D = 64 and 340 frames"
      if pre["accuracy"] < PAPER_PRETEXT_ACCURACY
      else "**yes**",
    ),
    (
      "(b) pre-training helps",
      "Trans MAE 13.25 → 5.23 m (−61%); Rot 1.00° → 0.59°",
      f"`test`: Trans MAE **{cell(mae['scratch'])} → {cell(mae['pretrained'])} m "
      f"({'−' if cut > 0 else '+'}{abs(100 * cut):.0f}%)**; Euclidean mean {mean('scratch', 'translation_error_m'):.1f} → "
      f"{mean('pretrained', 'translation_error_m'):.1f} m; Rot {mean('scratch', 'rot_mae_deg'):.1f}° "
      f"→ {mean('pretrained', 'rot_mae_deg'):.1f}°; {len(SEEDS)} seeds each",
      {
        "below": "**yes, on `test`**, by a margin beyond the seed spread (no seed of one arm "
        "reaches the other's)",
        "above": "**no, on `test`**: every from-scratch seed is better than every pretrained one",
        "overlap": "**on `test`, not clearly**: the arms' seeds overlap",
      }[order]
      + f". **No, on `test_far`**: both fail there (≈ {far_m:.0f} m)",
    ),
    (
      "(c) localizes under both protocols",
      "Perth-WA Trans 5.23 m; Apollo average RMSE 0.030 m, 0.113 rad",
      f"Trans MAE {np.mean(mae['pretrained']):.1f} m; RMSE {rmse:.1f} m (mean over axes); "
      f"**{pct(mean('pretrained', 'within_1m_2deg'))} of frames within 1 m and 2°**, "
      f"{pct(mean('pretrained', 'within_5m_5deg'))} within 5 m and 5°",
      "**no, not at this budget.** Both protocols run and report. The errors are meters, not "
      "the paper's centimeters, and the heading is often wrong",
    ),
  ]
  return "\n".join(
    ["| claim | paper | here | held? |", "| --- | --- | --- | --- |"]
    + [f"| {' | '.join(r)} |" for r in rows]
  )


def far_block() -> str:
  far = {a: _mean(f"localize_{a}", "test_far", "translation_error_m") for a in ARMS}
  return (
    "Neither network localizes in unseen territory. A pose regressor interpolates between "
    "the\nposes it was trained on: it cannot name a place it has never seen. Both arms "
    "predict\npositions inside the training area, "
    f"{far['pretrained']:.0f} m (pretrained) and {far['scratch']:.0f} m (baseline) from "
    "the truth on average"
    + (
      ". Pre-training makes no\ndifference."
      if abs(far["pretrained"] - far["scratch"]) < 0.1 * far["scratch"]
      else "."
    )
  )


def curve_block() -> str:
  """Seed 0's in-training eval error from step 750 to its last step, both arms."""
  parts = []
  for arm, name in (("pretrained", "pretrained"), ("scratch", "baseline")):
    curve = load(f"localize_{arm}_s0", "train")["eval_curve"]
    at = {
      r["step"]: r["eval_translation_error_m"] for r in curve if "eval_translation_error_m" in r
    }
    first = min((s for s in at if s >= 750), default=min(at))
    last = max(at)
    parts.append((name, first, last, at[first], at[last]))
  (_, first, last, _, _) = parts[0]
  trend = " and ".join(f"from {a:.1f} to {b:.1f} m ({name})" for name, _, _, a, b in parts)
  return (
    f"epoch 40. From step {first:,} to step {last:,}, seed 0's eval error (in training) "
    f"went\n{trend}."
  )


def pointloc_block() -> str:
  """PointLoc's row against the two Slice Transformer arms, on `test`."""
  point = seeds("pointloc", "test")
  arms = {arm: seeds(f"localize_{arm}", "test") for arm in ARMS}
  mae = lambda runs, k: [r[k] for r in runs]
  word = lambda order: "overlapping" if order == "overlap" else order
  parts = [
    f"{word(_apart(mae(point, 'trans_mae_m'), mae(runs, 'trans_mae_m')))} the "
    f"{'pretrained' if arm == 'pretrained' else 'from-scratch'} arm's "
    f"{cell(mae(runs, 'trans_mae_m'))} m"
    for arm, runs in arms.items()
  ]
  yaw = mae(point, "mae_yaw_deg")
  return (
    f"**PointLoc** (3 seeds): Trans MAE {cell(mae(point, 'trans_mae_m'))} m, "
    f"{' and '.join(parts)}; its yaw MAE is {cell(yaw)}° (seeds "
    f"{', '.join(f'{v:.1f}' for v in yaw)}), against "
    f"{cell(mae(arms['pretrained'], 'mae_yaw_deg'))}° pretrained and "
    f"{cell(mae(arms['scratch'], 'mae_yaw_deg'))}° from scratch."
  )


BLOCKS: dict[str, Callable[[], str]] = {
  "curve": curve_block,
  "verdict": verdict_block,
  "far": far_block,
  "pretext": pretext_block,
  "pretext_confusion": confusion_block,
  "localize_test": lambda: localize_tables("test"),
  "per_seed": per_seed_block,
  "pointloc": pointloc_block,
  "heading": heading_block,
  "pretraining": pretraining_block,
  "scale": scale_block,
  "localize_test_far": lambda: localize_tables("test_far"),
  "transfer": transfer_block,
  "ablation": ablation_block,
  "compute": compute_block,
}
# A block's body never crosses another marker, so an empty block (a new one) stays itself.
MARK = re.compile(r"(<!-- study:(\w+) -->\n)((?:(?!<!-- /?study).)*?)(\n?<!-- /study -->)", re.S)


def rewrite(text: str) -> tuple[str, list[str]]:
  """The page with every block it marks regenerated, and the blocks left as they were."""
  kept: list[str] = []

  def one(match: re.Match) -> str:
    name = match.group(2)
    if name not in BLOCKS:
      raise SystemExit(
        f"study_tables: {PAGE.name} marks an unknown block {name!r}; known: {', '.join(BLOCKS)}"
      )
    try:
      body = BLOCKS[name]()
    except Missing as e:
      kept.append(f"{name} (missing {e})")
      return match.group(0)
    return match.group(1) + body + "\n<!-- /study -->"

  return MARK.sub(one, text), kept


def main(argv: list[str]) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  mode = parser.add_mutually_exclusive_group()
  mode.add_argument("--check", action="store_true", help="exit 1 if the page would change")
  mode.add_argument("--print", action="store_true", help="print the blocks, write nothing")
  args = parser.parse_args(argv)
  if args.print:
    for name, block in BLOCKS.items():
      try:
        print(f"<!-- study:{name} -->\n{block()}\n")
      except Missing as e:
        print(f"<!-- study:{name}: missing {e} -->\n")
    return 0
  text = PAGE.read_text()
  new, kept = rewrite(text)
  for k in kept:
    print(f"study_tables: left as it is: {k}", file=sys.stderr)
  if args.check:
    if new != text:
      print(f"study_tables: {PAGE} differs from docs/results/runs/", file=sys.stderr)
      return 1
    return 0
  PAGE.write_text(new)
  print(
    f"study_tables: {PAGE.relative_to(ROOT)}: {len(MARK.findall(new)) - len(kept)} block(s) written"
  )
  return 0


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
