"""Pretext pre-training recipe (paper Sec. III-A; DESIGN.md "Training recipes").

Variants: ``paper`` (default) and ``tiny`` (the CPU quickstart). ``train.py`` consumes this
file once the training loop lands; until then it documents the recipe and is checked by tests.
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  variant = arg or "paper"
  if variant not in ("paper", "tiny"):
    raise ValueError(f"configs/pretext.py: unknown variant {variant!r}; expected 'paper' or 'tiny'")
  c = ml_collections.ConfigDict()
  c.task = "pretext"
  c.variant = variant
  c.seed = 0
  c.dataset = "synthetic_town/default" if variant == "paper" else "synthetic_town/tiny"

  # Slicing geometry (slicetr_jax.slicing.SliceConfig); D follows the model preset.
  c.slicing = ml_collections.ConfigDict(dict(
      num_slices=36, width=30.0, stride=10.0, max_radius=70.0, min_radius=0.0,
      points_per_slice=2048 if variant == "paper" else 128))
  c.max_points = 131072 if variant == "paper" else 16384  # Nmax: frames are padded/subsampled to it
  # Off: a uniform yaw makes the 4 cyclic quadrant labels indistinguishable (docs/pretext.md).
  c.random_yaw = False

  c.model = "paper" if variant == "paper" else "tiny"
  c.optimizer = ml_collections.ConfigDict(dict(name="adam", learning_rate=1e-3, b1=0.9, b2=0.999))
  c.batch_size = 8
  c.num_epochs = 100 if variant == "paper" else 2
  return c
