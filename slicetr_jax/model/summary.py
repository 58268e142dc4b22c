"""Per-block parameters and forward FLOPs of a model preset, and the docs/model.md table.

Everything comes from the modules themselves, so that changing a module changes the table:
one ``jax.eval_shape`` of ``init`` (nothing allocated) gives the real variables tree, whose
parameters are counted, and, through ``nn.intercept_methods``, every module call of the forward
pass that init runs, with its input and output shapes. FLOPs are an analytic count of the
matrix products (2 per multiply-add): each ``nn.Dense`` call (the 1×1 convs, the attention
projections, the dense layers) costs its input size times its output width, and each
``SliceAttention`` adds its scores and their weighted sum (QKᵀ and AV, S·S·D multiply-adds
each), the two products that are not Dense layers. Normalization, activations
and pooling are left out; ``tests/test_model.py`` checks the total against XLA's cost analysis
of the compiled forward pass.

PointLoc (``model.pointloc``) gets the same rows, one per set-abstraction layer, beside the
work of its sampling and grouping, which is not a matrix product and is counted apart
(``pointloc.grouping_flops``).

    python -m slicetr_jax.model.summary > docs/model.md
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
from typing import Any, Sequence

import flax.linen as nn
import jax
import numpy as np

from slicetr_jax.model import pointloc
from slicetr_jax.model.api import NetworkConfig, init
from slicetr_jax.model.backbone import LocalFeatureBlock, SliceTransformer
from slicetr_jax.model.config import PRESETS, ModelConfig
from slicetr_jax.model.heads import PoseLossWeights
from slicetr_jax.model.layers import SliceAttention, SliceMLP


@dataclasses.dataclass(frozen=True)
class Block:
  name: str
  shape: str  # output shape per frame
  params: int
  flops: int  # forward, per frame
  depth: int = 0  # indentation in the table


@dataclasses.dataclass(frozen=True)
class _Call:
  """One module call of the abstract forward pass (batch 1). Calls are listed as they return:
  children before their parent, siblings in call order."""

  path: tuple[str, ...]
  module: nn.Module
  output: Any  # the abstract output pytree
  macs: int  # multiply-adds of this module's own matrix products (not its children's)


def _count(tree) -> int:
  return int(sum(np.prod(x.shape, dtype=np.int64) for x in jax.tree_util.tree_leaves(tree)))


def _own_macs(module: nn.Module, args: tuple) -> int:
  if isinstance(module, nn.Dense):
    return math.prod(args[0].shape) * module.features  # (..., in) @ (in, features)
  if isinstance(module, SliceAttention):
    b, s, d = args[0].shape
    return 2 * b * s * s * d  # QKᵀ and AV over all heads; the projections are Dense calls
  return 0


@functools.lru_cache(maxsize=32)
def _trace(config: NetworkConfig) -> tuple[tuple[_Call, ...], Any]:
  """Every module call of one frame's forward pass, and the abstract params tree.

  Both come from one ``jax.eval_shape`` of ``init``, which runs the forward pass on a batch of
  one (nothing is computed or allocated). Kept per config: a trace of the paper preset takes
  about a second, and the table, the FLOP count and the parameter count each ask for it.
  """
  # The attention implementation and remat change neither shapes nor the products; the default
  # XLA path traces on any backend (cuDNN attention would not on a CPU host).
  if isinstance(config, ModelConfig):
    config = config.replace(attention=None, remat=None)
  calls: list[_Call] = []

  def record(next_fun, args, kwargs, context):
    out = next_fun(*args, **kwargs)
    if context.method_name == "__call__":
      calls.append(_Call(context.module.path, context.module, out, _own_macs(context.module, args)))
    return out

  with nn.intercept_methods(record):
    # A trace of its own: model.abstract_variables' cached shapes would record no calls.
    variables = jax.eval_shape(lambda k: init(config, k), jax.random.key(0))
  return tuple(calls), variables["params"]


def _under(calls: Sequence[_Call], path: tuple[str, ...]) -> list[_Call]:
  return [c for c in calls if c.path[: len(path)] == path]


def _instances(calls: Sequence[_Call], cls: type[nn.Module]) -> list[_Call]:
  return [c for c in calls if type(c.module) is cls]


def _shape(output: Any) -> str:
  """The per-frame output shape: the batch axis dropped; scalars (the loss weights) as ();
  of a (centers, features) pair (a set-abstraction layer), the features'."""
  leaves = jax.tree_util.tree_leaves(output)
  return "()" if all(x.ndim == 0 for x in leaves) else str(tuple(leaves[-1].shape[1:]))


# What a row's label adds to the class name.
_NOTES = {SliceAttention: "MHA", PoseLossWeights: "s_t, s_r"}


def _label(cls: type[nn.Module]) -> str:
  return f"{cls.__name__} ({_NOTES[cls]})" if cls in _NOTES else cls.__name__


def _call_label(call: _Call) -> str:
  """A row's label: the class, and what this instance is when it says (``summary_note``)."""
  note = getattr(call.module, "summary_note", None)
  return f"{type(call.module).__name__} ({note()})" if note else _label(type(call.module))


