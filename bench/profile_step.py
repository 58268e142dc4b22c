"""Where the train step's time goes: a profiler trace of the compiled step, grouped by phase and
by kind of operation, plus the slowest operations.

    python bench/profile_step.py [--preset=tiny] [--steps=5] [--variant=base] [--top=15]

It builds the step exactly as ``bench/train_step.py`` does (``build_run``: ``train.py``'s step,
shardings and donation, on a synthetic padded batch), runs ``--steps`` steps under
``jax.profiler.trace`` after two warm-up steps, and reads the trace back with
``jax.profiler.ProfileData``. Every executed HLO operation is attributed from the name stack
JAX records in its metadata:

- **phase**: ``slicing`` (the sort, the per-frame gathers and the pretext shuffle: everything
  before the network), ``forward`` (the network under ``jvp``), ``backward`` (under
  ``transpose``), ``optimizer`` (Adam and the update), ``other`` (the loss, the metrics, the
  gradient norm, the random keys);
- **kind**: ``matmul`` (dots, and the fusions built around one), ``sort``, ``copy/transpose``,
  ``reduce`` and ``elementwise`` (loop and input fusions), ``other``.

Times are the sum of the operations' durations over every thread, per step. On a multi-core
CPU, operations of one step overlap, so the sum may exceed the wall time; the table gives both.

Like ``train.py``, it re-executes itself with glibc's huge-page tunable
(``slicetr_jax/training/host_memory.py``), so that its steps run in the memory setup of
training; ``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` opts out. The header says which.
"""

from __future__ import annotations

import argparse
import collections
import glob
import pathlib
import re
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]

from slicetr_jax.training import host_memory  # noqa: E402 (imports nothing heavy)

if __name__ == "__main__":
  # The step in train.py's memory setup (glibc's huge pages), before JAX allocates anything;
  # GLIBC_TUNABLES=glibc.malloc.hugetlb=0 opts out.
  host_memory.reexec_with_huge_pages()

import jax  # noqa: E402

import _measure as m  # noqa: E402
import train_step as ts  # noqa: E402

