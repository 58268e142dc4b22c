"""Test helper: an untrained checkpoint laid out exactly as train.py writes one, in seconds
(no training steps), for the tests of eval.py, inference and the notebook."""

from __future__ import annotations

import pathlib

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from slicetr_jax import model as model_lib, tasks
from slicetr_jax.training import checkpoint, optim, recipe
from slicetr_jax.training.state import TrainState


class _Position:
  """Stands in for the Grain iterator whose position train.py saves."""

  def get_state(self) -> bytes:
    return b"{}"


def make_checkpoint(
  workdir: str | pathlib.Path,
  config: ml_collections.ConfigDict,
  *,
  seed: int = 0,
  step: int = 0,
  **task_meta,
) -> None:
  """Writes a freshly initialized state of ``config``'s model to ``workdir`` at ``step``, with
  the meta train.py writes: the task's (``num_classes=8``, ``translation_mean=...``, ...) given
  here, and the resolved config."""
  task = tasks.get(config.task)
  meta = {
    "task": config.task,
    "dataset": config.dataset,
    "model": config.model,
    **{k: np.asarray(v).tolist() for k, v in task_meta.items()},
    "config": recipe.to_json(config),
  }
  model_config = task.model_config(config, meta)
  tx = optim.make_optimizer(config.optimizer, steps_per_epoch=1)
  # model.init draws with small cached programs (model/batched_init.py), which the tasks'
  # models share.
  init_key, state_key = jax.random.split(jax.random.key(seed))
  variables = model_lib.init(model_config, init_key)
  state = TrainState(
    step=jnp.asarray(step, jnp.int32),
    params=variables["params"],
    batch_stats=variables["batch_stats"],
    opt_state=tx.init(variables["params"]),
    rng=jax.random.key_data(state_key),
  )
  mngr = checkpoint.manager(workdir)
  checkpoint.save(mngr, state, _Position(), meta)
  mngr.wait_until_finished()
