"""The device mesh and every sharding of a run, set up in one place.

The mesh has two axes: ``data`` splits the batch, ``model`` splits attention heads and wide
kernels. Parameters and activations carry logical axis names (``slicetr_jax.model.layers``,
``batch`` for the leading axis of a batch); a rule set, ``config.mesh.rules``, maps those names
onto mesh axes, so that neither the modules nor the steps mention the mesh. Names without a rule
are replicated.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator, Sequence

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA, MODEL = "data", "model"
Rules = tuple[tuple[str, str | None], ...]

# Data parallel, with attention heads and MLP hidden units split over ``model``.
DEFAULT_RULES: Rules = (("batch", DATA), ("heads", MODEL), ("hidden", MODEL))
# FSDP-style: besides the default, every kernel's input-side axis is split over ``data`` too,
# so each data shard holds 1/data of the parameters and optimizer moments (XLA gathers them per
# layer). ``--config.mesh.rules="(('batch','data'),('heads','model'),('hidden','model'),
# ('embed','data'),('channels','data'),('hidden_in','data'))"``.
FSDP_RULES: Rules = DEFAULT_RULES + (("embed", DATA), ("channels", DATA), ("hidden_in", DATA))


def check_rules(rules: Sequence[Sequence[Any]]) -> Rules:
  """``rules`` as a tuple of (logical name, mesh axis or None) pairs; a ValueError names the
  first bad entry."""
  out = []
  for i, rule in enumerate(rules):
    if (
      not isinstance(rule, (tuple, list))
      or len(rule) != 2
      or not isinstance(rule[0], str)
      or rule[1] not in (DATA, MODEL, None)
    ):
      raise ValueError(
        f"mesh.rules[{i}]: expected a pair (logical axis name, 'data' | 'model' "
        f"| None), got {rule!r}"
      )
    out.append((rule[0], rule[1]))
  names = [name for name, _ in out]
  if len(set(names)) != len(names):
    raise ValueError(f"mesh.rules: each logical axis may have one rule; got {names}")
  return tuple(out)


def make_mesh(data: int = -1, model: int = 1, devices: list | None = None) -> Mesh:
  """A ('data', 'model') mesh over all devices (or ``devices``); -1 means all that remain.

  Raises a ValueError naming the sizes when they do not divide the device count.
  """
  devices = list(jax.devices() if devices is None else devices)
  n = len(devices)
  if model < 1 or n % model:
    raise ValueError(f"mesh: model={model} must be >= 1 and divide the {n} devices")
  if data == -1:
    data = n // model
  if data < 1 or data * model != n:
    raise ValueError(f"mesh: data={data} × model={model} must equal the {n} devices")
  return Mesh(np.asarray(devices).reshape(data, model), (DATA, MODEL))


def batch_sharding(mesh: Mesh, rules: Rules = DEFAULT_RULES) -> NamedSharding:
  """Leading (``batch``) axis as the rules place it (``data``); the rest replicated."""
  return NamedSharding(mesh, P(dict(rules).get("batch")))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def tree_shardings(mesh: Mesh, logical_specs: Any, rules: Rules = DEFAULT_RULES) -> Any:
  """NamedShardings for a tree of logical PartitionSpecs (``model.logical_axes``)."""
  return nn.logical_to_mesh_sharding(logical_specs, mesh, check_rules(rules))


@contextlib.contextmanager
def activate(mesh: Mesh, rules: Rules = DEFAULT_RULES) -> Iterator[None]:
  """Steps traced inside see ``mesh`` and ``rules``, so that :func:`constrain_batch` and the
  modules' logical constraints place activations."""
  with jax.set_mesh(mesh), nn.logical_axis_rules(check_rules(rules)):
    yield


def constrain_batch(x: jax.Array) -> jax.Array:
  """``x`` (B, ...) constrained to the batch sharding (its leading axis ``batch``); a no-op
  outside :func:`activate`."""
  return nn.with_logical_constraint(x, ("batch",) + (None,) * (x.ndim - 1))


def global_batch(
  local: dict[str, Any], sharding: NamedSharding, keys: tuple[str, ...] | None = None
) -> dict[str, jax.Array]:
  """This process's rows of the batch -> global arrays sharded by ``sharding``.

  Every process passes its own (B / processes, ...) shard, in process order; with one
  process it is the whole batch. ``keys`` picks the features to send (default: all).
  """
  keys = tuple(local) if keys is None else keys
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(local[k])) for k in keys}
