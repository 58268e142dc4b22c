"""What the TFDS builders share: the format version, the data_dir check, construction by config
name, the feature sets, and the ``python -m slicetr_jax.data.{synthetic,real}.<name>`` command
lines.

Both kinds of builder use it (the built-in ones in :mod:`slicetr_jax.data.synthetic`, the
real-data ones in :mod:`slicetr_jax.data.real`), so it sits beside them rather than in either.

- Every builder: :func:`make`; :func:`localization_info` with :func:`localization_features`
  (``synthetic_town``, ``kitti_odometry``, ``apollo_southbay``, ``perth_wa``) or
  :func:`object_info` with :func:`object_features` (``synthetic_objects``, ``modelnet40``,
  ``scanobjectnn``).
- The built-in ones: :func:`main`, ``--config=... [--data_dir=...]``.
- The real-data ones, read from a user's download: :class:`ManualDataMixin` (the ``bad_input``
  policy, the manual_dir, the per-split tally), :func:`prepare_manual`, :func:`require` and
  :func:`manual_main`, ``--manual_dir=DIR [--config=...] [--data_dir=...] [--bad_input=...]``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
from typing import Iterable, Iterator, Mapping, Sequence, TypeVar

import numpy as np
import tensorflow_datasets as tfds

from slicetr_jax.data.real import bad_input as bad_input_lib

B = TypeVar("B", bound=tfds.core.GeneratorBasedBuilder)

# The format of every builder's examples (the features below): each builder declares
# ``VERSION = builders.VERSION``. 1.1.0 stores ``points`` as raw float32 bytes, where TFDS's
# default float list took 13.5 ms to serialize a 16,384-point frame against 0.17 ms, and twice
# as long to decode (docs/data.md). A folder of 1.0.0 is not read; TFDS builds 1.1.0 beside it.
VERSION = tfds.core.Version("1.1.0")
RELEASE_NOTES = {
  "1.0.0": "First release.",
  "1.1.0": "points stored as raw float32 bytes (the same values; 80x faster to write).",
}


def points_feature() -> tfds.features.Tensor:
  """Each example's ``points``, (N, 4) float32, stored as raw bytes (with the shape)."""
  return tfds.features.Tensor(
    shape=(None, 4), dtype=np.float32, encoding=tfds.features.Encoding.BYTES
  )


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


def make(
  cls: type[B],
  configs: Mapping[str, tfds.core.BuilderConfig],
  config: str | tfds.core.BuilderConfig,
  data_dir: str | os.PathLike | None,
  **kwargs,
) -> B:
  """``cls`` for a config name of ``configs`` (or a custom config), writing array_record.
  ``kwargs`` go to the builder (the real-data builders take ``bad_input``)."""
  if isinstance(config, str) and config not in configs:
    raise ValueError(f"{cls.name} has no config {config!r}; expected one of {sorted(configs)}")
  if data_dir is not None:
    kwargs["data_dir"] = str(check_data_dir(data_dir))
  return cls(config=config, file_format="array_record", **kwargs)


def prepare_manual(builder: B, manual_dir: str | os.PathLike | None) -> B:
  """Generates a real-data builder from the files a user downloaded into ``manual_dir``
  (a no-op once generated). Raises FileNotFoundError naming ``manual_dir`` when it is absent."""
  if manual_dir is None:
    if builder.is_prepared():
      return builder
    raise FileNotFoundError(
      f"{builder.name}: no manual_dir given; download the data as "
      f"{type(builder).__module__}'s docstring says and pass its folder "
      "(--config.manual_dir=...)"
    )
  path = pathlib.Path(manual_dir).expanduser()
  if not path.is_dir():
    raise FileNotFoundError(f"{builder.name}: manual_dir {path} is not a directory")
  builder.download_and_prepare(
    download_config=tfds.download.DownloadConfig(manual_dir=str(path.resolve()))
  )
  return builder


def require(path: pathlib.Path, dataset: str, what: str) -> pathlib.Path:
  """``path`` if it exists, else FileNotFoundError naming it and what it should hold."""
  if not path.exists():
    raise FileNotFoundError(f"{dataset}: missing {path} ({what})")
  return path


