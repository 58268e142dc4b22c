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

    python -m slicetr_jax.model.summary > docs/model.md
"""

from __future__ import annotations

import dataclasses
import math
import sys
from typing import Any

import flax.linen as nn
import jax
import numpy as np

from slicetr_jax.model.backbone import LocalFeatureBlock, SliceTransformer
from slicetr_jax.model.config import PRESETS, ModelConfig
from slicetr_jax.model.heads import PoseLossWeights
from slicetr_jax.model.layers import SliceAttention, SliceMLP
from slicetr_jax.model.network import abstract_variables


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


def _trace(config: ModelConfig) -> tuple[list[_Call], Any]:
  """Every module call of one frame's forward pass, and the abstract params tree.

  Both come from one ``jax.eval_shape`` of ``init``, which runs the forward pass on a batch of
  one (nothing is computed or allocated).
  """
  # The attention implementation and remat change neither shapes nor the products; the default
  # XLA path traces on any backend (cuDNN attention would not on a CPU host).
  config = config.replace(attention=None, remat=None)
  calls: list[_Call] = []

  def record(next_fun, args, kwargs, context):
    out = next_fun(*args, **kwargs)
    if context.method_name == "__call__":
      calls.append(_Call(context.module.path, context.module, out,
                         _own_macs(context.module, args)))
    return out

  with nn.intercept_methods(record):
    variables = abstract_variables(config)  # traces init afresh (a new function every call)
  return calls, variables["params"]


def _under(calls: list[_Call], path: tuple[str, ...]) -> list[_Call]:
  return [c for c in calls if c.path[:len(path)] == path]


def _instances(calls: list[_Call], cls: type[nn.Module]) -> list[_Call]:
  return [c for c in calls if type(c.module) is cls]


def _shape(output: Any) -> str:
  """The per-frame output shape: the batch axis dropped; scalars (the loss weights) as ()."""
  leaves = jax.tree_util.tree_leaves(output)
  return "()" if all(x.ndim == 0 for x in leaves) else str(tuple(leaves[0].shape[1:]))


# What a row's label adds to the class name.
_NOTES = {SliceAttention: "MHA", PoseLossWeights: "s_t, s_r"}


def _label(cls: type[nn.Module]) -> str:
  return f"{cls.__name__} ({_NOTES[cls]})" if cls in _NOTES else cls.__name__


def blocks(config: ModelConfig) -> list[Block]:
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
      rows.append(row(call, _label(cls)))
      continue
    # The local feature block, and one of each of its repeated blocks with how often it repeats.
    inner = _under(calls, call.path)
    transformers = _instances(inner, SliceTransformer)
    attentions, mlps = _instances(inner, SliceAttention), _instances(inner, SliceMLP)
    first = _under(inner, transformers[0].path)
    per_transformer = (len(_instances(first, SliceAttention)), len(_instances(first, SliceMLP)))
    rows += [
        row(call, f"{_label(cls)} ({len(transformers)} × [{_label(SliceTransformer)}, "
                  f"{_label(SliceMLP)}])"),
        row(transformers[0], f"{_label(SliceTransformer)} ({per_transformer[0]} MHA + "
                             f"{per_transformer[1]} {_label(SliceMLP)}), each", 1),
        row(attentions[0], f"{_label(SliceAttention)}, each of {len(attentions)}", 2),
        row(mlps[0], f"{_label(SliceMLP)}, each of {len(mlps)}", 2),
    ]
  top_rows = [r for r in rows if r.depth == 0]
  rows.append(Block("total", "", sum(r.params for r in top_rows), sum(r.flops for r in top_rows)))
  return rows


def total_flops(config: ModelConfig) -> int:
  return blocks(config)[-1].flops


def markdown() -> str:
  out = ["# Model: blocks, parameters and forward FLOPs", "",
         "Generated by `python -m slicetr_jax.model.summary > docs/model.md`. Parameters are",
         "counted from the variables tree (`jax.eval_shape`); FLOPs per frame are the analytic",
         "count of the matrix products (2 per multiply-add), which `tests/test_model.py` checks",
         "against XLA's cost analysis of the compiled forward pass. BatchNorm running statistics",
         "(`batch_stats`) are not parameters and are not counted.", ""]
  for name, preset in PRESETS.items():
    for task, head in (("pretext", "classification"), ("localize", "pose")):
      config = preset.replace(head=head)
      out += [f"## `{name}`, task `{task}`: S={config.num_slices}, D={config.points_per_slice}, "
              f"{config.num_heads} heads × {config.head_dim}", "",
              "| block | output per frame | parameters | forward GFLOP/frame |",
              "| --- | --- | ---: | ---: |"]
      for b in blocks(config):
        label = ("&nbsp;&nbsp;" * 2 * b.depth) + (f"**{b.name}**" if b.name == "total" else b.name)
        out.append(f"| {label} | {b.shape} | {b.params:,} | {b.flops / 1e9:.3f} |")
      out.append("")
  return "\n".join(out)


if __name__ == "__main__":
  sys.stdout.write(markdown())
