"""The fields every recipe in ``configs/`` shares, with their defaults. Each recipe file starts
from :func:`base` and sets what is its own (DESIGN.md, "Training recipes").
"""

from __future__ import annotations

import importlib.util
import json
import pathlib
from typing import Any, Mapping

import ml_collections

from slicetr_jax.training import mesh

VARIANTS = ("paper", "tiny")


def check_variant(recipe: str, arg: str | None) -> str:
  """The variant named by ``--config=<recipe>:<arg>``; 'paper' when none is given."""
  variant = arg or "paper"
  if variant not in VARIANTS:
    raise ValueError(
      f"configs/{recipe}.py: unknown variant {variant!r}; expected one of "
      f"{', '.join(map(repr, VARIANTS))}"
    )
  return variant


def base(task: str, variant: str) -> ml_collections.ConfigDict:
  """The shared fields. ``variant`` 'tiny' is the CPU quickstart, 'paper' the published recipe."""
  tiny = variant == "tiny"
  placeholder = ml_collections.config_dict.placeholder
  c = ml_collections.ConfigDict()
  c.task = task
  c.variant = variant
  c.seed = 0

  # Data: a TFDS name ("builder/config"); data_dir None is TFDS's default (~/tensorflow_datasets).
  c.dataset = "synthetic_town/tiny" if tiny else "synthetic_town/default"
  c.data_dir = placeholder(str)
  # Real datasets: the folder holding the user's download (read once, when first prepared),
  # and what to do with bad input there: 'strict' stops at the first bad file, 'skip' leaves
  # it out and counts it (slicetr_jax/data/real/bad_input.py).
  c.manual_dir = placeholder(str)
  c.bad_input = "strict"
  c.train_split = "train"
  c.eval_split = "test"
  c.max_points = 16384 if tiny else 131072  # Nmax: every example is padded/subsampled to it
  # Batches read, padded and put on the device on a thread this many steps ahead (0: off).
  c.prefetch = 2

  # Slicing geometry (slicetr_jax.slicing.SliceConfig); D must equal the model preset's.
  # sort 'auto' sorts with the package's kernel on CPU (where it was not built: NumPy on the
  # host for large frames, lax.sort for small ones), with lax.sort elsewhere; 'xla' always
  # lax.sort. The slices are the same bits either way. Inside the tiny train step on the CPU
  # the kernel is 5-6% faster than lax.sort at batch 8 (docs/performance.md, 2026-12-24).
  c.slicing = ml_collections.ConfigDict(
    dict(
      num_slices=36,
      width=30.0,
      stride=10.0,
      max_radius=70.0,
      min_radius=0.0,
      points_per_slice=64 if tiny else 2048,
      sort="auto",
    )
  )

  # Model: a preset of slicetr_jax.model.PRESETS; dtype 'bfloat16' on GPU/TPU; attention
  # None (JAX picks), 'xla', 'cudnn' or 'einsum'; remat None, 'blocks' or 'dots' trades
  # compute for activation memory (docs/performance.md); fused_bn False runs flax's BatchNorm
  # then ReLU, the same math in more ops (it rounds as the code before the fused op did).
  c.model = "tiny" if tiny else "paper"
  # (Slice Transformer, MLP) pairs of the local feature block: the paper's 3. One pair is a
  # shallower network of the same blocks that compiles in about half the time (docs/training.md).
  c.num_pairs = 3
  c.dtype = "float32"
  c.attention = placeholder(str)
  c.remat = placeholder(str)
  c.fused_bn = True
  # A pretext --workdir: its backbone initializes this run; the heads start fresh.
  c.init_from = placeholder(str)

  # Adam; weight_decay is L2 added to the gradient (torch's Adam); the learning rate is
  # multiplied by decay_rate once per epoch; clip_norm clips the global gradient norm first
  # (not in the paper: it speeds up the tiny CPU runs, docs/training.md).
  c.optimizer = ml_collections.ConfigDict(
    dict(
      name="adam",
      learning_rate=1e-3,
      b1=0.9,
      b2=0.999,
      weight_decay=0.0,
      decay_rate=1.0,
      clip_norm=1.0 if tiny else placeholder(float),
    )
  )
  # What the network reads of each sliced point (an interpretation; docs/results.md):
  # 'xyz' (rotated Cartesian) or 'spherical' (azimuth, elevation, range), divided by scale (m).
  c.input = ml_collections.ConfigDict(dict(channels="xyz", scale=1.0))
  c.batch_size = 8  # global, over all processes
  c.eval_batch_size = 8
  c.num_epochs = 100
  c.num_steps = placeholder(int)  # a step budget; overrides num_epochs when set

  # Mesh: data × model devices; -1 takes every device left. rules: logical axis -> mesh axis
  # (slicetr_jax/training/mesh.py); mesh.FSDP_RULES also splits the parameters over data.
  c.mesh = ml_collections.ConfigDict(dict(data=-1, model=1, rules=mesh.DEFAULT_RULES))

  c.log_every = 5 if tiny else 100
  # Train steps per jitted call (one program scanning K batches): fewer dispatches of the
  # state, the same bits. A call never passes a log, eval or checkpoint step, so where those
  # intervals are not multiples of it the loop runs single steps up to them.
  c.steps_per_call = 5 if tiny else 10
  c.eval_every = 150 if tiny else 5000
  c.eval_batches = -1  # -1: the whole eval split
  c.checkpoint_every = 300 if tiny else 5000
  c.keep_checkpoints = 3
  c.tensorboard = True  # event files in <workdir>/tensorboard when tensorboardX is installed
  return c


