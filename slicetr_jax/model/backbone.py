"""The Slice Transformer backbone: input embedding, positional embedding, local feature block."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from slicetr_jax.model import batched_init
from slicetr_jax.model.layers import ConvStack, SliceAttention, SliceMLP, bn_relu, dense


class InputEmbedding(nn.Module):
  """Slices (B, S, D, 3) to embeddings (B, S, D), slices as channels over a D×3 grid.

  Conv2D 1×1 S→64 and 64→128, then a 1×3 valid Conv2D 128→128 that collapses xyz, then 1×1
  Conv1Ds 128→128→128→64→S over D. BN + ReLU after each conv but the last.
  """

  dtype: jnp.dtype = jnp.float32
  fused_bn: bool = True

  @nn.compact
  def __call__(self, slices: jax.Array, train: bool) -> jax.Array:
    b, s, d, _ = slices.shape
    x = jnp.transpose(slices, (0, 2, 3, 1)).astype(self.dtype)  # (B, D, 3, S): channels last
    x = ConvStack(
      (64, 128),
      (("slices", "channels"), ("channels_in", "channels")),
      dtype=self.dtype,
      fused_bn=self.fused_bn,
      name="conv2d_1x1",
    )(x, train)
    # The 1×3 valid conv over (x, y, z) is a Dense on the flattened (3·128) window.
    x = dense(128, ("channels_in", "channels"), dtype=self.dtype, name="conv2d_1x3")(
      x.reshape(b, d, -1)
    )
    x = bn_relu(train, "channels", dtype=self.dtype, fused=self.fused_bn, name="bn_1x3")(x)
    x = ConvStack(
      (128, 128, 64, s),
      (("channels_in", "channels"),) * 3 + (("channels", "slices"),),
      linear_last=True,
      dtype=self.dtype,
      fused_bn=self.fused_bn,
      name="conv1d",
    )(x, train)
    return jnp.swapaxes(x, 1, 2)  # (B, S, D)


# One object for every init, so that batched_init's cached draw serves them all.
_EMBEDDING_INIT = batched_init.normal(0.02)


class SlicePositionalEmbedding(nn.Module):
  """Adds a learnable (S, D) embedding, one vector per slice position. (B, S, D) -> (B, S, D)."""

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    init = nn.with_logical_partitioning(_EMBEDDING_INIT, ("slices", "embed"))
    table = self.param("embedding", init, x.shape[1:], jnp.float32)
    return x + table.astype(x.dtype)


class SliceTransformer(nn.Module):
  """Four attentions and three MLPs, the MLPs before attentions 2-4. (B, S, D) -> (B, S, D).

  x = x + MHA_1(x); then x = x + MHA_i(MLP_{i-1}(x)) for i = 2, 3, 4.
  """

  num_heads: int
  dtype: jnp.dtype = jnp.float32
  attention: str | None = None
  fused_bn: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    mha = lambda name: SliceAttention(self.num_heads, self.dtype, self.attention, name=name)
    x = x + mha("mha1")(x).astype(x.dtype)
    for i in range(2, 5):
      y = SliceMLP(self.dtype, self.fused_bn, name=f"mlp{i - 1}")(x, train)
      x = x + mha(f"mha{i}")(y).astype(x.dtype)
    return x


def rematerialized(module: type[nn.Module], remat: str | None) -> type[nn.Module]:
  """``module`` (called as ``module(x, train)``) under ``remat`` (see ``ModelConfig.remat``).

  ``nn.remat`` keeps parameter names, so checkpoints load whatever the setting.
  """
  if remat is None:
    return module
  policy = (
    jax.checkpoint_policies.dots_with_no_batch_dims_saveable
    if remat == "dots"
    else jax.checkpoint_policies.nothing_saveable
  )
  # Argument 0 is the module itself, so ``train`` is argument 2.
  return nn.remat(module, static_argnums=(2,), policy=policy)


class LocalFeatureBlock(nn.Module):
  """``num_pairs`` (Slice Transformer, MLP) pairs with skips: h = h + MLP_p(ST_p(h)).
  (B, S, D) -> (B, S, D)."""

  num_heads: int
  num_pairs: int = 3
  dtype: jnp.dtype = jnp.float32
  attention: str | None = None
  remat: str | None = None
  fused_bn: bool = True

  @nn.compact
  def __call__(self, h: jax.Array, train: bool) -> jax.Array:
    transformer = rematerialized(SliceTransformer, self.remat)
    mlp = rematerialized(SliceMLP, self.remat)
    for p in range(1, self.num_pairs + 1):
      y = transformer(
        self.num_heads, self.dtype, self.attention, self.fused_bn, name=f"transformer{p}"
      )(h, train)
      h = h + mlp(self.dtype, self.fused_bn, name=f"mlp{p}")(y, train).astype(h.dtype)
    return h


class Backbone(nn.Module):
  """Slices (B, S, D, 3) to features (B, S, D): embedding, positional embedding, LFB of
  ``num_pairs`` pairs.

  The residual stream stays float32 whatever the compute dtype: 24 residual additions (3 pairs)
  in bfloat16 would round away most of each block's contribution.
  """

  num_heads: int
  dtype: jnp.dtype = jnp.float32
  attention: str | None = None
  remat: str | None = None
  fused_bn: bool = True
  num_pairs: int = 3

  @nn.compact
  def __call__(self, slices: jax.Array, train: bool) -> jax.Array:
    x = InputEmbedding(self.dtype, self.fused_bn, name="input_embedding")(slices, train)
    x = SlicePositionalEmbedding(name="positional_embedding")(x.astype(jnp.float32))
    return LocalFeatureBlock(
      self.num_heads,
      self.num_pairs,
      dtype=self.dtype,
      attention=self.attention,
      remat=self.remat,
      fused_bn=self.fused_bn,
      name="local_features",
    )(x, train)
