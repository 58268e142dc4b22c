"""The mesh, the sharded train state, and restoring onto a different mesh."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import numpy as np
import optax
import pytest

from slicetr_jax import model
from slicetr_jax.training import mesh as mesh_lib, state as state_lib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_make_mesh_validates_sizes():
  mesh = mesh_lib.make_mesh()
  assert mesh.axis_names == ("data", "model") and mesh.devices.size == jax.device_count()
  with pytest.raises(ValueError, match="must equal"):
    mesh_lib.make_mesh(data=jax.device_count() + 1)
  with pytest.raises(ValueError, match="divide"):
    mesh_lib.make_mesh(model=jax.device_count() + 1)


def test_state_shardings_cover_every_leaf():
  config = model.get_preset("tiny")
  abstract, shardings = state_lib.state_shardings(config, optax.adam(1e-3), mesh_lib.make_mesh())
  assert jax.tree_util.tree_structure(abstract) == jax.tree_util.tree_structure(shardings)


# The two tests on 8 simulated CPU devices share one subprocess (one start-up, one import of
# JAX, Orbax and the pipeline) and one 1-device baseline step: it runs both parts, each in its
# own try, and prints one RESULT line; each test then asserts its own part. Two states (1
# device, FSDP on 8x1; the 4x2 part reshards the 1-device one) and three steps compile, the
# slowest single item of the suite.
SCRIPT = textwrap.dedent('''
    import json, sys, traceback, numpy as np, jax, optax
    sys.path.insert(0, sys.argv[2])
    from train_runs import config as run_config
    from slicetr_jax.training import checkpoint, loop, mesh as mesh_lib, state as state_lib
    from jax.sharding import PartitionSpec as P
    assert jax.device_count() == 8
    query = lambda s: s.params["backbone"]["local_features"]["transformer1"]["mha1"]["query"]["kernel"]
    # On the host: optax.tree.norm would compile a program per leaf shape.
    norm = lambda t: float(np.sqrt(sum(np.sum(np.square(np.asarray(x, np.float64)))
                                       for x in jax.tree_util.tree_leaves(t))))
    minus = lambda a, b: jax.tree_util.tree_map(lambda x, y: np.asarray(x) - np.asarray(y), a, b)
    result = {}

    # The recipe with FSDP rules, built as train.py builds it (its state and step, no dataset):
    # the override must reach the run's state. The other steps take its model and slicing.
    config = run_config("pretext:tiny", sys.argv[1], **{"mesh.rules": mesh_lib.FSDP_RULES})
    run = loop.build(config, None, show=False, task_meta={})
    rng = np.random.default_rng(0)
    batch = {"points": (rng.normal(size=(8, 2048, 4)) * 10).astype(np.float32),
             "valid": rng.random((8, 2048)) < 0.9}
    sgd = optax.sgd(1e-2)

    def one_step(mesh, start=None):
      """One SGD step of the recipe's model on ``batch``, default rules, from a fresh state or
      from ``start`` (host arrays) placed on ``mesh``; (state, metrics), the start."""
      abstract, shardings = state_lib.state_shardings(run.model_config, sgd, mesh)
      if start is None:
        state = state_lib.create(run.model_config, sgd, shardings, jax.random.key(config.seed))
        start = jax.tree_util.tree_map(np.asarray, state)  # before the donating step
      else:
        state = jax.device_put(start, shardings)
      sharding = mesh_lib.batch_sharding(mesh)
      step = loop.step_functions(run.task, run.model_config, run.slice_config, sgd, {},
                                 config, shardings, sharding).train_step
      return step(state, mesh_lib.global_batch(batch, sharding)), start

    (single, m1), start = one_step(mesh_lib.make_mesh(1, 1, devices=jax.devices()[:1]))
    init = start.params

    def mesh_4x2():
      # The 1-device start, resharded: a third initializer would only cost its compile, and
      # the FSDP part checks that a sharded initializer gives the 1-device values.
      (state, m8), _ = one_step(mesh_lib.make_mesh(4, 2), start)
      # Attention kernels really are split over 'model': each device holds half the columns.
      assert query(state).sharding.spec == P(None, "model")
      assert query(state).addressable_shards[0].data.shape[1] == query(state).shape[1] // 2
      assert int(state.step) == 1
      # The batch is reduced in another order on 8 devices (BatchNorm's statistics above all).
      np.testing.assert_allclose(float(m8["loss"]), float(m1["loss"]), rtol=2e-4)
      np.testing.assert_allclose(float(m8["grad_norm"]), float(m1["grad_norm"]), rtol=1e-2)
      # The updates differ by 8% of their size, no more than rounding alone moves this step: on
      # one device, switching BatchNorm's variance between its two exact formulas moves the
      # update by 8.7% (docs/training.md). A wrong sharding would be off by ~100%.
      diff, update = norm(minus(state.params, single.params)), norm(minus(single.params, init))
      assert update > 0 and diff < 0.15 * update, (diff, update)

      # Save on the 4x2 mesh, restore onto a data-parallel 8x1 one.
      class It:
        def get_state(self): return b'{"position": 3}'
        def set_state(self, s): self.s = s
      mngr = checkpoint.manager(sys.argv[3])
      checkpoint.save(mngr, state, It())
      mngr.wait_until_finished()
      # The arrays split over 'model' are saved as themselves, the small replicated ones packed.
      sums = json.load(open(f"{sys.argv[3]}/checkpoints/1/sums/metadata"))
      split = {n for n, x in checkpoint._leaves(state).items() if not x.sharding.is_fully_replicated}
      assert split and not split & set(sums["packed"]) and len(sums["packed"]) > len(split)
      abstract, data_shardings = state_lib.state_shardings(run.model_config, sgd,
                                                           mesh_lib.make_mesh(8, 1))
      it = It()
      restored = checkpoint.restore(mngr, abstract, data_shardings, it)
      assert query(restored).sharding.mesh.shape["data"] == 8
      assert query(restored).addressable_shards[0].data.shape == query(restored).shape  # whole
      np.testing.assert_array_equal(np.asarray(query(restored)), np.asarray(query(state)))
      assert int(restored.step) == 1 and it.s == b'{"position": 3}'
      return "OK"

    def fsdp():
      q = query(run.state)
      moments = [str(leaf.sharding.spec) for path, leaf in
                 jax.tree_util.tree_flatten_with_path(run.state.opt_state)[0]
                 if "transformer1']['mha1']['query']['kernel']" in jax.tree_util.keystr(path)]
      got = {"spec": str(q.sharding.spec), "rows": q.shape[0], "mesh": dict(q.sharding.mesh.shape),
             "shard_rows": q.addressable_shards[0].data.shape[0], "moment_specs": moments,
             "default_spec": str(query(state_lib.state_shardings(
                 run.model_config, run.tx, mesh_lib.make_mesh(8, 1))[1]).spec)}
      # Created on the 8x1 FSDP mesh from the same seed: the 1-device initial values, to
      # rounding (the partitionable threefry draws the same bits on any mesh).
      got["init_max_diff"] = max(float(np.abs(d).max()) for d in
                                 jax.tree_util.tree_leaves(minus(run.state.params, init)))
      stats_start = jax.tree_util.tree_map(np.asarray, run.state.batch_stats)
      # The recipe's Adam, but a first step's loss, gradient and BatchNorm statistics do not
      # depend on the optimizer: they must be the 1-device step's, to rounding.
      state, m = run.train_step(run.state, mesh_lib.global_batch(batch, run.batch_sharding))
      got["loss"], got["loss_1"] = float(m["loss"]), float(m1["loss"])
      got["grad_norm"], got["grad_norm_1"] = float(m["grad_norm"]), float(m1["grad_norm"])
      got["stats_diff"] = norm(minus(state.batch_stats, single.batch_stats))
      got["stats_move"] = norm(minus(single.batch_stats, stats_start))
      return got

    for name, part in (("mesh_4x2", mesh_4x2), ("fsdp", fsdp)):
      try:
        result[name] = part()
      except BaseException:
        result[name] = {"error": traceback.format_exc()}
    print("RESULT " + json.dumps(result))
''')


@pytest.fixture(scope="module")
def eight_devices(tfds_dir, tmp_path_factory):
  """The RESULT of SCRIPT, run once on 8 simulated CPU devices. The timeout is a backstop only:
  on a loaded 2-core machine the script took 708 s (231-333 s alone)."""
  env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS="--xla_force_host_platform_device_count=8")
  result = subprocess.run(
    [
      sys.executable,
      "-c",
      SCRIPT,
      str(tfds_dir),
      str(ROOT / "tests"),
      str(tmp_path_factory.mktemp("eight_devices")),
    ],
    capture_output=True,
    text=True,
    timeout=1800,
    env=env,
  )
  assert result.returncode == 0 and "RESULT " in result.stdout, result.stderr[-4000:]
  return json.loads(result.stdout.split("RESULT ", 1)[1])


def _part(result, name):
  got = result[name]
  assert not (isinstance(got, dict) and "error" in got), got["error"][-4000:]
  return got


def test_a_4x2_mesh_step_equals_the_1_device_step_and_restores_onto_another_mesh(eight_devices):
  """8 simulated CPU devices. SGD, so that the parameter comparison is meaningful: Adam's
  first update is lr·sign(g), which turns rounding in near-zero gradients into full steps."""
  assert _part(eight_devices, "mesh_4x2") == "OK"


def test_fsdp_rules_from_the_config_shard_the_parameters_and_give_the_1_device_step(eight_devices):
  """8 simulated CPU devices: the recipe with the FSDP rule set (one --config.mesh.rules
  override), built as train.py builds it, splits the kernels and their Adam moments over
  'data' (the default rules replicate them over 'data'), and its
  first step gives the 1-device step's loss, gradient norm and BatchNorm statistics.

  Only the first step: Adam's first updates are lr·sign(g), which turn the reduction order's
  rounding in near-zero gradients into full steps (see the 4x2 test), so later losses of two
  shardings part by more than rounding. A wrong sharding (a gradient or statistic reduced over
  the wrong devices) is off by far more than the tolerances."""
  got = _part(eight_devices, "fsdp")
  assert got["mesh"] == {"data": 8, "model": 1} and got["default_spec"] == "P(None, 'model')"
  assert got["spec"] == "P('data', 'model')" and got["shard_rows"] == got["rows"] // 8
  assert got["moment_specs"] == ["P('data', 'model')"] * 2, got["moment_specs"]  # mu and nu
  # The same initial parameters: bit-identical on the AVX2 EPYC (2026-12-18); different keys
  # or a wrong sharding would be off by ~0.1.
  assert got["init_max_diff"] <= 1e-7, got["init_max_diff"]
  # Measured on an AVX2 EPYC (2026-12-17): loss 1.0e-4 apart, gradient norm 0.3%, statistics
  # 1.5e-5 of their move.
  np.testing.assert_allclose(got["loss"], got["loss_1"], rtol=5e-4)
  np.testing.assert_allclose(got["grad_norm"], got["grad_norm_1"], rtol=1e-2)
  assert got["stats_move"] > 0 and got["stats_diff"] < 1e-3 * got["stats_move"], got
