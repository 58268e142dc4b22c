"""TFDS builder ``scanobjectnn``: ScanObjectNN real-world object scans, for classification.

    python -m slicetr_jax.data.real.scanobjectnn --manual_dir=DIR [--config=pb_t50_rs] \\
        [--bad_input=skip]
    builders.prepare_manual(scanobjectnn.builder("pb_t50_rs"), DIR)
    source = tfds.data_source("scanobjectnn/pb_t50_rs", data_dir=...)["train"]

Data: ScanObjectNN (Uy et al., ICCV 2019), https://hkust-vgd.github.io/scanobjectnn/. The h5
files (``h5_files.zip``) are sent on request, after agreeing to the dataset's terms of use.
Unpack it so that the manual_dir holds ``h5_files/`` (the manual_dir may also be ``h5_files``
itself)::

    <manual_dir>/h5_files/
        main_split/training_objectdataset_augmentedrot_scale75.h5   pb_t50_rs (the default)
        main_split/test_objectdataset_augmentedrot_scale75.h5
        main_split/training_objectdataset.h5                        obj_bg
        main_split/test_objectdataset.h5
        main_split_nobg/training_objectdataset.h5                   obj_only
        main_split_nobg/test_objectdataset.h5

Only the chosen config's two files are needed. Each holds ``data`` (n, 2048, 3) float32 and
``label`` (n,) integers (and ``mask``, the per-point background mask: ignored, so ``obj_bg`` and
``pb_t50_rs`` keep their background points, as the benchmark does).

Configs (:data:`CONFIGS`): ``pb_t50_rs``, the hardest variant (objects with background, boxes
perturbed by translation, rotation and scaling; the benchmark usually reported);
``obj_bg``, objects with their background; ``obj_only``, objects without background.

Classes: :data:`CLASSES`, assumed to be the release's label order, 0-14: bag, bin, box,
cabinet, chair, desk, display, door, shelf, table, bed, pillow, sink, sofa, toilet. The h5
files carry no names; this is the order that code using the release commonly gives (and, as
far as we know, that of the paper's per-class tables), not read from the files. A custom
:class:`ScanObjectNNConfig` may set other ``class_names``.

Conversion (:mod:`~slicetr_jax.data.real.h5_objects`): ``points`` (2048, 4) float32 x, y, z,
intensity 0 (the release has no intensity). The release is taken to be y-up, like ModelNet40's
HDF5 release, and the project slices objects about z, so with ``up_axis='y'`` (the default)
points are rotated by +90 degrees about x, (x, y, z) -> (x, -z, y). This is an assumption: a
custom config with ``up_axis='z'`` keeps them as stored. ``object_id``: the object's row in
its split's file.

Splits: ``train`` and ``test``; commonly reported sizes: ``pb_t50_rs`` 11,416 / 2,882,
``obj_bg`` and ``obj_only`` 2,309 / 581.

Bad input follows the ``bad_input`` policy ('strict' by default: the first problem raises
BadInputError naming the file, and the object's row; 'skip' leaves it out and counts it in
``bad_input.json`` beside the records). Kinds: ``unreadable_file``, ``missing_field``,
``bad_field``, ``length_mismatch`` (a file left out whole), ``bad_label``, ``empty_object`` (an
object left out), ``nan_rows`` (points dropped); see h5_objects. A missing folder or h5 file is
a FileNotFoundError naming it, under either policy.
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

import tensorflow_datasets as tfds

# Aliased: the builders' `bad_input` argument (the policy) would hide the module's name.
from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input as bad_input_lib
from slicetr_jax.data.real import h5_objects

H5_FOLDER = "h5_files"
SPLITS = ("train", "test")
# The assumed label order of the release (see the module docstring).
CLASSES = (
  "bag",
  "bin",
  "box",
  "cabinet",
  "chair",
  "desk",
  "display",
  "door",
  "shelf",
  "table",
  "bed",
  "pillow",
  "sink",
  "sofa",
  "toilet",
)
NUM_CLASSES = len(CLASSES)
# Commonly reported split sizes of the release (documentation; the builder takes what it finds).
EXPECTED_COUNTS = {
  "pb_t50_rs": {"train": 11416, "test": 2882},
  "obj_bg": {"train": 2309, "test": 581},
  "obj_only": {"train": 2309, "test": 581},
}


class ScanObjectNNConfig(tfds.core.BuilderConfig):
  """A BuilderConfig naming one variant's files.

  Attributes:
    folder: the variant's folder under ``h5_files/`` ('main_split', 'main_split_nobg').
    files: split -> h5 file name in ``folder``.
    up_axis: 'y' (rotated to z up) or 'z' (kept as stored).
    class_names: the ClassLabel names, in label order.
  """

  def __init__(
    self,
    *,
    folder: str,
    files: dict[str, str],
    up_axis: str = "y",
    class_names: Sequence[str] = CLASSES,
    **kwargs,
  ):
    super().__init__(**kwargs)
    if set(files) != set(SPLITS):
      raise ValueError(
        f"scanobjectnn: files must name one h5 file for each of {SPLITS}, got {files!r}"
      )
    self.folder = folder
    self.files = dict(files)
    self.up_axis = h5_objects.check_up_axis(up_axis)
    self.class_names = h5_objects.check_class_names(class_names, "scanobjectnn")


_PLAIN = {"train": "training_objectdataset.h5", "test": "test_objectdataset.h5"}
CONFIGS = {
  "pb_t50_rs": ScanObjectNNConfig(
    name="pb_t50_rs",
    description="PB_T50_RS: with background, perturbed boxes.",
    folder="main_split",
    files={
      "train": "training_objectdataset_augmentedrot_scale75.h5",
      "test": "test_objectdataset_augmentedrot_scale75.h5",
    },
  ),
  "obj_bg": ScanObjectNNConfig(
    name="obj_bg",
    description="OBJ_BG: objects with their background.",
    folder="main_split",
    files=_PLAIN,
  ),
  "obj_only": ScanObjectNNConfig(
    name="obj_only",
    description="OBJ_ONLY: objects without background.",
    folder="main_split_nobg",
    files=_PLAIN,
  ),
}


class ScanObjectNN(builders.ManualDataMixin, tfds.core.GeneratorBasedBuilder):
  """ScanObjectNN from its h5 release (see the module docstring)."""

  name = "scanobjectnn"  # not TFDS's default from the class name, "scan_object_nn"
  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = "pb_t50_rs"
  MANUAL_DOWNLOAD_INSTRUCTIONS = f"""
  Request ScanObjectNN's h5 files at https://hkust-vgd.github.io/scanobjectnn/ (terms of use)
  and unpack h5_files.zip into manual_dir, so that it holds (each config needs only its two):
    {H5_FOLDER}/main_split/training_objectdataset_augmentedrot_scale75.h5   (pb_t50_rs)
    {H5_FOLDER}/main_split/test_objectdataset_augmentedrot_scale75.h5
    {H5_FOLDER}/main_split/training_objectdataset.h5                        (obj_bg)
    {H5_FOLDER}/main_split/test_objectdataset.h5
    {H5_FOLDER}/main_split_nobg/training_objectdataset.h5                   (obj_only)
    {H5_FOLDER}/main_split_nobg/test_objectdataset.h5
  """

  def _info(self) -> tfds.core.DatasetInfo:
    return builders.object_info(
      self,
      __doc__,
      self.builder_config.class_names,
      homepage="https://hkust-vgd.github.io/scanobjectnn/",
      citation="Uy et al., Revisiting Point Cloud Classification: A New Benchmark Dataset and "
      "Classification Model on Real-World Data, ICCV 2019.",
    )

  def _split_generators(self, dl_manager):
    config = self.builder_config
    root = self._manual_root(dl_manager, f"{H5_FOLDER}/{config.folder}")
    # manual_dir may be h5_files' parent (the documented layout) or h5_files itself.
    if (root / config.folder).is_dir() and not (root / H5_FOLDER).is_dir():
      h5_root = root
    else:
      h5_root = builders.require(root / H5_FOLDER, self.name, "the unpacked h5_files.zip")
    folder = builders.require(
      h5_root / config.folder, self.name, f"the h5 files of the {config.name} variant"
    )
    files = {
      split: [
        builders.require(
          folder / config.files[split], self.name, f"the {split} split of {config.name}"
        )
      ]
      for split in SPLITS
    }  # all checked before reading
    checker = bad_input_lib.InputChecker(self.name, self.bad_input)
    return h5_objects.split_generators(self, files, checker)


def builder(
  config: str | ScanObjectNNConfig = "pb_t50_rs",
  data_dir: str | os.PathLike | None = None,
  bad_input: str = "strict",
) -> ScanObjectNN:
  """The builder for a config name (``'pb_t50_rs'``, ``'obj_bg'``, ``'obj_only'``) or a custom
  :class:`ScanObjectNNConfig`. Prepare it with ``builders.prepare_manual(builder(...), dir)``."""
  return builders.make(ScanObjectNN, CONFIGS, config, data_dir, bad_input=bad_input)


def main(argv: list[str]) -> int:
  """``python -m slicetr_jax.data.real.scanobjectnn --manual_dir=DIR [--config=...]``."""
  return builders.manual_main(ScanObjectNN, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
