"""Multi-host start-up: what ``jax.distributed.initialize`` leaves to us.

JAX finds the coordinator, the process count and this process's index by itself on SLURM,
Open MPI and Cloud TPU, and its CPU collectives default to gloo (jax 0.10.2). Left to us,
first match wins:

1. settings JAX has no environment variables for: ``train.py``'s ``--coordinator_address``,
   ``--num_processes``, ``--process_id``, or ``SLICETR_COORDINATOR_ADDRESS``,
   ``SLICETR_NUM_PROCESSES``, ``SLICETR_PROCESS_ID``; all three or none, and an incomplete set
   is refused naming what is missing;
2. whether to start at all: with no cluster, ``jax.distributed.initialize()`` raises
   ``ValueError: coordinator_address should be defined.``, and in a one-task SLURM job it
   starts a coordinator for one process. It is called, with no arguments, only when JAX's own
   detection finds one of those clusters with more than one process;
3. otherwise one process, and nothing is called.

JAX's Kubernetes detection is left out of 2: it needs the ``kubernetes`` package and a Job
(its source raises for a pod without a controller), so a one-process run in any other pod
would fail. Give such jobs the flags.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Mapping

import jax

ENV_PREFIX = "SLICETR_"
# JAX's names for the clusters a no-argument jax.distributed.initialize() starts on.
AUTO_CLUSTERS = ("slurm", "ompi", "gcetpu", "gketpu")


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


def detected_cluster() -> tuple[str, int] | None:
  """(JAX's name, process count) of the cluster JAX's detection finds here, or None.

  JAX's own detection, read through its cluster registry (``jax._src.clusters``, which has no
  public API); it reads ``os.environ`` and, on a Cloud TPU VM only, the metadata server.
  """
  from jax._src import clusters  # pylint: disable=g-import-not-at-top

  for env in clusters.ClusterEnv._cluster_types:  # pylint: disable=protected-access
    if getattr(env, "name", "") in AUTO_CLUSTERS and env.is_env_present():
      return env.name, env.get_process_count()
  return None


def plan(
  coordinator_address: str | None = None,
  num_processes: int | None = None,
  process_id: int | None = None,
  env: Mapping[str, str] | None = None,
) -> Plan:
  """Decides how to start: explicit settings first (the ``SLICETR_*`` variables read from
  ``env``, default os.environ), then a cluster JAX detects.

  Raises:
    ValueError: for an incomplete or inconsistent explicit setting, naming what is missing.
  """
  env = os.environ if env is None else env
  address = coordinator_address or env.get(ENV_PREFIX + "COORDINATOR_ADDRESS") or None
  count = (
    num_processes
    if num_processes is not None
    else _int(ENV_PREFIX + "NUM_PROCESSES", env.get(ENV_PREFIX + "NUM_PROCESSES"))
  )
  index = (
    process_id
    if process_id is not None
    else _int(ENV_PREFIX + "PROCESS_ID", env.get(ENV_PREFIX + "PROCESS_ID"))
  )
  given = {"coordinator_address": address, "num_processes": count, "process_id": index}
  if any(v is not None for v in given.values()):
    missing = [k for k, v in given.items() if v is None]
    if missing:
      raise ValueError(
        f"distributed: {', '.join(missing)} missing; set all three of "
        "--coordinator_address, --num_processes, --process_id (or the "
        f"{ENV_PREFIX}* environment variables), or none"
      )
    if count < 1 or not 0 <= index < count:
      raise ValueError(
        f"distributed: need num_processes >= 1 and 0 <= process_id < "
        f"num_processes; got num_processes={count}, process_id={index}"
      )
    if count == 1:
      return Plan("single", reason="num_processes=1")
    return Plan("explicit", address, count, index, reason="flags or environment")
  cluster = detected_cluster()
  if cluster is None:
    return Plan("single", reason="no cluster detected")
  name, count = cluster
  if count <= 1:
    return Plan("single", reason=f"{name}: one process")
  return Plan("auto", num_processes=count, reason=f"{name}: {count} processes")


def initialize(p: Plan) -> None:
  """Carries out a :func:`plan`. Call it before any other JAX work."""
  if p.mode == "single":
    return
  # JAX releases before gloo became the default have no CPU collectives across processes.
  if jax.config.jax_cpu_collectives_implementation is None:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
  if p.mode == "explicit":
    jax.distributed.initialize(
      coordinator_address=p.coordinator_address,
      num_processes=p.num_processes,
      process_id=p.process_id,
    )
  else:
    jax.distributed.initialize()
