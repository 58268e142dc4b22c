"""Data, in stages: sources are written once as TFDS datasets, then read back for training.

- :mod:`.synthetic`: the built-in LiDAR world (town, sensor, drives, clutter) and its two TFDS
  builders, ``synthetic_town`` (localization) and ``synthetic_objects`` (classification).
- :mod:`.real`: the published datasets a user downloads: their readers (KITTI, PCD, HDF5), the
  bad-input policy, and their five TFDS builders.
- :mod:`.builders`: what every TFDS builder shares (features, construction, command lines).
- :mod:`.maps`: voxel down-sampling and the point-cloud map built beside a localization set.
- :mod:`.datasets`: every dataset by TFDS name: ``prepare`` one, ``open_split``.
- :mod:`.pipeline`: Grain over a split: shuffle, pad or subsample, batch, shard, resume.

A builder's module is named after its dataset and runs as
``python -m slicetr_jax.data.{synthetic,real}.<name>``. The packages' ``__init__`` import no
builder: TFDS registers a builder class when its module is imported and refuses a name twice,
which ``python -m`` would then do (it runs the module again as ``__main__``).
"""
