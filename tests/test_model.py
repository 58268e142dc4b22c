"""The Slice Transformer network: presets, the pure API, heads, sharding names, learning."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from slicetr_jax import losses, model, pretext
from slicetr_jax.model import batched_init, layers, summary
from slicetr_jax.slicing import SliceConfig, slice_frame

from compiles import recorded
from scenes import pad, street_frame

TINY = model.get_preset("tiny")
# The tests of the API and the wiring run one (transformer, MLP) pair: every block of the
# network, in programs that compile in about half the time. The preset's own 3 pairs are the
# quickstart's (tests/test_train.py).
SHALLOW = TINY.replace(num_pairs=1)
TASKS = {
  "pretext": SHALLOW,
  "classify": SHALLOW.replace(head="classification", num_classes=40),
  "localize": SHALLOW.replace(head="pose"),
}


@functools.partial(jax.jit, static_argnames=("model_config", "train"))
def run(variables, slices, model_config, train=False, rngs=None):
  return model.apply(variables, slices, model_config=model_config, train=train, rngs=rngs)


@pytest.fixture(scope="module")
def variables():
  return {task: model.init(c, jax.random.key(0)) for task, c in TASKS.items()}


def batch(seed=0, b=4, d=TINY.points_per_slice):
  return jax.random.normal(jax.random.key(seed), (b, 36, d, 3)) * 10.0


# --- initialization --------------------------------------------------------------------------


class _Mixed(nn.Module):
  """Every kind of initial value the networks have: the positional embedding's normal, kernels
  with lecun-normal and xavier-uniform draws (three of one shape), a flax initializer of no
  shared draw, biases, BatchNorm, and two scalar constants."""

  @nn.compact
  def __call__(self, x, train=False):
    x = model.SlicePositionalEmbedding()(x)  # (B, S, D)
    for i in range(3):
      x = layers.dense(x.shape[-1], ("embed", "channels"), dtype=jnp.float32)(x)
    x = layers.bn_relu(train, "channels", dtype=jnp.float32, fused=True, name="bn")(x)
    x = layers.bn_relu(train, "channels", dtype=jnp.float32, fused=False, name="flax_bn")(x)
    x = layers.dense(
      7, ("channels", "hidden"), dtype=jnp.float32, kernel_init=nn.initializers.he_normal()
    )(x)
    s_t, s_r = model.PoseLossWeights(init_s_t=0.5, init_s_r=-3.0)()
    return (
      layers.dense(
        5, ("hidden", "classes"), dtype=jnp.float32, kernel_init=batched_init.xavier_uniform()
      )(x)
      * s_t
      + s_r
    )


def test_batched_init_draws_flax_s_own_values_and_shards_them():
  """``model.init`` draws each kernel with a small cached program (model/batched_init.py);
  every value is the one flax's own init draws in one jitted program, bit for bit. (The
  quickstart's logged losses check the same for the whole tiny network, tests/test_train.py.)"""
  module, sample = _Mixed(), jax.ShapeDtypeStruct((2, 8, 6), jnp.float32)
  init_fn = lambda key, x: module.init({"params": key}, x)
  key = jax.random.key(3)
  want = jax.jit(init_fn)(key, jnp.zeros(sample.shape))
  one = jax.sharding.SingleDeviceSharding(jax.devices()[0])
  for shardings in (None, [one] * len(jax.tree_util.tree_leaves(want))):
    got = batched_init.initialize(init_fn, key, sample, shardings)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    for (path, g), w in zip(
      jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)
    ):
      assert g.dtype == w.dtype and np.array_equal(g, w), jax.tree_util.keystr(path)
  # Another key draws other values through the same cached programs.
  other = batched_init.initialize(init_fn, jax.random.key(4), sample)
  assert not np.array_equal(
    other["params"]["Dense_0"]["kernel"].value, want["params"]["Dense_0"]["kernel"].value
  )
  with pytest.raises(ValueError, match="2 shardings for 21 variables"):
    batched_init.initialize(init_fn, key, sample, [one, one])
  # Under a trace the key is not concrete: flax's init runs as it is.
  traced = jax.jit(lambda k: batched_init.initialize(init_fn, k, sample))(key)
  np.testing.assert_array_equal(
    traced["params"]["Dense_2"]["kernel"].value, want["params"]["Dense_2"]["kernel"].value
  )


