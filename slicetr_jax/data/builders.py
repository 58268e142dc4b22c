"""What every built-in TFDS builder shares: the data_dir check, construction by config name,
and the ``python -m slicetr_jax.data.<name> --config=...`` command line.
"""

from __future__ import annotations

import argparse
import os
import pathlib
from typing import Mapping, TypeVar

import tensorflow_datasets as tfds

B = TypeVar("B", bound=tfds.core.GeneratorBasedBuilder)


def check_data_dir(data_dir: str | os.PathLike) -> pathlib.Path:
  """The data_dir as a Path, or a clear error if it cannot hold a dataset."""
  path = pathlib.Path(data_dir).expanduser()
  probe = path
  while not probe.exists():
    probe = probe.parent
  if not probe.is_dir():
    raise NotADirectoryError(f"data_dir {path}: {probe} exists and is not a directory")
  if not os.access(probe, os.W_OK | os.X_OK):
    raise PermissionError(f"data_dir {path}: {probe} is not writable")
  return path


def make(cls: type[B], configs: Mapping[str, tfds.core.BuilderConfig],
         config: str | tfds.core.BuilderConfig, data_dir: str | os.PathLike | None) -> B:
  """``cls`` for a config name of ``configs`` (or a custom config), writing array_record."""
  if isinstance(config, str) and config not in configs:
    raise ValueError(f"{cls.name} has no config {config!r}; expected one of {sorted(configs)}")
  kwargs = {} if data_dir is None else {"data_dir": str(check_data_dir(data_dir))}
  return cls(config=config, file_format="array_record", **kwargs)


def main(cls: type[B], configs: Mapping[str, tfds.core.BuilderConfig], argv: list[str]) -> int:
  """Generates one config of ``cls`` and prints where it went, with the split sizes."""
  parser = argparse.ArgumentParser(description=f"Generate {cls.name} as array_record files.")
  parser.add_argument("--config", default="tiny", help=f"one of {sorted(configs)}")
  parser.add_argument("--data_dir", default=None, help="TFDS data_dir (default: TFDS's own)")
  args = parser.parse_args(argv)
  b = make(cls, configs, args.config, args.data_dir)
  b.download_and_prepare()
  print(f"{cls.name}/{args.config} is in {b.data_dir}: "
        + ", ".join(f"{k} {v.num_examples}" for k, v in b.info.splits.items()))
  return 0
