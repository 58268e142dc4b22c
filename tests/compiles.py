"""Test helper: the XLA programs a block of code compiles, by name."""

import contextlib
from collections.abc import Iterator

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
