"""TFDS builder ``modelnet40``: ModelNet40 CAD objects, 2048 points each, for classification.

    python -m slicetr_jax.data.real.modelnet40 --manual_dir=DIR [--data_dir=...] [--bad_input=skip]
    builders.prepare_manual(modelnet40.builder(), DIR)
    source = tfds.data_source("modelnet40/default", data_dir=...)["train"]

Data: PointNet's HDF5 release of ModelNet40, ``modelnet40_ply_hdf5_2048.zip`` (originally at
https://shapenet.cs.stanford.edu/media/modelnet40_ply_hdf5_2048.zip, the URL in PointNet's
``provider.py``; that host is often down, and copies of the zip are widely mirrored). Unpack it
so that the manual_dir holds (the manual_dir may also be the inner folder itself)::

    <manual_dir>/modelnet40_ply_hdf5_2048/
        shape_names.txt                 40 class names, one a line, in label order
        train_files.txt, test_files.txt the h5 files of each split (optional, see below)
        ply_data_train0.h5 ... ply_data_train4.h5
        ply_data_test0.h5, ply_data_test1.h5

Each h5 file holds ``data`` (n, 2048, 3) float32 and ``label`` (n, 1) uint8 (``normal``,
``faceId`` in some copies: ignored). The release's point clouds are sampled from the mesh
surfaces and scaled into the unit sphere.

Which files make a split: the base names listed in ``<split>_files.txt`` (whose lines carry a
prefix such as ``data/modelnet40_ply_hdf5_2048/``, dropped), in the listed order; when that file
is absent, ``ply_data_<split>*.h5`` in natural order (train2 before train10). A listed file
that is missing is an error naming it.

Classes: the ``label`` ClassLabel's names are the config's ``class_names``, by default
:data:`CLASSES`, the release's ``shape_names.txt``; the builder checks that file against them
and stops with an error naming its first differing line, since every label would otherwise be
misnamed.

Conversion (:mod:`~slicetr_jax.data.real.h5_objects`): ``points`` (2048, 4) float32 x, y, z,
intensity 0. The release is taken to be y-up (PointNet's augmentation rotates about y as the
up axis), and the project slices objects about z, so with ``up_axis='y'`` (the default) points
are rotated by +90 degrees about x, (x, y, z) -> (x, -z, y). This is an assumption: a custom
config with ``up_axis='z'`` keeps the coordinates as stored. ``object_id``: the object's row in
its split's files read one after another (see h5_objects).

Splits: ``train`` (9,843 objects in the full release) and ``test`` (2,468).

Bad input follows the ``bad_input`` policy ('strict' by default: the first problem raises
BadInputError naming the file, and the object's row; 'skip' leaves it out and counts it in
``bad_input.json`` beside the records). Kinds: ``unreadable_file``, ``missing_field``,
``bad_field``, ``length_mismatch`` (a file left out whole), ``bad_label``, ``empty_object`` (an
object left out), ``nan_rows`` (points dropped); see h5_objects. A missing folder, names file or
h5 file is a FileNotFoundError naming it, under either policy.
"""

from __future__ import annotations

import os
import pathlib
import sys
from typing import Sequence

from absl import logging
import tensorflow_datasets as tfds

# Aliased: the builders' `bad_input` argument (the policy) would hide the module's name.
from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input as bad_input_lib
from slicetr_jax.data.real import h5_objects

FOLDER = "modelnet40_ply_hdf5_2048"
SPLITS = ("train", "test")
# The release's shape_names.txt, in label order.
CLASSES = (
  "airplane",
  "bathtub",
  "bed",
  "bench",
  "bookshelf",
  "bottle",
  "bowl",
  "car",
  "chair",
  "cone",
  "cup",
  "curtain",
  "desk",
  "door",
  "dresser",
  "flower_pot",
  "glass_box",
  "guitar",
  "keyboard",
  "lamp",
  "laptop",
  "mantel",
  "monitor",
  "night_stand",
  "person",
  "piano",
  "plant",
  "radio",
  "range_hood",
  "sink",
  "sofa",
  "stairs",
  "stool",
  "table",
  "tent",
  "toilet",
  "tv_stand",
  "vase",
  "wardrobe",
  "xbox",
)
NUM_CLASSES = len(CLASSES)
# Objects per split in the full release (documentation; the builder takes what it finds).
EXPECTED_COUNTS = {"train": 9843, "test": 2468}


class ModelNet40Config(tfds.core.BuilderConfig):
  """A BuilderConfig with the stored frame's up axis and the class names.

  Attributes:
    up_axis: 'y' (rotated to z up) or 'z' (kept as stored).
    class_names: the ClassLabel names, which ``shape_names.txt`` must equal.
  """

  def __init__(self, *, up_axis: str = "y", class_names: Sequence[str] = CLASSES, **kwargs):
    super().__init__(**kwargs)
    self.up_axis = h5_objects.check_up_axis(up_axis)
    self.class_names = h5_objects.check_class_names(class_names, "modelnet40")


CONFIGS = {
  "default": ModelNet40Config(
    name="default", description="PointNet's HDF5 release, 2048 points, y-up rotated to z-up."
  ),
}


