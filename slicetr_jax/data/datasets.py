"""Datasets by TFDS name (``builder/config``): preparing them, opening any split.

    builder = prepare("synthetic_town/tiny", data_dir=None)
    builder = prepare("kitti_odometry/default", manual_dir="~/data/kitti/dataset")
    source = open_split(builder, "train+unlabeled")

The built-in datasets are generated on first use. The real ones (:data:`REAL`) are generated
once from the files a user downloaded into ``manual_dir``, under a bad-input policy
(``slicetr_jax.data.real.bad_input``); afterwards ``manual_dir`` is not needed. A split string
may combine splits as TFDS allows (``"train+unlabeled"``, ``"train[:80%]"``).
"""

from __future__ import annotations

import os
from typing import Any, Callable

import numpy as np
import tensorflow_datasets as tfds

# Importing a builder's module registers it with TFDS (by class name): every one is imported here.
from slicetr_jax.data import builders
from slicetr_jax.data.real import (
  apollo_southbay,
  kitti_odometry,
  modelnet40,
  perth_wa,
  scanobjectnn,
)
from slicetr_jax.data.synthetic import synthetic_objects, synthetic_town

# name -> (config names, builder(config, data_dir)).
BUILT_IN: dict[str, tuple[tuple[str, ...], Callable[..., Any]]] = {
  "synthetic_town": (tuple(synthetic_town.CONFIGS), synthetic_town.builder),
  "synthetic_objects": (tuple(synthetic_objects.CONFIGS), synthetic_objects.builder),
}
# Read from a user's download (manual_dir); builder(config, data_dir, bad_input).
REAL: dict[str, tuple[tuple[str, ...], Callable[..., Any]]] = {
  "kitti_odometry": (tuple(kitti_odometry.CONFIGS), kitti_odometry.builder),
  "apollo_southbay": (tuple(apollo_southbay.CONFIGS), apollo_southbay.builder),
  "perth_wa": (tuple(perth_wa.CONFIGS), perth_wa.builder),
  "modelnet40": (tuple(modelnet40.CONFIGS), modelnet40.builder),
  "scanobjectnn": (tuple(scanobjectnn.CONFIGS), scanobjectnn.builder),
}


def prepare(
  name: str,
  data_dir: str | os.PathLike | None = None,
  manual_dir: str | os.PathLike | None = None,
  bad_input: str = "strict",
) -> tfds.core.DatasetBuilder:
  """The prepared builder of ``name`` (``builder/config``, or ``builder`` for its first config).

  A built-in dataset is generated if it is not yet; a real one from ``manual_dir`` under the
  ``bad_input`` policy ('strict' or 'skip'), unless it was generated before.

  Raises:
    ValueError: for a name that is not ``builder/config`` of a known dataset.
    FileNotFoundError: a real dataset that is not prepared, with no or an incomplete manual_dir.
  """
  # An empty flag (--config.data_dir=, a shell variable that was unset) would mean the current
  # directory to TFDS: a dataset written wherever the command ran.
  if data_dir is not None and not str(data_dir).strip():
    raise ValueError(
      f"data_dir={str(data_dir)!r} is empty: give a folder, or leave it unset for TFDS's default"
    )
  if manual_dir is not None and not str(manual_dir).strip():
    raise ValueError(
      f"manual_dir={str(manual_dir)!r} is empty: give the folder of the download, or leave it "
      "unset for a built-in or an already prepared dataset"
    )
  builder_name, _, config = name.partition("/")
  known = {**BUILT_IN, **REAL}
  if builder_name not in known:
    raise ValueError(
      f"dataset {name!r}: unknown; expected one of "
      + ", ".join(f"{b}/{{{','.join(c)}}}" for b, (c, _) in known.items())
    )
  configs, make = known[builder_name]
  config = config or configs[0]  # a bare name: the builder's first (default) config
  if config not in configs:
    raise ValueError(
      f"dataset {name!r}: {builder_name} has no config {config!r}; expected one "
      f"of {', '.join(configs)}"
    )
  if builder_name in BUILT_IN:
    builder = make(config, data_dir)
    builder.download_and_prepare()  # a no-op once generated
    return builder
  return builders.prepare_manual(make(config, data_dir, bad_input=bad_input), manual_dir)


def report_groups(builder: tfds.core.DatasetBuilder) -> Callable[[Any], Any]:
  """How eval reports group a dataset's frames into Table III rows: sequence ids (N,) to group
  names (N,). Apollo-SouthBay by route, as the paper reports it; others by sequence."""
  if builder.name == apollo_southbay.NAME:
    return lambda ids: np.asarray([apollo_southbay.ROUTES[int(i) // 1000] for i in ids])
  return lambda ids: np.asarray([str(int(i)) for i in ids])


def open_split(builder: tfds.core.DatasetBuilder, split: str) -> Any:
  """A random-access source (``tfds.data_source``) of one split of a prepared ``builder``;
  custom builder configs work too, not only registered names.

  Raises:
    ValueError: for an unknown split, naming the splits there are.
  """
  known = set(builder.info.splits)
  for part in split.split("+"):
    base = part.split("[", 1)[0]
    if base not in known:
      raise ValueError(
        f"dataset {builder.name}/{builder.builder_config.name} has no split "
        f"{base!r}; its splits: {', '.join(sorted(known))}"
      )
  return builder.as_data_source(split=split)
