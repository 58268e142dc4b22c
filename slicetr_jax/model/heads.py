"""Task heads on backbone features (B, S, D): classification logits or a 6DoF pose."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from slicetr_jax.model.layers import ConvStack, bn_relu, dense, layer_norm

_xavier = nn.initializers.xavier_uniform()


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
    axes = (("slices", "channels"), ("channels_in", "channels"), ("channels_in", "channels"),
            ("channels", "hidden"), ("hidden_in", "hidden"))
    x = ConvStack((64, 128, 256, 512, 1024), axes, dtype=self.dtype, fused_bn=self.fused_bn,
                  name="convs")(
        jnp.swapaxes(features, 1, 2), train)  # (B, D, 1024)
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
  Translation comes out in training-split-normalized units; rotation in radians.
  """

  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, features: jax.Array) -> jax.Array:
    g = FeatureFilter(self.dtype, name="filter")(features)
    pooled = jnp.concatenate([jnp.max(g, axis=1), jnp.mean(g, axis=1)], axis=-1)  # (B, 2D)
    shared = nn.relu(dense(1024, ("embed", "hidden"), dtype=self.dtype, kernel_init=_xavier,
                           name="shared")(pooled))

    def branch(name: str, normalize: bool) -> jax.Array:
      x = shared
      for i, width in enumerate((1024, 512, 256)):
        x = dense(width, ("hidden_in", "hidden"), dtype=self.dtype, kernel_init=_xavier,
                  name=f"{name}_fc{i}")(x)
        if normalize:
          x = layer_norm("hidden", dtype=self.dtype, name=f"{name}_norm{i}")(x)
        x = nn.relu(x)
      return dense(3, ("hidden", "pose"), dtype=self.dtype, kernel_init=_xavier,
                   name=f"{name}_out")(x)

    pose = jnp.concatenate([branch("translation", False), branch("rotation", True)], axis=-1)
    return pose.astype(jnp.float32)
