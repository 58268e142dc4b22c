"""What the real-data builders do with bad input. The policy is configurable, and the default
is strict.

Bad input means a truncated scan, an unreadable file, rows holding NaN, a frame without a pose,
or a pose without a frame. Under each policy:

- ``'strict'`` (the default): the first problem raises :class:`BadInputError`, naming the file
  and, where there is one, the line.
- ``'skip'``: the builder leaves the bad example out, or for NaN rows only those rows. Every
  problem is counted by kind and logged with its first few places. The tally is written beside
  the records, in ``bad_input.json``, so nothing is dropped silently.

    checker = InputChecker("kitti_odometry", policy)
    if not checker.ok(len(points) > 0, "empty_scan", f"{path}", "no points"): continue
"""

from __future__ import annotations

import collections
import json
import pathlib
from typing import Iterable

from absl import logging

POLICIES = ("strict", "skip")
_EXAMPLES = 5  # places kept per kind, for the log and the JSON


class BadInputError(ValueError):
  """Bad input under the strict policy. The message names the file (and line)."""


def check_policy(policy: str) -> str:
  if policy not in POLICIES:
    raise ValueError(f"bad_input: expected one of {', '.join(map(repr, POLICIES))}, got {policy!r}")
  return policy


# Where the policy is set: train.py's config, the builders' and eval.py's flags, the API.
SKIP_HINT = "--config.bad_input=skip (--bad_input=skip for a builder; bad_input='skip' in Python)"


class InputChecker:
  """Applies a bad-input policy while one dataset is read, and keeps the tally."""

  def __init__(self, dataset: str, policy: str = "strict"):
    self.dataset = dataset
    self.policy = check_policy(policy)
    self.counts: collections.Counter[str] = collections.Counter()
    self.places: dict[str, list[str]] = collections.defaultdict(list)

  def bad(self, kind: str, where: str, message: str, count: int = 1, hint: str = "") -> None:
    """Reports ``count`` problems of one ``kind`` (e.g. 'pose_without_scan') at ``where`` (a file,
    ``file:line``, or the first of several places). Under 'strict' it raises; under 'skip' it
    counts, and the caller leaves the example (or rows) out."""
    if self.policy == "strict":
      raise BadInputError(
        f"{self.dataset}: {where}: {message}"
        + (f"; {hint}" if hint else "")
        + f" ({SKIP_HINT} leaves such input out and counts it)"
      )
    self.counts[kind] += count
    if len(self.places[kind]) < _EXAMPLES:
      self.places[kind].append(f"{where}: {message}")

  def ok(self, condition: bool, kind: str, where: str, message: str) -> bool:
    """``condition``, reporting a problem when it is False: ``if not checker.ok(...): continue``."""
    if not condition:
      self.bad(kind, where, message)
    return bool(condition)

  def summary(self) -> str:
    if not self.counts:
      return f"{self.dataset}: no bad input"
    parts = [f"{n} {kind}" for kind, n in sorted(self.counts.items())]
    lines = [f"{self.dataset}: bad input left out (policy 'skip'): " + ", ".join(parts)]
    for kind in sorted(self.places):
      lines += [f"  {kind}: {place}" for place in self.places[kind]]
    return "\n".join(lines)

  def log(self) -> None:
    """Logs the tally as a warning when anything was left out."""
    if self.counts:
      logging.warning("%s", self.summary())

  def write(self, directory: str | pathlib.Path, extra: dict | None = None) -> pathlib.Path:
    """Writes ``bad_input.json`` (policy, counts, first places) into ``directory``; logs it."""
    self.log()
    path = pathlib.Path(directory) / "bad_input.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
      json.dumps(
        {
          "dataset": self.dataset,
          "policy": self.policy,
          "counts": dict(self.counts),
          "examples": dict(self.places),
          **(extra or {}),
        },
        indent=1,
      )
      + "\n"
    )
    return path


def read_text(path: str | pathlib.Path) -> str:
  """The text of a file of a download (poses, calibration, class names), read as UTF-8.

  Raises:
    ValueError: naming the file when it is not UTF-8 text (the decoder's own message does not
      name it); an error under every policy, like a line that cannot be parsed.
  """
  try:
    return pathlib.Path(path).read_text(encoding="utf-8")
  except UnicodeDecodeError as e:
    raise ValueError(
      f"{path}: not UTF-8 text ({e.reason} at byte {e.start}); save it as UTF-8"
    ) from None


def read(directory: str | pathlib.Path) -> dict:
  """The ``bad_input.json`` tally of a prepared dataset, or {} when it has none."""
  path = pathlib.Path(directory) / "bad_input.json"
  return json.loads(path.read_text()) if path.exists() else {}


def first(places: Iterable[str], n: int = 3) -> str:
  """The first ``n`` places of a list, for a message: 'a, b, c and 17 more'."""
  places = list(places)
  head = ", ".join(places[:n])
  return head + (f" and {len(places) - n} more" if len(places) > n else "")
