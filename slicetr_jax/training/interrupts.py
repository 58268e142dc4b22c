"""Stopping a run cleanly: SIGINT/SIGTERM become a request the train loop honours between steps,
and a non-finite loss becomes an error that names the step.
"""

from __future__ import annotations

import math
import signal
from typing import Iterable

import jax
import numpy as np
from jax.experimental import multihost_utils


class Diverged(RuntimeError):
  """The loss became non-finite at ``step``; ``last_good`` names the checkpoint to go back to."""

  def __init__(self, step: int, value: float, last_good: str | None = None):
    message = f"the loss became non-finite ({value}) at step {step}"
    if last_good is not None:
      message += f"; stopped. The last good checkpoint is {last_good}"
    super().__init__(message)
    self.step, self.value, self.last_good = step, value, last_good


def first_non_finite(steps: Iterable[int], values: Iterable[float]) -> tuple[int, float] | None:
  """The first (step, value) whose value is NaN or infinite, or None."""
  for step, value in zip(steps, values):
    if not math.isfinite(value):
      return step, value
  return None


class StopRequest:
  """Installs SIGINT and SIGTERM handlers that record the signal instead of raising.

  A second signal of the same kind restores the default behaviour (a second Ctrl-C kills).
  With several processes, :meth:`agreed` makes every process see a request that any one of
  them got, so that all stop (and save) at the same step.
  """

  SIGNALS = (signal.SIGINT, signal.SIGTERM)

  def __init__(self):
    self.signum: int | None = None
    self._previous = {}

  def __enter__(self) -> "StopRequest":
    for sig in self.SIGNALS:
      self._previous[sig] = signal.signal(sig, self._handle)
    return self

  def __exit__(self, *exc) -> None:
    for sig, handler in self._previous.items():
      signal.signal(sig, handler)

  def _handle(self, signum, frame) -> None:
    del frame
    if self.signum == signum:  # asked twice: stop waiting
      signal.signal(signum, self._previous.get(signum, signal.SIG_DFL))
      signal.raise_signal(signum)
    self.signum = signum

  def agreed(self) -> int | None:
    """The signal number if this or (with several processes) any process got one."""
    if jax.process_count() == 1:
      return self.signum
    got = multihost_utils.process_allgather(np.int32(self.signum or 0))
    got = [int(s) for s in np.ravel(got) if s]
    return got[0] if got else None
