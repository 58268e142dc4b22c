"""One process of tests/test_distributed.py: 3 pretext steps on a fixed global batch of 4.

With ``--num_processes N`` this process feeds only rows [i·4/N, (i+1)·4/N) of every global
batch, as train.py's loader does; the step, the mesh and the batch assembly are train.py's.
"""

import argparse

import jax
import numpy as np
import optax

from slicetr_jax import model
from slicetr_jax.slicing import SliceConfig
from slicetr_jax.training import distributed, mesh as mesh_lib, state as state_lib, steps

parser = argparse.ArgumentParser()
parser.add_argument("--coordinator")
parser.add_argument("--num_processes", type=int)
parser.add_argument("--process_id", type=int)
parser.add_argument("--sort", default="auto")
args = parser.parse_args()
distributed.initialize(distributed.plan(args.coordinator, args.num_processes, args.process_id,
                                        env={}))
count, index = jax.process_count(), jax.process_index()
assert count == (args.num_processes or 1), count

config, tx = model.get_preset("tiny"), optax.adam(1e-3)
slicing = SliceConfig(points_per_slice=config.points_per_slice, sort=args.sort)
mesh = mesh_lib.make_mesh()  # data over every process's devices
_, shardings = state_lib.state_shardings(config, tx, mesh)
state = state_lib.create(config, tx, shardings, jax.random.key(0))
sharding = mesh_lib.batch_sharding(mesh)
step = steps.jit_train_step(lambda s, b: steps.pretext_train_step(
    s, b, model_config=config, slice_config=slicing, tx=tx), shardings, sharding)
losses = []
for i in range(3):
  rng = np.random.default_rng(i)
  batch = {"points": (rng.normal(size=(4, 1024, 4)) * 10).astype(np.float32),
           "valid": rng.random((4, 1024)) < 0.9}
  rows = slice(index * 4 // count, (index + 1) * 4 // count)
  state, metrics = step(state, mesh_lib.global_batch({k: v[rows] for k, v in batch.items()},
                                                     sharding))
  losses.append(float(jax.device_get(metrics["loss"])))
print("LOSSES", *losses, flush=True)
