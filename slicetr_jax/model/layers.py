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

import functools
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from slicetr_jax.model import batched_init

Initializer = Callable[..., jax.Array]
# Filled on the host under model.init (batched_init.constant).
_ZEROS, _ONES = batched_init.constant(0.0), batched_init.constant(1.0)


def dense(
  features: int,
  axes: tuple[str, str],
  *,
  dtype,
  name: str | None = None,
  kernel_init: Initializer = batched_init.lecun_normal(),
  use_bias: bool = True,
) -> nn.Dense:
  """nn.Dense whose kernel (in, out) and bias (out,) are named ``axes`` for sharding rules."""
  return nn.Dense(
    features,
    use_bias=use_bias,
    dtype=dtype,
    name=name,
    kernel_init=nn.with_logical_partitioning(batched_init.deferred(kernel_init), axes),
    bias_init=nn.with_logical_partitioning(_ZEROS, (axes[1],)),
  )


def batch_norm(train: bool, axis_name: str, *, dtype, name: str | None = None) -> nn.BatchNorm:
  """BatchNorm over the last axis, with PyTorch's defaults (momentum 0.1 there is 0.9 here)."""
  return nn.BatchNorm(
    use_running_average=not train,
    momentum=0.9,
    epsilon=1e-5,
    dtype=dtype,
    name=name,
    scale_init=nn.with_logical_partitioning(_ONES, (axis_name,)),
    bias_init=nn.with_logical_partitioning(_ZEROS, (axis_name,)),
  )


def layer_norm(axis_name: str, *, dtype, name: str | None = None) -> nn.LayerNorm:
  return nn.LayerNorm(
    epsilon=1e-5,
    dtype=dtype,
    name=name,
    scale_init=nn.with_logical_partitioning(_ONES, (axis_name,)),
    bias_init=nn.with_logical_partitioning(_ZEROS, (axis_name,)),
  )


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _normalize_relu(
  x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float
) -> tuple[jax.Array, jax.Array, jax.Array]:
  """(relu(BatchNorm_train(x)), mean, var): statistics over all axes but the last, in float32.
  (..., C) -> ((..., C), (C,), (C,))."""
  return _normalize_relu_fwd(x, scale, bias, eps)[0]


def _normalize_relu_fwd(x, scale, bias, eps):
  axes = tuple(range(x.ndim - 1))
  x32 = x.astype(jnp.float32)
  mean = jnp.mean(x32, axes)
  # One pass, as flax's use_fast_variance; clipped, since rounding can make it negative.
  var = jnp.maximum(jnp.mean(jnp.square(x32), axes) - jnp.square(mean), 0.0)
  inv = jax.lax.rsqrt(var + eps)
  a = scale * inv
  y = jnp.maximum(x32 * a + (bias - mean * a), 0.0).astype(x.dtype)
  return (y, mean, var), (x, y, mean, inv, scale)


def _normalize_relu_bwd(eps, residuals, cotangents):
  del eps
  x, y, mean, inv, scale = residuals
  dy, dmean, dvar = cotangents  # dmean, dvar: zeros unless the statistics feed the loss
  axes = tuple(range(x.ndim - 1))
  n = x.size // x.shape[-1]
  g = jnp.where(y > 0, dy, 0).astype(jnp.float32)  # through the ReLU
  centred = x.astype(jnp.float32) - mean
  xhat = centred * inv
  dbias, dscale = jnp.sum(g, axes), jnp.sum(g * xhat, axes)
  # The batch-statistics terms of d/dx, folded into the one elementwise pass.
  dx = (scale * inv) * (g - (dbias + xhat * dscale) / n) + (dmean + 2.0 * dvar * centred) / n
  return dx.astype(x.dtype), dscale, dbias


_normalize_relu.defvjp(_normalize_relu_fwd, _normalize_relu_bwd)


class BatchNormReLU(nn.Module):
  """relu(BatchNorm(x)) over the last axis, one fused op with a hand-written backward pass.

  The same variables as ``relu(batch_norm(...)(x))`` (params ``scale``, ``bias``; batch_stats
  ``mean``, ``var``), the same momentum, epsilon and one-pass variance, so checkpoints load
  either way. Autodiff of the unfused pair makes XLA run separate passes for the centring,
  the affine map, the ReLU and their gradients; this makes one reduction and one elementwise
  pass each way (docs/performance.md measures it).
  """

  train: bool
  axis_name: str
  dtype: jnp.dtype = jnp.float32
  epsilon: float = 1e-5
  momentum: float = 0.9

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    c = x.shape[-1]
    scale = self.param(
      "scale",
      nn.with_logical_partitioning(_ONES, (self.axis_name,)),
      (c,),
      jnp.float32,
    )
    bias = self.param(
      "bias",
      nn.with_logical_partitioning(_ZEROS, (self.axis_name,)),
      (c,),
      jnp.float32,
    )
    # batched_init constants: under model.init they are placeholders, so the eval-mode
    # arithmetic below is traced, not run (and compiled) op by op on concrete arrays.
    ra_mean = self.variable("batch_stats", "mean", lambda: _ZEROS(None, (c,), jnp.float32))
    ra_var = self.variable("batch_stats", "var", lambda: _ONES(None, (c,), jnp.float32))
    x = x.astype(self.dtype)
    if not self.train:
      a = scale * jax.lax.rsqrt(ra_var.value + self.epsilon)
      y = jnp.maximum(x.astype(jnp.float32) * a + (bias - ra_mean.value * a), 0.0)
      return y.astype(self.dtype)
    y, mean, var = _normalize_relu(x, scale, bias, self.epsilon)
    if not self.is_initializing():
      ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
      ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
    return y


