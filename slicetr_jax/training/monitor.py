"""What a run reports: JSON lines, TensorBoard events, and the closing summary.

Only the lead process (``jax.process_index() == 0``) writes; the others get ``enabled=False``.
"""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib
import signal
from typing import Any, Mapping

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def tensorboard_available() -> bool:
  return importlib.util.find_spec("tensorboardX") is not None


class MetricWriter:
  """Appends ``{"step": n, ...}`` lines to ``<workdir>/metrics.jsonl`` and, when tensorboardX
  is installed and ``tensorboard`` is on, scalars to ``<workdir>/tensorboard``.

  Keys starting with ``eval_`` go to TensorBoard as ``eval/<key>``, the rest as ``train/<key>``.
  """

  def __init__(self, workdir: str | pathlib.Path, enabled: bool = True, tensorboard: bool = True):
    self.enabled = enabled
    self.path = pathlib.Path(workdir) / METRICS_FILE
    self._file = self.path.open("a") if enabled else None
    self._tb = None
    if enabled and tensorboard and tensorboard_available():
      from tensorboardX import SummaryWriter  # optional dependency
      self._tb = SummaryWriter(str(pathlib.Path(workdir) / TENSORBOARD_DIR))

  @property
  def tensorboard_dir(self) -> pathlib.Path | None:
    return pathlib.Path(self._tb.logdir) if self._tb is not None else None

  def write(self, step: int, record: Mapping[str, float]) -> None:
    if not self.enabled or not record:
      return
    self._file.write(json.dumps({"step": step, **record}) + "\n")
    self._file.flush()
    if self._tb is not None:
      for key, value in record.items():
        tag = f"eval/{key[5:]}" if key.startswith("eval_") else f"train/{key}"
        self._tb.add_scalar(tag, value, step)
      self._tb.flush()

  def close(self) -> None:
    if self._file is not None:
      self._file.close()
    if self._tb is not None:
      self._tb.close()


def _fmt(value: Any) -> str:
  if isinstance(value, float):
    if math.isfinite(value) and value != 0 and (abs(value) >= 1e4 or abs(value) < 1e-3):
      return f"{value:.3e}"
    return f"{value:.4g}"
  return str(value)


def _line(metrics: Mapping[str, Any], keys: tuple[str, ...]) -> str:
  shown = [k for k in keys if k in metrics] or sorted(metrics)
  return "  ".join(f"{k} {_fmt(metrics[k])}" for k in shown)


def duration(seconds: float) -> str:
  minutes, secs = divmod(int(round(seconds)), 60)
  hours, minutes = divmod(minutes, 60)
  return f"{hours}h {minutes:02d}m {secs:02d}s" if hours else f"{minutes}m {secs:02d}s"


def summary(*, title: str, rows: list[tuple[str, str]], train: Mapping[str, Any] | None,
            evaluation: Mapping[str, Any] | None, keys: tuple[str, ...]) -> str:
  """The one-screen end-of-run report, as text.

  Args:
    title: the run, e.g. ``'pretext (tiny)'``.
    rows: (label, text) lines shown first: steps, time, paths.
    train: the last logged train means; evaluation: the last eval metrics (``eval_`` keys).
    keys: the metric names to show first, in order.
  """
  lines = [f"── slicetr_jax train: {title} " + "─" * max(0, 60 - len(title))]
  width = max(len(label) for label, _ in rows + [("train", ""), ("eval", "")])
  for label, text in rows:
    lines.append(f"{label:<{width}}  {text}")
  if train:
    lines.append(f"{'train':<{width}}  {_line(train, keys)}")
  if evaluation:
    ev = {k[5:]: v for k, v in evaluation.items() if k.startswith("eval_")}
    lines.append(f"{'eval':<{width}}  {_line(ev, keys)}")
  return "\n".join(lines)


def format_summary(run: Mapping[str, Any]) -> str:
  """:func:`summary` of what ``loop.train_and_evaluate`` returns."""
  steps = f"{run['steps']} / {run['num_steps']}" + (
      f" (resumed at {run['resumed_at']})" if run["resumed_at"] else "")
  if run["stopped_by"]:
    steps += f", stopped by {signal.Signals(run['stopped_by']).name}; rerun to resume"
  rows = [("steps", steps),
          ("time", duration(run["seconds"]) + (f", {run['frames_per_s']:.1f} frames/s"
                                                if run["frames_per_s"] else "")),
          ("checkpoint", f"{run['checkpoint']} (kept: {', '.join(map(str, run['kept']))})"),
          ("metrics", run["metrics"])]
  if run["tensorboard"]:
    rows.append(("tensorboard", run["tensorboard"]))
  return summary(title=run["title"], rows=rows, train=run["train"], evaluation=run["eval"],
                 keys=tuple(run["summary_keys"]))