@pytest.mark.parametrize(
  "name, init",
  [
    ("lecun_normal", batched_init.lecun_normal),
    ("xavier_uniform", batched_init.xavier_uniform),
    ("normal", lambda: batched_init.normal(0.02)),
  ],
)
def test_shared_draws_are_flax_s_values_for_any_shape(name, init):
  """A value is the prefix of one shared draw of a power-of-two size: flax's own value, bit for
  bit, for sizes below, at and past a power of two and for kernels with a receptive field."""
  flax_init = getattr(nn.initializers, name)(*(0.02,) * (name == "normal"))
  shapes = [(1, 1), (32, 32), (33, 31), (1025, 3), (2, 3, 4, 6)]
  key = jax.random.key(11)
  # flax's values, all shapes in one jitted program (as in a jitted model.init).
  wants = jax.jit(lambda k: [flax_init(k, shape, jnp.float32) for shape in shapes])(key)
  for shape, want in zip(shapes, wants):
    got = init().draw(key, shape, jnp.dtype(jnp.float32), None)
    assert got.shape == shape and np.array_equal(got, want), shape


def test_a_network_s_init_compiles_a_few_shared_programs_then_none():
  """The network's kernels draw through one program per distribution and power-of-two size
  (8 for the one-pair pretext network, against 16 per kernel shape before); constants are
  filled on the host; the eval-mode BatchNorm arithmetic is traced, not run op by op. Another
  seed compiles nothing again."""
  batched_init._shared_draw.cache_clear()  # as in a fresh process
  with recorded() as first:
    model.init(SHALLOW, jax.random.key(5))
  draws = [n for n in first if n == "jit(<lambda>)"]
  assert 0 < len(draws) <= 10, first
  assert not {"jit(rsqrt)", "jit(multiply)", "jit(subtract)"} & set(first), first
  with recorded() as again:
    model.init(SHALLOW, jax.random.key(6))
  assert again == [], again


# --- presets ---------------------------------------------------------------------------------


def test_paper_preset_parameter_count():
  paper = model.get_preset("paper")
  assert (paper.num_slices, paper.points_per_slice, paper.num_heads, paper.head_dim) == (
    36,
    2048,
    16,
    128,
  )
  count = model.param_count(paper)  # jax.eval_shape: allocates nothing
  assert count == 203_537_836  # PyTorch-style (BN scale and bias are parameters): about 204 M
  # 12 attention layers of 4 · (D² + D) + LayerNorm hold almost all of it.
  assert 12 * (4 * (2048**2 + 2048) + 2 * 2048) / count > 0.98


def test_abstract_variables_trace_once_per_config_and_give_a_new_tree_each_call():
  config = SHALLOW.replace(num_classes=7)  # a config no other test asks for
  traced = []

  def listen(event, duration, **kwargs):
    if event.endswith("jaxpr_trace_duration"):
      traced.append(kwargs)

  jax.monitoring.register_event_duration_secs_listener(listen)
  try:
    first = model.abstract_variables(config)
    n = len(traced)
    assert n > 0  # the first call traces the flax init
    first["params"].clear()  # the caller's tree: the cache must not see this
    again, boxed = model.abstract_variables(config), model.abstract_variables(config, boxed=True)
    axes = model.logical_axes(config)
    assert len(traced) == n  # nothing traced again
  finally:
    jax.monitoring.unregister_event_duration_listener(listen)
  kernel = again["params"]["classification_head"]["fc2"]["kernel"]
  assert kernel.shape == (512, 7)
  assert isinstance(
    boxed["params"]["classification_head"]["fc2"]["kernel"], nn.LogicallyPartitioned
  )
  assert nn.unbox(boxed)["params"]["classification_head"]["fc2"]["kernel"] == kernel
  assert axes["params"]["classification_head"]["fc2"]["kernel"] == jax.sharding.PartitionSpec(
    "hidden", "classes"
  )


