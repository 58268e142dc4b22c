"""Builds the next batches on a background thread while the device runs the current step.

    batches = Prefetcher(iter(loader), to_device, depth=2)
    checkpoint.restore(..., batches)        # set_state before the first batch
    state, metrics = step(state, next(batches))
    checkpoint.save(..., batches)           # get_state: the position after the *consumed* batch

The thread is Grain's (``grain.experimental.ThreadPrefetchDatasetIterator``). Every batch
travels with the iterator position read right after it, so ``get_state`` is the position of
the batch the loop consumed, not of those already prefetched: a resumed run skips nothing.

What is ours is the parent it runs: ``transform`` (train.py's device transfer,
``mesh.global_batch``) over a Grain DataLoader iterator, whose position is bytes. Grain's own
``grain.experimental.device_put`` needs an ``IterDataset`` rather than a DataLoader, and calls
``jax.device_put``, not the assembly of a global array from each process's rows.
"""

from __future__ import annotations

import sys
from typing import Any, Callable, Iterator

import grain


class _Mapped:
  """``transform`` over ``iterator``, with ``iterator``'s position."""

  def __init__(self, iterator: Iterator[Any], transform: Callable[[Any], Any]):
    self._iterator, self._transform = iterator, transform

  def __next__(self) -> Any:
    return self._transform(next(self._iterator))

  def get_state(self) -> Any:
    return self._iterator.get_state()

  def set_state(self, state: Any) -> None:
    self._iterator.set_state(state)


class Prefetcher(grain.experimental.ThreadPrefetchDatasetIterator):
  """An iterator over ``transform(batch)`` for the batches of ``iterator``, ``depth`` ahead.

  ``iterator`` needs ``get_state()`` / ``set_state()`` (a Grain DataLoader iterator); this
  class has them too, with the same values. ``depth`` 0 prefetches nothing: the batch is read
  when asked for. An exception in the thread is raised by the ``next`` call that would have got
  its batch. ``set_state`` drops what was prefetched and reads on from the new position.
  ``close()`` stops the thread (after the batch it may be reading).
  """

  def __init__(self, iterator: Iterator[Any], transform: Callable[[Any], Any], depth: int = 2):
    if depth < 0:
      raise ValueError(f"prefetch depth must be >= 0, got {depth}")
    super().__init__(_Mapped(iterator, transform), prefetch_buffer_size=depth)

  def __del__(self, _finalizing: Callable[[], bool] = sys.is_finalizing) -> None:
    # Grain's close() reads module globals, which are gone once the interpreter is exiting
    # (this module's too, hence the default argument): a Prefetcher still referenced then (a
    # script's `run = loop.build(...)`) printed a traceback. Its thread is a daemon, so not
    # closing it then leaves nothing running.
    if not _finalizing():
      super().__del__()
