"""The pretext train step against the same architecture in plain PyTorch (eager), interleaved in
one process, with the speed ratio per preset: what a user choosing between the two would ask.

    python bench/vs_pytorch.py [--presets=tiny,small,paper] [--rounds=5] [--steps=4]
        [--warmup=2] [--batch=8] [--steps_per_call=K] [--quick] [--json=PATH]

Needs PyTorch, which the library never does: ``pip install -e '.[bench]'``.

Both sides run one train step of the pretext task on the same pre-sliced input, a (B, S, D, 3)
batch of ``--batch`` frames with 24-class labels: forward in train mode (BatchNorm on batch
statistics, dropout on), softmax cross-entropy, backward, the global gradient norm and the
accuracy (the metrics the project's step logs), and one Adam update (lr 1e-4).

- **slicetr_jax**: ``slicetr_jax.tasks``'s cross-entropy update (the pretext step of
  ``train.py`` after its slicing and shuffle) on a ``TrainState`` from ``model.init``, which
  calls ``model.apply``; jitted with the state donated and ``loop.train_step_compiler_options``,
  as ``train.py`` jits it. Its optimizer is ``training.optim.make_optimizer`` (plain Adam
  without clipping or decay).
- **slicetr_jax, K a call**: the same step, K of them in one jitted call
  (``loop.scan_steps`` over K batches, here the same one), as ``train.py`` runs its
  ``steps_per_call``: K is the pretext recipe's (5 for tiny, 10 for the others;
  ``--steps_per_call`` sets another). Each call's time over K is a step's; a round runs about
  ``--steps`` steps of it, at least one call, after one untimed step of the one-step program
  (the first step after another side is slow; the one-step side's median leaves it out). The
  table's last two columns.
- **PyTorch**: :class:`TorchSliceTransformer` below, the network of ``slicetr_jax/model`` layer
  for layer in ``torch.nn`` idioms: the 1×1 convs with slices as channels are ``Conv1d`` /
  ``Conv2d`` (the paper's), attention is ``F.scaled_dot_product_attention``, BatchNorm and
  LayerNorm are torch's; ``torch.optim.Adam`` (``--torch_adam``: its default for-loop, or
  ``foreach`` / ``fused``); ``--torch_pointwise=matmul`` runs the 1×1 convs as batched matmuls
  of the same weights instead of oneDNN convolutions. ``torch.set_num_threads(--threads)``, 2
  by default (this machine's cores). It starts from the JAX side's initial weights (:func:`load_jax_params`), so both
  train the same network from the same point.

The parameter counts of both sides are printed and must agree. The table also gives each step's
**floor**: XLA's FLOP count of the JAX step over this machine's float32 matmul peak, the best
of a jitted ``jnp.dot`` and ``torch.mm`` of (n, n) matrices (n = 2048), measured after every
round of the run and taken at its best: the host's speed drifts within a run, and a peak
measured once, in a slow moment, would put the floor above what the steps reached. No
implementation of the same FLOPs on the same cores runs faster than the floor (the peak is the
one operation the hardware does best), so ``PyTorch ms / floor`` bounds the ratio
that any faster JAX step could reach without fewer FLOPs. The tenth column is the project's
target ratio for the preset (docs/performance.md, "The targets") and the MFU at which the JAX
step would reach it in this run: ``floor × target / PyTorch ms``. Timing: per round, ``--steps``
steps of each side in turn, the order of the sides reversed from one round to the next, so
that a drift of the machine's speed hits them alike; each call is synchronized (JAX's
``block_until_ready``, torch's ``.item()``). The table gives the median and the range of the
per-step times over all rounds, and the ratio torch / jax (above 1: slicetr_jax is faster).
Progress goes to stderr, the table to stdout.

Measure on a quiet machine: under load (more runnable threads than cores) torch's OpenMP
threads wait on each other at every operation, and its step slows several times more than
XLA's, which inflates the ratio. The header gives the load before and after and the cores
busy in the second before the run (``/proc/stat``), and says so when the machine was busy. A
host's load on a virtual machine shows in neither: compare runs of one hour.

Both sides run in the memory setup ``train.py`` gives itself: the script re-executes itself with
glibc's huge-page tunable (``slicetr_jax/training/host_memory.py``), which one process's two
sides share. ``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` times both without it; the header says
which. A side that runs after the other may take a few slow steps while the kernel finds
huge pages again: the medians are over 20 steps a side by default.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import statistics
import sys
import functools
import time
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent
sys.path[:0] = [str(HERE.parent), str(HERE)]

from slicetr_jax.training import host_memory  # noqa: E402 (imports nothing heavy)

if __name__ == "__main__":
  # The step in train.py's memory setup (glibc's huge pages), before JAX allocates anything;
  # GLIBC_TUNABLES=glibc.malloc.hugetlb=0 opts out.
  host_memory.reexec_with_huge_pages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import _measure as m  # noqa: E402
from slicetr_jax import model as model_lib, tasks  # noqa: E402
from slicetr_jax.training import loop, optim, recipe, state as state_lib  # noqa: E402

try:
  import torch
  import torch.nn.functional as F
  from torch import nn
except ImportError:  # the module still imports, so that --help and the missing-torch line work
  torch = None

PRESET_NAMES = ("tiny", "small", "paper")
LEARNING_RATE = 1e-4
TORCH_MISSING = (
  "vs_pytorch.py needs PyTorch, which is in the optional [bench] extra: "
  "pip install -e '.[bench]' (or pip install torch)"
)


# --- the PyTorch network ---------------------------------------------------------------------
# Module names mirror the flax tree (slicetr_jax/model), so that load_jax_params maps every
# parameter by its path alone.

# How ConvStack runs its 1×1 convs: torch's Conv1d / Conv2d (False), or the same weights as a
# batched matmul (True), which skips oneDNN's convolution primitives (--torch_pointwise).
POINTWISE = {"matmul": False}

if torch is not None:

  class ConvStack(nn.Module):
    """1×1 convs (conv{i}) with BatchNorm (bn{i}) + ReLU after each but optionally the last;
    channels first, (B, C, L) or (B, C, H, W) with ``dims`` 1 or 2."""

    def __init__(self, c_in: int, widths, linear_last: bool = False, dims: int = 1):
      super().__init__()
      self.matmul = POINTWISE["matmul"]
      conv, norm = (nn.Conv1d, nn.BatchNorm1d) if dims == 1 else (nn.Conv2d, nn.BatchNorm2d)
      self.n = len(widths)
      self.linear_last = linear_last
      for i, width in enumerate(widths):
        self.add_module(f"conv{i}", conv(c_in, width, 1))
        if not (linear_last and i == self.n - 1):
          self.add_module(f"bn{i}", norm(width))
        c_in = width

    def forward(self, x):
      for i in range(self.n):
        conv = getattr(self, f"conv{i}")
        if self.matmul:  # the same map as one batched matmul over the flattened positions
          y = torch.matmul(conv.weight.flatten(1), x.flatten(2)) + conv.bias[:, None]
          x = y.view(x.shape[0], -1, *x.shape[2:])
        else:
          x = conv(x)
        if not (self.linear_last and i == self.n - 1):
          x = F.relu(getattr(self, f"bn{i}")(x))
      return x

  class SliceMLP(nn.Module):
    """Conv1d S→64→64→128→128→128→S over the D positions. (B, S, D) -> (B, S, D)."""

    def __init__(self, s: int):
      super().__init__()
      self.convs = ConvStack(s, (64, 64, 128, 128, 128, s), linear_last=True)

    def forward(self, x):
      return self.convs(x)

  class SliceAttention(nn.Module):
    """Pre-LayerNorm multi-head self-attention over the S tokens. (B, S, D) -> (B, S, D)."""

    def __init__(self, d: int, heads: int):
      super().__init__()
      self.heads = heads
      self.norm = nn.LayerNorm(d, eps=1e-5)
      self.query, self.key, self.value, self.out = (nn.Linear(d, d) for _ in range(4))

    def forward(self, x):
      b, s, d = x.shape
      h = self.norm(x)
      split = lambda t: t.view(b, s, self.heads, d // self.heads).transpose(1, 2)
      q, k, v = split(self.query(h)), split(self.key(h)), split(self.value(h))
      o = F.scaled_dot_product_attention(q, k, v)  # (B, heads, S, head_dim)
      return self.out(o.transpose(1, 2).reshape(b, s, d))

  class SliceTransformer(nn.Module):
    """x = x + MHA_1(x); then x = x + MHA_i(MLP_{i-1}(x)) for i = 2, 3, 4."""

    def __init__(self, s: int, d: int, heads: int):
      super().__init__()
      for i in range(1, 5):
        self.add_module(f"mha{i}", SliceAttention(d, heads))
      for i in range(1, 4):
        self.add_module(f"mlp{i}", SliceMLP(s))

    def forward(self, x):
      x = x + self.mha1(x)
      for i in range(2, 5):
        x = x + getattr(self, f"mha{i}")(getattr(self, f"mlp{i - 1}")(x))
      return x

  class LocalFeatures(nn.Module):
    """Three (Slice Transformer, MLP) pairs: h = h + MLP_p(ST_p(h))."""

    def __init__(self, s: int, d: int, heads: int, pairs: int = 3):
      super().__init__()
      self.pairs = pairs
      for p in range(1, pairs + 1):
        self.add_module(f"transformer{p}", SliceTransformer(s, d, heads))
        self.add_module(f"mlp{p}", SliceMLP(s))

    def forward(self, h):
      for p in range(1, self.pairs + 1):
        h = h + getattr(self, f"mlp{p}")(getattr(self, f"transformer{p}")(h))
      return h

  class InputEmbedding(nn.Module):
    """Slices (B, S, D, 3), slices as channels over the D×3 grid: Conv2d 1×1 S→64→128, a 1×3
    valid Conv2d 128→128 that collapses xyz, Conv1d 128→128→128→64→S. (B, S, D)."""

    def __init__(self, s: int):
      super().__init__()
      self.conv2d_1x1 = ConvStack(s, (64, 128), dims=2)
      self.conv2d_1x3 = nn.Conv2d(128, 128, (1, 3))
      self.bn_1x3 = nn.BatchNorm1d(128)
      self.conv1d = ConvStack(128, (128, 128, 64, s), linear_last=True)

    def forward(self, slices):
      x = self.conv2d_1x3(self.conv2d_1x1(slices)).squeeze(-1)  # (B, 128, D)
      return self.conv1d(F.relu(self.bn_1x3(x)))

  class Backbone(nn.Module):
    def __init__(self, s: int, d: int, heads: int):
      super().__init__()
      self.input_embedding = InputEmbedding(s)
      self.positional_embedding = nn.Module()
      self.positional_embedding.embedding = nn.Parameter(0.02 * torch.randn(s, d))
      self.local_features = LocalFeatures(s, d, heads)

    def forward(self, slices):
      x = self.input_embedding(slices) + self.positional_embedding.embedding
      return self.local_features(x)

  class ClassificationHead(nn.Module):
    """Conv1d S→64→128→256→512→1024 with BN + ReLU, max over D, Linear 512 + BN + ReLU +
    Dropout, Linear num_classes."""

    def __init__(self, s: int, num_classes: int, dropout: float):
      super().__init__()
      self.convs = ConvStack(s, (64, 128, 256, 512, 1024))
      self.fc1 = nn.Linear(1024, 512)
      self.bn_fc1 = nn.BatchNorm1d(512)
      self.dropout = nn.Dropout(dropout)
      self.fc2 = nn.Linear(512, num_classes)

    def forward(self, features):
      x = self.convs(features).amax(dim=-1)  # (B, 1024)
      return self.fc2(self.dropout(F.relu(self.bn_fc1(self.fc1(x)))))

  class TorchSliceTransformer(nn.Module):
    """The pretext network of ``slicetr_jax.model`` for ``config`` (classification head).
    Slices (B, S, D, 3) to logits (B, num_classes)."""

    def __init__(self, config: model_lib.ModelConfig):
      super().__init__()
      s, d = config.num_slices, config.points_per_slice
      self.backbone = Backbone(s, d, config.num_heads)
      self.classification_head = ClassificationHead(s, config.num_classes, config.dropout_rate)

    def forward(self, slices):
      return self.classification_head(self.backbone(slices))


def torch_param_count(config: model_lib.ModelConfig) -> int:
  """Parameters of the PyTorch network, built on the meta device: nothing is allocated."""
  with torch.device("meta"):
    net = TorchSliceTransformer(config)
  return sum(p.numel() for p in net.parameters())


def load_jax_params(net: "nn.Module", params: Any) -> None:
  """Copies the flax ``params`` into ``net`` in place, by path: a Dense kernel (in, out) is a
  Linear / 1×1 conv weight (out, in[, 1, 1]); the 1×3 conv's kernel (3·128, out), flattened
  (xyz, channel), is the Conv2d weight (out, channel, 1, xyz); scales are weights."""
  flat = {
    "/".join(str(k.key) for k in path): np.asarray(leaf)
    for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
  }
  named = dict(net.named_parameters())
  if len(flat) != len(named):
    raise ValueError(f"{len(flat)} flax parameters against {len(named)} torch ones")
  rename = {"kernel": "weight", "scale": "weight", "bias": "bias", "embedding": "embedding"}
  with torch.no_grad():
    for path, value in flat.items():
      *where, leaf = path.split("/")
      target = named[".".join(where + [rename[leaf]])]
      if leaf == "kernel" and where[-1] == "conv2d_1x3":
        value = value.reshape(3, -1, value.shape[-1]).transpose(2, 1, 0)[:, :, None, :]
      elif leaf == "kernel":
        value = value.T.reshape(target.shape)
      if tuple(value.shape) != tuple(target.shape):
        raise ValueError(f"{path}: flax {value.shape} against torch {tuple(target.shape)}")
      target.copy_(torch.from_numpy(np.array(value)))  # a writable copy


# --- the two steps ---------------------------------------------------------------------------


def inputs(
  config: model_lib.ModelConfig, batch: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
  """Pre-sliced frames (B, S, D, 3) and pretext labels (B,), the same for both sides."""
  rng = np.random.default_rng(seed)
  shape = (batch, config.num_slices, config.points_per_slice, 3)
  return (
    rng.normal(size=shape).astype(np.float32),
    rng.integers(0, config.num_classes, size=batch).astype(np.int32),
  )


def jax_side(
  config: model_lib.ModelConfig, slices: np.ndarray, labels: np.ndarray, steps_per_call: int
):
  """(step(), steps(), initial params, compiled step): the project's cross-entropy update,
  jitted with the state donated. ``step()`` runs one and blocks on its metrics; ``steps()``
  runs ``steps_per_call`` in one call (``loop.scan_steps``, as ``train.py`` does) on the same
  state and batch and blocks on theirs."""
  tx = optim.make_optimizer({"learning_rate": LEARNING_RATE}, 1)
  init_key, state_key = jax.random.split(jax.random.key(0))
  variables = model_lib.init(config, init_key)
  params = variables["params"]
  state = state_lib.TrainState(
    step=jnp.zeros((), jnp.int32),
    params=params,
    batch_stats=variables["batch_stats"],
    opt_state=tx.init(params),
    rng=jax.random.key_data(state_key),
  )
  host_params = jax.tree_util.tree_map(np.asarray, params)  # before the step donates them

  def train_step(state, batch):
    # Pretext.train_step without the slicing and the quadrant shuffle: the input is given.
    key, k_drop = jax.random.split(jax.random.wrap_key_data(state.rng))
    return tasks._cross_entropy_update(
      state, tx, batch["slices"], batch["labels"], config, k_drop, key
    )

  batch = {"slices": jnp.asarray(slices), "labels": jnp.asarray(labels)}
  jit = functools.partial(
    jax.jit, donate_argnums=0, compiler_options=loop.train_step_compiler_options()
  )
  compiled = jit(train_step).lower(state, batch).compile()
  batches = (batch,) * steps_per_call
  scanned = jit(functools.partial(loop.scan_steps, train_step)).lower(state, batches).compile()
  box = {"state": state}

  def step():
    box["state"], metrics = compiled(box["state"], batch)
    return float(jax.block_until_ready(metrics)["loss"])

  def steps():
    box["state"], metrics = scanned(box["state"], batches)
    return float(jax.block_until_ready(metrics)["loss"][-1])

  return step, steps, host_params, compiled


def torch_side(
  config: model_lib.ModelConfig, slices: np.ndarray, labels: np.ndarray, params: Any, adam: str
):
  """(step(), net): the PyTorch network from the JAX side's initial ``params``, one train step
  per ``step()``, returning the loss (``.item()`` synchronizes)."""
  net = TorchSliceTransformer(config)
  load_jax_params(net, params)
  net.train()
  kwargs = {"foreach": adam == "foreach", "fused": adam == "fused" or None}
  opt = torch.optim.Adam(net.parameters(), lr=LEARNING_RATE, **kwargs)
  x, y = torch.from_numpy(slices), torch.from_numpy(labels).long()
  weights = list(net.parameters())

  def step():
    opt.zero_grad(set_to_none=True)
    logits = net(x)
    loss = F.cross_entropy(logits, y)
    loss.backward()
    # The metrics the JAX step returns: the global gradient norm and the accuracy.
    grad_norm = torch.linalg.vector_norm(torch.stack([w.grad.norm() for w in weights]))
    accuracy = (logits.argmax(-1) == y).float().mean()
    opt.step()
    grad_norm.item(), accuracy.item()
    return loss.item()

  return step, net


# --- the run ---------------------------------------------------------------------------------

PEAK_SIZE = 2048  # the (n, n) matmul of the peak: n = 2048 and 4096 agree within 1% on CPUs
TARGET_RATIOS = {"tiny": 2.0, "small": 2.0, "paper": 1.6}  # docs/performance.md, "The targets"


SCANNED = "slicetr_jax, K a call"  # the side that runs train.py's steps_per_call steps a call


def steps_per_call(preset: str) -> int:
  """The pretext recipe's steps a call for a preset: the tiny variant's for tiny, else the
  paper variant's (``configs/pretext.py``)."""
  return recipe.base("pretext", "tiny" if preset == "tiny" else "paper").steps_per_call


