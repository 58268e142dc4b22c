"""What the HDF5 object-classification builders share
(:mod:`~slicetr_jax.data.real.modelnet40`, :mod:`~slicetr_jax.data.real.scanobjectnn`): their
configs' checks, reading the h5 files under the bad-input policy, the up-axis conversion, and
the split generators.

Both releases store one split as one or more h5 files, each holding

- ``data``: (n, P, 3) float32 x, y, z of n objects of P points (P = 2048 in both releases);
- ``label``: (n,) or (n, 1) integer class indices.

Other datasets (``normal``, ``faceId``, ``mask``) are ignored.

An example is one object: ``points`` (P', 4) float32 x, y, z, intensity 0 (neither release has
intensity) after the up-axis conversion and with non-finite rows dropped; ``label``;
``object_id``; ``num_points`` = P'. The features are ``builders.object_features``, as
``synthetic_objects``'s.

``object_id`` is the object's row in its split's files read one after another, in the order
the builder lists them (row r of a file that follows files of n1, n2, ... objects is
n1 + n2 + ... + r). Objects left out under ``bad_input='skip'`` keep their ids reserved, so the
ids still match the release's rows; a file left out whole counts as 0 rows, since its size is
not always known (an unreadable file), and only then do later ids shift (``bad_input.json``
names the file).

Bad input (:mod:`~slicetr_jax.data.real.bad_input`; ``where`` is the file, or
``"<file>: object <row>"``):

=================  ==============================================  =============================
kind               what                                            under 'skip'
=================  ==============================================  =============================
unreadable_file    h5py cannot open or read the file (OSError)     the file is left out, 1
missing_field      no ``data`` or no ``label`` dataset             the file is left out, 1
bad_field          ``data`` not (n, P, 3), ``label`` not (n,) or   the file is left out, 1
                   (n, 1), or not numeric
length_mismatch    ``data`` and ``label`` differ in length         the file is left out, 1
bad_label          a label outside [0, number of classes) or not   the object is left out, 1
                   a whole number
nan_rows           points with a NaN or infinite coordinate        those points are dropped, 1
                                                                   per point
empty_object       an object with no (finite) points left          the object is left out, 1
=================  ==============================================  =============================
"""

from __future__ import annotations

import pathlib
import re
from typing import Iterable, Iterator, Mapping, Sequence

import h5py
import numpy as np

from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input

UP_AXES = ("y", "z")

# A rotation by +90 degrees about x, (x, y, z) -> (x, -z, y): the y-up frame's up vector
# (0, 1, 0) goes to (0, 0, 1). A proper rotation (det +1), not an axis swap, so that shapes are
# not mirrored (a mirrored chair is still a chair, but a mirrored scan is not a real scan).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], np.float32)


def check_up_axis(up_axis: str) -> str:
  """``up_axis`` if it is one of :data:`UP_AXES`, else a ValueError."""
  if up_axis not in UP_AXES:
    raise ValueError(f"up_axis: expected one of {UP_AXES}, got {up_axis!r}")
  return up_axis


def to_points(xyz: np.ndarray, up_axis: str) -> np.ndarray:
  """The ``points`` feature of an object.

  Args:
    xyz: (P, 3) finite x, y, z as stored.
    up_axis: the stored frame's up axis; 'y' is rotated to z up (:data:`Y_UP_TO_Z_UP`), 'z' is
      kept as is.

  Returns:
    (P, 4) float32 x, y, z (z up), intensity 0.
  """
  xyz = np.asarray(xyz, np.float32)
  if check_up_axis(up_axis) == "y":
    xyz = xyz @ Y_UP_TO_Z_UP.T  # exact: every product is by 0 or +-1
  return np.concatenate([xyz, np.zeros((len(xyz), 1), np.float32)], axis=1)


def check_class_names(names: Sequence[str], dataset: str) -> tuple[str, ...]:
  """``names`` as a tuple, or a ValueError when they are empty, blank or repeated."""
  names = tuple(names)
  if not names or not all(isinstance(n, str) and n.strip() for n in names):
    raise ValueError(f"{dataset}: class_names must be non-empty strings, got {names!r}")
  if len(set(names)) != len(names):
    raise ValueError(f"{dataset}: class_names are repeated: {names!r}")
  return names


def natural_key(path: pathlib.Path) -> list:
  """Sorts ``x2.h5`` before ``x10.h5``."""
  return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def _then(checker: bad_input.InputChecker, action: str) -> str:
  """What 'skip' does about a problem, for its message (under 'strict' nothing is done)."""
  return f"; {action}" if checker.policy == "skip" else ""


