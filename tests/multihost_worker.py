"""One process of tests/test_distributed.py: 3 pretext steps on a fixed global batch of 4, then
a checkpoint of the state and of a Grain iterator over this process's shard, and a restore.

With ``--num_processes N`` (or a cluster's environment) this process feeds only rows
[i·4/N, (i+1)·4/N) of every global batch, as train.py's loader does; the step, the mesh, the
batch assembly, the prefetcher and the checkpoint are train.py's.
"""

import argparse
import json
import os
import pathlib

import grain
import jax
import numpy as np
import optax

from slicetr_jax import model, tasks
from slicetr_jax.slicing import SliceConfig
from slicetr_jax.training import (
  checkpoint,
  distributed,
  mesh as mesh_lib,
  prefetch,
  state as state_lib,
)

parser = argparse.ArgumentParser()
parser.add_argument("--coordinator")
parser.add_argument("--num_processes", type=int)
parser.add_argument("--process_id", type=int)
parser.add_argument("--sort", default="auto")
parser.add_argument("--workdir", help="checkpoint here (shared by the processes of a run)")
args = parser.parse_args()
plan = distributed.plan(args.coordinator, args.num_processes, args.process_id, env={})
distributed.initialize(plan)
count, index = jax.process_count(), jax.process_index()
print("PLAN", plan.mode, count, flush=True)

# One (transformer, MLP) pair (tests/train_runs.py, SHALLOW): the program compiles in half the time.
# SGD: no moments to compile, save and restore; what is shared and resumed does not depend on it.
config, tx = model.get_preset("tiny", num_pairs=1), optax.sgd(1e-3)
slicing = SliceConfig(points_per_slice=config.points_per_slice, sort=args.sort)
mesh = mesh_lib.make_mesh()  # data over every process's devices
abstract_state, shardings = state_lib.state_shardings(config, tx, mesh)
state = state_lib.create(config, tx, shardings, jax.random.key(0))
sharding = mesh_lib.batch_sharding(mesh)
step = jax.jit(
  lambda s, b: tasks.get("pretext").train_step(
    s, b, model_config=config, slice_config=slicing, tx=tx
  ),
  in_shardings=(shardings, sharding),
  out_shardings=(shardings, None),
  donate_argnums=0,
)
losses = []
for i in range(3):
  rng = np.random.default_rng(i)
  batch = {
    "points": (rng.normal(size=(4, 1024, 4)) * 10).astype(np.float32),
    "valid": rng.random((4, 1024)) < 0.9,
  }
  rows = slice(index * 4 // count, (index + 1) * 4 // count)
  state, metrics = step(
    state, mesh_lib.global_batch({k: v[rows] for k, v in batch.items()}, sharding)
  )
  losses.append(float(jax.device_get(metrics["loss"])))
print("LOSSES", *losses, flush=True)

if args.workdir:

  def batches() -> prefetch.Prefetcher:
    """Batches of 2 of record indices, shuffled, from this process's shard, prefetched."""
    loader = grain.DataLoader(
      data_source=list(range(64)),
      operations=[grain.transforms.Batch(2)],
      sampler=grain.samplers.IndexSampler(
        64, grain.sharding.ShardOptions(index, count), shuffle=True, seed=0
      ),
    )
    return prefetch.Prefetcher(iter(loader), lambda b: b.tolist(), depth=2)

  mngr = checkpoint.manager(args.workdir)
  data = batches()
  for _ in range(3):
    next(data)
  state = checkpoint.save(mngr, state, data, {"config": {"mesh": {"shape": [count, 1]}}})
  expected = next(data)  # the loop draws on while Orbax writes
  mngr.wait_until_finished()
  data.close()
  resumed = batches()
  restored = checkpoint.restore(mngr, abstract_state, shardings, resumed)
  files = sorted(
    f
    for f in os.listdir(pathlib.Path(args.workdir) / "checkpoints" / "3" / "data")
    if f.startswith("process_")
  )
  print(
    "RESUME",
    json.dumps(
      {
        "expected": expected,
        "got": next(resumed),
        "step": int(jax.device_get(restored.step)),
        "files": files,
        "meta": checkpoint.read_meta(mngr),
      }
    ),
    flush=True,
  )
  resumed.close()