def torch_matmul_rate(n: int, reps: int = 5) -> float:
  """Best FLOP/s of torch.mm of two (n, n) float32 matrices, 2n³ FLOPs each, timed as
  ``_measure.matmul_rate`` times XLA's (torch's CPU products return when done)."""
  g = torch.Generator().manual_seed(n)
  a, b = torch.randn(n, n, generator=g), torch.randn(n, n, generator=g)
  return 2 * n**3 / m.best_seconds_per_call(lambda: torch.mm(a, b), lambda out: out, reps)


def matmul_peaks() -> dict[str, float]:
  """This machine's float32 matmul FLOP/s in each library, and the better of the two."""
  rates = {
    "slicetr_jax": m.matmul_rate(PEAK_SIZE, "float32"),
    "torch": torch_matmul_rate(PEAK_SIZE),
  }
  return {**rates, "peak": max(rates.values())}


def best_peaks(samples: list[dict[str, float]]) -> dict[str, float]:
  """The run's peaks from :func:`matmul_peaks` samples: each library's best, the better of the
  two (``peak``), the number of samples and the lowest sample's ``peak``."""
  if not samples:
    raise ValueError("best_peaks: no matmul_peaks() samples")
  best = {k: max(s[k] for s in samples) for k in ("slicetr_jax", "torch")}
  return {
    **best,
    "peak": max(best.values()),
    "samples": len(samples),
    "lowest": min(s["peak"] for s in samples),
  }