def blocks(config: NetworkConfig) -> list[Block]:
  """The table rows for one config, per frame (batch 1)."""
  calls, params = _trace(config)

  def row(call: _Call, name: str, depth: int = 0) -> Block:
    subtree = params
    for key in call.path:
      subtree = subtree.get(key, {})
    flops = 2 * sum(c.macs for c in _under(calls, call.path))
    return Block(name, _shape(call.output), _count(subtree), flops, depth)

  # Top-level rows: the backbone's blocks, then whatever the network puts beside the backbone
  # (the task head, the pose loss weights), in call order; the first of each repeated block
  # below is the first one called.
  top = [c for c in calls if len(c.path) == 2 and c.path[0] == "backbone"]
  top += [c for c in calls if len(c.path) == 1 and c.path[0] != "backbone"]
  rows = []
  for call in top:
    cls = type(call.module)
    if cls is not LocalFeatureBlock:
      rows.append(row(call, _call_label(call)))
      continue
    # The local feature block, and one of each of its repeated blocks with how often it repeats.
    inner = _under(calls, call.path)
    transformers = _instances(inner, SliceTransformer)
    attentions, mlps = _instances(inner, SliceAttention), _instances(inner, SliceMLP)
    first = _under(inner, transformers[0].path)
    per_transformer = (len(_instances(first, SliceAttention)), len(_instances(first, SliceMLP)))
    rows += [
      row(
        call,
        f"{_label(cls)} ({len(transformers)} × [{_label(SliceTransformer)}, {_label(SliceMLP)}])",
      ),
      row(
        transformers[0],
        f"{_label(SliceTransformer)} ({per_transformer[0]} MHA + "
        f"{per_transformer[1]} {_label(SliceMLP)}), each",
        1,
      ),
      row(attentions[0], f"{_label(SliceAttention)}, each of {len(attentions)}", 2),
      row(mlps[0], f"{_label(SliceMLP)}, each of {len(mlps)}", 2),
    ]
  top_rows = [r for r in rows if r.depth == 0]
  rows.append(Block("total", "", sum(r.params for r in top_rows), sum(r.flops for r in top_rows)))
  return rows


def total_flops(config: NetworkConfig) -> int:
  return blocks(config)[-1].flops


def _table(config: NetworkConfig) -> list[str]:
  out = [
    "| block | output per frame | parameters | forward GFLOP/frame |",
    "| --- | --- | ---: | ---: |",
  ]
  for b in blocks(config):
    label = ("&nbsp;&nbsp;" * 2 * b.depth) + (f"**{b.name}**" if b.name == "total" else b.name)
    out.append(f"| {label} | {b.shape} | {b.params:,} | {b.flops / 1e9:.3f} |")
  return out + [""]


def pointloc_markdown() -> list[str]:
  """The PointLoc section: a table per preset, then the interpretations."""
  out = [
    "## PointLoc (Wang et al., 2021), the Table II baseline: `configs/pointloc.py`",
    "",
    "The framework's second network (`slicetr_jax/model/pointloc.py`, task `pointloc`):",
    "a PointNet++ encoder on the raw points, a self-attention module, a group-all layer",
    "and a two-branch pose regressor, trained with the same pose loss and scored by the",
    "same reports as `localize`. The sampling and grouping (farthest-point sampling, ball",
    "query) are distance computations, not matrix products: their arithmetic, 8 FLOP per",
    "point pair, is given under each table and is not in its total.",
    "",
  ]
  for name, config in pointloc.PRESETS.items():
    sa = ", ".join(
      f"{m}/{r:g} m/{k}" for m, r, k in zip(config.centers, config.radii, config.neighbors)
    )
    out += [
      f"### PointLoc `{name}`, task `pointloc`: N={config.num_points} points; "
      f"centers/radius/K {sa}",
      "",
    ]
    out += _table(config)[:-1]
    out += [
      "",
      f"Sampling and grouping: {pointloc.grouping_flops(config) / 1e9:.3f} GFLOP/frame "
      f"beside the total.",
      "",
    ]
  out += [
    "### PointLoc: interpretations",
    "",
    "What the PointLoc paper leaves open, as `slicetr_jax/model/pointloc.py` decides it:",
    "",
  ]
  out += [f"- {text}" for text in pointloc.INTERPRETATIONS]
  return out + [""]


def markdown() -> str:
  out = [
    "# Model: blocks, parameters and forward FLOPs",
    "",
    "Generated by `python -m slicetr_jax.model.summary > docs/model.md`. Parameters are",
    "counted from the variables tree (`jax.eval_shape`); FLOPs per frame are the analytic",
    "count of the matrix products (2 per multiply-add), which `tests/test_model.py` checks",
    "against XLA's cost analysis of the compiled forward pass. BatchNorm running statistics",
    "(`batch_stats`) are not parameters and are not counted.",
    "",
  ]
  for name, preset in PRESETS.items():
    for task, head in (("pretext", "classification"), ("localize", "pose")):
      config = preset.replace(head=head)
      out += [
        f"## `{name}`, task `{task}`: S={config.num_slices}, D={config.points_per_slice}, "
        f"{config.num_heads} heads × {config.head_dim}",
        "",
      ]
      out += _table(config)
  out += pointloc_markdown()
  return "\n".join(out)


if __name__ == "__main__":
  sys.stdout.write(markdown())
