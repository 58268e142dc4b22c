"""PointLoc (Wang et al., IEEE Sensors J. 2021), the paper's Table II baseline, in Flax linen.

A PointNet++ pose regressor on the raw points: set-abstraction layers (farthest-point sampling,
ball grouping, a shared MLP and a max over each ball), a self-attention module that re-weights
the last layer's point features, a group-all layer that pools them into one global feature, and
a two-branch regressor for translation and rotation. The outputs and the loss are this
project's (``{'pose', 's_t', 's_r'}``, ``losses.pose_loss``), so the localization steps, eval
and reports serve both networks. What the paper leaves open is listed in :data:`INTERPRETATIONS`
(and in ``docs/model.md``).

    config = pointloc.get_preset("tiny")
    points = pointloc.sample_points(batch["points"], batch["valid"], config.num_points, key)
    variables = model.init(config, key)                      # slicetr_jax.model's API
    outputs = model.apply(variables, points, model_config=config)

Every shape is static: sampling and grouping are index computations of fixed size, so one
compiled step serves every frame, however many points it has.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from slicetr_jax._arrays import check_shape, shape_message
from slicetr_jax.losses import ROTATION_LOSSES
from slicetr_jax.model import batched_init
from slicetr_jax.model.heads import PoseLossWeights
from slicetr_jax.model.layers import ConvStack, dense

Variables = Mapping[str, Any]
SAMPLINGS = ("fps", "stride")
_xavier = batched_init.xavier_uniform()


@dataclasses.dataclass(frozen=True)
class PointLocConfig:
  """Hyper-parameters of PointLoc. Hashable, so it can be static under jit.

  Attributes:
    num_points: N, the points of a frame the network reads (``sample_points``).
    centers: centers of each set-abstraction layer, decreasing; the first at most N.
    radii: ball radius of each layer, meters.
    neighbors: K, points grouped in each ball (the first K within the radius, in point order).
    sa_widths: the shared MLP of each layer.
    attention_width: hidden width of the self-attention module's mask MLP.
    global_widths: the group-all layer's shared MLP; its last width is the global feature.
    regressor_widths: hidden widths of each of the two pose branches.
    sampling: 'fps' (farthest-point sampling, the paper's) or 'stride' (every (n/m)-th point:
      the input is already a random draw, so this is random sampling at no cost).
    init_s_t, init_s_r: initial log-variances of the pose loss.
    rotation_loss: the pose loss's rotation term (``ModelConfig.rotation_loss``).
    dtype: compute dtype; parameters and the geometry stay float32.
    fused_bn: BatchNorm + ReLU as one op (``layers.BatchNormReLU``).
  """

  num_points: int = 4096
  centers: tuple[int, ...] = (2048, 1024, 512, 256)
  radii: tuple[float, ...] = (0.2, 0.4, 0.8, 1.2)
  neighbors: tuple[int, ...] = (64, 32, 16, 16)
  sa_widths: tuple[tuple[int, ...], ...] = (
    (64, 64, 128),
    (128, 128, 256),
    (128, 128, 256),
    (128, 128, 256),
  )
  attention_width: int = 64
  global_widths: tuple[int, ...] = (256, 512, 1024)
  regressor_widths: tuple[int, ...] = (512, 128, 64)
  sampling: str = "fps"
  init_s_t: float = 0.0
  init_s_r: float = -3.0
  rotation_loss: str = "per_angle"
  dtype: str = "float32"
  fused_bn: bool = True

  def __post_init__(self):
    def fail(field, expected):
      raise ValueError(f"PointLocConfig.{field}: expected {expected}, got {getattr(self, field)!r}")

    def positive(x):
      return isinstance(x, int) and not isinstance(x, bool) and x > 0

    for field in ("num_points", "attention_width"):
      if not positive(getattr(self, field)):
        fail(field, "a positive integer")
    layers = len(self.centers)
    if not layers or not all(map(positive, self.centers)):
      fail("centers", "a non-empty tuple of positive integers")
    previous = (self.num_points,) + tuple(self.centers[:-1])
    if any(c > p for c, p in zip(self.centers, previous)):
      fail("centers", f"non-increasing counts, the first at most num_points={self.num_points}")
    if len(self.radii) != layers or not all(r > 0 for r in self.radii):
      fail("radii", f"{layers} positive radii, one per layer")
    if len(self.neighbors) != layers or not all(
      positive(k) and k <= p for k, p in zip(self.neighbors, previous)
    ):
      fail("neighbors", f"{layers} positive counts, each at most the points of its layer")
    if len(self.sa_widths) != layers or not all(
      w and all(map(positive, w)) for w in self.sa_widths
    ):
      fail("sa_widths", f"{layers} non-empty tuples of positive widths")
    for field in ("global_widths", "regressor_widths"):
      widths = getattr(self, field)
      if not widths or not all(map(positive, widths)):
        fail(field, "a non-empty tuple of positive widths")
    if self.sampling not in SAMPLINGS:
      fail("sampling", f"one of {SAMPLINGS}")
    if self.dtype not in ("float32", "bfloat16", "float16"):
      fail("dtype", "'float32', 'bfloat16' or 'float16'")
    if self.rotation_loss not in ROTATION_LOSSES:
      fail("rotation_loss", f"one of {ROTATION_LOSSES}")

  @property
  def head(self) -> str:
    return "pose"  # the one head: what the pose tasks and the reports read

  @property
  def compute_dtype(self) -> jnp.dtype:
    return jnp.dtype(self.dtype)

  def replace(self, **changes) -> "PointLocConfig":
    return dataclasses.replace(self, **changes)


# paper: the widths, counts and radii of PointLoc as we read the paper (INTERPRETATIONS).
# tiny: the CPU quickstart and tests: the same four layers on 512 points, radii scaled to the
# sparser draw (a train step on 8 frames takes about 0.25 s on 2 CPU cores).
PRESETS: dict[str, PointLocConfig] = {
  "paper": PointLocConfig(),
  "tiny": PointLocConfig(
    num_points=512,
    centers=(128, 64, 32, 16),
    radii=(1.5, 3.0, 6.0, 12.0),
    neighbors=(16, 16, 16, 16),
    sa_widths=((32, 32, 64), (64, 64, 128), (64, 64, 128), (64, 64, 128)),
    attention_width=32,
    global_widths=(128, 256, 512),
    regressor_widths=(256, 64, 32),
  ),
}

# What the paper leaves open, as this module decides it (docs/model.md prints this list).
INTERPRETATIONS: tuple[str, ...] = (
  "**Input.** N = 4,096 points per frame (tiny: 512), x, y, z in the sensor frame, meters, "
  "not normalized; intensity is not read. `sample_points` draws them stratified over the "
  "frame's valid points in scan order (point i is member floor((i + u_i)·n / N), u_i ~ U[0,1) "
  "in training, 0.5 in evaluation), repeating members when a frame has fewer than N: the "
  "slicing's rule, so a prediction does not depend on the rest of the batch. Every valid "
  "point counts; there is no range cut-off.",
  "**Set abstraction.** Four layers, centers 2048, 1024, 512, 256, radii 0.2, 0.4, 0.8, "
  "1.2 m, K = 64, 32, 16, 16, shared MLPs (64, 64, 128), (128, 128, 256) × 3, as we read the "
  "paper (tiny: 128, 64, 32, 16 centers, 1.5, 3, 6, 12 m, K = 16). The radii are kept in "
  "meters, unscaled. On outdoor scans they are small: over 10 `synthetic_town/tiny` test "
  "frames a ball holds on average 1.3, 1.2, 1.2, 1.0 points within its radius in the four "
  "layers (tiny: 3.0, 1.4, 1.3, 1.5), the rest of its K slots repeating its first member, so "
  "the layers act mostly as shared MLPs on the farthest-point centers.",
  "**Sampling and grouping with static shapes.** Farthest-point sampling starts at the "
  "first point (a `lax.fori_loop`); the ball query is PointNet++'s: the first K points "
  "within the radius in the points' order (a cumulative count and a binary search per "
  "slot), a ball with fewer repeating its first member. A ball's input is its points' "
  "offsets from the center (not divided by the radius) concatenated with their features; "
  "BatchNorm + ReLU follow "
  "every 1×1 conv; the max runs over the K points. `sampling='stride'` replaces the "
  "farthest-point sampling by every (n/m)-th point.",
  "**Self-attention module.** A per-point weight in (0, 1): a shared MLP C→64→1 (ReLU, then "
  "sigmoid) on the last layer's features, multiplied into them. The paper's module re-weights "
  "point features with a learned mask; the hidden width is ours (tiny: 32).",
  "**Group-all layer.** The centers' coordinates concatenated with the weighted features, "
  "a shared MLP (256, 512, 1024) with BatchNorm + ReLU, and a max over the points: the "
  "1024-d global feature (tiny: (128, 256, 512)).",
  "**Pose regressor.** Two branches on the global feature, each Dense 512, 128, 64 with ReLU "
  "and a linear output of 3, Xavier-uniform (tiny: 256, 64, 32); no BatchNorm or dropout.",
  "**Rotation and loss: this project's, not the paper's.** PointLoc regresses the log "
  "quaternion with an L1 term; here the rotation branch outputs (roll, pitch, yaw) in "
  "radians and the loss is `losses.pose_loss`, the same learnable-weight family "
  "(exp(-s_t)·L1 of the normalized translation + s_t + exp(-s_r)·(1 - cos) + s_r, s_t = 0, "
  "s_r = -3 at the start), so the localization steps, metrics and reports are shared.",
)


# --- sampling and grouping: pure functions with static shapes --------------------------------


def sample_points(
  points: jax.Array, valid: jax.Array, num_points: int, key: jax.Array | None = None
) -> jax.Array:
  """Each frame's valid points, ``num_points`` of them, stratified in their stored order.

  Point i is valid member floor((i + u_i)·n / num_points) of the frame's n, with u_i ~ U[0, 1)
  from ``key`` (training) or 0.5 (``key`` None: deterministic). With n < num_points members
  repeat in order; a frame with none gives zeros.

  Args:
    points: (B, Nmax, C >= 3) padded frames; x, y, z are read.
    valid: (B, Nmax) bool, which rows are points.
    num_points: N, the points per frame returned.
    key: a PRNG key, or None.

  Returns:
    (B, N, 3) float32.
  """
  check_shape(
    points,
    (None, None, None),
    shape_message("sample_points", "points of shape (B, Nmax, C >= 3)", points.shape),
  )
  check_shape(
    valid,
    points.shape[:2],
    shape_message("sample_points", f"valid of shape {tuple(points.shape[:2])}", valid.shape),
  )
  if points.shape[-1] < 3:
    raise ValueError(
      shape_message("sample_points", "points of shape (B, Nmax, C >= 3)", points.shape)
    )
  b, nmax = valid.shape
  rank = jnp.cumsum(valid.astype(jnp.int32), axis=-1)  # rank[j]: valid rows up to j
  n = rank[:, -1:]
  u = 0.5 if key is None else jax.random.uniform(key, (b, num_points))
  # Position of each pick among the valid rows, in [0, n); float32 is exact for n < 2**24.
  r = jnp.floor((jnp.arange(num_points) + u) * n.astype(jnp.float32) / num_points)
  r = jnp.minimum(r.astype(jnp.int32), jnp.maximum(n - 1, 0))
  # The r-th valid row is the first whose rank exceeds r.
  rows = jax.vmap(lambda rk, q: jnp.searchsorted(rk, q, side="right"))(rank, r)
  rows = jnp.minimum(rows, nmax - 1)
  xyz = jnp.take_along_axis(points[..., :3].astype(jnp.float32), rows[..., None], axis=1)
  return jnp.where(n[:, :, None] > 0, xyz, 0.0)


def square_distances(a: jax.Array, b: jax.Array) -> jax.Array:
  """|a_i - b_j|² of a (B, m, 3) and b (B, n, 3): (B, m, n) float32.

  Summed over the three axes one by one: a reduction over a trailing axis of 3 vectorizes
  badly (measured 20x slower on the CPU), and |a|² + |b|² - 2a·b loses the precision a 0.2 m
  radius needs 70 m from the sensor.
  """
  a, b = jnp.asarray(a, jnp.float32), jnp.swapaxes(jnp.asarray(b, jnp.float32), 1, 2)  # (B, 3, n)
  return sum(jnp.square(a[:, :, i, None] - b[:, None, i]) for i in range(3))


def farthest_point_sample(xyz: jax.Array, num_centers: int) -> jax.Array:
  """Farthest-point sampling from the first point: (B, N, 3) -> (B, m) int32 indices.

  Each next center is the point farthest from those picked (the first on ties). Once every
  distinct point is picked the distances are all 0 and the first point repeats.
  """
  b, n, _ = xyz.shape
  xyz = jax.lax.stop_gradient(jnp.asarray(xyz, jnp.float32))
  rows = jnp.arange(b)

  def pick(i, carry):
    picked, distance, last = carry
    distance = jnp.minimum(distance, square_distances(xyz[rows, last][:, None], xyz)[:, 0])
    last = jnp.argmax(distance, axis=-1).astype(jnp.int32)
    return picked.at[:, i].set(last), distance, last

  start = jnp.zeros((b,), jnp.int32)
  picked = jnp.zeros((b, num_centers), jnp.int32)
  distance = jnp.full((b, n), jnp.inf, jnp.float32)
  picked, _, _ = jax.lax.fori_loop(1, num_centers, pick, (picked, distance, start))
  return picked


def stride_sample(num_points: int, num_centers: int) -> jax.Array:
  """Every (N/m)-th of N points, stratified at the middle: (m,) int32 indices."""
  return jnp.floor((jnp.arange(num_centers) + 0.5) * num_points / num_centers).astype(jnp.int32)


def ball_query(xyz: jax.Array, centers: jax.Array, radius: float, k: int) -> jax.Array:
  """PointNet++'s ball query: for each center (B, m, 3), the first K points of ``xyz``
  (B, N, 3), in their order, within ``radius``: (B, m, K) int32.

  A ball with fewer than K points repeats its first one in the remaining slots, as PointNet++
  pads. A center drawn from ``xyz`` is in its own ball, so no ball is empty.
  """
  xyz = jax.lax.stop_gradient(jnp.asarray(xyz, jnp.float32))
  centers = jax.lax.stop_gradient(jnp.asarray(centers, jnp.float32))
  inside = square_distances(centers, xyz) <= radius * radius
  rank = jnp.cumsum(inside.astype(jnp.int32), axis=-1)  # (B, m, N): members up to each point
  # Slot j holds the first point whose rank exceeds j: a binary search per slot. (lax.top_k
  # of the distances sorts every row, measured 16x slower on the CPU; counting the ranks <= j
  # in one compare-and-sum, 4x slower.)
  slots = jnp.arange(k, dtype=jnp.int32)
  idx = jax.vmap(jax.vmap(lambda r: jnp.searchsorted(r, slots, side="right")))(rank)
  return jnp.where(slots < rank[..., -1:], idx, idx[..., :1]).astype(jnp.int32)


def gather(x: jax.Array, idx: jax.Array) -> jax.Array:
  """Rows of x (B, N, C) at idx (B, ...) int: (B, ..., C)."""
  return jax.vmap(lambda xb, ib: xb[ib])(jnp.asarray(x), jnp.asarray(idx))


# --- the network ------------------------------------------------------------------------------


class SetAbstraction(nn.Module):
  """Sample centers, group balls around them, a shared MLP and a max over each ball.

  Points (B, N, 3) and their features (B, N, C) (or None) to centers (B, m, 3) and features
  (B, m, widths[-1]).
  """

  num_centers: int
  radius: float
  num_neighbors: int
  widths: Sequence[int]
  sampling: str = "fps"
  dtype: jnp.dtype = jnp.float32
  fused_bn: bool = True

  @nn.compact
  def __call__(
    self, xyz: jax.Array, features: jax.Array | None, train: bool
  ) -> tuple[jax.Array, jax.Array]:
    if self.sampling == "fps":
      idx = farthest_point_sample(xyz, self.num_centers)
    else:
      idx = jnp.broadcast_to(
        stride_sample(xyz.shape[1], self.num_centers), (xyz.shape[0], self.num_centers)
      )
    centers = gather(xyz, idx)
    balls = ball_query(xyz, centers, self.radius, self.num_neighbors)  # (B, m, K)
    x = gather(xyz, balls) - centers[:, :, None]  # offsets from the center (B, m, K, 3)
    if features is not None:
      x = jnp.concatenate([x, gather(features, balls).astype(x.dtype)], axis=-1)
    axes = (("channels_in", "channels"),) * len(self.widths)
    x = ConvStack(self.widths, axes, dtype=self.dtype, fused_bn=self.fused_bn, name="mlp")(
      x.astype(self.dtype), train
    )
    return centers, jnp.max(x, axis=2)

  def summary_note(self) -> str:
    return f"{self.num_centers} centers, r {self.radius:g} m, K {self.num_neighbors}"


class PointAttention(nn.Module):
  """PointLoc's self-attention module: features (B, m, C) times a learned per-point weight
  sigmoid(MLP(features)) in (0, 1), (B, m, 1); output (B, m, C)."""

  width: int
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, features: jax.Array) -> jax.Array:
    h = nn.relu(
      dense(self.width, ("channels_in", "channels"), dtype=self.dtype, name="mask_conv1")(features)
    )
    weight = nn.sigmoid(dense(1, ("channels", None), dtype=self.dtype, name="mask_conv2")(h))
    return features * weight


class GroupAll(nn.Module):
  """Centers (B, m, 3) and features (B, m, C) to the global feature (B, widths[-1]): a shared
  MLP on [xyz, features] and a max over the points."""

  widths: Sequence[int]
  dtype: jnp.dtype = jnp.float32
  fused_bn: bool = True

  @nn.compact
  def __call__(self, xyz: jax.Array, features: jax.Array, train: bool) -> jax.Array:
    x = jnp.concatenate([xyz.astype(self.dtype), features.astype(self.dtype)], axis=-1)
    axes = (("channels_in", "channels"),) * (len(self.widths) - 1) + (("channels", "hidden"),)
    x = ConvStack(self.widths, axes, dtype=self.dtype, fused_bn=self.fused_bn, name="mlp")(x, train)
    return jnp.max(x, axis=1)


class PointLocEncoder(nn.Module):
  """Points (B, N, 3) to the global feature (B, global_widths[-1]): the set-abstraction
  layers, the self-attention module and the group-all layer."""

  config: PointLocConfig

  @nn.compact
  def __call__(self, points: jax.Array, train: bool) -> jax.Array:
    c = self.config
    xyz, features = points, None
    for i, (m, r, k, widths) in enumerate(zip(c.centers, c.radii, c.neighbors, c.sa_widths)):
      xyz, features = SetAbstraction(
        m, r, k, widths, c.sampling, c.compute_dtype, c.fused_bn, name=f"sa{i}"
      )(xyz, features, train)
    features = PointAttention(c.attention_width, c.compute_dtype, name="attention")(features)
    return GroupAll(c.global_widths, c.compute_dtype, c.fused_bn, name="group_all")(
      xyz, features, train
    )


class PoseRegressor(nn.Module):
  """Global feature (B, F) to a pose (B, 6) = [translation (normalized units), roll, pitch, yaw
  (radians)]: two branches of Dense + ReLU layers, Xavier-uniform, each ending in 3 outputs."""

  widths: Sequence[int]
  dtype: jnp.dtype = jnp.float32

  @nn.compact
  def __call__(self, feature: jax.Array) -> jax.Array:
    def branch(name: str) -> jax.Array:
      x = feature
      for i, width in enumerate(self.widths):
        axes = ("hidden_in", "hidden") if i else ("embed", "hidden")
        x = nn.relu(
          dense(width, axes, dtype=self.dtype, kernel_init=_xavier, name=f"{name}_fc{i}")(x)
        )
      return dense(
        3, ("hidden", "pose"), dtype=self.dtype, kernel_init=_xavier, name=f"{name}_out"
      )(x)

    return jnp.concatenate([branch("translation"), branch("rotation")], -1).astype(jnp.float32)


class PointLocNet(nn.Module):
  """Points (B, N, 3) to ``{'pose': (B, 6), 's_t': (), 's_r': ()}``.

  The encoder sits under ``params['backbone']`` (``init_from`` of another PointLoc run loads
  it), the regressor under ``pose_regressor``, the loss weights under ``pose_loss_weights``.
  """

  config: PointLocConfig

  @nn.compact
  def __call__(self, points: jax.Array, train: bool = False) -> dict[str, jax.Array]:
    c = self.config
    feature = PointLocEncoder(c, name="backbone")(points.astype(jnp.float32), train)
    pose = PoseRegressor(c.regressor_widths, c.compute_dtype, name="pose_regressor")(feature)
    s_t, s_r = PoseLossWeights(c.init_s_t, c.init_s_r, name="pose_loss_weights")()
    return {"pose": pose, "s_t": s_t, "s_r": s_r}


# --- the functional API (``slicetr_jax.model`` dispatches here on the config's type) ----------


def sample_input(config: PointLocConfig, batch: int = 1) -> jax.ShapeDtypeStruct:
  """The abstract input (batch, N, 3) float32 that ``init`` traces with."""
  return jax.ShapeDtypeStruct((batch, config.num_points, 3), jnp.float32)


def _check_points(points: jax.Array, config: PointLocConfig) -> None:
  batch = (None,) if points.ndim == 3 else ()
  check_shape(
    points,
    batch + (config.num_points, 3),
    f"points must have shape (B, {config.num_points}, 3) or ({config.num_points}, 3) "
    f"for this PointLocConfig (N={config.num_points}); got {tuple(points.shape)}",
  )


def apply(
  variables: Variables,
  points: jax.Array,
  *,
  model_config: PointLocConfig,
  train: bool = False,
  rngs: Mapping[str, jax.Array] | None = None,
):
  """Runs PointLoc.

  Args:
    variables: ``{'params', 'batch_stats'}``.
    points: (B, N, 3) from :func:`sample_input`'s N, or one frame (N, 3).
    model_config: the architecture (static under jit).
    train: batch statistics instead of running averages.
    rngs: accepted for the shared step code; PointLoc draws no randomness.

  Returns:
    eval: the outputs dict. train: ``(outputs, new_batch_stats)``.
  """
  del rngs
  _check_points(points, model_config)
  model = PointLocNet(model_config)
  single = points.ndim == 2
  if single:
    if train:
      raise ValueError("apply(train=True) needs a batch of 2 or more frames for BatchNorm")
    points = points[None]
  if not train:
    out = model.apply(variables, points, train=False)
    return jax.tree_util.tree_map(lambda y: y[0] if y.ndim else y, out) if single else out
  outputs, mutated = model.apply(variables, points, train=True, mutable=["batch_stats"])
  return outputs, mutated["batch_stats"]


def grouping_flops(config: PointLocConfig) -> int:
  """Per frame, the arithmetic of the sampling and grouping distances (8 per point pair: 3
  differences, 3 squares, 2 sums), which the matrix-product count of the summary leaves out.
  Farthest-point sampling measures each center against every point once, the ball query too."""
  total, n = 0, config.num_points
  for m in config.centers:
    total += 8 * m * n * (2 if config.sampling == "fps" else 1)
    n = m
  return total


def get_preset(name: str, **overrides) -> PointLocConfig:
  """A PointLoc preset by name, with field overrides, validated."""
  if name not in PRESETS:
    raise ValueError(f"unknown PointLoc preset {name!r}; expected one of {sorted(PRESETS)}")
  return PRESETS[name].replace(**overrides)


__all__ = [
  "INTERPRETATIONS",
  "PRESETS",
  "GroupAll",
  "PointAttention",
  "PointLocConfig",
  "PointLocEncoder",
  "PointLocNet",
  "PoseRegressor",
  "SetAbstraction",
  "apply",
  "ball_query",
  "farthest_point_sample",
  "gather",
  "get_preset",
  "square_distances",
  "grouping_flops",
  "sample_input",
  "sample_points",
  "stride_sample",
]
