"""Pretext pre-training recipe: quadrant shuffling, 24 pseudo-labels (paper Sec. III-A).

python train.py --config=pretext            # the paper recipe (default variant)
python train.py --config=pretext:tiny       # the CPU quickstart on synthetic_town/tiny
python train.py --config=pretext:tiny --config.batch_size=4
"""

import ml_collections

from slicetr_jax.training import recipe


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  variant = recipe.check_variant("pretext", arg)
  tiny = variant == "tiny"
  c = recipe.base("pretext", variant)
  # Labels are free: the unlabeled drives train the pretext task too.
  c.train_split = "train+unlabeled"
  # A uniform random yaw makes the 4 cyclic quadrant labels indistinguishable
  # (docs/pretext.md); a bounded jitter, in degrees, does not. 0 turns it off.
  c.yaw_jitter_deg = 0.0
  c.batch_size = 8
  c.num_epochs = 70 if tiny else 100  # tiny: 2,940 steps, 5-12 minutes on 2 CPU cores
  return c