@pytest.mark.parametrize("name", sorted(model.PRESETS))
@pytest.mark.parametrize("head", ["classification", "pose"])
def test_summary_parameters_add_up(name, head):
  config = model.get_preset(name, head=head)
  rows = summary.blocks(config)
  assert rows[-1].params == model.param_count(config)
  assert config.num_slices == 36  # presets keep the slicing geometry


def test_paper_forward_flops():
  assert summary.total_flops(model.get_preset("paper")) == pytest.approx(20.5e9, rel=0.01)


@pytest.mark.parametrize("head", ["classification", "pose"])
def test_analytic_flops_match_xla_cost_analysis(head):
  config = TINY.replace(head=head)
  fn = jax.jit(lambda v, x: model.apply(v, x, model_config=config))
  cost = (
    fn.lower(model.abstract_variables(config), model.sample_input(config)).compile().cost_analysis()
  )
  cost = cost[0] if isinstance(cost, list) else cost
  # XLA also counts normalization and activations, which the analytic count leaves out.
  assert 0.95 < summary.total_flops(config) / cost["flops"] <= 1.0


@pytest.mark.parametrize(
  "kwargs, field",
  [
    (dict(points_per_slice=100, num_heads=16), "num_heads"),
    (dict(num_slices=30), "num_slices"),
    (dict(head="segment"), "head"),
    (dict(num_classes=0), "num_classes"),
    (dict(dropout_rate=1.0), "dropout_rate"),
    (dict(dtype="int8"), "dtype"),
    (dict(attention="flash"), "attention"),
    (dict(remat="everything"), "remat"),
  ],
)
def test_bad_presets_raise(kwargs, field):
  with pytest.raises(ValueError, match=f"ModelConfig.{field}"):
    model.ModelConfig(**kwargs)
  with pytest.raises(ValueError, match="unknown model preset"):
    model.get_preset("huge")


# --- the pure API ----------------------------------------------------------------------------


def test_output_shapes_and_dtypes(variables):
  x = batch()
  assert run(variables["pretext"], x, TASKS["pretext"])["logits"].shape == (4, 24)
  out = run(variables["classify"], x, TASKS["classify"])
  assert out["logits"].shape == (4, 40) and out["logits"].dtype == jnp.float32
  out = run(variables["localize"], x, TASKS["localize"])
  assert out["pose"].shape == (4, 6) and out["pose"].dtype == jnp.float32
  assert out["s_t"].shape == () and float(out["s_t"]) == 0.0 and float(out["s_r"]) == -3.0


def test_variables_hold_params_and_batch_stats(variables):
  v = variables["pretext"]
  assert set(v) == {"params", "batch_stats"}
  assert all(isinstance(x, jax.Array) for x in jax.tree_util.tree_leaves(v))  # unboxed
  # One backbone tree for every task: a pretext backbone loads into the other models.
  shapes = lambda t: jax.tree_util.tree_map(jnp.shape, variables[t]["params"]["backbone"])
  assert shapes("pretext") == shapes("localize") == shapes("classify")


def test_batch_norm_differs_between_train_and_eval(variables):
  v, x = variables["localize"], batch()
  eval_out = run(v, x, TASKS["localize"])
  train_out, stats = run(v, x, TASKS["localize"], train=True)
  assert not np.allclose(eval_out["pose"], train_out["pose"])
  old, new = jax.tree_util.tree_leaves(v["batch_stats"]), jax.tree_util.tree_leaves(stats)
  assert len(old) == len(new) and any(not np.allclose(a, b) for a, b in zip(old, new))
  # Eval mode leaves the statistics alone and does not depend on the rest of the batch.
  np.testing.assert_allclose(
    run(v, x[:1], TASKS["localize"])["pose"], eval_out["pose"][:1], rtol=1e-5, atol=1e-5
  )


