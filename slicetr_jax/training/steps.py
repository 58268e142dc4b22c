"""The jitted steps. Slicing runs on the device, inside the step.

Every step takes a state and a batch ``{'points': (B, Nmax, 4), 'valid': (B, Nmax), ...}``
sharded over ``data``, and returns metrics averaged over the global batch.
"""

from __future__ import annotations

import jax
import optax

from slicetr_jax import losses, pretext
from slicetr_jax import model as model_lib
from slicetr_jax.slicing import SliceConfig, slice_frames
from slicetr_jax.training.state import TrainState


def pretext_train_step(state: TrainState, batch: dict[str, jax.Array], *,
                       model_config: model_lib.ModelConfig, slice_config: SliceConfig,
                       tx: optax.GradientTransformation, yaw_jitter: float = 0.0
                       ) -> tuple[TrainState, dict[str, jax.Array]]:
  """Slice (training mode), shuffle quadrants with per-example labels, one optimizer step."""
  key = jax.random.wrap_key_data(state.rng)
  key, k_yaw, k_slice, k_label, k_drop = jax.random.split(key, 5)
  points = batch["points"]
  if yaw_jitter > 0:
    points, _ = pretext.random_yaw(k_yaw, points, max_angle=yaw_jitter)
  slices, _ = slice_frames(points, batch["valid"], slice_config, key=k_slice)
  shuffled, labels = pretext.make_pretext_batch(k_label, slices)

  def loss_fn(params):
    outputs, batch_stats = model_lib.apply(
        {"params": params, "batch_stats": state.batch_stats}, shuffled,
        model_config=model_config, train=True, rngs={"dropout": k_drop})
    return losses.softmax_cross_entropy(outputs["logits"], labels), (batch_stats, outputs)

  (loss, (batch_stats, outputs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  new_state = state.replace(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                            batch_stats=batch_stats, opt_state=opt_state,
                            rng=jax.random.key_data(key))
  metrics = {"loss": loss, "accuracy": losses.accuracy(outputs["logits"], labels),
             "grad_norm": optax.global_norm(grads)}
  return new_state, metrics


def pretext_eval_step(state: TrainState, batch: dict[str, jax.Array], key: jax.Array, *,
                      model_config: model_lib.ModelConfig, slice_config: SliceConfig
                      ) -> dict[str, jax.Array]:
  """Evaluation-mode slicing and BatchNorm; labels from ``key``, so a fixed key fixes them."""
  slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)
  shuffled, labels = pretext.make_pretext_batch(key, slices)
  outputs = model_lib.apply(state.variables, shuffled, model_config=model_config)
  return {"loss": losses.softmax_cross_entropy(outputs["logits"], labels),
          "accuracy": losses.accuracy(outputs["logits"], labels)}
