"""The network's performance options compute the same network: fused BatchNorm + ReLU,
einsum attention, rematerialization (docs/performance.md measures their speed)."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from slicetr_jax import losses, model
from slicetr_jax.model import layers

TINY = model.get_preset("tiny")
# The options act block by block: one (transformer, MLP) pair has every block of the network,
# in programs that compile in about half the time of the preset's three pairs.
SHALLOW = TINY.replace(num_pairs=1)


def _reference_bn_relu(x, scale, bias, eps=1e-5):
  axes = tuple(range(x.ndim - 1))
  mean = x.mean(axis=axes)
  var = jnp.square(x - mean).mean(axis=axes)
  return jnp.maximum((x - mean) / jnp.sqrt(var + eps) * scale + bias, 0.0), mean, var


def test_fused_bn_relu_gradient_matches_autodiff_of_the_formula():
  x = jax.random.normal(jax.random.key(0), (4, 50, 16)) * 3.0 + 1.0
  scale = jax.random.normal(jax.random.key(1), (16,))
  bias = jax.random.normal(jax.random.key(2), (16,))
  # Cotangents for the output and for the statistics (which feed the running averages).
  dy = (
    jax.random.normal(jax.random.key(3), x.shape),
    jax.random.normal(jax.random.key(4), (16,)),
    jax.random.normal(jax.random.key(5), (16,)),
  )
  out, vjp = jax.vjp(lambda *a: layers._normalize_relu(*a, 1e-5), x, scale, bias)
  out_ref, vjp_ref = jax.vjp(_reference_bn_relu, x, scale, bias)
  for got, want in zip(out, out_ref):
    np.testing.assert_allclose(got, want, atol=1e-5)
  assert 0.2 < float(jnp.mean(out[0] > 0)) < 0.8  # the ReLU's mask matters in the test
  for cotangent in (dy, (dy[0], jnp.zeros(16), jnp.zeros(16))):
    for got, want in zip(vjp(cotangent), vjp_ref(cotangent)):
      np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("train", [True, False])
def test_fused_bn_relu_module_matches_flax_batch_norm_then_relu(train):
  x = jax.random.normal(jax.random.key(0), (3, 20, 8)) * 2.0 - 0.5
  fused = layers.BatchNormReLU(train, "channels")
  plain = nn.Sequential([layers.batch_norm(train, "channels", dtype=jnp.float32), nn.relu])
  v = nn.unbox(plain.init(jax.random.key(1), x))
  v_fused = nn.unbox(fused.init(jax.random.key(1), x))
  assert jax.tree_util.tree_structure(v_fused) == jax.tree_util.tree_structure(
    {"params": v["params"]["layers_0"], "batch_stats": v["batch_stats"]["layers_0"]}
  )
  # Trained-looking statistics and affine parameters, the same in both.
  p = {"scale": jnp.linspace(0.5, 2.0, 8), "bias": jnp.linspace(-1.0, 1.0, 8)}
  stats = {"mean": jnp.linspace(-0.3, 0.3, 8), "var": jnp.linspace(0.5, 3.0, 8)}
  y, new = fused.apply({"params": p, "batch_stats": stats}, x, mutable=["batch_stats"])
  y_ref, new_ref = plain.apply(
    {"params": {"layers_0": p}, "batch_stats": {"layers_0": stats}}, x, mutable=["batch_stats"]
  )
  np.testing.assert_allclose(y, y_ref, atol=1e-5)
  for k in ("mean", "var"):
    np.testing.assert_allclose(
      new["batch_stats"][k], new_ref["batch_stats"]["layers_0"][k], atol=1e-6
    )
    assert train != bool(np.allclose(new["batch_stats"][k], stats[k]))  # updated when training


def test_einsum_attention_matches_dot_product_attention():
  q, k, v = (jax.random.normal(jax.random.key(i), (2, 36, 4, 16)) for i in range(3))
  np.testing.assert_allclose(
    layers.einsum_attention(q, k, v), jax.nn.dot_product_attention(q, k, v), atol=1e-5
  )


X = jax.random.normal(jax.random.key(7), (4, 36, 64, 3)) * 10.0


@functools.lru_cache(maxsize=None)
def _variables():
  return model.init(SHALLOW, jax.random.key(0))


@functools.lru_cache(maxsize=None)
def _loss_and_grads(model_config):
  """Train-mode loss and gradients of the shared variables, and eval-mode logits."""
  v = _variables()

  def loss(params):
    out, _ = model.apply(
      {"params": params, "batch_stats": v["batch_stats"]},
      X,
      model_config=model_config,
      train=True,
      rngs={"dropout": jax.random.key(1)},
    )
    return losses.softmax_cross_entropy(out["logits"], jnp.arange(X.shape[0]) % 24)

  value, grads = jax.jit(jax.value_and_grad(loss))(v["params"])
  flat = jnp.concatenate([g.ravel() for g in jax.tree_util.tree_leaves(grads)])
  return float(value), flat


# Two compilations cover the four options: flax's BN with einsum attention, and remat (whose
# 'dots' policy differs from 'blocks' only in what it saves, which the residual test checks).
@pytest.mark.parametrize(
  "changes", [dict(fused_bn=False, attention="einsum"), dict(remat="blocks")]
)
def test_options_keep_variables_loss_and_gradients(changes):
  """The same variable tree (checkpoints load either way), the same loss, and the same
  gradients up to float32 rounding. (At initialization the residual blocks amplify
  rounding: on the 3-pair preset, perturbing the parameters by 1e-6 moves the gradient as much,
  a cosine of 0.998.)"""
  other = SHALLOW.replace(**changes)
  tree = lambda c: jax.tree_util.tree_structure(
    jax.eval_shape(functools.partial(model.init, c), jax.random.key(0))
  )
  assert tree(other) == tree(SHALLOW)
  loss, grads = _loss_and_grads(SHALLOW)
  loss_other, grads_other = _loss_and_grads(other)
  np.testing.assert_allclose(loss_other, loss, rtol=1e-3)
  cosine = float(grads @ grads_other / (jnp.linalg.norm(grads) * jnp.linalg.norm(grads_other)))
  assert cosine > 0.99


def test_remat_saves_fewer_residuals():
  """The backward pass keeps fewer bytes of activations with remat: the residuals that
  ``jax.vjp`` holds (the leaves of its backward function), counted abstractly, on the preset's
  3 pairs (one pair's would be outweighed by the input embedding and the head)."""
  v = model.abstract_variables(TINY)

  def residual_bytes(model_config):
    def backward(params, stats):
      return jax.vjp(
        lambda p: model.apply(
          {"params": p, "batch_stats": stats},
          X,
          model_config=model_config,
          train=True,
          rngs={"dropout": jax.random.key(0)},
        )[0]["logits"],
        params,
      )[1]

    leaves = jax.tree_util.tree_leaves(jax.eval_shape(backward, v["params"], v["batch_stats"]))
    return sum(np.prod(leaf.shape) * leaf.dtype.itemsize for leaf in leaves)

  plain = residual_bytes(TINY)
  assert residual_bytes(TINY.replace(remat="blocks")) < 0.6 * plain
  assert residual_bytes(TINY.replace(remat="dots")) < 0.9 * plain


# --- the depth of the local feature block ------------------------------------------------------


def test_num_pairs_sets_the_depth_and_reaches_the_network_from_the_config():
  """--config.num_pairs=N: N (transformer, MLP) pairs, every other variable as with 3; a config
  saved before the field ran 3; PointLoc, which has no pairs, refuses another value."""
  import pathlib
  from slicetr_jax import tasks
  from slicetr_jax.training import recipe

  def paths(config):
    return {
      jax.tree_util.keystr(p): leaf.shape
      for p, leaf in jax.tree_util.tree_flatten_with_path(model.abstract_variables(config))[0]
    }

  one, three = paths(SHALLOW), paths(TINY)
  later = {
    p
    for p in three
    if any(f"['local_features']['{n}{i}']" in p for n in ("transformer", "mlp") for i in (2, 3))
  }
  assert later and one == {p: s for p, s in three.items() if p not in later}

  configs = pathlib.Path(__file__).resolve().parents[1] / "configs"
  c = recipe.load("pretext:tiny", configs)
  assert tasks.get("pretext").model_config(c).num_pairs == 3
  c.num_pairs = 2
  assert tasks.get("pretext").model_config(c).num_pairs == 2
  del c["num_pairs"]
  assert tasks.get("pretext").model_config(c).num_pairs == 3
  with pytest.raises(ValueError, match="ModelConfig.num_pairs: expected a positive integer"):
    TINY.replace(num_pairs=0)
  p = recipe.load("pointloc:tiny", configs)
  tasks.get("pointloc").model_config(p)
  p.num_pairs = 1
  with pytest.raises(ValueError, match="num_pairs=1: PointLoc has no local feature block"):
    tasks.get("pointloc").model_config(p)


# --- the interpretations (docs/results.md): options of the recipe, reaching the network --------


def test_interpretation_options_reach_the_network_and_the_loss():
  """--config.input.*, pose_head.rotation_norm and pose_loss.rotation set the model config;
  'l2' gives a unit rotation vector; 'spherical' feeds the backbone other values."""
  import pathlib
  from slicetr_jax import tasks
  from slicetr_jax.training import recipe

  c = recipe.load("localize:tiny", pathlib.Path(__file__).resolve().parents[1] / "configs")
  c.input.channels, c.input.scale = "spherical", 10.0
  c.pose_head.rotation_norm, c.pose_loss.rotation = "l2", "vector_cosine"
  got = tasks.get("localize").model_config(c)
  assert (got.input_channels, got.input_scale, got.rotation_norm, got.rotation_loss) == (
    "spherical",
    10.0,
    "l2",
    "vector_cosine",
  )
  del c["input"], c.pose_head["rotation_norm"]  # a config saved before the options: defaults
  old = tasks.get("localize").model_config(c)
  assert (old.input_channels, old.input_scale, old.rotation_norm) == ("xyz", 1.0, "layernorm")

  pose = SHALLOW.replace(head="pose", rotation_loss="vector_cosine")
  x = jax.random.normal(jax.random.key(0), (2, 36, 64, 3)) * 10
  v = model.init(pose, jax.random.key(1))
  unit = model.apply(v, x, model_config=pose.replace(rotation_norm="l2"))["pose"][:, 3:]
  np.testing.assert_allclose(np.linalg.norm(unit, axis=-1), 1.0, rtol=1e-5)
  # 'l2' has no LayerNorm in the rotation branch: its variables are a subset of the default's.
  l2 = model.init(pose.replace(rotation_norm="l2"), jax.random.key(1))
  assert set(l2["params"]["localization_head"]) < set(v["params"]["localization_head"])
  base = model.apply(v, x, model_config=pose)["pose"]
  spherical = model.apply(v, x, model_config=pose.replace(input_channels="spherical"))["pose"]
  scaled = model.apply(v, x, model_config=pose.replace(input_scale=10.0))["pose"]
  assert not np.allclose(base, spherical) and not np.allclose(base, scaled)
  for field, value in (
    ("input_channels", "polar"),
    ("input_scale", 0.0),
    ("rotation_norm", "batch"),
    ("rotation_loss", "l1"),
  ):
    with pytest.raises(ValueError, match=f"ModelConfig.{field}"):
      TINY.replace(**{field: value})
  with pytest.raises(ValueError, match="only rotation_loss='vector_cosine' can train"):
    pose.replace(rotation_loss="per_angle", rotation_norm="l2")
