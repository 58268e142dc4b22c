"""The recipes' optimizer: per-epoch exponential decay and torch-style L2 weight decay; the
global gradient norm the steps log, and the train step's XLA options."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from slicetr_jax.training import loop, optim


def test_learning_rate_decays_by_the_rate_once_per_epoch():
  schedule = optim.learning_rate({"learning_rate": 1e-3, "decay_rate": 0.9}, steps_per_epoch=10)
  got = [float(schedule(s)) for s in (0, 9, 10, 19, 20, 35)]
  np.testing.assert_allclose(got, [1e-3, 1e-3, 9e-4, 9e-4, 8.1e-4, 1e-3 * 0.9**3], rtol=1e-6)
  constant = optim.learning_rate({"learning_rate": 1e-3}, steps_per_epoch=10)
  assert float(constant(1000)) == pytest.approx(1e-3)


def test_weight_decay_is_added_to_the_gradient_before_adam():
  """torch's Adam(weight_decay=wd): Adam on g + wd·p, not AdamW's decoupled decay."""
  params = {"w": jnp.array([1.0, -2.0, 3.0])}
  grads = {"w": jnp.array([0.1, 0.0, -0.3])}
  wd = 0.1
  tx = optim.make_optimizer({"learning_rate": 1e-2, "weight_decay": wd}, steps_per_epoch=1)
  updates, _ = tx.update(grads, tx.init(params), params)
  adam = optax.adam(1e-2)
  want, _ = adam.update(
    jax.tree_util.tree_map(lambda g, p: g + wd * p, grads, params), adam.init(params)
  )
  np.testing.assert_allclose(updates["w"], want["w"], rtol=1e-6)
  # With the decay the parameter whose gradient is 0 still moves toward 0.
  assert float(updates["w"][1]) > 0


@pytest.mark.parametrize(
  "config, message",
  [
    ({"learning_rate": 0.0}, "learning_rate"),
    ({"learning_rate": 1e-3, "decay_rate": 1.5}, "decay_rate"),
    ({"learning_rate": 1e-3, "weight_decay": -1.0}, "weight_decay"),
    ({"learning_rate": 1e-3, "name": "sgd"}, "only 'adam'"),
  ],
)
def test_bad_optimizer_settings_are_refused(config, message):
  with pytest.raises(ValueError, match=message):
    optim.make_optimizer(config, steps_per_epoch=1)


class GlobalNormTest(chex.TestCase):
  """``optim.global_norm`` is ``optax.tree.norm``, computed without writing the squares out."""

  @chex.variants(with_jit=True, without_jit=True)
  def test_it_is_the_norm_of_all_leaves_together(self):
    rng = np.random.default_rng(0)
    tree = {
      "kernel": rng.normal(size=(64, 32)).astype(np.float32),
      "bias": rng.normal(size=(32,)).astype(np.float32),
      "nested": [rng.normal(size=(3, 4, 5)).astype(np.float32), np.float32(2.5)],
    }
    got = self.variant(optim.global_norm)(tree)
    chex.assert_shape(got, ())
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, optax.tree.norm(tree), rtol=1e-6)
    flat = np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)]).astype(np.float64)
    np.testing.assert_allclose(got, np.sqrt(np.sum(flat**2)), rtol=1e-5)

  @chex.variants(with_jit=True, without_jit=True)
  def test_bfloat16_leaves_sum_in_float32(self):
    tree = [jnp.full((4096,), 3.0, jnp.bfloat16), jnp.full((2,), 4.0, jnp.bfloat16)]
    got = self.variant(optim.global_norm)(tree)
    assert got.dtype == jnp.float32
    np.testing.assert_allclose(got, np.sqrt(4096 * 9.0 + 2 * 16.0), rtol=1e-6)

  def test_an_empty_tree_has_norm_zero(self):
    assert float(optim.global_norm({})) == 0.0


def test_the_train_steps_compiler_options_keep_the_donated_parameters_uncopied():
  """On the CPU, XLA copies a donated parameter that the backward pass reads before it is
  updated in place, unless the step is compiled with ``loop.train_step_compiler_options``."""

  def loss(ws, x):
    return jnp.sum(jnp.tanh(jnp.tanh(x @ ws[0]) @ ws[1]))

  def step(ws, x):
    return jax.tree_util.tree_map(lambda w, g: w - 0.1 * g, ws, jax.grad(loss)(ws, x))

  ws, x = [jnp.ones((16, 16)), jnp.ones((16, 16))], jnp.ones((8, 16))

  def copies(options):
    text = jax.jit(step, donate_argnums=0, compiler_options=options).lower(ws, x).compile()
    text = text.as_text()
    return sum(" copy(" in line for line in text[text.index("ENTRY") :].splitlines())

  options = loop.train_step_compiler_options()
  if jax.default_backend() != "cpu":
    assert options is None
    return
  assert copies(None) >= 1  # the copy the option removes: else this test tests nothing
  assert copies(options) == 0