def with_floor(result: dict[str, Any], peak: float, target: float | None = None) -> dict[str, Any]:
  """``result`` plus its floor (XLA's FLOPs at ``peak`` FLOP/s), the ratio the floor bounds and,
  for a ``target`` ratio, the MFU a JAX step would need to reach it against this PyTorch time."""
  flops = result["xla_flops_per_step"]
  if not flops:
    return result
  floor = flops / peak
  torch_s = result["torch"]["median_s"]
  sides = ("slicetr_jax", "torch")
  out = {
    **result,
    "floor_s": floor,
    "ratio_bound": torch_s / floor,
    "mfu": {k: flops / result[k]["median_s"] / peak for k in sides},
    **({"target": target, "target_mfu": floor * target / torch_s} if target else {}),
  }
  peaks = [sample["peak"] for sample in result.get("peak_samples", [])]
  if peaks:
    # Each round's steps against the peak measured right after them: the MFU of the moment.
    n = len(result["slicetr_jax"]["times_s"]) // len(peaks)  # steps a side a round
    out["mfu_per_round"] = {
      k: statistics.median(
        flops / statistics.median(result[k]["times_s"][r * n : (r + 1) * n]) / p
        for r, p in enumerate(peaks)
      )
      for k in sides
    }
  return out


def measure(name: str, args: argparse.Namespace) -> dict[str, Any]:
  """One preset's interleaved rounds, with a :func:`matmul_peaks` sample after every round
  (``peak_samples``)."""
  config = model_lib.get_preset(name)
  slices, labels = inputs(config, args.batch)
  jax_params, torch_params = model_lib.param_count(config), torch_param_count(config)
  print(
    f"[{name}] parameters: slicetr_jax {jax_params:,}, PyTorch {torch_params:,}",
    file=sys.stderr,
    flush=True,
  )
  if jax_params != torch_params:
    raise RuntimeError(
      f"{name}: parameter counts differ ({jax_params:,} against "
      f"{torch_params:,}): the two networks are not the same architecture"
    )
  per_call = args.steps_per_call or steps_per_call(name)
  start = time.perf_counter()
  jax_step, jax_steps, host_params, compiled = jax_side(config, slices, labels, per_call)
  compile_s = time.perf_counter() - start
  torch_step, _ = torch_side(config, slices, labels, host_params, args.torch_adam)
  del host_params
  sides = {"slicetr_jax": jax_step, SCANNED: jax_steps, "torch": torch_step}
  # Steps a call of each side; a round runs about --steps steps of each, at least one call.
  size = {k: per_call if k == SCANNED else 1 for k in sides}
  calls = lambda k, steps: max(1, round(steps / size[k]))
  times = {k: [] for k in sides}
  losses = {k: [] for k in sides}
  for k, step in sides.items():
    for _ in range(calls(k, args.warmup)):
      losses[k].append(step())
  print(
    f"[{name}] compiled in {compile_s:.1f} s; first losses: jax {losses['slicetr_jax'][0]:.4f}"
    f", torch {losses['torch'][0]:.4f}",
    file=sys.stderr,
    flush=True,
  )
  order = list(sides)
  peak_samples = []
  for r in range(args.rounds):
    for k in order if r % 2 == 0 else order[::-1]:
      if k == SCANNED:
        # The first step after another side is slow (the huge pages found again), and the
        # one-step side's median leaves it out: here it would be one of K steps of a call.
        jax_step()
      for _ in range(calls(k, args.steps)):
        t0 = time.perf_counter()
        losses[k].append(sides[k]())
        times[k].append((time.perf_counter() - t0) / size[k])  # seconds a step
    peak_samples.append(matmul_peaks())
    print(
      f"[{name}] round {r + 1}/{args.rounds}: "
      + ", ".join(f"{k} {statistics.median(v) * 1e3:.1f} ms" for k, v in times.items())
      + f"; matmul peak {peak_samples[-1]['peak'] / 1e9:.1f} GFLOP/s",
      file=sys.stderr,
      flush=True,
    )
  summary = {
    k: {"median_s": statistics.median(v), "min_s": min(v), "max_s": max(v), "times_s": v}
    for k, v in times.items()
  }
  return {
    "params": jax_params,
    "torch_params": torch_params,
    "steps_per_call": per_call,
    "peak_samples": peak_samples,
    "compile_s": compile_s,
    "xla_flops_per_step": m.xla_flops(compiled),
    "losses": losses,
    **summary,
    "ratio": summary["torch"]["median_s"] / summary["slicetr_jax"]["median_s"],
    "ratio_scanned": summary["torch"]["median_s"] / summary[SCANNED]["median_s"],
  }


