"""The recipes' optimizer: per-epoch exponential decay and torch-style L2 weight decay; the
train step's XLA options."""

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


def test_the_train_steps_compiler_options_keep_the_donated_parameters_uncopied():
  """On the CPU, XLA copies a donated parameter that the backward pass reads before it is
  updated in place, unless the step is compiled with ``loop.train_step_compiler_options``."""

  def loss(ws, x):
    return jnp.sum(jnp.tanh(jnp.tanh(x @ ws[0]) @ ws[1]))

  def step(ws, x):
    return jax.tree_util.tree_map(lambda w, g: w - 0.1 * g, ws, jax.grad(loss)(ws, x))

  ws, x = [jnp.ones((16, 16)), jnp.ones((16, 16))], jnp.ones((8, 16))

  def copies(options):
    compiled = jax.jit(step, donate_argnums=0, compiler_options=options).lower(ws, x).compile()
    text = compiled.as_text()
    return sum(" copy(" in line for line in text[text.index("ENTRY") :].splitlines())

  options = loop.train_step_compiler_options()
  if jax.default_backend() != "cpu":
    assert options is None
    return
  assert copies(None) >= 1  # the copy the option removes: else this test tests nothing
  assert copies(options) == 0
