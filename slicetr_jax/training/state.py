"""The train state: parameters, BatchNorm statistics, optimizer state, step and RNG."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from slicetr_jax import model as model_lib
from slicetr_jax.training import mesh as mesh_lib


@flax.struct.dataclass
class TrainState:
  """Everything a step reads and writes; a pytree, so it shards and checkpoints as one.

  ``rng`` holds raw key data (uint32), which checkpoints as a plain array.
  """

  step: jax.Array
  params: Any
  batch_stats: Any
  opt_state: Any
  rng: jax.Array

  @property
  def variables(self) -> dict[str, Any]:
    return {"params": self.params, "batch_stats": self.batch_stats}


def _state(variables: Any, opt_state: Any, state_key: jax.Array) -> TrainState:
  """Step 0 of ``variables`` and ``opt_state``, with ``state_key`` as the state's RNG."""
  return TrainState(
    step=jnp.zeros((), jnp.int32),
    params=variables["params"],
    batch_stats=variables.get("batch_stats", {}),
    opt_state=opt_state,
    rng=jax.random.key_data(state_key),
  )


def state_shardings(
  model_config: model_lib.NetworkConfig,
  tx: optax.GradientTransformation,
  mesh: Mesh,
  rules: mesh_lib.Rules = mesh_lib.DEFAULT_RULES,
) -> tuple[TrainState, TrainState]:
  """(abstract state, shardings): shapes from ``jax.eval_shape``, shardings from ``rules``
  (``config.mesh.rules``). The optimizer moments follow their parameters."""

  # The variables' shapes are cached per config (model.abstract_variables); only the
  # optimizer's state is traced here, on them.
  def state(variables: Any, key: jax.Array) -> TrainState:
    return _state(variables, tx.init(variables["params"]), jax.random.split(key)[1])

  boxed = jax.eval_shape(
    state, model_lib.abstract_variables(model_config, boxed=True), jax.random.key(0)
  )
  shardings = mesh_lib.tree_shardings(mesh, nn.get_partition_spec(boxed), rules)
  return nn.unbox(boxed), shardings


def create(
  model_config: model_lib.NetworkConfig,
  tx: optax.GradientTransformation,
  shardings: TrainState,
  key: jax.Array,
) -> TrainState:
  """A fresh state in ``shardings`` (from :func:`state_shardings`), with no copy of the whole
  state on one device first: flax's init and ``tx.init`` value for value, each variable drawn
  by a small shared program (``model/batched_init.py``) rather than one large one, and placed
  in its sharding as it is drawn."""
  init_key, state_key = jax.random.split(key)
  variable_shardings = {"params": shardings.params, "batch_stats": shardings.batch_stats}
  variables = nn.unbox(
    model_lib.init_boxed(model_config, init_key, jax.tree_util.tree_leaves(variable_shardings))
  )
  opt_state = jax.jit(tx.init, out_shardings=shardings.opt_state)(variables["params"])
  # Only the step and the RNG move: the rest is in its sharding already.
  return jax.device_put(_state(variables, opt_state, state_key), shardings)


def with_backbone(state: TrainState, params: Any, batch_stats: Any) -> TrainState:
  """``state`` with its ``backbone`` params and BatchNorm statistics replaced (fine-tuning from
  a pretext run: :func:`slicetr_jax.training.checkpoint.load_backbone`); heads and optimizer
  state stay as they are."""
  return state.replace(
    params={**state.params, "backbone": params["backbone"]},
    batch_stats={**state.batch_stats, "backbone": batch_stats["backbone"]},
  )