def read_file(
  path: pathlib.Path, checker: bad_input.InputChecker
) -> tuple[np.ndarray, np.ndarray] | None:
  """The objects of one h5 file, or None when the file is left out (reported to ``checker``).

  Args:
    path: the h5 file.
    checker: the bad-input policy; it raises under 'strict'. Labels are checked per object,
      by :func:`examples`.

  Returns:
    ``data`` (n, P, 3) and ``label`` (n,), with the dtypes stored, or None.
  """
  where = str(path)
  try:
    with h5py.File(path, "r") as f:
      missing = [k for k in ("data", "label") if k not in f]
      if missing:
        checker.bad(
          "missing_field",
          where,
          f"no {' or '.join(map(repr, missing))} dataset (it holds: "
          f"{', '.join(sorted(f.keys())) or 'nothing'})" + _then(checker, "the file is left out"),
        )
        return None
      fields = {k: f[k] for k in ("data", "label")}
      for key, field in fields.items():
        if not isinstance(field, h5py.Dataset):
          checker.bad(
            "bad_field",
            where,
            f"{key!r} is a group, not a dataset" + _then(checker, "the file is left out"),
          )
          return None
      data, label = fields["data"], fields["label"]
      shape_ok = len(data.shape) == 3 and data.shape[2] == 3
      label_ok = len(label.shape) == 1 or (len(label.shape) == 2 and label.shape[1] == 1)
      numeric = all(np.issubdtype(v.dtype, np.number) for v in (data, label))
      if not (shape_ok and label_ok and numeric):
        checker.bad(
          "bad_field",
          where,
          f"expected 'data' (n, P, 3) and 'label' (n,) or (n, 1), numeric; got "
          f"'data' {data.shape} {data.dtype} and 'label' {label.shape} "
          f"{label.dtype}" + _then(checker, "the file is left out"),
        )
        return None
      if data.shape[0] != label.shape[0]:
        checker.bad(
          "length_mismatch",
          where,
          f"'data' holds {data.shape[0]} objects and 'label' {label.shape[0]}"
          + _then(checker, "the file is left out"),
        )
        return None
      # Whole arrays at once: a corrupt chunk then fails here, before any object is written.
      points, labels = data[()], label[()].reshape(-1)
  except OSError as e:
    checker.bad(
      "unreadable_file",
      where,
      f"h5py cannot read it ({e})"
      + _then(checker, "the whole file is left out, its objects uncounted"),
      hint="download it again",
    )
    return None
  return points, labels


def examples(
  files: Iterable[pathlib.Path],
  checker: bad_input.InputChecker,
  class_names: Sequence[str],
  up_axis: str,
) -> Iterator[tuple[str, dict]]:
  """The (key, example) pairs of one split's h5 files, read in the given order.

  Keys are ``"<file name>/<row>"``; see the module docstring for ``object_id`` and what
  happens to bad input.
  """
  num_classes = len(class_names)
  first_id = 0
  for path in files:
    read = read_file(path, checker)
    if read is None:
      continue
    data, labels = read
    for row in range(len(data)):
      where = f"{path}: object {row}"
      label = labels[row]
      if not (np.isfinite(label) and label == np.floor(label) and 0 <= label < num_classes):
        checker.bad(
          "bad_label",
          where,
          f"label {label} is not a class index in "
          f"[0, {num_classes})" + _then(checker, "the object is left out"),
        )
        continue
      xyz = data[row]
      finite = np.isfinite(xyz).all(axis=1)
      dropped = int(len(finite) - finite.sum())
      if dropped:
        checker.bad(
          "nan_rows",
          where,
          f"{dropped} of {len(xyz)} points have a NaN or infinite "
          "coordinate" + _then(checker, "those points are dropped"),
          count=dropped,
        )
        xyz = xyz[finite]
      if not checker.ok(
        len(xyz) > 0,
        "empty_object",
        where,
        "no points" + (" left" if dropped else "") + _then(checker, "the object is left out"),
      ):
        continue
      points = to_points(xyz, up_axis)
      yield (
        f"{path.name}/{row:06d}",
        {
          "points": points,
          "label": int(label),
          "object_id": first_id + row,
          "num_points": len(points),
        },
      )
    first_id += len(data)


def split_generators(
  builder: builders.ManualDataMixin,
  files: Mapping[str, Sequence[pathlib.Path]],
  checker: bad_input.InputChecker,
) -> dict[str, Iterator[tuple[str, dict]]]:
  """The split generators of a modelnet40 or scanobjectnn ``builder`` (its config has
  ``class_names`` and ``up_axis``): split -> its h5 files, read in that order. Counted and
  tallied by ``builders.ManualDataMixin.tallied``; the tally also lists the files."""
  config = builder.builder_config
  return builder.tallied(
    {
      split: examples(paths, checker, config.class_names, config.up_axis)
      for split, paths in files.items()
    },
    checker,
    sources={split: "files " + bad_input.first(map(str, paths)) for split, paths in files.items()},
    extra={"files": {split: [str(p) for p in paths] for split, paths in files.items()}},
  )
