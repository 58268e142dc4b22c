"""Datasets by TFDS name (``builder/config``): preparing the built-in ones, opening any split.

    builder = prepare("synthetic_town/tiny", data_dir=None)
    source = open_split(builder, "train+unlabeled")

The built-in datasets are generated on first use; a split string may combine splits as TFDS
allows (``"train+unlabeled"``, ``"train[:80%]"``).
"""

from __future__ import annotations

import os
from typing import Any, Callable

import tensorflow_datasets as tfds

from slicetr_jax.data import synthetic_objects, synthetic_town

# name -> (config names, builder(config, data_dir)).
BUILT_IN: dict[str, tuple[tuple[str, ...], Callable[..., Any]]] = {
    "synthetic_town": (tuple(synthetic_town.CONFIGS), synthetic_town.builder),
    "synthetic_objects": (tuple(synthetic_objects.CONFIGS), synthetic_objects.builder),
}


def prepare(name: str, data_dir: str | os.PathLike | None = None) -> tfds.core.DatasetBuilder:
  """The prepared builder of ``name``; a built-in dataset is generated if it is not yet.

  Raises:
    ValueError: for a name that is not ``builder/config`` of a known dataset.
  """
  builder_name, _, config = name.partition("/")
  if builder_name not in BUILT_IN:
    raise ValueError(f"dataset {name!r}: not a built-in dataset; expected one of "
                     + ", ".join(f"{b}/{{{','.join(c)}}}" for b, (c, _) in BUILT_IN.items()))
  configs, make = BUILT_IN[builder_name]
  if config not in configs:
    raise ValueError(f"dataset {name!r}: {builder_name} has no config {config!r}; expected one "
                     f"of {', '.join(configs)}")
  builder = make(config, data_dir)
  builder.download_and_prepare()  # a no-op once generated
  return builder


def open_split(builder: tfds.core.DatasetBuilder, split: str) -> Any:
  """A random-access source (``tfds.data_source``) of one split of a prepared ``builder``.

  Raises:
    ValueError: for an unknown split, naming the splits there are.
  """
  known = set(builder.info.splits)
  for part in split.split("+"):
    base = part.split("[", 1)[0]
    if base not in known:
      raise ValueError(f"dataset {builder.name}/{builder.builder_config.name} has no split "
                       f"{base!r}; its splits: {', '.join(sorted(known))}")
  return tfds.data_source(f"{builder.name}/{builder.builder_config.name}", split=split,
                          data_dir=builder.data_dir_root)