def test_dropout_needs_a_key_and_uses_it(variables):
  v, x, c = variables["pretext"], batch(), TASKS["pretext"]
  with pytest.raises(ValueError, match="dropout"):
    model.apply(v, x, model_config=c, train=True)
  a, _ = run(v, x, c, train=True, rngs={"dropout": jax.random.key(1)})
  b, _ = run(v, x, c, train=True, rngs={"dropout": jax.random.key(2)})
  assert not np.allclose(a["logits"], b["logits"])


def test_determinism_for_a_key():
  a, b = model.init(TINY, jax.random.key(7)), model.init(TINY, jax.random.key(7))
  jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)
  c = model.init(TINY, jax.random.key(8))
  assert not np.array_equal(
    a["params"]["backbone"]["positional_embedding"]["embedding"],
    c["params"]["backbone"]["positional_embedding"]["embedding"],
  )


def test_quadrant_shuffle_changes_the_logits(variables):
  x = batch(3, b=1)
  logits = run(variables["pretext"], x, SHALLOW)["logits"]
  for label in (1, 6, 23):
    shuffled = pretext.shuffle_quadrants(x, jnp.array([label]))
    assert not np.allclose(
      run(variables["pretext"], shuffled, SHALLOW)["logits"], logits, atol=1e-4
    )


def test_wrong_input_shape_raises(variables):
  with pytest.raises(ValueError, match=r"\(B, 36, 64, 3\)"):
    model.apply(variables["pretext"], jnp.zeros((2, 36, 128, 3)), model_config=SHALLOW)


def test_jit_vmap_grad(variables):
  v, c = variables["localize"], TASKS["localize"]
  x = batch(4, b=2)
  stacked = jnp.stack([x, x * 0.5])  # (2, B, S, D, 3)
  # Under jit: vmap run op by op compiles every batched op on its own (5.3 s against 2.1 s).
  vmapped = jax.jit(
    jax.vmap(lambda v, s: model.apply(v, s, model_config=c)["pose"], in_axes=(None, 0))
  )(v, stacked)
  np.testing.assert_allclose(vmapped[0], run(v, x, c)["pose"], rtol=1e-4, atol=1e-4)

  target = jnp.zeros((2, 6))

  def loss(params):
    out, _ = model.apply(
      {"params": params, "batch_stats": v["batch_stats"]}, x, model_config=c, train=True
    )
    return losses.pose_loss(out["pose"], target, out["s_t"], out["s_r"])[0]

  grads = jax.jit(jax.grad(loss))(v["params"])
  norms = jax.tree_util.tree_map(lambda g: float(jnp.abs(g).max()), grads)
  assert all(np.isfinite(n) for n in jax.tree_util.tree_leaves(norms))
  assert norms["pose_loss_weights"]["s_t"] > 0 and norms["pose_loss_weights"]["s_r"] > 0
  assert norms["backbone"]["input_embedding"]["conv2d_1x3"]["kernel"] > 0


def test_bfloat16_compute_keeps_float32_params():
  c = SHALLOW.replace(dtype="bfloat16")
  v = model.init(c, jax.random.key(0))
  assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(v["params"]))
  out = jax.jit(lambda v, x: model.apply(v, x, model_config=c))(v, batch())
  assert out["logits"].dtype == jnp.float32 and np.all(np.isfinite(out["logits"]))


def test_kernels_carry_logical_axis_names():
  specs = model.logical_axes(model.get_preset("paper", head="pose"))["params"]
  mha = specs["backbone"]["local_features"]["transformer2"]["mha3"]
  assert tuple(mha["query"]["kernel"]) == ("embed", "heads")
  assert tuple(mha["out"]["kernel"]) == ("heads", "embed")
  flat = jax.tree_util.tree_flatten_with_path(
    specs, is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec)
  )[0]
  for path, spec in flat:
    name = jax.tree_util.keystr(path)
    if "kernel" in name:
      assert len(spec) == 2 and spec[0] is not None, name  # every kernel is named
  # Logical rules alone map heads and wide layers onto a 'model' mesh axis, for every leaf.
  rules = (("heads", "model"), ("hidden", "model"))
  assert nn.logical_to_mesh_axes(mha["query"]["kernel"], rules) == jax.sharding.PartitionSpec(
    None, "model"
  )
  mesh_specs = jax.tree_util.tree_map(
    lambda s: nn.logical_to_mesh_axes(s, rules),
    specs,
    is_leaf=lambda x: isinstance(x, jax.sharding.PartitionSpec),
  )
  assert mesh_specs["localization_head"]["rotation_fc1"]["kernel"] == jax.sharding.PartitionSpec(
    None, "model"
  )


