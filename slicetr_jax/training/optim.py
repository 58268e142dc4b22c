"""The optimizer of every recipe, from its ``config.optimizer`` block.

Adam with two optional parts, as the paper's recipes need them (DESIGN.md, "Training recipes"):

- ``weight_decay``: L2 regularization as torch's ``Adam(weight_decay=...)`` does it, i.e. the
  decay is added to the gradient *before* the moment estimates (not AdamW's decoupled decay);
- ``decay_rate``: the learning rate is multiplied by it once per epoch (1.0 keeps it constant);
- ``clip_norm``: gradients are first clipped to this global norm (None: not clipped). Not in
  the paper; the tiny CPU recipes use it (docs/training.md has the measurement).
"""

from __future__ import annotations

from typing import Any, Mapping

import optax


def learning_rate(config: Mapping[str, Any], steps_per_epoch: int) -> optax.Schedule:
  """Step -> learning rate: ``learning_rate · decay_rate ** (step // steps_per_epoch)``."""
  lr, rate = float(config["learning_rate"]), float(config.get("decay_rate", 1.0))
  if lr <= 0:
    raise ValueError(f"optimizer.learning_rate: expected > 0, got {lr}")
  if not 0 < rate <= 1:
    raise ValueError(f"optimizer.decay_rate: expected a factor in (0, 1], got {rate}")
  if rate == 1.0:
    return optax.constant_schedule(lr)
  return optax.exponential_decay(
    lr, transition_steps=max(1, steps_per_epoch), decay_rate=rate, staircase=True
  )


def make_optimizer(config: Mapping[str, Any], steps_per_epoch: int) -> optax.GradientTransformation:
  """Adam (``b1``, ``b2``) with the clipping, L2 weight decay and per-epoch decay of ``config``."""
  if config.get("name", "adam") != "adam":
    raise ValueError(f"optimizer.name: only 'adam' is built, got {config['name']!r}")
  weight_decay = float(config.get("weight_decay", 0.0))
  if weight_decay < 0:
    raise ValueError(f"optimizer.weight_decay: expected >= 0, got {weight_decay}")
  adam = optax.adam(
    learning_rate(config, steps_per_epoch),
    b1=float(config.get("b1", 0.9)),
    b2=float(config.get("b2", 0.999)),
  )
  parts = []
  clip = config.get("clip_norm")
  if clip is not None:
    if float(clip) <= 0:
      raise ValueError(f"optimizer.clip_norm: expected None or > 0, got {clip}")
    parts.append(optax.clip_by_global_norm(float(clip)))
  if weight_decay:
    parts.append(optax.add_decayed_weights(weight_decay))
  return optax.chain(*parts, adam) if parts else adam
