"""Test helper: the XLA programs a block of code compiles, by name."""

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import jax


@contextlib.contextmanager
def recorded() -> Iterator[list[str]]:
  """Yields a list that collects the function name of every backend compile in the block."""
  names: list[str] = []

  def listener(event: str, duration: float, **kwargs) -> None:
    if event.endswith("backend_compile_duration"):
      names.append(kwargs.get("fun_name"))

  jax.monitoring.register_event_duration_secs_listener(listener)
  try:
    yield names
  finally:
    jax.monitoring.unregister_event_duration_listener(listener)


def run_twice(calls: dict[str, Callable[[], Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
  """Runs every call twice and returns both rounds' results. Asserts that the first round
  compiles at most one program per call, named ``jit(name)`` (none where an earlier test
  compiled the shape; op by op, every primitive would compile on its own), and that the
  second round compiles nothing."""
  with recorded() as first:
    once = {name: call() for name, call in calls.items()}
  with recorded() as second:
    twice = {name: call() for name, call in calls.items()}
  assert set(first) <= {f"jit({name})" for name in calls}, first
  assert len(first) == len(set(first)) and second == [], (first, second)
  return once, twice
