"""The jitted steps of the three tasks. Slicing runs on the device, inside the step.

Every step takes a state and a batch ``{'points': (B, Nmax, 4), 'valid': (B, Nmax), ...}``
sharded over ``data`` (plus ``'pose'`` (B, 6) for localization, ``'label'`` (B,) for
classification) and returns metrics averaged over the global batch. Train steps draw all their
randomness from ``state.rng``; eval steps are deterministic (pretext: given their ``key``).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

from slicetr_jax import geometry, losses, pretext
from slicetr_jax import model as model_lib
from slicetr_jax.slicing import SliceConfig, normalize_objects, slice_frames
from slicetr_jax.training.state import TrainState

Metrics = dict[str, jax.Array]


def _apply_gradients(state: TrainState, tx: optax.GradientTransformation, grads, batch_stats,
                     key: jax.Array) -> TrainState:
  with jax.named_scope("optimizer"):  # the scopes name the phases in profiles
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
  return state.replace(step=state.step + 1, params=params, batch_stats=batch_stats,
                       opt_state=opt_state, rng=jax.random.key_data(key))


def _train_apply(state: TrainState, params, slices: jax.Array, model_config, key: jax.Array):
  return model_lib.apply({"params": params, "batch_stats": state.batch_stats}, slices,
                         model_config=model_config, train=True, rngs={"dropout": key})


def _cross_entropy_update(state: TrainState, tx: optax.GradientTransformation, slices: jax.Array,
                          labels: jax.Array, model_config, k_drop: jax.Array, key: jax.Array
                          ) -> tuple[TrainState, Metrics]:
  """One optimizer step on the cross-entropy of (B, S, D, 3) slices against (B,) labels."""
  def loss_fn(params):
    outputs, batch_stats = _train_apply(state, params, slices, model_config, k_drop)
    return losses.softmax_cross_entropy(outputs["logits"], labels), (batch_stats, outputs)

  (loss, (batch_stats, outputs)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
  metrics = {"loss": loss, "accuracy": losses.accuracy(outputs["logits"], labels),
             "grad_norm": optax.global_norm(grads)}
  return _apply_gradients(state, tx, grads, batch_stats, key), metrics


def jit_train_step(step: Callable[..., tuple[TrainState, Metrics]], state_shardings: TrainState,
                   batch_sharding: jax.sharding.Sharding):
  """``step(state, batch)`` jitted with the run's shardings, the state donated."""
  return jax.jit(step, in_shardings=(state_shardings, batch_sharding),
                 out_shardings=(state_shardings, None), donate_argnums=0)


# --- pretext ---------------------------------------------------------------------------------

def pretext_train_step(state: TrainState, batch: dict[str, jax.Array], *,
                       model_config: model_lib.ModelConfig, slice_config: SliceConfig,
                       tx: optax.GradientTransformation, yaw_jitter: float = 0.0
                       ) -> tuple[TrainState, Metrics]:
  """Slice (training mode), shuffle quadrants with per-example labels, one optimizer step."""
  key = jax.random.wrap_key_data(state.rng)
  key, k_yaw, k_slice, k_label, k_drop = jax.random.split(key, 5)
  with jax.named_scope("slicing"):
    points = batch["points"]
    if yaw_jitter > 0:
      points, _ = pretext.random_yaw(k_yaw, points, max_angle=yaw_jitter)
    slices, _ = slice_frames(points, batch["valid"], slice_config, key=k_slice)
    shuffled, labels = pretext.make_pretext_batch(k_label, slices)
  return _cross_entropy_update(state, tx, shuffled, labels, model_config, k_drop, key)


def pretext_eval_step(state: TrainState, batch: dict[str, jax.Array], key: jax.Array, *,
                      model_config: model_lib.ModelConfig, slice_config: SliceConfig
                      ) -> Metrics:
  """Evaluation-mode slicing and BatchNorm; labels from ``key``, so a fixed key fixes them."""
  slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)
  shuffled, labels = pretext.make_pretext_batch(key, slices)
  outputs = model_lib.apply(state.variables, shuffled, model_config=model_config)
  return {"loss": losses.softmax_cross_entropy(outputs["logits"], labels),
          "accuracy": losses.accuracy(outputs["logits"], labels)}


