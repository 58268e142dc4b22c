"""Before/after: train-step variants of one preset, compiled side by side in one process and
timed in interleaved rounds, so that a drift in the machine's speed hits every variant alike.

    python bench/ab_step.py --preset=tiny --variants='fused_bn=false;base' [--rounds=5] [--steps=4]

The first variant is the baseline ("before"); every other row gives its speed-up over it.
Variants are those of ``bench/train_step.py --variants`` (``base``, or ``key=value`` items of
``sort``, ``dtype``, ``donate`` and any ``ModelConfig`` field). Each variant is built by
``bench/train_step.py``'s ``build_run``: ``train.py``'s step, shardings and donation on a
synthetic padded batch.

Per round, each variant runs ``--steps`` steps, each synchronized; the figure is the median
over all rounds, with the interquartile range of the per-step times beside it. Memory is
XLA's plan for one step (arguments + outputs + temporaries, donated buffers counted once),
which is exact and per variant, where a process peak would mix the variants.

Shared machines drift by ±10-20% over minutes (docs/performance.md): differences under the
interquartile ranges are noise.

Like ``train.py``, it re-executes itself with glibc's huge-page tunable
(``slicetr_jax/training/host_memory.py``), so that its steps run in the memory setup of
training; ``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` opts out. The header says which.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import statistics
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]

from slicetr_jax.training import host_memory  # noqa: E402 (imports nothing heavy)

if __name__ == "__main__":
  # The step in train.py's memory setup (glibc's huge pages), before JAX allocates anything;
  # GLIBC_TUNABLES=glibc.malloc.hugetlb=0 opts out.
  host_memory.reexec_with_huge_pages()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import _measure as m  # noqa: E402
import train_step as ts  # noqa: E402


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--preset", default="tiny", choices=ts.PRESET_NAMES)
  parser.add_argument("--task", default="pretext", choices=("pretext", "localize"))
  parser.add_argument(
    "--variants", default="fused_bn=false;base", help="';'-separated variants, the baseline first"
  )
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--rounds", type=int, default=5)
  parser.add_argument("--steps", type=int, default=4, help="timed steps per variant per round")
  parser.add_argument("--sort", default="auto", choices=ts.SORTS)  # the recipes'
  parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
  args = parser.parse_args()
  variants = [v.strip() for v in args.variants.split(";") if v.strip()]
  if len(variants) < 2:
    parser.error("--variants: give a baseline and at least one change")

  dtypes = sorted({ts.variant_settings(args, v)[0]["dtype"] for v in variants})
  peaks = {d: max(m.matmul_rate(n, d) for n in ts.MATMUL_SIZES) for d in dtypes}
  built = []
  for variant in variants:
    settings, overrides = ts.variant_settings(args, variant)
    run = ts.build_run(
      args.preset, task=args.task, batch_size=args.batch, overrides=overrides, **settings
    )
    start = time.perf_counter()
    compiled = run.train_step.lower(run.state, run.batch).compile()
    compile_s = time.perf_counter() - start
    flops = (
      ts.model_train_flops(run, run.state) if run.model_config.remat else m.xla_flops(compiled)
    )
    box = {"state": run.state}

    def one_step(box=box, compiled=compiled, batch=run.batch):
      box["state"], metrics = compiled(box["state"], batch)
      jax.block_until_ready(metrics)

    one_step()  # warm-up
    built.append(
      dict(
        variant=variant,
        step=one_step,
        times=[],
        compile_s=compile_s,
        flops=flops,
        planned=m.planned_bytes(compiled),
        dtype=settings["dtype"],
      )
    )
    print(f"[{variant}] compiled in {compile_s:.1f} s", file=sys.stderr, flush=True)

  for r in range(args.rounds):
    for b in built:
      for _ in range(args.steps):
        start = time.perf_counter()
        b["step"]()
        b["times"].append(time.perf_counter() - start)
    print(
      f"round {r + 1}/{args.rounds}: "
      + ", ".join(f"{b['variant']} {statistics.median(b['times']) * 1e3:.1f} ms" for b in built),
      file=sys.stderr,
      flush=True,
    )

  base = statistics.median(built[0]["times"])
  print(
    f"# {args.preset} {args.task} train step, batch {args.batch}, sort={args.sort}: "
    f"{args.rounds} interleaved rounds × {args.steps} steps per variant; {m.cpu_name()}, "
    f"{os.cpu_count()} cores (load {os.getloadavg()[0]:.1f} at the end); jax {jax.__version__}; "
    f"glibc huge pages {m.huge_pages()}"
  )
  print("# matmul peak: " + ", ".join(f"{d} {p / 1e9:.1f} GFLOP/s" for d, p in peaks.items()))
  print(
    "| variant | ms/step (median) | IQR ms | frames/s | speed-up vs first | train MFU | "
    "XLA plan GiB | compile s |"
  )
  print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
  for b in built:
    med = statistics.median(b["times"])
    q1, q3 = np.percentile(b["times"], [25, 75])
    mfu = b["flops"] / med / peaks[b["dtype"]] if b["flops"] else None
    speed = "—" if b is built[0] else f"{base / med - 1:+.1%}"
    print(
      f"| {b['variant']} | {med * 1e3:.1f} | {q1 * 1e3:.1f}-{q3 * 1e3:.1f} | "
      f"{args.batch / med:.1f} | {speed} | {m.fmt(mfu * 100 if mfu else None, '.1f')} % | "
      f"{m.fmt(b['planned'] / m.GIB if b['planned'] else None, '.2f')} | {b['compile_s']:.1f} |"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