# --- learning --------------------------------------------------------------------------------

NUM_FRAMES = 8


def test_the_network_learns_the_pretext_task_on_8_frames():
  """Adam 1e-3 (the recipe), batch 8, fresh labels every step: from chance to >= 90% accuracy
  on all 8 × 24 (frame, permutation) pairs, in eval mode, within 1000 steps (it takes ~300).

  The tiny widths on one (transformer, MLP) pair: every block of the network, at half the
  preset's cost a step (38 s against 82 s alone, 2026-12-23). The preset's 3 pairs took ~600
  steps; their training is pinned step by step by the quickstart's logged losses
  (tests/test_train.py)."""
  config = SHALLOW
  slicing = SliceConfig(points_per_slice=config.points_per_slice)
  # Padded to one length (valid masks), so that one compiled slicer serves all 8 frames; op by
  # op, each frame's own length compiled every slicing op again (~12 s).
  scans = [street_frame(seed) for seed in range(NUM_FRAMES)]
  slice_one = jax.jit(slice_frame, static_argnames="config")
  frames = jnp.stack(
    [slice_one(*pad(scan, max(map(len, scans))), config=slicing)[0] for scan in scans]
  )
  v = model.init(config, jax.random.key(0))
  tx = optax.adam(1e-3)

  def loss_fn(params, stats, x, labels, key):
    out, stats = model.apply(
      {"params": params, "batch_stats": stats},
      x,
      model_config=config,
      train=True,
      rngs={"dropout": key},
    )
    return losses.softmax_cross_entropy(out["logits"], labels), stats

  @jax.jit
  def train_steps(params, stats, opt_state, key):
    def step(carry, key):
      params, stats, opt_state = carry
      k_labels, k_drop = jax.random.split(key)
      shuffled, labels = pretext.make_pretext_batch(k_labels, frames)
      (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        params, stats, shuffled, labels, k_drop
      )
      updates, opt_state = tx.update(grads, opt_state, params)
      return (optax.apply_updates(params, updates), stats, opt_state), loss

    (params, stats, opt_state), loss = jax.lax.scan(
      step, (params, stats, opt_state), jax.random.split(key, 100)
    )
    return params, stats, opt_state, loss

  @jax.jit
  def accuracy(params, stats):
    labels = jnp.tile(jnp.arange(24), NUM_FRAMES)
    x = pretext.shuffle_quadrants(jnp.repeat(frames, 24, axis=0), labels)
    out = model.apply({"params": params, "batch_stats": stats}, x, model_config=config)
    return losses.accuracy(out["logits"], labels)

  params, stats, opt_state = v["params"], v["batch_stats"], tx.init(v["params"])
  before = float(accuracy(params, stats))
  key, history = jax.random.key(1), []
  for _ in range(10):
    key, sub = jax.random.split(key)
    params, stats, opt_state, loss = train_steps(params, stats, opt_state, sub)
    history.append(float(accuracy(params, stats)))
    if history[-1] >= 0.9:
      break
  assert history[-1] >= 0.9, f"accuracy every 100 steps: {history}"
  assert before < 0.2, before  # it learned; it did not start there (chance is 1/24)


def test_docs_model_md_is_current():
  import pathlib

  doc = pathlib.Path(__file__).resolve().parents[1] / "docs" / "model.md"
  assert doc.read_text() == summary.markdown(), (
    "regenerate: python -m slicetr_jax.model.summary > docs/model.md"
  )


