"""Building blocks shared by the backbone and the heads.

Activations between blocks are (B, S, D): S slice tokens of width D. A "1×1 conv with slices
as channels" (the paper's 1D CNNs) is a Dense on the slice axis, applied at every one of the D
positions; it is written as a Dense on the last axis of (B, D, S), which is the same map with
the same parameters as PyTorch's Conv1d(S, C, 1).

Every kernel carries logical axis names (``nn.with_logical_partitioning``) so that training can
shard wide kernels over a ``model`` mesh axis through rules alone:

- ``embed``: the token width D; ``heads``: the D = heads × head_dim axis of q, k, v;
- ``slices``: S; ``channels``: the narrow conv channels (≤ 128); ``hidden``: wide head layers;
  a layer from one such width to the same kind names its input ``channels_in`` / ``hidden_in``
  (a kernel may not repeat a name);
- ``classes`` and ``pose``: output layers.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

Initializer = Callable[..., jax.Array]


def dense(features: int, axes: tuple[str, str], *, dtype, name: str | None = None,
          kernel_init: Initializer = nn.initializers.lecun_normal(), use_bias: bool = True) -> nn.Dense:
  """nn.Dense whose kernel (in, out) and bias (out,) are named ``axes`` for sharding rules."""
  return nn.Dense(
      features, use_bias=use_bias, dtype=dtype, name=name,
      kernel_init=nn.with_logical_partitioning(kernel_init, axes),
      bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), (axes[1],)))


def batch_norm(train: bool, axis_name: str, *, dtype, name: str | None = None) -> nn.BatchNorm:
  """BatchNorm over the last axis, with PyTorch's defaults (momentum 0.1 there is 0.9 here)."""
  return nn.BatchNorm(
      use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=dtype, name=name,
      scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), (axis_name,)),
      bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), (axis_name,)))


def layer_norm(axis_name: str, *, dtype, name: str | None = None) -> nn.LayerNorm:
  return nn.LayerNorm(
      epsilon=1e-5, dtype=dtype, name=name,
      scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), (axis_name,)),
      bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), (axis_name,)))


class ConvStack(nn.Module):
  """1×1 convs on the last (channel) axis, BN + ReLU after each but optionally the last.

  Input (..., C_in), output (..., widths[-1]). BatchNorm statistics run over all leading axes.
  """

  widths: Sequence[int]
  axes: Sequence[tuple[str, str]]
  linear_last: bool = False
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    for i, (width, axes) in enumerate(zip(self.widths, self.axes)):
      x = dense(width, axes, dtype=self.dtype, name=f"conv{i}")(x)
      if self.linear_last and i == len(self.widths) - 1:
        break
      x = nn.relu(batch_norm(train, axes[1], dtype=self.dtype, name=f"bn{i}")(x))
    return x


class SliceMLP(nn.Module):
  """Six 1×1 convs with slices as channels: S→64→64→128→128→128→S, BN+ReLU, the last linear.

  Input and output (B, S, D).
  """

  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    s = x.shape[1]
    widths = (64, 64, 128, 128, 128, s)
    axes = (("slices", "channels"),) + (("channels_in", "channels"),) * 4 + (("channels", "slices"),)
    y = ConvStack(widths, axes, linear_last=True, dtype=self.dtype, name="convs")(
        jnp.swapaxes(x, 1, 2), train)
    return jnp.swapaxes(y, 1, 2)


class SliceAttention(nn.Module):
  """Pre-LayerNorm multi-head self-attention over the S slice tokens: W_O·MHA(LN(x)).

  Input and output (B, S, D); heads × head_dim = D. The attention itself is
  ``jax.nn.dot_product_attention`` with ``implementation`` (None: JAX's choice, today its XLA
  path; 'cudnn': the fused GPU kernel, which needs fp16/bf16).
  """

  num_heads: int
  dtype: jnp.dtype = jnp.float32
  implementation: str | None = None

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    b, s, d = x.shape
    h = layer_norm("embed", dtype=self.dtype, name="norm")(x)
    split = lambda t: t.reshape(b, s, self.num_heads, d // self.num_heads)
    q, k, v = (split(dense(d, ("embed", "heads"), dtype=self.dtype, name=n)(h))
               for n in ("query", "key", "value"))
    # (B, S, heads, head_dim), scaled by 1/sqrt(head_dim).
    out = jax.nn.dot_product_attention(q, k, v, implementation=self.implementation)
    return dense(d, ("heads", "embed"), dtype=self.dtype, name="out")(out.reshape(b, s, d))
