"""Model presets, in one place.

Every preset keeps the slicing geometry (S = 36 slices of the paper's 30° windows) and sets the
token width D, the points per slice, which the paper ties to the embedding width. Smaller presets
shrink D and the number of heads, never S.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from slicetr_jax.losses import ROTATION_LOSSES
from slicetr_jax.slicing import INPUT_CHANNELS

HEADS = ("classification", "pose")
NUM_PRETEXT_CLASSES = 24
ATTENTIONS = (None, "xla", "cudnn", "einsum")
REMATS = (None, "blocks", "dots")
# The rotation branch's readings of "normalize" (docs/results.md); the first is the default.
ROTATION_NORMS = ("layernorm", "l2")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  """Hyper-parameters of the Slice Transformer. Hashable, so it can be static under jit.

  Attributes:
    num_slices: S, tokens per frame. Divisible by 4 (the pretext quadrants).
    points_per_slice: D, the token width (also the points per slice).
    num_heads: attention heads; D must be divisible by it.
    num_pairs: (Slice Transformer, MLP) pairs of the local feature block; the paper's 3
      ("empirically selected"). Fewer make a shallower network of the same blocks.
    head: 'classification' (num_classes logits: the pretext task's 24 permutations, or object
      classes) or 'pose' (the 6DoF pose and the pose loss's learnable weights). Which task uses
      which head is the task's choice (``slicetr_jax.tasks``).
    num_classes: classes of the classification head.
    dropout_rate: dropout before the last classification layer.
    init_s_t, init_s_r: initial log-variances of the pose loss (localize only).
    dtype: compute dtype (float32, or bfloat16 on GPU/TPU); parameters stay float32.
    attention: ``jax.nn.dot_product_attention``'s ``implementation``: None lets JAX choose
      (today always its XLA path), 'cudnn' asks for the fused GPU kernel (fp16/bf16 only);
      'einsum' writes the attention out in einsums (the reference it is measured against).
    remat: rematerialization of the backbone in the backward pass, to trade compute for
      activation memory. None keeps every activation; 'blocks' keeps only the inputs of each
      Slice Transformer and MLP block of the local feature block and recomputes the rest;
      'dots' keeps the matmul outputs and recomputes normalizations and activations.
    fused_bn: every BatchNorm + ReLU pair as one op with a hand-written backward pass
      (``layers.BatchNormReLU``); False uses flax's BatchNorm then ReLU. Same variables, same
      results to rounding.
    input_channels: what the backbone reads of each sliced point: 'xyz' (the rotated
      Cartesian coordinates) or 'spherical' (azimuth in the window, elevation, range);
      ``slicing.input_channels``.
    input_scale: meters per input unit (xyz, or the range, are divided by it).
    rotation_norm: the pose head's rotation branch "normalization": 'layernorm' after each
      hidden layer, or 'l2': no LayerNorm, the branch's (3,) output L2-normalized (a unit
      vector: only the vector cosine loss can train it, which ignores length).
    rotation_loss: the pose loss's rotation term, 'per_angle' (Eq. 3 as printed) or
      'vector_cosine' (the text's cosine embedding loss); ``losses.pose_loss``.
  """

  num_slices: int = 36
  points_per_slice: int = 2048
  num_heads: int = 16
  num_pairs: int = 3
  head: str = "classification"
  num_classes: int = NUM_PRETEXT_CLASSES
  dropout_rate: float = 0.5
  init_s_t: float = 0.0
  init_s_r: float = -3.0
  dtype: str = "float32"
  attention: str | None = None
  remat: str | None = None
  fused_bn: bool = True
  input_channels: str = "xyz"
  input_scale: float = 1.0
  rotation_norm: str = "layernorm"
  rotation_loss: str = "per_angle"

  def __post_init__(self):
    def fail(field, expected):
      raise ValueError(f"ModelConfig.{field}: expected {expected}, got {getattr(self, field)!r}")

    for field in ("num_slices", "points_per_slice", "num_heads", "num_pairs", "num_classes"):
      value = getattr(self, field)
      if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        fail(field, "a positive integer")
    if self.num_slices % 4:
      fail("num_slices", "a multiple of 4 (the pretext task shuffles 4 quadrants)")
    if self.points_per_slice % self.num_heads:
      fail("num_heads", f"a divisor of points_per_slice = {self.points_per_slice}")
    if self.head not in HEADS:
      fail("head", f"one of {HEADS}")
    if not 0.0 <= self.dropout_rate < 1.0:
      fail("dropout_rate", "a rate in [0, 1)")
    if self.dtype not in ("float32", "bfloat16", "float16"):
      fail("dtype", "'float32', 'bfloat16' or 'float16'")
    if self.attention not in ATTENTIONS:
      fail("attention", "None, 'xla', 'cudnn' or 'einsum'")
    if self.remat not in REMATS:
      fail("remat", "None, 'blocks' or 'dots'")
    for field, allowed in (
      ("input_channels", INPUT_CHANNELS),
      ("rotation_norm", ROTATION_NORMS),
      ("rotation_loss", ROTATION_LOSSES),
    ):
      if getattr(self, field) not in allowed:
        fail(field, f"one of {allowed}")
    if (
      not isinstance(self.input_scale, (int, float))
      or isinstance(self.input_scale, bool)
      or not self.input_scale > 0
      or self.input_scale == float("inf")
    ):
      fail("input_scale", "meters > 0")
    if self.rotation_norm == "l2" and self.rotation_loss != "vector_cosine":
      # A unit vector read as three angles cannot leave [-1, 1] rad: headings near 180° are
      # out of its reach, and the per-angle loss cannot train it.
      fail(
        "rotation_norm",
        "'layernorm' with rotation_loss='per_angle' ('l2' outputs a unit "
        "vector, which only rotation_loss='vector_cosine' can train)",
      )
    if self.attention == "cudnn" and self.dtype == "float32":
      fail("attention", "'xla' or None with float32 (cuDNN attention needs fp16/bf16)")

  @property
  def head_dim(self) -> int:
    return self.points_per_slice // self.num_heads

  @property
  def compute_dtype(self) -> jnp.dtype:
    return jnp.dtype(self.dtype)

  def replace(self, **changes) -> "ModelConfig":
    return dataclasses.replace(self, **changes)


# paper: the published network, about 204 M parameters (16 heads × 128 = 2048 = D).
# small: a workstation-sized network (4 heads × 128). tiny: the CPU quickstart and tests.
PRESETS: dict[str, ModelConfig] = {
  "paper": ModelConfig(points_per_slice=2048, num_heads=16),
  "small": ModelConfig(points_per_slice=512, num_heads=4),
  "tiny": ModelConfig(points_per_slice=64, num_heads=2),
}


def get_preset(name: str, **overrides) -> ModelConfig:
  """A preset by name, with field overrides (e.g. ``head='pose'``), validated."""
  if name not in PRESETS:
    raise ValueError(f"unknown model preset {name!r}; expected one of {sorted(PRESETS)}")
  return PRESETS[name].replace(**overrides)
