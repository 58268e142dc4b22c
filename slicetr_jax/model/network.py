"""The Slice Transformer network; the package's `model.init` / `model.apply` (model/api.py)
dispatch to it for a ModelConfig:

    variables = init(model_config, key)                   # {'params', 'batch_stats'}
    outputs = apply(variables, slices, model_config=cfg)  # eval mode
    outputs, batch_stats = apply(variables, slices, model_config=cfg, train=True,
                                 rngs={'dropout': key})  # train mode

``slices`` is (B, S, D, 3), or one frame (S, D, 3). ``outputs`` is ``{'logits': (B, C)}`` for
pretext and classification, ``{'pose': (B, 6), 's_t': (), 's_r': ()}`` for localization (no B
axis for one frame). Both functions are pure: ``jit`` (with ``model_config`` and ``train``
static), ``vmap`` (over frames or over batches) and ``grad`` apply.

Against DESIGN.md's sketch ``apply(variables, slices, train, rngs)``, ``apply`` also takes the
``model_config`` (attention heads cannot be read off the parameter shapes), and ``init`` needs no
sample input (the config fixes every shape).
"""

from __future__ import annotations

from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from slicetr_jax._arrays import check_shape
from slicetr_jax.model.backbone import Backbone
from slicetr_jax.model.config import ModelConfig
from slicetr_jax.model.heads import ClassificationHead, LocalizationHead, PoseLossWeights
from slicetr_jax.slicing import input_channels

Variables = Mapping[str, Any]


class SliceTransformerNet(nn.Module):
  """Backbone plus the head of ``config.head``. Slices (B, S, D, 3) to a dict of outputs.

  The backbone sits under ``params['backbone']`` for every head, so a pretext checkpoint's
  backbone loads into a localization or classification model unchanged.
  """

  config: ModelConfig

  @nn.compact
  def __call__(self, slices: jax.Array, train: bool = False) -> dict[str, jax.Array]:
    c = self.config
    if (c.input_channels, c.input_scale) != ("xyz", 1.0):
      slices = input_channels(slices, c.input_channels, c.input_scale)
    features = Backbone(
      c.num_heads, c.compute_dtype, c.attention, c.remat, c.fused_bn, c.num_pairs, name="backbone"
    )(slices, train)
    if c.head == "pose":
      pose = LocalizationHead(c.compute_dtype, c.rotation_norm, name="localization_head")(features)
      s_t, s_r = PoseLossWeights(c.init_s_t, c.init_s_r, name="pose_loss_weights")()
      return {"pose": pose, "s_t": s_t, "s_r": s_r}
    logits = ClassificationHead(
      c.num_classes, c.dropout_rate, c.compute_dtype, c.fused_bn, name="classification_head"
    )(features, train)
    return {"logits": logits}


def _check_slices(slices: jax.Array, config: ModelConfig) -> None:
  """Checks slices (B, S, D, 3) or (S, D, 3) against the config, at trace time."""
  want = (config.num_slices, config.points_per_slice, 3)
  batch = (None,) if slices.ndim == 4 else ()
  check_shape(
    slices,
    batch + want,
    f"slices must have shape (B, {want[0]}, {want[1]}, 3) or ({want[0]}, "
    f"{want[1]}, 3) for this ModelConfig (S={want[0]}, D={want[1]}); "
    f"got {tuple(slices.shape)}",
  )


def sample_input(config: ModelConfig, batch: int = 1) -> jax.ShapeDtypeStruct:
  """The abstract input (batch, S, D, 3) float32 that ``init`` traces with."""
  return jax.ShapeDtypeStruct((batch, config.num_slices, config.points_per_slice, 3), jnp.float32)


def apply(
  variables: Variables,
  slices: jax.Array,
  *,
  model_config: ModelConfig,
  train: bool = False,
  rngs: Mapping[str, jax.Array] | None = None,
):
  """Runs the network.

  Args:
    variables: ``{'params', 'batch_stats'}`` from ``model.init`` (or a checkpoint).
    slices: (B, S, D, 3) float, from ``slicing.slice_frames``, or one frame (S, D, 3).
    model_config: the architecture (static under jit).
    train: batch statistics instead of running averages, and dropout on.
    rngs: ``{'dropout': key}``, needed with ``train=True`` by the classification head.

  Returns:
    eval: the outputs dict. train: ``(outputs, new_batch_stats)``.
  """
  _check_slices(slices, model_config)
  model = SliceTransformerNet(model_config)
  single = slices.ndim == 3
  if single:
    slices = slices[None]
  unbatch = (
    (lambda out: jax.tree_util.tree_map(lambda y: y[0] if y.ndim else y, out))
    if single
    else (lambda out: out)
  )
  if not train:
    return unbatch(model.apply(variables, slices, train=False))
  if model_config.head == "classification":
    if not (rngs and "dropout" in rngs):
      raise ValueError(
        "apply(train=True) needs rngs={'dropout': key}: the classification head uses dropout"
      )
    if slices.shape[0] == 1:
      # The head's BatchNorm over a batch of one outputs its bias: logits would not depend on
      # the input at all.
      raise ValueError(
        "apply(train=True) needs a batch of 2 or more frames for the "
        "classification head's BatchNorm; got 1"
      )
  outputs, mutated = model.apply(variables, slices, train=True, rngs=rngs, mutable=["batch_stats"])
  return unbatch(outputs), mutated["batch_stats"]
