"""What a run reports: JSON lines, TensorBoard events, and the closing summary.

Only the lead process (``jax.process_index() == 0``) writes; the others get ``enabled=False``.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import pathlib
import signal
from typing import Any, Iterable, Iterator, Mapping

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"


def tensorboard_available() -> bool:
  return importlib.util.find_spec("tensorboardX") is not None


class MetricWriter:
  """Appends ``{"step": n, ...}`` lines to ``<workdir>/metrics.jsonl`` and, when tensorboardX
  is installed and ``tensorboard`` is on, scalars to ``<workdir>/tensorboard``.

  Keys starting with ``eval_`` go to TensorBoard as ``eval/<key>``, the rest as ``train/<key>``.

  A run that resumes at step ``resume_from`` logs the steps after it again, so opening the
  writer drops the rows past ``resume_from`` (and a line a kill cut short) from
  ``metrics.jsonl``; ``dropped`` counts them. TensorBoard is told the same (``purge_step``).
  """

  def __init__(
    self,
    workdir: str | pathlib.Path,
    enabled: bool = True,
    tensorboard: bool = True,
    resume_from: int | None = None,
  ):
    """``resume_from``: the step the run starts after (0 for a fresh run); None keeps the log
    as it is."""
    self.enabled = enabled
    self.path = pathlib.Path(workdir) / METRICS_FILE
    self.dropped = 0
    if enabled and resume_from is not None:
      self.dropped = _truncate_log(self.path, resume_from)
    self._file = self.path.open("a") if enabled else None
    self._tb = None
    if enabled and tensorboard and tensorboard_available():
      from tensorboardX import SummaryWriter  # optional dependency

      purge = resume_from + 1 if resume_from is not None else None
      self._tb = SummaryWriter(str(pathlib.Path(workdir) / TENSORBOARD_DIR), purge_step=purge)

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


def _parse(lines: Iterable[str]) -> Iterator[tuple[str, dict[str, Any]]]:
  """(line, record) of every line that is a JSON object with an integer ``step``."""
  for line in lines:
    try:
      record = json.loads(line)
    except ValueError:  # a line a kill cut short
      continue
    if isinstance(record, dict) and isinstance(record.get("step"), int):
      yield line, record


def _once_per_step(lines: Iterable[str]) -> list[tuple[str, dict[str, Any]]]:
  """:func:`_parse`, where a row whose step is not past the one before it starts a resumed run
  (a log from before resumes dropped rows): it supersedes the earlier rows from its step on."""
  rows: list[tuple[str, dict[str, Any]]] = []
  for line, record in _parse(lines):
    while rows and rows[-1][1]["step"] >= record["step"]:
      rows.pop()
    rows.append((line, record))
  return rows


def _truncate_log(path: pathlib.Path, last_step: int) -> int:
  """Rewrites ``path`` keeping the whole rows with ``step <= last_step``, each step once
  (:func:`_once_per_step`), atomically (a kill mid-rewrite leaves the old log whole); returns
  how many lines went."""
  if not path.exists():
    return 0
  text = path.read_text()
  lines = [line for line in text.splitlines() if line.strip()]
  kept = [line for line, record in _once_per_step(lines) if record["step"] <= last_step]
  if len(kept) == len(lines) and (text.endswith("\n") or not text):
    return 0
  tmp = path.with_name(path.name + ".tmp")
  tmp.write_text("".join(line + "\n" for line in kept))
  os.replace(tmp, path)
  return len(lines) - len(kept)


def read_metrics(path: str | pathlib.Path) -> list[dict[str, Any]]:
  """The records of a ``metrics.jsonl`` (or of the one in a workdir), one per step, in step
  order: what plots and reports should read.

  Logs written before resumes dropped their later rows may hold a step more than once: a row
  whose step is not past the one before it starts a resumed run, and it and the rows after it
  supersede the earlier rows from its step on (the resumed run's rows are the ones its state
  went on from). Lines that are not whole records are skipped. No log gives [].
  """
  path = pathlib.Path(path)
  if path.is_dir():
    path = path / METRICS_FILE
  if not path.exists():
    return []
  return [record for _, record in _once_per_step(path.read_text().splitlines())]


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


def summary(
  *,
  title: str,
  rows: list[tuple[str, str]],
  train: Mapping[str, Any] | None,
  evaluation: Mapping[str, Any] | None,
  keys: tuple[str, ...],
) -> str:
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
    f" (resumed at {run['resumed_at']})" if run["resumed_at"] else ""
  )
  if run["stopped_by"]:
    steps += f", stopped by {signal.Signals(run['stopped_by']).name}; rerun to resume"
  rows = [
    ("steps", steps),
    (
      "time",
      duration(run["seconds"])
      + (f", {run['frames_per_s']:.1f} frames/s" if run["frames_per_s"] else ""),
    ),
    ("checkpoint", f"{run['checkpoint']} (kept: {', '.join(map(str, run['kept']))})"),
    ("metrics", run["metrics"]),
  ]
  if run["tensorboard"]:
    rows.append(("tensorboard", run["tensorboard"]))
  return summary(
    title=run["title"],
    rows=rows,
    train=run["train"],
    evaluation=run["eval"],
    keys=tuple(run["summary_keys"]),
  )
