"""Train-step throughput, forward throughput, latency and MFU of every model preset, one table.

    python bench/train_step.py [--presets=tiny,small,paper] [--batch=8] [--steps=10]
        [--warmup=2] [--task=pretext|localize] [--dtype=float32|bfloat16] [--sort=auto]
        [--variants='base;remat=blocks;dtype=bfloat16'] [--max_points=N] [--max_rss_gb=G]
        [--out=results.json]

``--variants`` gives one row per preset and variant, in one run: ``base``, or comma-separated
``key=value`` of ``sort``, ``dtype``, ``donate`` or any ``ModelConfig`` field. Each row's MFU
is against the matmul peak of its own compute dtype. For before/after comparisons of one
preset, ``bench/ab_step.py`` interleaves the variants in one process, which cancels the
machine's drift.

For each preset (``slicetr_jax.model.PRESETS``) it measures, in a fresh subprocess:

- the real train step of ``train.py`` (slicing on the device, the pretext shuffle or the pose
  loss, backward, Adam), built as ``train.py`` builds it from the task's recipe (``tiny`` for
  the tiny preset, ``paper`` otherwise, its ``model`` set to the preset) and jitted with the
  run's shardings and donation; its input is a synthetic padded batch, ``--batch`` frames of
  random points in a 70 m disc, padded to Nmax = the recipe's ``max_points`` (16,384 tiny,
  131,072 otherwise). The step time is the median of ``--steps`` steps after ``--warmup``, each
  synchronized with ``jax.block_until_ready``; compile time is ``lower`` + ``compile`` of the
  step, apart from the steps;
- the forward pass alone (``model.apply``, eval mode) on pre-sliced (B, 36, D, 3) inputs, at
  ``--batch`` frames (throughput) and at 1 frame (latency);
- peak memory: the device allocator's peak on a GPU, the process's peak RSS on the CPU (so
  including Python, JAX and the compiler: about 1.2 GiB for tiny). A preset that does not fit
  gets its row marked ("OOM at batch 8") instead of numbers.

How to read MFU (model FLOP utilization): achieved FLOP/s ÷ the dense matmul rate of this
machine, measured in the same run (best jitted ``jnp.dot`` of (n, n) matrices in ``--dtype``,
n = 2048 and 4096, 2n³ FLOPs each; on a GPU JAX's default precision lets float32 use TF32).
The rate is measured before the rows and again after each, and every row is divided by the
run's best: a CPU host's speed drifts by tens of percent within minutes, and a single
measurement taken in a slow moment would raise every MFU.
The FLOPs are XLA's count of the compiled executable (``cost_analysis()``): it includes what
is not matrix products (slicing, normalization, activations, Adam), so it runs a little above
the analytic matmul-only count of ``docs/model.md`` (``slicetr_jax.model.summary``; train ≈
3 × forward), printed beside it. A row falls back to the analytic count, marked †, where XLA
gives none. MFU near 100 % is unreachable: the denominator is the best case of the one
operation the hardware is best at.

Runs one preset at a time, each in a fresh subprocess (so that peak memory is its own); the
paper preset takes minutes on a CPU and may not fit a small machine at batch 8:
``--max_rss_gb`` (default 80 % of physical memory) caps each child's address space on the CPU
so that the child fails, not the machine. Progress goes to stderr, the table to stdout.

Like ``train.py``, it re-executes itself with glibc's huge-page tunable
(``slicetr_jax/training/host_memory.py``), so that its steps run in the memory setup of
training; ``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` opts out. The header says which.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import datetime
import functools
import json
import os
import pathlib
import subprocess
import sys
import threading
import time
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
# Runnable as `python bench/train_step.py` from a checkout without `pip install -e .`.
sys.path[:0] = [str(ROOT), str(HERE)]

from slicetr_jax.training import host_memory  # noqa: E402 (imports nothing heavy)

if __name__ == "__main__":
  # The step in train.py's memory setup (glibc's huge pages), before JAX allocates anything;
  # GLIBC_TUNABLES=glibc.malloc.hugetlb=0 opts out.
  host_memory.reexec_with_huge_pages()

# Importing these initializes no JAX backend: the parent process never touches the device,
# whose memory (on a GPU) its children need.
import flax  # noqa: E402
import jax  # noqa: E402
import jaxlib  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402

import _measure as m  # noqa: E402
from slicetr_jax import model as model_lib, tasks  # noqa: E402
from slicetr_jax.model import summary  # noqa: E402
from slicetr_jax.slicing import SORTS, SliceConfig, slice_frames  # noqa: E402
from slicetr_jax.training import loop, mesh as mesh_lib, recipe, state as state_lib  # noqa: E402

CONFIGS_DIR = ROOT / "configs"
PRESET_NAMES = ("tiny", "small", "paper")
MATMUL_SIZES = (2048, 4096)
STEPS_PER_EPOCH = 1000  # only shapes the learning-rate schedule, which costs the same anyway
DISC_RADIUS = 68.0  # m; inside the slicer's 70 m (3-D) radius, so every valid point is kept


# --- child: one preset, or the matmul peak ---------------------------------------------------


def _emit(result: dict[str, Any]) -> None:
  """The child's answer so far, one JSON line: a child that dies later still leaves it."""
  print(json.dumps(result), flush=True)


