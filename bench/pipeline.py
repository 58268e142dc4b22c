"""Input-pipeline throughput: the Grain loader of train.py alone, with no device step.

    python bench/pipeline.py [--dataset=synthetic_town/tiny] [--batches=40]

It reads ``train+unlabeled`` as ``train.py``'s pretext run does: shuffle, pad or subsample each
frame to Nmax rows, batch. It also times building the global device arrays
(``mesh.global_batch``). That is the host's share of every train step when nothing overlaps it.
Compare ``ms/batch`` with the step time of ``bench/train_step.py``. All rows come from one run.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import jax

from slicetr_jax.data import datasets, pipeline
from slicetr_jax.training import mesh as mesh_lib


def time_loader(source, batch: int, max_points: int, batches: int, to_device: bool) -> float:
  """Mean seconds per batch over ``batches``, after one warm-up batch."""
  sharding = mesh_lib.batch_sharding(mesh_lib.make_mesh())
  it = iter(
    pipeline.make_loader(source, pipeline.PipelineConfig(batch_size=batch, max_points=max_points))
  )
  next(it)
  start = time.perf_counter()
  for _ in range(batches):
    host = next(it)
    if to_device:
      jax.block_until_ready(mesh_lib.global_batch(host, sharding, ("points", "valid")))
  return (time.perf_counter() - start) / batches


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--dataset", default="synthetic_town/tiny")
  parser.add_argument("--split", default="train+unlabeled")
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--batches", type=int, default=40)
  args = parser.parse_args()
  source = datasets.open_split(datasets.prepare(args.dataset), args.split)
  print(
    f"# {args.dataset}:{args.split}, {len(source)} frames, batch {args.batch}; "
    f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
    f"jax {jax.__version__}"
  )
  print("| Nmax | to device | ms/batch | frames/s |\n| ---: | --- | ---: | ---: |")
  for max_points in (16384, 131072):
    for to_device in (False, True):
      s = time_loader(source, args.batch, max_points, args.batches, to_device)
      print(
        f"| {max_points:,} | {'yes' if to_device else 'no'} | {1e3 * s:.1f} | "
        f"{args.batch / s:.0f} |"
      )


if __name__ == "__main__":
  main()
