"""The pure functional API of every network of the framework, dispatched on its config's type.

    variables = init(model_config, key)                       # {'params', 'batch_stats'}
    outputs = apply(variables, x, model_config=model_config)  # eval mode
    outputs, batch_stats = apply(variables, x, model_config=model_config, train=True,
                                 rngs={'dropout': key})     # train mode

``x`` is what the network reads: (B, S, D, 3) slices for the Slice Transformer
(:class:`ModelConfig`), (B, N, 3) points for PointLoc (:class:`PointLocConfig`). The train
state, checkpoints, inference and the summary call only these functions, so a network is one
module with a flax module class (built from its config), ``apply`` and ``sample_input``, one
config class, and one line in :data:`NETWORKS` (docs/architecture.md, "A second network").
For a concrete key, ``init`` draws each value with a small cached program per (initializer,
shape) (``model/batched_init.py``): flax's own values, compiled in a fraction of the time.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, NamedTuple, Sequence, Union

import flax.linen as nn
import jax
import numpy as np

from slicetr_jax.model import batched_init, network, pointloc
from slicetr_jax.model.config import ModelConfig
from slicetr_jax.model.pointloc import PointLocConfig

Variables = Mapping[str, Any]
NetworkConfig = Union[ModelConfig, PointLocConfig]


class Network(NamedTuple):
  """A network's flax module class and two functions; the rest of the API is built on them.
  ``module(config).init({'params': key}, x, train=False)`` creates its variables."""

  module: Callable[[Any], nn.Module]
  apply: Callable[..., Any]
  sample_input: Callable[[Any, int], jax.ShapeDtypeStruct]


NETWORKS: dict[type, Network] = {
  ModelConfig: Network(network.SliceTransformerNet, network.apply, network.sample_input),
  PointLocConfig: Network(pointloc.PointLocNet, pointloc.apply, pointloc.sample_input),
}


def network_of(model_config: NetworkConfig) -> Network:
  """The functions of ``model_config``'s network; a TypeError names the known config types."""
  try:
    return NETWORKS[type(model_config)]
  except KeyError:
    known = ", ".join(t.__name__ for t in NETWORKS)
    raise TypeError(
      f"no network for a {type(model_config).__name__}; expected one of {known}"
    ) from None


def _flax_init(model_config: NetworkConfig) -> Callable[[jax.Array, jax.Array], Variables]:
  module = network_of(model_config).module(model_config)
  return lambda key, x: module.init({"params": key}, x, train=False)


def init_boxed(
  model_config: NetworkConfig, key: jax.Array, shardings: Sequence[Any] | None = None
) -> Variables:
  """Like :func:`init`, but kernels stay wrapped in ``nn.LogicallyPartitioned`` boxes.
  ``shardings``: one per variable, in ``tree_leaves`` order, to create each in place
  (``training/state.py``); ``batched_init.initialize``."""
  return batched_init.initialize(
    _flax_init(model_config), key, sample_input(model_config), shardings
  )


def init(model_config: NetworkConfig, key: jax.Array) -> Variables:
  """Fresh variables ``{'params': ..., 'batch_stats': ...}`` as plain arrays, deterministic in
  ``key``; shapes depend only on ``model_config``."""
  return nn.unbox(init_boxed(model_config, key))


def apply(
  variables: Variables,
  inputs: jax.Array,
  *,
  model_config: NetworkConfig,
  train: bool = False,
  rngs: Mapping[str, jax.Array] | None = None,
):
  """Runs the network of ``model_config`` on ``inputs`` (with or without the batch axis).

  Returns:
    eval: the outputs dict. train: ``(outputs, new_batch_stats)``.
  """
  return network_of(model_config).apply(
    variables, inputs, model_config=model_config, train=train, rngs=rngs
  )


def sample_input(model_config: NetworkConfig, batch: int = 1) -> jax.ShapeDtypeStruct:
  """The abstract input (batch, ...) float32 that ``init`` traces with."""
  return network_of(model_config).sample_input(model_config, batch)


@functools.lru_cache(maxsize=32)
def _abstract_boxed(model_config: NetworkConfig) -> Variables:
  # Tracing a flax init takes about a second (tiny preset); the state's shardings, every
  # checkpoint read and the summary's counts ask for the same shapes again.
  return jax.eval_shape(lambda k: init_boxed(model_config, k), jax.random.key(0))


def abstract_variables(model_config: NetworkConfig, *, boxed: bool = False) -> Variables:
  """Shapes and dtypes of the variables (``jax.ShapeDtypeStruct`` leaves), via
  ``jax.eval_shape``: allocates nothing. Traced once per config and process; each call returns a
  new tree. ``boxed``: kernels stay in their ``nn.LogicallyPartitioned`` boxes, as
  :func:`init_boxed` gives them."""
  tree = _abstract_boxed(model_config)
  return jax.tree_util.tree_map(lambda x: x, tree) if boxed else nn.unbox(tree)


def logical_axes(model_config: NetworkConfig) -> Variables:
  """The variables tree with a ``PartitionSpec`` of logical axis names at every leaf."""
  return nn.get_partition_spec(_abstract_boxed(model_config))


def param_count(model_config: NetworkConfig, collection: str = "params") -> int:
  """Number of scalars in one collection, counted from abstract shapes."""
  tree = abstract_variables(model_config).get(collection, {})
  return int(sum(np.prod(leaf.shape, dtype=np.int64) for leaf in jax.tree_util.tree_leaves(tree)))