# --- localization ----------------------------------------------------------------------------

def pose_target(pose: jax.Array, stats: losses.TranslationStats) -> jax.Array:
  """(B, 6) poses in meters/radians -> the regression target: translation normalized."""
  return jnp.concatenate([stats.normalize(pose[:, :3]), pose[:, 3:]], axis=-1)


def pose_errors(pred: jax.Array, pose: jax.Array, stats: losses.TranslationStats) -> Metrics:
  """Mean absolute errors of a predicted pose (normalized translation) against the truth.

  Returns ``translation_error_m`` (mean Euclidean distance, meters), ``rotation_error_deg``
  (mean over roll, pitch and yaw of the wrapped absolute angle difference, degrees) and the
  per-axis ``mae_{x,y,z}_m`` and ``mae_{roll,pitch,yaw}_deg``.
  """
  dt = stats.denormalize(pred[:, :3]) - pose[:, :3]
  wrapped = jnp.mod(pred[:, 3:] - pose[:, 3:] + jnp.pi, 2 * jnp.pi) - jnp.pi
  dr = jnp.abs(jnp.rad2deg(wrapped))
  out = {"translation_error_m": jnp.mean(jnp.linalg.norm(dt, axis=-1)),
         "rotation_error_deg": jnp.mean(dr)}
  for i, axis in enumerate("xyz"):
    out[f"mae_{axis}_m"] = jnp.mean(jnp.abs(dt[:, i]))
  for i, angle in enumerate(("roll", "pitch", "yaw")):
    out[f"mae_{angle}_deg"] = jnp.mean(dr[:, i])
  return out


def localize_train_step(state: TrainState, batch: dict[str, jax.Array], *,
                        model_config: model_lib.ModelConfig, slice_config: SliceConfig,
                        tx: optax.GradientTransformation, stats: losses.TranslationStats
                        ) -> tuple[TrainState, Metrics]:
  """Slice (training mode), regress the pose with the learnable-weight pose loss."""
  key = jax.random.wrap_key_data(state.rng)
  key, k_slice, k_drop = jax.random.split(key, 3)
  with jax.named_scope("slicing"):
    slices, _ = slice_frames(batch["points"], batch["valid"], slice_config, key=k_slice)
  target = pose_target(batch["pose"], stats)

  def loss_fn(params):
    outputs, batch_stats = _train_apply(state, params, slices, model_config, k_drop)
    loss, aux = losses.pose_loss(outputs["pose"], target, outputs["s_t"], outputs["s_r"])
    return loss, (batch_stats, outputs, aux)

  (loss, (batch_stats, outputs, aux)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
      state.params)
  errors = pose_errors(outputs["pose"], batch["pose"], stats)
  metrics = {"loss": loss, **aux, "grad_norm": optax.global_norm(grads),
             "translation_error_m": errors["translation_error_m"],
             "rotation_error_deg": errors["rotation_error_deg"]}
  return _apply_gradients(state, tx, grads, batch_stats, key), metrics


def localize_eval_step(state: TrainState, batch: dict[str, jax.Array], key: jax.Array, *,
                       model_config: model_lib.ModelConfig, slice_config: SliceConfig,
                       stats: losses.TranslationStats) -> Metrics:
  """Evaluation-mode slicing; the pose loss and the errors in meters and degrees."""
  del key  # deterministic
  slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)
  outputs = model_lib.apply(state.variables, slices, model_config=model_config)
  loss, aux = losses.pose_loss(outputs["pose"], pose_target(batch["pose"], stats),
                               outputs["s_t"], outputs["s_r"])
  return {"loss": loss, "translation_l1": aux["translation_l1"],
          "rotation_cos": aux["rotation_cos"], **pose_errors(outputs["pose"], batch["pose"], stats)}


# --- classification --------------------------------------------------------------------------

def object_slices(batch: dict[str, jax.Array], slice_config: SliceConfig,
                  key: jax.Array | None = None) -> jax.Array:
  """Centred, unit-normalized objects sliced about their up axis: (B, S, D, 3)."""
  points = normalize_objects(batch["points"], batch["valid"])
  return slice_frames(points, batch["valid"], slice_config, key=key)[0]