def read_shape_names(path: pathlib.Path) -> list[str]:
  """The class names of a ``shape_names.txt``, one a line; blank lines are ignored."""
  return [line.strip() for line in bad_input_lib.read_text(path).splitlines() if line.strip()]


def check_shape_names(path: pathlib.Path, expected: Sequence[str]) -> None:
  """Raises a ValueError naming ``path:line`` where ``shape_names.txt`` differs from the config's
  class names (under any policy: no object can be labelled without them)."""
  lines = bad_input_lib.read_text(path).splitlines()
  names = [(i, line.strip()) for i, line in enumerate(lines, 1) if line.strip()]
  for k, want in enumerate(expected):
    if k >= len(names):
      raise ValueError(
        f"modelnet40: {path}: holds {len(names)} class names, the config expects "
        f"{len(expected)} (next: {want!r})"
      )
    line, got = names[k]
    if got != want:
      raise ValueError(
        f"modelnet40: {path}:{line}: class {k} is {got!r}, the config expects "
        f"{want!r}; pass a ModelNet40Config with this file's class_names"
      )
  if len(names) > len(expected):
    line, got = names[len(expected)]
    raise ValueError(
      f"modelnet40: {path}:{line}: more class names than the config's "
      f"{len(expected)} (extra: {got!r})"
    )


def split_files(folder: pathlib.Path, split: str) -> list[pathlib.Path]:
  """The h5 files of one split: ``<split>_files.txt``'s base names in order, else
  ``ply_data_<split>*.h5`` in natural order. FileNotFoundError names what is missing."""
  listing = folder / f"{split}_files.txt"
  if listing.exists():
    files, seen = [], set()
    for number, line in enumerate(bad_input_lib.read_text(listing).splitlines(), 1):
      name = pathlib.PurePosixPath(line.strip().replace("\\", "/")).name
      if not name:
        continue
      if name in seen:  # the same objects twice would be two examples with one key
        logging.warning("modelnet40: %s:%d lists %s again; read once", listing, number, name)
        continue
      seen.add(name)
      files.append(
        builders.require(
          folder / name, "modelnet40", f"an h5 file listed in {listing.name} line {number}"
        )
      )
    if not files:
      raise FileNotFoundError(f"modelnet40: {listing} lists no h5 files for {split}")
    return files
  files = sorted(folder.glob(f"ply_data_{split}*.h5"), key=h5_objects.natural_key)
  if not files:
    raise FileNotFoundError(
      f"modelnet40: missing {folder / f'ply_data_{split}*.h5'} (the {split} "
      f"split's h5 files; no {listing.name} either)"
    )
  return files


class ModelNet40(builders.ManualDataMixin, tfds.core.GeneratorBasedBuilder):
  """ModelNet40 from PointNet's HDF5 release (see the module docstring)."""

  name = "modelnet40"  # not TFDS's default from the class name, "model_net40"
  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = "default"
  MANUAL_DOWNLOAD_INSTRUCTIONS = f"""
  Download PointNet's modelnet40_ply_hdf5_2048.zip (the URL in PointNet's provider.py,
  https://shapenet.cs.stanford.edu/media/modelnet40_ply_hdf5_2048.zip, or a mirror) and unpack
  it into manual_dir, so that it holds:
    {FOLDER}/shape_names.txt
    {FOLDER}/train_files.txt, test_files.txt   (optional)
    {FOLDER}/ply_data_train0.h5 ... ply_data_train4.h5
    {FOLDER}/ply_data_test0.h5, ply_data_test1.h5
  """

  def _info(self) -> tfds.core.DatasetInfo:
    return builders.object_info(
      self,
      __doc__,
      self.builder_config.class_names,
      homepage="https://modelnet.cs.princeton.edu/",
      citation="Wu et al., 3D ShapeNets: A Deep Representation for Volumetric Shapes, "
      "CVPR 2015; Qi et al., PointNet, CVPR 2017 (the HDF5 release).",
    )

  def _split_generators(self, dl_manager):
    root = self._manual_root(dl_manager, FOLDER)
    # manual_dir may be the unpacked zip's parent (the documented layout) or the folder itself.
    if (root / "shape_names.txt").exists() and not (root / FOLDER).is_dir():
      folder = root
    else:
      folder = builders.require(root / FOLDER, self.name, f"the unpacked {FOLDER}.zip")
    names = builders.require(
      folder / "shape_names.txt", self.name, "the 40 class names, one a line, in label order"
    )
    config = self.builder_config
    check_shape_names(names, config.class_names)
    files = {split: split_files(folder, split) for split in SPLITS}  # all checked before reading
    checker = bad_input_lib.InputChecker(self.name, self.bad_input)
    return h5_objects.split_generators(self, files, checker)


def builder(
  config: str | ModelNet40Config = "default",
  data_dir: str | os.PathLike | None = None,
  bad_input: str = "strict",
) -> ModelNet40:
  """The builder for a config name (``'default'``) or a custom :class:`ModelNet40Config`.

  Prepare it with ``builders.prepare_manual(builder(...), manual_dir)``.
  """
  return builders.make(ModelNet40, CONFIGS, config, data_dir, bad_input=bad_input)


def main(argv: list[str]) -> int:
  """``python -m slicetr_jax.data.real.modelnet40 --manual_dir=DIR [--config=...]``."""
  return builders.manual_main(ModelNet40, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
