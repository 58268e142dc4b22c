"""The mesh, the sharded train state, and restoring onto a different mesh."""

import os
import pathlib
import subprocess
import sys
import textwrap

import jax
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


SCRIPT = textwrap.dedent('''
    import tempfile, numpy as np, jax, optax
    from slicetr_jax import model
    from slicetr_jax.slicing import SliceConfig
    from slicetr_jax.training import checkpoint, mesh as mesh_lib, state as state_lib, steps
    from jax.sharding import PartitionSpec as P
    assert jax.device_count() == 2
    config, tx = model.get_preset("tiny"), optax.adam(1e-3)
    slicing = SliceConfig(points_per_slice=config.points_per_slice)
    rng = np.random.default_rng(0)
    batch = {"points": (rng.normal(size=(4, 2048, 4)) * 10).astype(np.float32),
             "valid": np.ones((4, 2048), bool)}
    query = lambda s: s.params["backbone"]["local_features"]["transformer1"]["mha1"]["query"]["kernel"]

    # A model-parallel mesh: attention kernels split in half over 'model'; one sharded step.
    mesh = mesh_lib.make_mesh(1, 2)
    abstract, shardings = state_lib.state_shardings(config, tx, mesh)
    state = state_lib.create(config, tx, shardings, jax.random.key(0))
    assert query(state).sharding.spec == P(None, "model")
    assert query(state).addressable_shards[0].data.shape[1] == query(state).shape[1] // 2
    step = jax.jit(lambda s, b: steps.pretext_train_step(s, b, model_config=config,
                                                        slice_config=slicing, tx=tx),
                   in_shardings=(shardings, mesh_lib.batch_sharding(mesh)),
                   out_shardings=(shardings, None), donate_argnums=0)
    state, metrics = step(state, {k: jax.device_put(v, mesh_lib.batch_sharding(mesh))
                                  for k, v in batch.items()})
    assert np.isfinite(float(metrics["loss"])) and int(state.step) == 1
    assert query(state).sharding.spec == P(None, "model")

    # Save on the model-parallel mesh, restore onto a data-parallel one.
    class It:
      def get_state(self): return b'{"position": 3}'
      def set_state(self, s): self.s = s
    mngr = checkpoint.manager(tempfile.mkdtemp())
    checkpoint.save(mngr, state, It())
    mngr.wait_until_finished()
    data_mesh = mesh_lib.make_mesh(2, 1)
    abstract, data_shardings = state_lib.state_shardings(config, tx, data_mesh)
    it = It()
    restored = checkpoint.restore(mngr, abstract, data_shardings, it)
    assert query(restored).sharding.mesh.shape["data"] == 2
    assert query(restored).addressable_shards[0].data.shape == query(restored).shape  # whole
    np.testing.assert_array_equal(np.asarray(query(restored)), np.asarray(query(state)))
    assert int(restored.step) == 1 and it.s == b'{"position": 3}'
    print("OK")
''')


def test_two_devices_model_parallel_step_and_restore_onto_another_mesh():
  env = dict(os.environ, PYTHONPATH=str(ROOT), XLA_FLAGS="--xla_force_host_platform_device_count=2")
  result = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                          timeout=600, env=env)
  assert result.returncode == 0 and "OK" in result.stdout, result.stderr[-4000:]
