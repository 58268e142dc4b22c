"""Before/after for settings a process reads when it starts (environment variables such as
``GLIBC_TUNABLES`` or ``XLA_FLAGS``): one preset's train step, each variant in fresh processes,
the variants alternated round by round so that a drift in the machine's speed hits all alike.

    python bench/ab_env.py --preset=tiny --env='GLIBC_TUNABLES=glibc.malloc.hugetlb=0;GLIBC_TUNABLES=glibc.malloc.hugetlb=1'
        [--rounds=4] [--steps=20] [--batch=8]

``--env`` is a ';'-separated list of variants, the baseline first; each variant is
space-separated ``NAME=VALUE`` items (``base`` for the environment as it is). Per round, every
variant runs in its own child process: it builds the step as ``bench/train_step.py`` does
(``build_run``: ``train.py``'s step, shardings and donation on a synthetic padded batch), takes
3 untimed steps, then times ``--steps`` synchronized ones. The table gives, per variant, the
median over rounds of each child's median step time, and the child's minor page faults, kernel
(sys) and user CPU per step over the timed steps.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import resource
import statistics
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]


def child(args: argparse.Namespace) -> None:
  import jax

  import train_step as ts

  run = ts.build_run(args.preset, batch_size=args.batch)
  step = run.train_step.lower(run.state, run.batch).compile()
  state = run.state
  for _ in range(3):
    state, metrics = step(state, run.batch)
    jax.block_until_ready(metrics)
  times = []
  before = resource.getrusage(resource.RUSAGE_SELF)
  for _ in range(args.steps):
    start = time.perf_counter()
    state, metrics = step(state, run.batch)
    jax.block_until_ready(metrics)
    times.append(time.perf_counter() - start)
  after = resource.getrusage(resource.RUSAGE_SELF)
  n = args.steps
  print(
    "RESULT "
    + json.dumps(
      {
        "ms": statistics.median(times) * 1e3,
        "faults": (after.ru_minflt - before.ru_minflt) / n,
        "sys_ms": (after.ru_stime - before.ru_stime) / n * 1e3,
        "user_ms": (after.ru_utime - before.ru_utime) / n * 1e3,
        "rss_mb": after.ru_maxrss / 1024,
      }
    ),
    flush=True,
  )


def parse_env(variant: str) -> dict[str, str]:
  """'A=1 B=x=y' -> {'A': '1', 'B': 'x=y'}; 'base' -> {}."""
  out = {}
  for item in variant.split():
    if item == "base":
      continue
    if "=" not in item:
      raise ValueError(f"--env variant {variant!r}: expected NAME=VALUE items, got {item!r}")
    name, value = item.split("=", 1)
    out[name] = value
  return out


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--preset", default="tiny", choices=("tiny", "small", "paper"))
  parser.add_argument(
    "--env",
    default="base;GLIBC_TUNABLES=glibc.malloc.hugetlb=1",
    help="';'-separated variants, the baseline first",
  )
  parser.add_argument("--rounds", type=int, default=4)
  parser.add_argument("--steps", type=int, default=20)
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
  args = parser.parse_args()
  if args.child:
    child(args)
    return 0
  variants = [v.strip() for v in args.env.split(";") if v.strip()]
  if len(variants) < 2:
    parser.error("--env: give a baseline and at least one change")
  envs = [parse_env(v) for v in variants]
  results: list[list[dict]] = [[] for _ in variants]
  command = [
    sys.executable,
    __file__,
    "--child",
    f"--preset={args.preset}",
    f"--steps={args.steps}",
    f"--batch={args.batch}",
  ]
  for r in range(args.rounds):
    for i, env in enumerate(envs):
      proc = subprocess.run(command, env={**os.environ, **env}, capture_output=True, text=True)
      line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
      if proc.returncode or line is None:
        print(f"variant {variants[i]!r} failed:\n{proc.stderr[-3000:]}", file=sys.stderr)
        return 1
      results[i].append(json.loads(line[len("RESULT ") :]))
      print(
        f"[round {r + 1}/{args.rounds}] {variants[i]}: {results[i][-1]['ms']:.1f} ms/step",
        file=sys.stderr,
        flush=True,
      )
  median = lambda rows, key: statistics.median(row[key] for row in rows)
  base = median(results[0], "ms")
  print(
    f"# {args.preset} train step, batch {args.batch}: {args.rounds} alternated rounds, one "
    f"fresh process per variant per round, {args.steps} timed steps each; medians over rounds"
  )
  print(f"# {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC; {os.cpu_count()} cores\n")
  print(
    "| variant | ms/step | per round | speed-up | minor faults/step | sys ms/step | "
    "user ms/step | peak RSS MB |"
  )
  print("| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |")
  for variant, rows in zip(variants, results):
    ms, per_round = median(rows, "ms"), ", ".join(f"{row['ms']:.0f}" for row in rows)
    print(
      f"| `{variant}` | {ms:.1f} | {per_round} | "
      f"{base / ms:.2f}× | {median(rows, 'faults'):,.0f} | {median(rows, 'sys_ms'):.1f} | "
      f"{median(rows, 'user_ms'):.1f} | {median(rows, 'rss_mb'):,.0f} |"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