def _progress(label: str, text: str) -> None:
  print(f"[{label}] {text}", file=sys.stderr, flush=True)


def _device_info() -> dict[str, Any]:
  dev = jax.devices()[0]
  return {
    "platform": dev.platform,
    "device_kind": dev.device_kind,
    "device_count": jax.device_count(),
  }


def _maybe_limit_memory(args: argparse.Namespace) -> None:
  if jax.devices()[0].platform == "cpu" and args.max_rss_gb > 0:
    m.limit_address_space(args.max_rss_gb)


def child_matmul(args: argparse.Namespace) -> dict[str, Any]:
  # Not capped: two 4096² matrices are small, and a tight --max_rss_gb is for the presets.
  result = _device_info()
  result["matmul"] = {}
  for dtype in args.matmul_dtypes.split(","):
    rates = result["matmul"][dtype] = {}
    for n in MATMUL_SIZES:
      rates[str(n)] = m.matmul_rate(n, dtype)
      _progress("matmul", f"{n}×{n} {dtype}: {rates[str(n)] / 1e9:.1f} GFLOP/s")
  return result


def best_peaks(measurements: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
  """Per dtype, from :func:`child_matmul` measurements ({dtype: {n: FLOP/s}} each): the best
  rate over every measurement and size (``peak``), the lowest measurement's best (``lowest``)
  and the number of measurements (``samples``)."""
  if not measurements:
    raise ValueError("best_peaks: no matmul measurements")
  out = {}
  for dtype in measurements[0]:
    bests = [max(sample[dtype].values()) for sample in measurements]
    out[dtype] = {"peak": max(bests), "lowest": min(bests), "samples": len(bests)}
  return out


def synthetic_batch(
  rng: np.random.Generator, batch: int, max_points: int, keys: tuple[str, ...] = ("points", "valid")
) -> dict[str, np.ndarray]:
  """Padded frames of random points in a disc: 85-100 % of the rows valid, like a real scan
  padded to Nmax; range uniform in [2 m, DISC_RADIUS], so denser near the sensor. With 'pose'
  in ``keys``, poses over a town too."""
  n = rng.integers(int(0.85 * max_points), max_points + 1, size=batch)
  valid = np.arange(max_points)[None, :] < n[:, None]
  r = rng.uniform(2.0, DISC_RADIUS, (batch, max_points))
  azimuth = rng.uniform(-np.pi, np.pi, (batch, max_points))
  points = np.stack(
    [
      r * np.cos(azimuth),
      r * np.sin(azimuth),
      rng.uniform(-2.0, 3.0, (batch, max_points)),
      rng.uniform(0.0, 1.0, (batch, max_points)),
    ],
    -1,
  ).astype(np.float32)
  points[~valid] = 0.0
  out = {"points": points, "valid": valid}
  if "pose" in keys:
    # x, y over a town, z near the ground, small roll and pitch, any yaw.
    out["pose"] = np.concatenate(
      [
        rng.uniform(-300, 300, (batch, 2)),
        rng.uniform(-2, 2, (batch, 1)),
        rng.uniform(-0.05, 0.05, (batch, 2)),
        rng.uniform(-np.pi, np.pi, (batch, 1)),
      ],
      -1,
    ).astype(np.float32)
  return out


def time_forward(
  variables, slices: jax.Array, model_config, args: argparse.Namespace
) -> dict[str, float | None]:
  """XLA FLOPs and median seconds of an eval-mode forward call, at the whole batch of
  ``slices`` ('forward_*') and at its first frame ('latency_*')."""
  forward = jax.jit(functools.partial(model_lib.apply, model_config=model_config))
  out: dict[str, float | None] = {}
  for label, x in (("forward", slices), ("latency", slices[:1])):
    fn = forward.lower(variables, x).compile()
    out[f"{label}_flops_per_call"] = m.xla_flops(fn)
    out[f"{label}_s"] = m.median_call_seconds(
      lambda: jax.block_until_ready(fn(variables, x)), args.steps, args.warmup
    )
  return out


@dataclasses.dataclass
class Run:
  """One preset's train step, built by ``train.py``'s own ``loop.build``, and its inputs."""

  config: Any  # the recipe's ConfigDict
  model_config: model_lib.ModelConfig
  slice_config: SliceConfig
  tx: optax.GradientTransformation
  state: state_lib.TrainState
  host_batch: dict[str, np.ndarray]
  batch: dict[str, jax.Array]
  train_step: Any  # jitted, the state donated
  step_fn: Any  # the same step, not jitted: its arguments bound
  max_points: int


def build_run(
  name: str,
  *,
  task: str = "pretext",
  batch_size: int = 8,
  dtype: str = "float32",
  sort: str = "auto",
  max_points: int = 0,
  donate: bool = True,
  overrides: dict[str, Any] | None = None,
) -> Run:
  """The train step of preset ``name`` on a synthetic batch, from ``loop.build`` (what
  ``train.py`` runs). ``overrides`` are ModelConfig fields (``remat``, ``attention``, ...),
  applied after the recipe's; ``donate=False`` jits the step without donating the state (the
  "before" of buffer donation)."""
  config = recipe.load(f"{task}:{'tiny' if name == 'tiny' else 'paper'}", CONFIGS_DIR)
  config.model = name
  config.dtype = dtype
  config.batch_size = batch_size
  config.max_points = max_points = max_points or config.max_points
  config.slicing.sort = sort
  config.slicing.points_per_slice = model_lib.get_preset(name).points_per_slice
  job = tasks.get(task)
  rng = np.random.default_rng(0)
  host_batch = synthetic_batch(rng, batch_size, max_points, job.batch_keys)
  # train.py reads the task's statistics off the training split; here, off the batch.
  meta = job.fit_meta([dict(zip(host_batch, row)) for row in zip(*host_batch.values())], False)
  run = loop.build(
    config,
    None,
    task_meta=meta,
    donate=donate,
    steps_per_epoch=STEPS_PER_EPOCH,
    model_overrides=overrides,
  )
  batch = mesh_lib.global_batch(host_batch, run.batch_sharding, job.batch_keys)
  return Run(
    config,
    run.model_config,
    run.slice_config,
    run.tx,
    run.state,
    host_batch,
    batch,
    run.train_step,
    run.train_fn,
    max_points,
  )


def model_train_flops(run: Run, state: state_lib.TrainState) -> float | None:
  """XLA's FLOPs of ``run``'s step without rematerialization (compiled, never run): MFU
  counts the model's FLOPs, not the recomputed ones. ``state`` gives the shapes."""
  plain = functools.partial(
    run.step_fn.func,
    **{**run.step_fn.keywords, "model_config": run.model_config.replace(remat=None)},
  )
  return m.xla_flops(jax.jit(plain).lower(state, run.batch).compile())


RUN_KEYS = ("sort", "dtype", "donate")  # variant keys of the run; the rest are ModelConfig's


def parse_variant(text: str) -> dict[str, Any]:
  """'remat=block,attention=einsum' -> {'remat': 'block', 'attention': 'einsum'}; 'base' -> {}.
  Values 'none', 'true' and 'false' read as None, True and False, digits as an int
  ('num_pairs=1'). Keys are :data:`RUN_KEYS` or fields of ``ModelConfig``."""
  out: dict[str, Any] = {}
  fields = {f.name for f in dataclasses.fields(model_lib.ModelConfig)}
  for item in text.split(","):
    item = item.strip()
    if not item or item == "base":
      continue
    if "=" not in item:
      raise ValueError(f"variant {text!r}: expected key=value items, got {item!r}")
    key, value = (x.strip() for x in item.split("=", 1))
    if key not in fields and key not in RUN_KEYS:
      raise ValueError(
        f"variant {text!r}: unknown key {key!r}; expected one of "
        f"{', '.join(RUN_KEYS)} or a ModelConfig field ({', '.join(sorted(fields))})"
      )
    out[key] = (
      int(value)
      if value.isdigit()
      else {"none": None, "true": True, "false": False}.get(value.lower(), value)
    )
  return out


def variant_settings(
  args: argparse.Namespace, variant: str
) -> tuple[dict[str, Any], dict[str, Any]]:
  """(run settings: sort, dtype, donate; ModelConfig overrides) of ``variant`` over the flags."""
  overrides = parse_variant(variant)
  run = {"sort": args.sort, "dtype": args.dtype, "donate": True}
  run.update({k: overrides.pop(k) for k in RUN_KEYS if k in overrides})
  return run, overrides


def child_preset(args: argparse.Namespace, name: str) -> None:
  """Measures one preset, emitting the result after every phase; raises on failure."""
  _maybe_limit_memory(args)
  device = jax.devices()[0]
  label = name if args.variant == "base" else f"{name}, {args.variant}"
  result: dict[str, Any] = {
    "preset": name,
    "variant": args.variant,
    **_device_info(),
    "phase": "setup",
  }

  # --- Build the run as train.py does ------------------------------------------------------
  settings, overrides = variant_settings(args, args.variant)
  run = build_run(
    name,
    task=args.task,
    batch_size=args.batch,
    max_points=args.max_points,
    overrides=overrides,
    **settings,
  )
  model_config, slice_config, state, batch = (
    run.model_config,
    run.slice_config,
    run.state,
    run.batch,
  )
  train_step, max_points = run.train_step, run.max_points
  result.update(
    max_points=max_points,
    params=model_lib.param_count(model_config),
    analytic_forward_flops_per_frame=float(summary.total_flops(model_config)),
  )
  result["phase"] = "compile"  # the phase under way: a child that dies in it leaves this
  _emit(result)
  _progress(
    label,
    f"{result['params'] / 1e6:.1f} M params, Nmax={max_points}, "
    f"D={model_config.points_per_slice}; compiling the train step",
  )

  # --- Compile the train step --------------------------------------------------------------
  start = time.perf_counter()
  lowered = train_step.lower(state, batch)
  result["lower_s"] = time.perf_counter() - start
  start = time.perf_counter()
  compiled = lowered.compile()
  result["compile_s"] = time.perf_counter() - start
  result["train_flops_per_step"] = m.xla_flops(compiled)
  result["train_planned_bytes"] = m.planned_bytes(compiled)
  result["phase"] = "forward"
  _emit(result)
  planned = result["train_planned_bytes"]
  _progress(
    label,
    f"train step lowered in {result['lower_s']:.1f} s, compiled in "
    f"{result['compile_s']:.1f} s" + (f"; XLA plans {planned / m.GIB:.2f} GiB" if planned else ""),
  )

  # --- Forward only, eval mode, on pre-sliced frames ---------------------------------------
  slices = jax.block_until_ready(
    jax.jit(slice_frames, static_argnames="config")(
      batch["points"], batch["valid"], config=slice_config
    )[0]
  )
  # The state's own buffers: time them before the train step donates them.
  result.update(time_forward(state.variables, slices, model_config, args))
  result["phase"] = "train"
  _emit(result)
  _progress(
    label,
    f"forward timed: {args.batch / result['forward_s']:.1f} frames/s at batch "
    f"{args.batch}, {result['latency_s'] * 1e3:.1f} ms at batch 1",
  )

  # --- Train steps -------------------------------------------------------------------------
  box = {"state": state}
  del state
  losses_seen = []

  def one_step():
    box["state"], metrics = compiled(box["state"], batch)
    losses_seen.append(jax.block_until_ready(metrics)["loss"])

  result["step_s"] = m.median_call_seconds(one_step, args.steps, args.warmup)
  result["final_loss"] = float(losses_seen[-1])
  result["peak_bytes"], result["peak_what"] = m.peak_memory(device)
  if model_config.remat:  # compiled after the peak memory was read, so it does not count
    result["model_train_flops_per_step"] = model_train_flops(run, box["state"])
  result["phase"] = "done"
  _emit(result)
  _progress(
    label,
    f"train timed: {result['step_s'] * 1e3:.1f} ms/step, "
    f"{args.batch / result['step_s']:.1f} frames/s, loss {result['final_loss']:.3g}",
  )


# --- parent: run the children, print the table -----------------------------------------------


def run_child(
  args: argparse.Namespace, child: str, label: str, variant: str = "base"
) -> tuple[dict[str, Any] | None, int, str]:
  """(last JSON result, return code, stderr tail) of ``--_child=child`` under ``variant``.
  Progress lines of the child pass through to stderr as they come."""
  argv = [
    sys.executable,
    str(pathlib.Path(__file__).resolve()),
    f"--_child={child}",
    f"--batch={args.batch}",
    f"--steps={args.steps}",
    f"--warmup={args.warmup}",
    f"--task={args.task}",
    f"--dtype={args.dtype}",
    f"--sort={args.sort}",
    f"--variant={variant}",
    f"--matmul_dtypes={args.matmul_dtypes}",
    f"--max_points={args.max_points}",
    f"--max_rss_gb={args.max_rss_gb}",
  ]
  proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
  tail: collections.deque[str] = collections.deque(maxlen=60)

  def pump():  # a thread, so that a chatty stderr never blocks the child's stdout
    for line in proc.stderr:
      tail.append(line)
      if line.startswith(f"[{label}]"):
        sys.stderr.write(line)
        sys.stderr.flush()

  reader = threading.Thread(target=pump, daemon=True)
  reader.start()
  lines = proc.stdout.read().splitlines()
  rc = proc.wait()
  reader.join()
  result = None
  for line in reversed(lines):
    try:
      result = json.loads(line)
      break
    except json.JSONDecodeError:
      continue
  return result, rc, "".join(tail)


def failure_text(
  result: dict[str, Any] | None, rc: int, tail: str, args: argparse.Namespace, platform: str
) -> str:
  """What a failed child's row says: OOM when it ran out of memory, else the error's line."""
  phase = (result or {}).get("phase", "setup")
  where = {"train": "", "compile": " (compiling)", "forward": " (forward)"}.get(
    phase, f" ({phase})"
  )
  if m.is_oom(tail) or rc == -9:
    planned = (result or {}).get("train_planned_bytes")
    note = f"; XLA plans {planned / m.GIB:.1f} GiB" if planned else ""
    if platform == "cpu" and args.max_rss_gb > 0:
      note += f"; capped at {args.max_rss_gb:g} GiB"
    return f"OOM at batch {args.batch}{where}{note}"
  errors = [l for l in tail.splitlines() if "Error" in l or "error" in l]
  if errors:
    return m.first_line(errors[-1]) + where
  if m.last_line(tail):
    return m.last_line(tail) + where
  return (f"died of signal {-rc}" if rc < 0 else f"exit {rc}") + where


def derive(result: dict[str, Any], peak: float, batch: int) -> dict[str, Any]:
  """Per-frame FLOPs, rates and MFU from one child's raw numbers."""
  d: dict[str, Any] = {}
  fwd_analytic = result.get("analytic_forward_flops_per_frame")
  d["train_gflop_analytic"] = 3 * fwd_analytic / 1e9 if fwd_analytic else None
  d["fwd_gflop_analytic"] = fwd_analytic / 1e9 if fwd_analytic else None
  # Rematerialized rows: the model's FLOPs (the step without remat), not the hardware's.
  xla_train = result.get("model_train_flops_per_step") or result.get("train_flops_per_step")
  d["train_gflop_xla"] = xla_train / batch / 1e9 if xla_train else None
  xla_fwd = result.get("forward_flops_per_call")
  d["fwd_gflop_xla"] = xla_fwd / batch / 1e9 if xla_fwd else None
  for kind in ("train", "fwd"):
    xla = d[f"{kind}_gflop_xla"]
    d[f"{kind}_flops_source"] = "xla" if xla else "analytic"
    d[f"{kind}_gflop_used"] = xla or d[f"{kind}_gflop_analytic"]
  if result.get("step_s"):
    d["train_fps"] = batch / result["step_s"]
    if d["train_gflop_used"]:
      d["train_gflops"] = d["train_fps"] * d["train_gflop_used"]
      d["train_mfu"] = d["train_gflops"] * 1e9 / peak
  if result.get("forward_s"):
    d["fwd_fps"] = batch / result["forward_s"]
    if d["fwd_gflop_used"]:
      d["fwd_mfu"] = d["fwd_fps"] * d["fwd_gflop_used"] * 1e9 / peak
  return d


def table_row(
  name: str, result: dict[str, Any] | None, d: dict[str, Any], error: str | None
) -> str:
  r = result or {}

  def mfu(kind: str) -> str:
    value = d.get(f"{kind}_mfu")
    if value is None:
      return "—"
    return f"{100 * value:.1f} %" + ("†" if d.get(f"{kind}_flops_source") == "analytic" else "")

  def gflop(kind: str) -> str:
    xla, analytic = d.get(f"{kind}_gflop_xla"), d.get(f"{kind}_gflop_analytic")
    return f"{m.fmt(xla, '.3f')} ({m.fmt(analytic, '.3f')})"

  ms = lambda key: m.fmt(r[key] * 1e3 if r.get(key) else None, ".1f")
  compile_s = (r["lower_s"] + r["compile_s"]) if "compile_s" in r else None
  train_cells = [
    m.fmt(d.get("train_fps"), ".1f"),
    ms("step_s"),
    gflop("train"),
    m.fmt(d.get("train_gflops"), ".1f"),
    mfu("train"),
  ]
  if error and "step_s" not in r:
    train_cells = [f"**{error}**", "—", gflop("train"), "—", "—"]
  cells = [
    name,
    m.fmt(r["params"] / 1e6 if r.get("params") else None, ".1f"),
    m.fmt(r.get("max_points"), ","),
    *train_cells,
    gflop("fwd"),
    m.fmt(d.get("fwd_fps"), ".1f"),
    mfu("fwd"),
    ms("latency_s"),
    m.fmt(compile_s, ".1f"),
    m.fmt(r["peak_bytes"] / m.GIB if r.get("peak_bytes") else None, ".2f"),
    m.fmt(r["train_planned_bytes"] / m.GIB if r.get("train_planned_bytes") else None, ".2f"),
  ]
  if error and "step_s" in r:  # failed after the timing: say so, keep the numbers
    cells[0] += f" ({error})"
  return "| " + " | ".join(cells) + " |"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "--presets",
    default=",".join(PRESET_NAMES),
    help="comma-separated presets of slicetr_jax.model.PRESETS",
  )
  parser.add_argument("--batch", type=int, default=8, help="frames per train step / forward call")
  parser.add_argument("--steps", type=int, default=10, help="timed calls (median)")
  parser.add_argument("--warmup", type=int, default=2, help="untimed calls before the timed ones")
  parser.add_argument("--task", choices=("pretext", "localize"), default="pretext")
  parser.add_argument(
    "--dtype",
    choices=("float32", "bfloat16"),
    default="float32",
    help="the model's compute dtype and the matmul peak's dtype",
  )
  parser.add_argument(
    "--sort",
    default="auto",
    help="slicing sort, one of SliceConfig.sort's: "
    + "|".join(SORTS)
    + " (auto, every recipe's: the CPU kernel on the CPU, lax.sort elsewhere)",
  )
  parser.add_argument(
    "--variants",
    default="base",
    help="';'-separated variants, one row each per preset, in one run: 'base' "
    "or comma-separated key=value of sort, dtype, donate or any ModelConfig "
    "field, e.g. 'base;sort=auto;remat=block;donate=false'",
  )
  parser.add_argument("--variant", default="base", help=argparse.SUPPRESS)
  parser.add_argument("--matmul_dtypes", default="float32", help=argparse.SUPPRESS)
  parser.add_argument(
    "--max_points",
    type=int,
    default=0,
    help="Nmax; 0 takes the recipe's (16384 tiny, 131072 otherwise)",
  )
  parser.add_argument(
    "--max_rss_gb",
    type=float,
    default=round(0.8 * m.physical_memory_bytes() / m.GIB, 1),
    help="CPU: address-space cap of each child, GiB (0: none)",
  )
  parser.add_argument("--out", default=None, help="also write the table and raw numbers (JSON)")
  parser.add_argument("--_child", default=None, help=argparse.SUPPRESS)
  args = parser.parse_args()

  if args._child:
    if args._child == "matmul":
      _emit(child_matmul(args))
    else:
      child_preset(args, args._child)
    return 0

  if args.sort not in SORTS:
    parser.error(f"--sort: expected one of {', '.join(SORTS)}; got {args.sort!r}")
  presets = [p.strip() for p in args.presets.split(",") if p.strip()]
  unknown = sorted(set(presets) - set(PRESET_NAMES))
  if unknown:
    parser.error(f"--presets: unknown {unknown}; expected some of {', '.join(PRESET_NAMES)}")
  # Several variants (--variants='base;remat=block') compare changes in one run, a row each.
  variants = [v.strip() for v in args.variants.split(";") if v.strip()] or ["base"]
  try:
    settings = {v: variant_settings(args, v)[0] for v in variants}
  except ValueError as e:
    parser.error(f"--variants: {e}")
  args.matmul_dtypes = ",".join(sorted({s["dtype"] for s in settings.values()}))
  started = datetime.datetime.now(datetime.timezone.utc)

  machine, rc, tail = run_child(args, "matmul", "matmul")
  if not machine or rc:
    print(f"train_step.py: measuring the matmul peak failed: {m.last_line(tail)}", file=sys.stderr)
    return 1
  # The peak again after every row: the host's speed drifts within a run, and one measurement
  # in a slow moment would inflate every MFU. The rows use the run's best.
  measurements = [machine["matmul"]]

  raw = {}
  for name in presets:
    for variant in variants:
      label = name if variant == "base" else f"{name}, {variant}"
      result, rc, tail = run_child(args, name, label, variant)
      error = (
        None
        if rc == 0 and result and result.get("phase") == "done"
        else failure_text(result, rc, tail, args, machine["platform"])
      )
      if error:
        print(f"[{label}] failed: {error}", file=sys.stderr)
      raw[label] = {
        "result": result,
        "error": error,
        "variant": variant,
        "settings": settings[variant],
      }
      again, rc, tail = run_child(args, "matmul", "matmul")
      if again and not rc:
        measurements.append(again["matmul"])
      else:
        print(f"[matmul] after {label}: failed, not counted: {m.last_line(tail)}", file=sys.stderr)

  # Each row's MFU is against the matmul peak of its own compute dtype; the step and the
  # forward pass run data-parallel over every device of the mesh.
  best = best_peaks(measurements)
  peaks = {dtype: b["peak"] for dtype, b in best.items()}
  rows = []
  for label, entry in raw.items():
    peak = peaks[entry["settings"]["dtype"]] * machine["device_count"]
    entry["derived"] = derive(entry["result"] or {}, peak, args.batch)
    rows.append(table_row(label, entry["result"], entry["derived"], entry["error"]))

  load = os.getloadavg()
  peak_text = "; ".join(
    f"{dtype} {b['peak'] / 1e9:,.1f} (the lowest measurement's best: {b['lowest'] / 1e9:,.1f})"
    for dtype, b in best.items()
  )
  header = [
    f"# Train step ({args.task}), forward and latency per preset: batch {args.batch}, "
    f"{args.dtype}, slicing sort={args.sort} unless a row says otherwise; median of "
    f"{args.steps} after {args.warmup} warm-up",
    f"# {started:%Y-%m-%d %H:%M} UTC; {m.cpu_name()}, {os.cpu_count()} cores (load "
    f"{load[0]:.1f} at the end); {machine['device_count']} × {machine['platform']} "
    f"({machine['device_kind']}); jax {jax.__version__}, jaxlib {jaxlib.__version__}, "
    f"flax {flax.__version__}, optax {optax.__version__}; glibc huge pages {m.huge_pages()}",
    f"# matmul peak (jit jnp.dot, n×n for n in {', '.join(map(str, MATMUL_SIZES))}, best of 5 "
    f"timings each), the best of {len(measurements)} measurements, one before the rows and one "
    f"after each, GFLOP/s: {peak_text}; each row's MFU denominator is the peak of its compute dtype"
    + (f" × {machine['device_count']} devices" if machine["device_count"] > 1 else ""),
    "# GFLOP/frame: XLA's count of the compiled executable (analytic matmul count of "
    "docs/model.md; train = 3 × forward); MFU uses XLA's (†: the analytic); with remat, "
    "the model's FLOPs (the step without remat), so recomputation does not count",
    "",
    "| preset | params (M) | Nmax | train frames/s | step ms | train GFLOP/frame | "
    "train GFLOP/s | train MFU | fwd GFLOP/frame | fwd frames/s | fwd MFU | "
    "batch-1 latency ms | compile s | peak mem GiB | XLA plan GiB |",
    "| --- |" + " ---: |" * 14,
  ]
  mem_kinds = {r["result"].get("peak_what") for r in raw.values() if r["result"]} - {None}
  footer = [
    f"\nPeak memory: {', '.join(sorted(mem_kinds)) or '—'}"
    + (
      f"; children capped at {args.max_rss_gb:g} GiB of address space"
      if machine["platform"] == "cpu" and args.max_rss_gb > 0
      else ""
    )
    + ". XLA plan: arguments + outputs + temporaries of one train step (donated buffers "
    "once), exact per variant."
  ]
  text = "\n".join(header + rows + footer)
  print(text)
  if args.out:
    pathlib.Path(args.out).write_text(
      json.dumps(
        {
          "args": vars(args),
          "started": started.isoformat(),
          "machine": machine,
          "cpu": m.cpu_name(),
          "cores": os.cpu_count(),
          "matmul_peak_flops": peaks,
          "matmul_measurements": measurements,
          "versions": {
            "jax": jax.__version__,
            "jaxlib": jaxlib.__version__,
            "flax": flax.__version__,
            "optax": optax.__version__,
          },
          "presets": raw,
          "table": text,
        },
        indent=2,
      )
    )
  return 0 if all(r["error"] is None for r in raw.values()) else 1


if __name__ == "__main__":
  sys.exit(main())