PHASES = ("slicing", "forward", "backward", "optimizer", "other")
KINDS = ("matmul", "sort", "copy/transpose", "reduce", "elementwise", "other")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*.*?\s([a-z][\w\-]*)\((.*)$")


def hlo_instructions(hlo_text: str) -> dict[str, tuple[str, str, str]]:
  """{instruction name: (opcode, fusion kind or '', JAX op_name metadata or '')} of a module."""
  out = {}
  for line in hlo_text.splitlines():
    match = _INSTRUCTION.match(line)
    if not match:
      continue
    rest = match.group(3)
    kind = re.search(r"kind=(k\w+)", rest)
    op_name = re.search(r'op_name="([^"]*)"', rest)
    out[match.group(1)] = (
      match.group(2),
      kind.group(1) if kind else "",
      op_name.group(1) if op_name else "",
    )
  return out


def phase_of(op_name: str) -> str:
  """The step's phase from a JAX name stack such as
  ``jit(pretext_train_step)/transpose(jvp(SliceTransformerNet))/backbone/...``; the train
  steps name ``slicing`` and ``optimizer`` with ``jax.named_scope``."""
  stack = op_name.split("/", 1)[-1]  # without the jit(...) of the step itself
  if stack.startswith("slicing"):
    return "slicing"
  if stack.startswith("optimizer"):
    return "optimizer"
  if "transpose(jvp(" in stack:
    return "backward"
  if "jvp(" in stack:
    return "forward"
  return "other"


def kind_of(name: str, opcode: str, fusion_kind: str, op_name: str) -> str:
  last = op_name.rsplit("/", 1)[-1]
  if opcode in ("dot", "convolution") or "dot_general" in last or name.startswith(("ynn", "xnn")):
    return "matmul"
  if opcode == "sort" or "sort" in last:
    return "sort"
  if (
    opcode in ("copy", "transpose") or name.startswith(("copy", "transpose")) or last == "transpose"
  ):
    return "copy/transpose"
  if opcode == "reduce" or fusion_kind == "kInput" or "reduce" in last:
    return "reduce"
  if opcode == "fusion" or opcode in ("add", "multiply", "subtract", "divide", "maximum"):
    return "elementwise"
  return "other"


def profile(run: ts.Run, steps: int):
  """Per step: ({HLO op: ns summed over threads}, wall seconds, {(phase, kind): ns}, and
  {HLO op: (opcode, fusion kind, JAX op_name)} of the compiled step)."""
  compiled = run.train_step.lower(run.state, run.batch).compile()
  info = hlo_instructions(compiled.as_text())
  state = run.state
  for _ in range(2):
    state, metrics = compiled(state, run.batch)
    jax.block_until_ready(metrics)
  with tempfile.TemporaryDirectory() as tmp:
    with jax.profiler.trace(tmp):
      start = time.perf_counter()
      for _ in range(steps):
        state, metrics = compiled(state, run.batch)
        jax.block_until_ready(metrics)
      wall = (time.perf_counter() - start) / steps
    path = glob.glob(f"{tmp}/**/*.xplane.pb", recursive=True)[0]
    trace = jax.profiler.ProfileData.from_file(path)
  per_op: collections.Counter[str] = collections.Counter()
  for plane in trace.planes:
    for line in plane.lines:
      for event in line.events:
        op = dict(event.stats).get("hlo_op")
        if op:
          per_op[op] += event.duration_ns / steps
  groups: collections.Counter[tuple[str, str]] = collections.Counter()
  for op, ns in per_op.items():
    opcode, fusion_kind, op_name = info.get(op, ("", "", ""))
    groups[phase_of(op_name), kind_of(op, opcode, fusion_kind, op_name)] += ns
  return dict(per_op), wall, dict(groups), info


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--preset", default="tiny", choices=ts.PRESET_NAMES)
  parser.add_argument("--task", default="pretext", choices=("pretext", "localize"))
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--steps", type=int, default=5)
  parser.add_argument("--sort", default="auto", choices=ts.SORTS)  # the recipes'
  parser.add_argument(
    "--variant",
    default="base",
    help="as one entry of bench/train_step.py --variants, e.g. 'remat=block'",
  )
  parser.add_argument("--top", type=int, default=15, help="slowest operations to list")
  parser.add_argument(
    "--phase", default=None, choices=PHASES, help="list the slowest operations of this phase only"
  )
  args = parser.parse_args()
  args.dtype = "float32"
  settings, overrides = ts.variant_settings(args, args.variant)
  run = ts.build_run(
    args.preset, task=args.task, batch_size=args.batch, overrides=overrides, **settings
  )
  per_op, wall, groups, info = profile(run, args.steps)
  total = sum(per_op.values())

  print(
    f"# {args.preset}, {args.variant}, sort={args.sort}: {args.task} train step, "
    f"batch {args.batch}, "
    f"{args.steps} profiled steps; {m.cpu_name()}; jax {jax.__version__}; "
    f"glibc huge pages {m.huge_pages()}"
  )
  print(
    f"# wall {wall * 1e3:.1f} ms/step; operations {total / 1e6:.1f} ms/step summed over "
    f"threads ({len(per_op)} distinct operations)\n"
  )
  print("| phase | " + " | ".join(KINDS) + " | total | share |")
  print("| --- |" + " ---: |" * (len(KINDS) + 2))
  for phase in PHASES:
    cells = [groups.get((phase, k), 0.0) for k in KINDS]
    print(
      f"| {phase} | "
      + " | ".join(f"{c / 1e6:.1f}" for c in cells)
      + f" | {sum(cells) / 1e6:.1f} | {sum(cells) / total:.1%} |"
    )
  cols = [sum(groups.get((p, k), 0.0) for p in PHASES) for k in KINDS]
  print(
    "| **all** | " + " | ".join(f"{c / 1e6:.1f}" for c in cols) + f" | {total / 1e6:.1f} | 100% |"
  )
  print("| share | " + " | ".join(f"{c / total:.1%}" for c in cols) + " | | |")
  ops = sorted(per_op.items(), key=lambda kv: -kv[1])
  if args.phase:
    ops = [(op, ns) for op, ns in ops if phase_of(info.get(op, ("", "", ""))[2]) == args.phase]
  print(
    f"\nms per step, summed over threads.\n\n## The {args.top} slowest operations"
    + (f" of {args.phase}" if args.phase else "")
    + "\n"
  )
  print("| ms/step | share | operation | kind | JAX op |\n| ---: | ---: | --- | --- | --- |")
  for op, ns in ops[: args.top]:
    opcode, fusion_kind, op_name = info.get(op, ("", "", ""))
    where = op_name.replace("jit(pretext_train_step)/", "").replace("jit(localize_train_step)/", "")
    print(
      f"| {ns / 1e6:.2f} | {ns / total:.1%} | {op} | {kind_of(op, opcode, fusion_kind, op_name)}"
      f" | {where[-110:]} |"
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