def classify_train_step(state: TrainState, batch: dict[str, jax.Array], *,
                        model_config: model_lib.ModelConfig, slice_config: SliceConfig,
                        tx: optax.GradientTransformation) -> tuple[TrainState, Metrics]:
  """Normalize and slice the objects (training mode), cross-entropy on the labels."""
  key = jax.random.wrap_key_data(state.rng)
  key, k_slice, k_drop = jax.random.split(key, 3)
  with jax.named_scope("slicing"):
    slices = object_slices(batch, slice_config, k_slice)
  labels = batch["label"].astype(jnp.int32)
  return _cross_entropy_update(state, tx, slices, labels, model_config, k_drop, key)


def classify_eval_step(state: TrainState, batch: dict[str, jax.Array], key: jax.Array, *,
                       model_config: model_lib.ModelConfig, slice_config: SliceConfig
                       ) -> Metrics:
  """Loss, accuracy, and per-class hit/total counts (B-summed, (C,)) for mean class accuracy."""
  del key  # deterministic
  slices = object_slices(batch, slice_config)
  labels = batch["label"].astype(jnp.int32)
  logits = model_lib.apply(state.variables, slices, model_config=model_config)["logits"]
  one_hot = jax.nn.one_hot(labels, model_config.num_classes)
  hit = (jnp.argmax(logits, -1) == labels)[:, None] * one_hot
  return {"loss": losses.softmax_cross_entropy(logits, labels),
          "accuracy": losses.accuracy(logits, labels),
          "class_hits": jnp.sum(hit, 0), "class_counts": jnp.sum(one_hot, 0)}


# --- prediction (eval.py, slicetr_jax.evaluation.inference) ---------------------------------

def localize_predict(variables, batch: dict[str, jax.Array], *,
                     model_config: model_lib.ModelConfig, slice_config: SliceConfig,
                     stats: losses.TranslationStats) -> jax.Array:
  """(B, 6) predicted poses [x, y, z, roll, pitch, yaw], meters and radians in [-pi, pi)."""
  slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)
  pose = model_lib.apply(variables, slices, model_config=model_config)["pose"]
  return jnp.concatenate([stats.denormalize(pose[:, :3]), geometry.wrap_angle(pose[:, 3:])], -1)


def pretext_predict(variables, batch: dict[str, jax.Array], *,
                    model_config: model_lib.ModelConfig, slice_config: SliceConfig) -> jax.Array:
  """(24, B) predicted labels: row ``l`` is every frame shuffled by permutation ``l``."""
  slices, _ = slice_frames(batch["points"], batch["valid"], slice_config)

  def predict(label):
    shuffled = pretext.shuffle_quadrants(slices, jnp.full(slices.shape[:1], label))
    return jnp.argmax(model_lib.apply(variables, shuffled, model_config=model_config)["logits"],
                      -1).astype(jnp.int32)

  # One permutation at a time: 24 copies of a paper-size batch would not fit.
  return jax.lax.map(predict, jnp.arange(pretext.NUM_PERMUTATIONS))


def classify_predict(variables, batch: dict[str, jax.Array], *,
                     model_config: model_lib.ModelConfig, slice_config: SliceConfig) -> jax.Array:
  """(B, C) logits of the normalized, sliced objects."""
  logits = model_lib.apply(variables, object_slices(batch, slice_config),
                           model_config=model_config)["logits"]
  return logits.astype(jnp.float32)


TrainStep = Callable[..., tuple[TrainState, Metrics]]
EvalStep = Callable[..., Metrics]
TRAIN_STEPS: dict[str, TrainStep] = {"pretext": pretext_train_step,
                                     "localize": localize_train_step,
                                     "classify": classify_train_step}
EVAL_STEPS: dict[str, EvalStep] = {"pretext": pretext_eval_step,
                                   "localize": localize_eval_step,
                                   "classify": classify_eval_step}

PREDICT_STEPS: dict[str, Callable[..., jax.Array]] = {"pretext": pretext_predict,
                                                     "localize": localize_predict,
                                                     "classify": classify_predict}