def _load_file(path: str, variant: str):
  spec = importlib.util.spec_from_file_location("recipe", path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(variant or None)


def _recipe_path(spec: str, configs_dir: pathlib.Path, prog: str) -> tuple[str, str]:
  """``NAME[:VARIANT]`` or ``path.py[:VARIANT]`` -> (path of the recipe file, variant)."""
  path, _, variant = spec.partition(":")
  if not path.endswith(".py") and "/" not in path:
    if not (configs_dir / f"{path}.py").exists():
      known = sorted(p.stem for p in configs_dir.glob("*.py"))
      raise SystemExit(f"{prog}: no recipe {path!r}; expected one of {known} or a path")
    path = str(configs_dir / f"{path}.py")
  if not pathlib.Path(path).exists():
    raise SystemExit(f"{prog}: no config file {path}")
  return path, variant


def load(spec: str, configs_dir: str | pathlib.Path) -> ml_collections.ConfigDict:
  """The recipe ``NAME[:VARIANT]`` (a file of ``configs_dir``) or ``path.py[:VARIANT]``,
  as ``--config`` would load it: ``load('localize:tiny', 'configs')``."""
  path, variant = _recipe_path(spec, pathlib.Path(configs_dir), "recipe.load")
  return _load_file(path, variant)


def resolve_argv(argv: list[str], configs_dir: str | pathlib.Path, prog: str) -> list[str]:
  """Rewrites ``--config=NAME[:VARIANT]`` to ``<configs_dir>/NAME.py[:VARIANT]``, and checks
  every ``--config.key=value`` names a field of that recipe, before anything is built."""
  out, recipe = [], None
  for arg in argv:
    if arg.startswith("--config="):
      path, variant = _recipe_path(arg.split("=", 1)[1], pathlib.Path(configs_dir), prog)
      try:
        recipe = _load_file(path, variant)
      except ValueError as e:
        raise SystemExit(f"{prog}: {e}") from None
      arg = f"--config={path}" + (f":{variant}" if variant else "")
    out.append(arg)
  for arg in argv:
    if arg.startswith("--config.") and recipe is not None:
      key = arg[len("--config.") :].split("=", 1)[0]
      node = recipe
      for i, part in enumerate(key.split(".")):
        if not hasattr(node, "keys") or part not in node:
          where = ".".join(key.split(".")[:i]) or "the config"
          if not hasattr(node, "keys"):  # a leaf: `model` is a preset name, not a block
            raise SystemExit(
              f"{prog}: --config.{key}: {where} is a value ({node!r}), not a block with fields"
            )
          raise SystemExit(
            f"{prog}: --config.{key}: {where} has no field {part!r}; "
            f"fields: {', '.join(sorted(node.keys()))}"
          )
        node = node[part]
  return out


def to_json(config: ml_collections.ConfigDict) -> dict[str, Any]:
  """The resolved config as plain JSON values (what the checkpoint keeps)."""
  return json.loads(config.to_json())


def from_json(values: Mapping[str, Any]) -> ml_collections.ConfigDict:
  """The inverse of :func:`to_json`: JSON lists back to the tuples the recipes use."""

  def tuples(v):
    if isinstance(v, dict):
      return {k: tuples(x) for k, x in v.items()}
    if isinstance(v, list):
      return tuple(tuples(x) for x in v)
    return v

  return ml_collections.ConfigDict(tuples(dict(values)))