def bn_relu(train: bool, axis_name: str, *, dtype, fused: bool, name: str):
  """relu(BatchNorm(x)): the fused :class:`BatchNormReLU`, or flax's BatchNorm then ReLU."""
  if fused:
    return BatchNormReLU(train, axis_name, dtype=dtype, name=name)
  norm = batch_norm(train, axis_name, dtype=dtype, name=name)
  return lambda x: nn.relu(norm(x))


class ConvStack(nn.Module):
  """1×1 convs on the last (channel) axis, BN + ReLU after each but optionally the last.

  Input (..., C_in), output (..., widths[-1]). BatchNorm statistics run over all leading axes.
  With ``fused_bn`` the stack runs on rows, (prod(...), C): XLA's CPU products and their
  gradients are faster on 2-D operands than on (B, D, C) ones, about 1.18× the tiny step at
  batch 16 and the small step at batch 8 (docs/performance.md). Flax's unfused BatchNorm keeps
  the (..., C) layout that the quickstart's reference losses were recorded with
  (tests/test_train.py).
  """

  widths: Sequence[int]
  axes: Sequence[tuple[str, str]]
  linear_last: bool = False
  dtype: jnp.dtype = jnp.float32
  fused_bn: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    lead = x.shape[:-1]
    if self.fused_bn:
      x = x.reshape(-1, x.shape[-1])
    for i, (width, axes) in enumerate(zip(self.widths, self.axes)):
      x = dense(width, axes, dtype=self.dtype, name=f"conv{i}")(x)
      if self.linear_last and i == len(self.widths) - 1:
        break
      x = bn_relu(train, axes[1], dtype=self.dtype, fused=self.fused_bn, name=f"bn{i}")(x)
    return x.reshape(*lead, x.shape[-1])


class SliceMLP(nn.Module):
  """Six 1×1 convs with slices as channels: S→64→64→128→128→128→S, BN+ReLU, the last linear.

  Input and output (B, S, D).
  """

  dtype: jnp.dtype = jnp.float32
  fused_bn: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    s = x.shape[1]
    widths = (64, 64, 128, 128, 128, s)
    axes = (
      (("slices", "channels"),) + (("channels_in", "channels"),) * 4 + (("channels", "slices"),)
    )
    y = ConvStack(
      widths, axes, linear_last=True, dtype=self.dtype, fused_bn=self.fused_bn, name="convs"
    )(jnp.swapaxes(x, 1, 2), train)
    return jnp.swapaxes(y, 1, 2)


class SliceAttention(nn.Module):
  """Pre-LayerNorm multi-head self-attention over the S slice tokens: W_O·MHA(LN(x)).

  Input and output (B, S, D); heads × head_dim = D. The attention itself is
  ``jax.nn.dot_product_attention`` with ``implementation`` (None: JAX's choice, today its XLA
  path; 'cudnn': the fused GPU kernel, which needs fp16/bf16), or with 'einsum' the textbook
  softmax(QKᵀ/√d)·V written out, kept as the reference that bench/train_step.py measures
  against (docs/performance.md).
  """

  num_heads: int
  dtype: jnp.dtype = jnp.float32
  implementation: str | None = None

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    b, s, d = x.shape
    h = layer_norm("embed", dtype=self.dtype, name="norm")(x)
    split = lambda t: t.reshape(b, s, self.num_heads, d // self.num_heads)
    q, k, v = (
      split(dense(d, ("embed", "heads"), dtype=self.dtype, name=n)(h))
      for n in ("query", "key", "value")
    )
    # (B, S, heads, head_dim), scaled by 1/sqrt(head_dim).
    if self.implementation == "einsum":
      out = einsum_attention(q, k, v)
    else:
      out = jax.nn.dot_product_attention(q, k, v, implementation=self.implementation)
    return dense(d, ("heads", "embed"), dtype=self.dtype, name="out")(out.reshape(b, s, d))


def einsum_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
  """softmax(q·kᵀ/√head_dim)·v per head, the softmax in float32. (B, S, H, Dh) each -> (B, S, H, Dh)."""
  logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) / jnp.sqrt(q.shape[-1]).astype(q.dtype)
  weights = jax.nn.softmax(logits.astype(jnp.float32), axis=-1).astype(v.dtype)
  return jnp.einsum("bhqk,bkhd->bqhd", weights, v)
