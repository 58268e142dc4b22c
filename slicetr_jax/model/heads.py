"""Task heads on backbone features (B, S, D): classification logits or a 6DoF pose, and the
pose loss's learnable weights."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from slicetr_jax.model import batched_init
from slicetr_jax.model.layers import ConvStack, bn_relu, dense, layer_norm

_xavier = batched_init.xavier_uniform()


class ClassificationHead(nn.Module):
  """Features (B, S, D) to logits (B, num_classes).

  Five 1×1 convs S→64→128→256→512→1024 over D with BN + ReLU, max-pool over D, then
  Dense 512 + BN + ReLU + Dropout and Dense num_classes.
  """

  num_classes: int
  dropout_rate: float = 0.5
  dtype: jnp.dtype = jnp.float32
  fused_bn: bool = True

  @nn.compact
  def __call__(self, features: jax.Array, train: bool) -> jax.Array:
    axes = (
      ("slices", "channels"),
      ("channels_in", "channels"),
      ("channels_in", "channels"),
      ("channels", "hidden"),
      ("hidden_in", "hidden"),
    )
    x = ConvStack(
      (64, 128, 256, 512, 1024), axes, dtype=self.dtype, fused_bn=self.fused_bn, name="convs"
    )(jnp.swapaxes(features, 1, 2), train)  # (B, D, 1024)
    x = jnp.max(x, axis=1)  # (B, 1024)
    x = dense(512, ("hidden_in", "hidden"), dtype=self.dtype, name="fc1")(x)
    x = bn_relu(train, "hidden", dtype=self.dtype, fused=self.fused_bn, name="bn_fc1")(x)
    x = nn.Dropout(self.dropout_rate, deterministic=not train)(x)
    logits = dense(self.num_classes, ("hidden", "classes"), dtype=self.dtype, name="fc2")(x)
    return logits.astype(jnp.float32)


class FeatureFilter(nn.Module):
  """A learned soft mask over the D positions: g = LayerNorm_D(f · sigmoid(MLP(f))).

  The mask comes from 1×1 convs S→64→1 (slices as channels) and has shape (B, 1, D); it
  broadcasts over the slices. Input and output (B, S, D).
  """

  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, features: jax.Array) -> jax.Array:
    x = jnp.swapaxes(features, 1, 2)  # (B, D, S)
    x = nn.relu(dense(64, ("slices", "channels"), dtype=self.dtype, name="mask_conv1")(x))
    mask = nn.sigmoid(dense(1, ("channels", None), dtype=self.dtype, name="mask_conv2")(x))
    return layer_norm("embed", dtype=self.dtype, name="norm")(features * jnp.swapaxes(mask, 1, 2))


class LocalizationHead(nn.Module):
  """Features (B, S, D) to a pose (B, 6) = [x, y, z, roll, pitch, yaw].

  Feature filter, then max- and mean-pooling over slices, concatenated (B, 2D); a shared
  Dense 1024 + ReLU; then a translation branch and a rotation branch, each Dense
  1024-512-256-3 with ReLU, Xavier-uniform. The rotation branch has LayerNorm after each
  hidden layer: rotations vary far less than translations (the paper "normalizes" this branch).
  ``rotation_norm='l2'`` reads that as an L2-normalized output instead (no LayerNorm).
  Translation comes out in training-split-normalized units; rotation in radians.
  """

  dtype: jnp.dtype = jnp.float32
  rotation_norm: str = "layernorm"

  @nn.compact
  def __call__(self, features: jax.Array) -> jax.Array:
    g = FeatureFilter(self.dtype, name="filter")(features)
    pooled = jnp.concatenate([jnp.max(g, axis=1), jnp.mean(g, axis=1)], axis=-1)  # (B, 2D)
    shared = nn.relu(
      dense(1024, ("embed", "hidden"), dtype=self.dtype, kernel_init=_xavier, name="shared")(pooled)
    )

    def branch(name: str, normalize: bool) -> jax.Array:
      x = shared
      for i, width in enumerate((1024, 512, 256)):
        x = dense(
          width,
          ("hidden_in", "hidden"),
          dtype=self.dtype,
          kernel_init=_xavier,
          name=f"{name}_fc{i}",
        )(x)
        if normalize:
          x = layer_norm("hidden", dtype=self.dtype, name=f"{name}_norm{i}")(x)
        x = nn.relu(x)
      return dense(
        3, ("hidden", "pose"), dtype=self.dtype, kernel_init=_xavier, name=f"{name}_out"
      )(x)

    rotation = branch("rotation", self.rotation_norm == "layernorm")
    if self.rotation_norm == "l2":
      rotation = rotation / jnp.maximum(jnp.linalg.norm(rotation, axis=-1, keepdims=True), 1e-6)
    pose = jnp.concatenate([branch("translation", False), rotation], axis=-1)
    return pose.astype(jnp.float32)


class PoseLossWeights(nn.Module):
  """The pose loss's learnable log-variances (s_t, s_r), beside the pose head that they weight.

  A module, so that they sit in the params tree (``params['pose_loss_weights']``, names ``s_t``
  and ``s_r``) and the optimizer trains them with the network; ``losses.pose_loss`` takes them
  as arguments. Initialization is deterministic: the init key is unused.

  Attributes:
    init_s_t: initial translation log-variance s_t.
    init_s_r: initial rotation log-variance s_r; -3 weights rotation by exp(3) ≈ 20 at the
      start, since angle residuals are much smaller than normalized translation residuals.
  """

  init_s_t: float = 0.0
  init_s_r: float = -3.0

  @nn.compact
  def __call__(self) -> tuple[jax.Array, jax.Array]:
    """Returns the () float32 scalars (s_t, s_r)."""
    s_t = self.param("s_t", batched_init.constant(self.init_s_t), (), jnp.float32)
    s_r = self.param("s_r", batched_init.constant(self.init_s_r), (), jnp.float32)
    return s_t, s_r
