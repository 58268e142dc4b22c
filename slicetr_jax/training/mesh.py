"""The device mesh and every sharding of a run, set up in one place.

The mesh has two axes: ``data`` splits the batch, ``model`` splits attention heads and wide
kernels. Parameters carry logical axis names (``slicetr_jax.model.layers``); ``LOGICAL_RULES``
maps those names onto mesh axes, so the modules never mention the mesh.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA, MODEL = "data", "model"

# Logical parameter axes -> mesh axes. Unlisted names (embed, slices, channels, ...) replicate.
LOGICAL_RULES: tuple[tuple[str, str | None], ...] = (("heads", MODEL), ("hidden", MODEL))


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


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis over ``data``; the rest replicated."""
  return NamedSharding(mesh, P(DATA))


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def tree_shardings(mesh: Mesh, logical_specs: Any) -> Any:
  """NamedShardings for a tree of logical PartitionSpecs (``model.logical_axes``)."""
  return nn.logical_to_mesh_sharding(logical_specs, mesh, LOGICAL_RULES)


def global_batch(local: dict[str, Any], sharding: NamedSharding,
                 keys: tuple[str, ...] | None = None) -> dict[str, jax.Array]:
  """This process's rows of the batch -> global arrays sharded by ``sharding``.

  Every process passes its own (B / processes, ...) shard, in process order; with one
  process it is the whole batch. ``keys`` picks the features to send (default: all).
  """
  keys = tuple(local) if keys is None else keys
  return {k: jax.make_array_from_process_local_data(sharding, np.asarray(local[k])) for k in keys}