def localization_features() -> tfds.features.FeaturesDict:
  """The features of every localization dataset: ``points`` (N, 4) float32 x, y, z, intensity
  in the sensor frame; ``pose`` (6,) [x, y, z, roll, pitch, yaw] and ``pose_matrix`` (4, 4)
  sensor-to-world; ``sequence_id``, ``frame_id``; ``num_points`` and ``empty``."""
  return tfds.features.FeaturesDict(
    {
      "points": points_feature(),
      "pose": tfds.features.Tensor(shape=(6,), dtype=np.float32),
      "pose_matrix": tfds.features.Tensor(shape=(4, 4), dtype=np.float32),
      "sequence_id": np.int32,
      "frame_id": np.int32,
      "num_points": np.int32,
      "empty": np.bool_,
    }
  )


def object_features(class_names: Sequence[str]) -> tfds.features.FeaturesDict:
  """The features of every object-classification dataset: ``points`` (N, 4) float32 x, y, z,
  intensity; ``label``, a ClassLabel of ``class_names`` in label order; ``object_id``;
  ``num_points``."""
  return tfds.features.FeaturesDict(
    {
      "points": points_feature(),
      "label": tfds.features.ClassLabel(names=list(class_names)),
      "object_id": np.int32,
      "num_points": np.int32,
    }
  )


def localization_info(
  builder: tfds.core.DatasetBuilder, description: str, **kwargs
) -> tfds.core.DatasetInfo:
  """The DatasetInfo of a localization dataset: :func:`localization_features`, no supervised
  keys; ``kwargs`` (homepage, citation, metadata) go to DatasetInfo."""
  return tfds.core.DatasetInfo(
    builder=builder,
    description=description,
    features=localization_features(),
    supervised_keys=None,
    **kwargs,
  )


def object_info(
  builder: tfds.core.DatasetBuilder, description: str, class_names: Sequence[str], **kwargs
) -> tfds.core.DatasetInfo:
  """The DatasetInfo of an object-classification dataset: :func:`object_features`, supervised
  keys ("points", "label"); ``kwargs`` (homepage, citation) go to DatasetInfo."""
  return tfds.core.DatasetInfo(
    builder=builder,
    description=description,
    features=object_features(class_names),
    supervised_keys=("points", "label"),
    **kwargs,
  )


class ManualDataMixin:
  """What the real-data builders share. It goes first in the bases:

      class KittiOdometry(builders.ManualDataMixin, tfds.core.GeneratorBasedBuilder):

  (a mixin, since TFDS would register a GeneratorBasedBuilder subclass as a dataset of its
  own). It adds the ``bad_input`` keyword ('strict' or 'skip', see
  :mod:`slicetr_jax.data.real.bad_input`) and, for ``_split_generators``, :meth:`_manual_root` and
  :meth:`tallied`, which wraps each split's examples in :meth:`_generate_examples`.
  """

  def __init__(self, *, bad_input: str = "strict", **kwargs):
    # Set before super().__init__, which may already look at the builder's attributes.
    self.bad_input = bad_input_lib.check_policy(bad_input)
    super().__init__(**kwargs)

  def _manual_root(self, dl_manager, expected: str) -> pathlib.Path:
    """The manual_dir, or FileNotFoundError naming ``expected`` (a path relative to it) when it
    is empty: TFDS itself raises an AssertionError there, with its instructions."""
    try:
      return pathlib.Path(dl_manager.manual_dir)
    except AssertionError:
      where = getattr(dl_manager, "_manual_dir", None)  # the folder TFDS found empty
      if where is None:
        raise
      raise FileNotFoundError(
        f"{self.name}: missing {pathlib.Path(where) / expected} (manual_dir "
        f"{where} does not exist or is empty)"
      ) from None

  def tallied(
    self,
    splits: Mapping[str, Iterable[tuple[str, dict]]],
    checker: bad_input_lib.InputChecker,
    sources: Mapping[str, str] | None = None,
    extra: Mapping | None = None,
  ) -> dict[str, Iterator[tuple[str, dict]]]:
    """The generators of ``splits`` (split -> its (key, example) pairs), counted.

    A split that ends with no examples raises ValueError with the tally (TFDS would only say
    "No examples were yielded"), naming ``sources[split]``, what it was read from, if given.
    Each split that ends (re)writes ``bad_input.json`` with the split sizes so far and
    ``extra``: TFDS writes splits one after another, so the last write covers them all.
    """
    sizes: dict[str, int] = {}
    return {
      split: self._generate_examples(split, examples, checker, sizes, sources, extra)
      for split, examples in splits.items()
    }

  def _generate_examples(
    self,
    split: str,
    examples: Iterable[tuple[str, dict]],
    checker: bad_input_lib.InputChecker,
    sizes: dict[str, int],
    sources: Mapping[str, str] | None = None,
    extra: Mapping | None = None,
  ) -> Iterator[tuple[str, dict]]:
    """Yields one split's (key, example) pairs, counting them; see :meth:`tallied`."""
    count = 0
    for example in examples:
      count += 1
      yield example
    if not count:
      raise ValueError(
        f"{self.name}: the {split} split has no examples"
        + (f" (read from {sources[split]})" if sources else "")
        + f"; {checker.summary()}"
      )
    sizes[split] = count
    # The in-progress data_dir, renamed with the records on success.
    checker.write(
      self.data_dir,
      extra={"config": self.builder_config.name, "split_sizes": dict(sizes), **(extra or {})},
    )


