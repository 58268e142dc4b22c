"""Multi-host start-up: when and how to call ``jax.distributed.initialize``.

Three ways, first match wins:

1. explicit settings (``train.py`` flags ``--coordinator_address``, ``--num_processes``,
   ``--process_id``), or the environment variables ``SLICETR_COORDINATOR_ADDRESS``,
   ``SLICETR_NUM_PROCESSES``, ``SLICETR_PROCESS_ID`` (the same three, for launchers that set
   the environment);
2. a cluster JAX detects by itself: a SLURM job with more than one task, or a multi-host
   Cloud TPU slice. ``jax.distributed.initialize()`` is called with no arguments and JAX's
   cluster detection fills everything in;
3. otherwise one process, and nothing is called.

On the CPU backend several processes need a collectives implementation: gloo.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Mapping

import jax

ENV_PREFIX = "SLICETR_"


@dataclasses.dataclass(frozen=True)
class Plan:
  """What :func:`initialize` will do. ``mode`` is 'single', 'explicit' or 'auto'."""

  mode: str
  coordinator_address: str | None = None
  num_processes: int | None = None
  process_id: int | None = None
  reason: str = ""


def _int(name: str, value: str | int | None) -> int | None:
  if value is None or value == "":
    return None
  try:
    return int(value)
  except (TypeError, ValueError):
    raise ValueError(f"distributed: {name} must be an integer, got {value!r}") from None


def plan(coordinator_address: str | None = None, num_processes: int | None = None,
         process_id: int | None = None, env: Mapping[str, str] | None = None) -> Plan:
  """Decides how to start, from explicit settings first, then ``env`` (default os.environ).

  Raises:
    ValueError: for an incomplete or inconsistent explicit setting, naming what is missing.
  """
  env = os.environ if env is None else env
  address = coordinator_address or env.get(ENV_PREFIX + "COORDINATOR_ADDRESS") or None
  count = num_processes if num_processes is not None else _int(
      ENV_PREFIX + "NUM_PROCESSES", env.get(ENV_PREFIX + "NUM_PROCESSES"))
  index = process_id if process_id is not None else _int(
      ENV_PREFIX + "PROCESS_ID", env.get(ENV_PREFIX + "PROCESS_ID"))
  given = {"coordinator_address": address, "num_processes": count, "process_id": index}
  if any(v is not None for v in given.values()):
    missing = [k for k, v in given.items() if v is None]
    if missing:
      raise ValueError(f"distributed: {', '.join(missing)} missing; set all three of "
                       "--coordinator_address, --num_processes, --process_id (or the "
                       f"{ENV_PREFIX}* environment variables), or none")
    if count < 1 or not 0 <= index < count:
      raise ValueError(f"distributed: need num_processes >= 1 and 0 <= process_id < "
                       f"num_processes; got num_processes={count}, process_id={index}")
    if count == 1:
      return Plan("single", reason="num_processes=1")
    return Plan("explicit", address, count, index, reason="flags or environment")
  if _int("SLURM_NTASKS", env.get("SLURM_NTASKS")) not in (None, 0, 1) and "SLURM_JOB_ID" in env:
    return Plan("auto", reason=f"SLURM job {env['SLURM_JOB_ID']} with "
                f"{env['SLURM_NTASKS']} tasks")
  hosts = env.get("TPU_WORKER_HOSTNAMES", "")
  if len([h for h in hosts.split(",") if h]) > 1:
    return Plan("auto", reason="multi-host Cloud TPU slice")
  return Plan("single", reason="no cluster detected")


def initialize(p: Plan) -> None:
  """Carries out a :func:`plan`. Call it before any other JAX work."""
  if p.mode == "single":
    return
  # Only the CPU backend reads this; GPU and TPU keep their own collectives.
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  if p.mode == "explicit":
    jax.distributed.initialize(coordinator_address=p.coordinator_address,
                               num_processes=p.num_processes, process_id=p.process_id)
  else:
    jax.distributed.initialize()