def table(
  results: dict[str, dict[str, Any]],
  args: argparse.Namespace,
  load_before: float,
  peaks: dict[str, float],
  others_before: float | None = None,
) -> str:
  load_after, cores = os.getloadavg()[0], os.cpu_count() or 1
  # This run's own threads add about `cores` to the load after it, none to the load before.
  # What else ran in the second before the run, where it could be read, says more than the
  # load average before it, which still counts a benchmark that ended a minute ago.
  busy_before = others_before > 0.5 if others_before is not None else load_before > 0.5 * cores
  busy = busy_before or load_after > 1.5 * cores
  cell = lambda r: f"{r['median_s'] * 1e3:.1f} ({r['min_s'] * 1e3:.1f}–{r['max_s'] * 1e3:.1f})"
  pair = lambda d: f"{d['slicetr_jax']:.0%} / {d['torch']:.0%}"
  mfu = lambda r: (
    pair(r["mfu"]) + (f" ({pair(r['mfu_per_round'])})" if "mfu_per_round" in r else "")
  )
  lines = [
    f"# Pretext train step (forward + backward + Adam), batch {args.batch}, pre-sliced input: "
    f"{args.rounds} interleaved rounds × {args.steps} steps per side after {args.warmup} "
    "warm-up; ms per step, median (min–max)",
    f"# {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC; {m.cpu_name()}, "
    f"{os.cpu_count()} cores (load {load_before:.1f} before, {load_after:.1f} after"
    + (
      f"; {others_before:.1f} cores busy in the second before" if others_before is not None else ""
    )
    + "); jax "
    f"{jax.__version__}, torch {torch.__version__} ({args.threads} threads, Adam "
    f"{args.torch_adam}, 1×1 convs as {args.torch_pointwise}); glibc huge pages "
    f"{m.huge_pages()} (both sides)",
    *(
      [
        f"# BUSY MACHINE (load {load_before:.1f} before, {load_after:.1f} after, on {cores} "
        "cores): torch's OpenMP threads suffer more from contention than XLA's, so the ratio "
        "is inflated"
      ]
      if busy
      else []
    ),
    f"# float32 matmul peak ({PEAK_SIZE}×{PEAK_SIZE}), the best of {peaks['samples']} "
    f"measurements, one after every round (the lowest: {peaks['lowest'] / 1e9:.1f}): "
    f"slicetr_jax (XLA) {peaks['slicetr_jax'] / 1e9:.1f}, torch {peaks['torch'] / 1e9:.1f} "
    "GFLOP/s. Floor: XLA's "
    "FLOPs of the step at the better peak; bound: PyTorch ms / floor, the most any JAX step "
    "of these FLOPs could reach; MFU: each side's FLOP/s over that peak, and in parentheses "
    "the median over rounds of each round's steps against the peak measured right after them; "
    "target: the "
    "project's ratio target and the MFU at which the JAX step would reach it (floor × target / "
    "PyTorch ms)",
    "",
    "| preset | params | slicetr_jax ms | PyTorch ms | speed ratio (torch / jax) | GFLOP/step | "
    "MFU jax / torch (per round) | floor ms | ratio bound | target: the jax MFU it needs | "
    "K steps a call, as train.py: slicetr_jax ms | ratio |",
    "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
  ]
  for name, r in results.items():
    floor = (
      (
        f"{r['xla_flops_per_step'] / 1e9:.2f} | {mfu(r)} | {r['floor_s'] * 1e3:.1f} | "
        f"{r['ratio_bound']:.2f}×"
      )
      if "floor_s" in r
      else "n/a | n/a | n/a | n/a"
    )
    need = f"{r['target']:.1f}×: {r['target_mfu']:.0%}" if "target" in r else "n/a"
    lines.append(
      f"| {name} | {r['params']:,} | {cell(r['slicetr_jax'])} | {cell(r['torch'])} | "
      f"{r['ratio']:.2f}× | {floor} | {need} | K = {r['steps_per_call']}: "
      f"{cell(r[SCANNED])} | {r['ratio_scanned']:.2f}× |"
    )
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument(
    "--presets",
    default="tiny,small,paper",
    help="comma-separated presets of slicetr_jax.model.PRESETS",
  )
  parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds")
  parser.add_argument("--steps", type=int, default=4, help="timed steps per side per round")
  parser.add_argument("--warmup", type=int, default=2, help="untimed steps per side first")
  parser.add_argument("--batch", type=int, default=8)
  parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
  parser.add_argument(
    "--torch_adam",
    default="default",
    choices=("default", "foreach", "fused"),
    help="torch.optim.Adam's implementation (default: its CPU for-loop)",
  )
  parser.add_argument(
    "--torch_pointwise",
    default="conv",
    choices=("conv", "matmul"),
    help="the 1×1 convs as torch's Conv1d / Conv2d, or as batched matmuls",
  )
  parser.add_argument(
    "--quick",
    action="store_true",
    help="tiny only, 2 rounds of 1 step after 1 warm-up: a smoke test",
  )
  parser.add_argument(
    "--steps_per_call",
    type=int,
    default=0,
    help="steps a call of the scanned JAX side (0: the pretext recipe's, as train.py runs)",
  )
  parser.add_argument("--json", default=None, help="also write the raw numbers here")
  args = parser.parse_args(argv)
  if torch is None:
    print(TORCH_MISSING, file=sys.stderr)
    return 2
  if args.quick:
    args.presets, args.rounds, args.steps, args.warmup = "tiny", 2, 1, 1
  presets = [p.strip() for p in args.presets.split(",") if p.strip()]
  unknown = sorted(set(presets) - set(PRESET_NAMES))
  if unknown:
    parser.error(f"--presets: unknown {unknown}; expected some of {', '.join(PRESET_NAMES)}")
  torch.set_num_threads(args.threads)
  POINTWISE["matmul"] = args.torch_pointwise == "matmul"
  load_before, others_before = os.getloadavg()[0], m.busy_cores()
  results = {name: measure(name, args) for name in presets}
  peaks = best_peaks([sample for r in results.values() for sample in r["peak_samples"]])
  results = {
    name: with_floor(r, peaks["peak"], TARGET_RATIOS.get(name)) for name, r in results.items()
  }
  text = table(results, args, load_before, peaks, others_before)
  print(text)
  if args.json:
    pathlib.Path(args.json).write_text(
      json.dumps(
        {
          "args": vars(args),
          "cpu": m.cpu_name(),
          "cores": os.cpu_count(),
          "versions": {"jax": jax.__version__, "torch": torch.__version__},
          "matmul_peaks": peaks,
          "presets": results,
          "table": text,
        },
        indent=2,
      )
    )
  return 0


if __name__ == "__main__":
  sys.exit(main())