def _print_splits(b: tfds.core.DatasetBuilder, config: str) -> None:
  print(
    f"{b.name}/{config} is in {b.data_dir}: "
    + ", ".join(f"{k} {v.num_examples}" for k, v in b.info.splits.items())
  )


def main(cls: type[B], configs: Mapping[str, tfds.core.BuilderConfig], argv: list[str]) -> int:
  """Generates one config of a built-in ``cls`` and prints where it went, with the split sizes."""
  parser = argparse.ArgumentParser(description=f"Generate {cls.name} as array_record files.")
  parser.add_argument("--config", default="tiny", help=f"one of {sorted(configs)}")
  parser.add_argument("--data_dir", default=None, help="TFDS data_dir (default: TFDS's own)")
  args = parser.parse_args(argv)
  b = make(cls, configs, args.config, args.data_dir)
  b.download_and_prepare()
  _print_splits(b, args.config)
  return 0


def manual_main(
  cls: type[B], configs: Mapping[str, tfds.core.BuilderConfig], argv: list[str]
) -> int:
  """``python -m slicetr_jax.data.real.<name> --manual_dir=DIR [--config] [--data_dir]
  [--bad_input]`` for a real-data ``cls``: generates one config from the user's download and
  prints where it went, the split sizes and the bad-input tally. A missing file, or bad input
  under 'strict', prints one line naming it and returns 1."""
  parser = argparse.ArgumentParser(
    prog=f"python -m slicetr_jax.data.real.{cls.name}",  # the module is named after the dataset
    description=f"Generate {cls.name} as array_record files from the downloaded data.",
    epilog=cls.MANUAL_DOWNLOAD_INSTRUCTIONS,
    formatter_class=argparse.RawDescriptionHelpFormatter,
  )
  parser.add_argument(
    "--manual_dir", required=True, help="the folder holding the downloaded data, laid out as below"
  )
  parser.add_argument("--config", default=cls.DEFAULT_CONFIG_NAME, choices=sorted(configs))
  parser.add_argument("--data_dir", default=None, help="TFDS data_dir (default: TFDS's own)")
  parser.add_argument(
    "--bad_input",
    default="strict",
    choices=bad_input_lib.POLICIES,
    help="'strict' stops at the first bad file; 'skip' leaves it out and "
    "counts it in bad_input.json",
  )
  args = parser.parse_args(argv)
  try:
    b = prepare_manual(
      make(cls, configs, args.config, args.data_dir, bad_input=args.bad_input), args.manual_dir
    )
  except (bad_input_lib.BadInputError, FileNotFoundError) as e:
    # The message names the file; a traceback through TFDS would only bury it.
    print(f"error: {e}", file=sys.stderr)
    return 1
  _print_splits(b, args.config)
  # A prepared dataset is not built again: say which policy the existing one was built with.
  tally = bad_input_lib.read(b.data_dir)
  counts = tally.get("counts", {})
  print(
    f"bad input (policy {tally.get('policy', '?')!r}): "
    + (", ".join(f"{n} {kind}" for kind, n in sorted(counts.items())) or "none")
  )
  for kind, places in sorted(tally.get("examples", {}).items()):
    for place in places:
      print(f"  {kind}: {place}")
  return 0
