"""Pretext pre-training recipe (paper Sec. III-A; DESIGN.md "Training recipes").

    python train.py --config=pretext            # the paper recipe (default variant)
    python train.py --config=pretext:tiny       # the CPU quickstart on synthetic_town/tiny
    python train.py --config=pretext:tiny --config.batch_size=4
"""

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  variant = arg or "paper"
  if variant not in ("paper", "tiny"):
    raise ValueError(f"configs/pretext.py: unknown variant {variant!r}; expected 'paper' or 'tiny'")
  tiny = variant == "tiny"
  c = ml_collections.ConfigDict()
  c.task = "pretext"
  c.variant = variant
  c.seed = 0

  # Data: a TFDS name; data_dir None is TFDS's default (~/tensorflow_datasets).
  c.dataset = "synthetic_town/tiny" if tiny else "synthetic_town/default"
  c.data_dir = ml_collections.config_dict.placeholder(str)
  c.train_split = "train"
  c.eval_split = "test"
  c.max_points = 16384 if tiny else 131072  # Nmax: frames are padded/subsampled to it

  # Slicing geometry (slicetr_jax.slicing.SliceConfig); D follows the model preset.
  c.slicing = ml_collections.ConfigDict(dict(
      num_slices=36, width=30.0, stride=10.0, max_radius=70.0, min_radius=0.0,
      points_per_slice=64 if tiny else 2048))
  # A uniform random yaw makes the 4 cyclic quadrant labels indistinguishable
  # (docs/pretext.md); a bounded jitter, in degrees, does not. 0 turns it off.
  c.yaw_jitter_deg = 0.0

  c.model = "tiny" if tiny else "paper"
  c.optimizer = ml_collections.ConfigDict(dict(name="adam", learning_rate=1e-3, b1=0.9, b2=0.999))
  c.batch_size = 8  # global, over all processes
  c.num_epochs = 4 if tiny else 100

  # Mesh: data × model devices; -1 takes every device left.
  c.mesh = ml_collections.ConfigDict(dict(data=-1, model=1))

  c.log_every = 5 if tiny else 100
  c.eval_every = 30 if tiny else 5000
  c.eval_batches = 4 if tiny else 100
  c.checkpoint_every = 30 if tiny else 5000
  c.keep_checkpoints = 3
  return c
