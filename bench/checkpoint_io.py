"""Checkpoint save and restore of a preset's train state: the project's against Orbax's own.

    python bench/checkpoint_io.py [--preset=tiny] [--num_pairs=3] [--rounds=5]

Each round times, one after the other in one process:

- ``checkpoint.save`` + ``wait_until_finished``, and ``checkpoint.restore``: small arrays packed
  into one vector per field and dtype (docs/training.md), CRC-32s written and checked;
- Orbax's ``StandardCheckpointer`` saving and restoring the same TrainState as its own tree, one
  array per leaf. That is what ``checkpoint.save`` wrote before the packing, without the CRCs.

It prints the median (min-max) wall and CPU seconds (this process's, all threads) of each.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

import jax
import numpy as np
import optax
import orbax.checkpoint as ocp

from _measure import cpu_name
from slicetr_jax import model
from slicetr_jax.training import checkpoint, mesh as mesh_lib, state as state_lib


class _Position:
  """An input position that is always the same."""

  def get_state(self) -> bytes:
    return b"{}"

  def set_state(self, state: bytes) -> None:
    pass


def timed(fn) -> tuple[float, float]:
  """(wall, CPU) seconds of ``fn()``."""
  wall, cpu = time.perf_counter(), time.process_time()
  jax.block_until_ready(fn())
  return time.perf_counter() - wall, time.process_time() - cpu


def cell(values: list[float]) -> str:
  return f"{statistics.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--preset", default="tiny")
  parser.add_argument("--num_pairs", type=int, default=None, help="default: the preset's")
  parser.add_argument("--rounds", type=int, default=5)
  args = parser.parse_args()
  overrides = {} if args.num_pairs is None else {"num_pairs": args.num_pairs}
  config, tx = model.get_preset(args.preset, **overrides), optax.adam(1e-3)
  abstract, shardings = state_lib.state_shardings(config, tx, mesh_lib.make_mesh())
  state = state_lib.create(config, tx, shardings, jax.random.key(0))
  leaves = jax.tree_util.tree_leaves(state)
  mb = sum(np.size(x) * x.dtype.itemsize for x in leaves) / 1e6
  packed = sum(checkpoint._packable(x) for x in leaves)
  print(
    f"# {args.preset} state{'' if args.num_pairs is None else f', {args.num_pairs} pairs'}: "
    f"{len(leaves):,} arrays, {mb:.1f} MB, {packed:,} packed; {cpu_name()}, "
    f"{os.cpu_count()} cores; jax {jax.__version__}, orbax {ocp.__version__}"
  )
  root = tempfile.mkdtemp(prefix="checkpoint_io_")
  times = {k: [] for k in ("save", "restore", "orbax save", "orbax restore")}
  try:
    mngr = checkpoint.manager(os.path.join(root, "packed"))
    plain = ocp.StandardCheckpointer()
    target = checkpoint._abstract(abstract, shardings)
    for i in range(args.rounds):
      state = state.replace(step=state.step + 1)

      def save():
        fresh = checkpoint.save(mngr, state, _Position())
        mngr.wait_until_finished()
        return fresh

      path = os.path.join(root, "orbax", str(i))

      def orbax_save():
        plain.save(path, state)
        plain.wait_until_finished()

      for name, fn in (
        ("save", save),
        ("orbax save", orbax_save),
        ("restore", lambda: checkpoint.restore(mngr, abstract, shardings, _Position())),
        ("orbax restore", lambda: plain.restore(path, target)),
      ):
        times[name].append(timed(fn))
    mngr.close()
  finally:
    shutil.rmtree(root, ignore_errors=True)
  print("| operation | wall s | CPU s |\n| --- | ---: | ---: |")
  for name, values in times.items():
    print(f"| {name} | {cell([w for w, _ in values])} | {cell([c for _, c in values])} |")


if __name__ == "__main__":
  main()