# --- wiring: the residual structure of DESIGN.md's table ------------------------------------


def _zero(params, predicate):
  return jax.tree_util.tree_map_with_path(
    lambda path, x: jnp.zeros_like(x) if predicate(jax.tree_util.keystr(path)) else x, params
  )


def test_slice_transformer_residuals(variables):
  """x = x + MHA1(x); x = x + MHA_i(MLP_{i-1}(x)): with every attention output zeroed the
  transformer is the identity (the MLPs feed attention only, never the stream)."""
  v = variables["pretext"]
  st = model.SliceTransformer(TINY.num_heads)
  params = v["params"]["backbone"]["local_features"]["transformer1"]
  stats = v["batch_stats"]["backbone"]["local_features"]["transformer1"]
  h = batch(5)[..., 0]  # (B, S, D)
  zeroed = _zero(params, lambda p: "'out'" in p)
  np.testing.assert_allclose(st.apply({"params": zeroed, "batch_stats": stats}, h, train=False), h)
  assert not np.allclose(st.apply({"params": params, "batch_stats": stats}, h, train=False), h)


def test_local_feature_block_and_backbone_residuals(variables):
  """h = h + MLP_p(ST_p(h)): with attention outputs and each pair's last MLP conv zeroed, the
  backbone returns the input embedding plus the positional embedding."""
  v = variables["pretext"]
  x = batch(6)
  zeroed = dict(v["params"])
  zeroed["backbone"] = _zero(
    v["params"]["backbone"],
    lambda p: (
      "'out'" in p or ("'local_features'" in p and "transformer" not in p and "'conv5'" in p)
    ),
  )
  features = model.Backbone(TINY.num_heads, num_pairs=SHALLOW.num_pairs).apply(
    {"params": zeroed["backbone"], "batch_stats": v["batch_stats"]["backbone"]}, x, train=False
  )
  embedded = model.InputEmbedding().apply(
    {
      "params": v["params"]["backbone"]["input_embedding"],
      "batch_stats": v["batch_stats"]["backbone"]["input_embedding"],
    },
    x,
    train=False,
  )
  table = v["params"]["backbone"]["positional_embedding"]["embedding"]
  np.testing.assert_allclose(features, embedded + table, rtol=1e-5, atol=1e-5)


def test_head_structure_and_xavier_init(variables):
  p = variables["localize"]["params"]
  head = p["localization_head"]
  assert {f"rotation_norm{i}" for i in range(3)} <= set(head)
  assert not any(k.startswith("translation_norm") for k in head)  # LayerNorm: rotation only
  mlp = p["backbone"]["local_features"]["mlp1"]["convs"]
  assert {f"bn{i}" for i in range(5)} <= set(mlp) and "bn5" not in mlp  # last conv linear
  for name in ("shared", "translation_fc0", "rotation_fc1", "rotation_out"):
    kernel = np.asarray(head[name]["kernel"])
    fan_in, fan_out = kernel.shape
    bound = np.sqrt(6.0 / (fan_in + fan_out))  # Xavier-uniform
    assert np.abs(kernel).max() <= bound
    np.testing.assert_allclose(kernel.std(), bound / np.sqrt(3), rtol=0.1)


def test_one_frame_and_batch_of_one_rules(variables):
  x = batch(7, b=2)
  one = run(variables["pretext"], x[0], SHALLOW)["logits"]
  assert one.shape == (24,)
  np.testing.assert_allclose(
    one, run(variables["pretext"], x, SHALLOW)["logits"][0], rtol=1e-5, atol=1e-5
  )
  with pytest.raises(ValueError, match="batch of 2 or more"):
    model.apply(
      variables["pretext"],
      x[:1],
      model_config=SHALLOW,
      train=True,
      rngs={"dropout": jax.random.key(0)},
    )
  with pytest.raises(ValueError, match="ModelConfig.attention"):
    TINY.replace(attention="cudnn")  # needs fp16/bf16
