"""Host-side readers for the KITTI odometry benchmark layout.

  dataset/sequences/XX/velodyne/NNNNNN.bin  float32 rows x, y, z, intensity
  dataset/sequences/XX/calib.txt            "KEY: v1 v2 ..." lines (Tr, P0..P3)
  dataset/poses/XX.txt                      one 3x4 row-major cam0 -> world
                                            pose per line

These are plain NumPy (no JAX) so they can run in data-loading workers. Errors
name the offending file, and the line for text files, because a bad file in a
folder of thousands is otherwise hard to find.
"""

from collections.abc import Sequence
import os
import pathlib

import numpy as np

from slicetr_jax.data.real.bad_input import read_text

PathLike = str | os.PathLike

_POINT_BYTES = 16  # Four little-endian float32 per point.


def _existing_file(path: PathLike, what: str) -> pathlib.Path:
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"{what} not found: {path}")
  return path


def _parse_floats(tokens: Sequence[str], where: str, expected: str) -> np.ndarray:
  """Parses tokens as float64, naming `where` and `expected` on failure."""
  values = []
  for token in tokens:
    try:
      values.append(float(token))
    except ValueError:
      raise ValueError(
        f"{where}: could not parse {token!r} as a number; expected {expected}"
      ) from None
  return np.array(values, dtype=np.float64)


def _to_4x4(values: np.ndarray) -> np.ndarray:
  """12 row-major numbers (a 3x4 matrix) -> 4x4 with a [0, 0, 0, 1] row."""
  out = np.eye(4, dtype=np.float64)
  out[:3, :] = values.reshape(3, 4)
  return out


def read_velodyne_bin(path: PathLike) -> np.ndarray:
  """Reads one Velodyne scan.

  Args:
    path: a sequences/XX/velodyne/NNNNNN.bin file.

  Returns:
    (N, 4) float32 rows [x, y, z, intensity] in the Velodyne frame (meters).

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError: the file size is not a multiple of 16 bytes (truncated or not
      a KITTI scan).
  """
  path = _existing_file(path, "Velodyne scan")
  size = path.stat().st_size
  if size % _POINT_BYTES:
    raise ValueError(
      f"{path}: size {size} bytes is not a multiple of {_POINT_BYTES} "
      "(4 float32 x, y, z, intensity per point); the scan is truncated or "
      "not a KITTI Velodyne .bin file"
    )
  # Explicit little-endian: that is how KITTI wrote them, whatever the host.
  points = np.fromfile(path, dtype="<f4").reshape(-1, 4)
  return points.astype(np.float32, copy=False)


def read_poses(path: PathLike) -> np.ndarray:
  """Reads a poses/XX.txt ground-truth file.

  Args:
    path: a text file with one pose per line, 12 numbers forming a 3x4
      row-major [R | t] matrix (cam0 of frame i -> world, i.e. cam0 of frame
      0). Trailing blank lines are allowed; blank lines in between are not,
      since they would shift every later frame index.

  Returns:
    (T, 4, 4) float64 homogeneous poses.

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError: a line does not hold exactly 12 numbers (message
      "path:line: ..."), the file holds no poses, or it is not UTF-8 text.
  """
  path = _existing_file(path, "Poses file")
  lines = read_text(path).rstrip().splitlines()
  expected = "12 numbers (a 3x4 row-major pose matrix)"
  poses = []
  for number, line in enumerate(lines, start=1):
    tokens = line.split()
    where = f"{path}:{number}"
    if len(tokens) != 12:
      raise ValueError(f"{where}: found {len(tokens)} values; expected {expected}")
    poses.append(_to_4x4(_parse_floats(tokens, where, expected)))
  if not poses:
    raise ValueError(f"{path}: no poses; expected one line of {expected} per frame")
  return np.stack(poses)


def read_calib(path: PathLike) -> dict[str, np.ndarray]:
  """Reads a sequences/XX/calib.txt file.

  Args:
    path: a text file of "KEY: v1 v2 ..." lines (blank lines are skipped).

  Returns:
    A dict from key to float64 values: entries with 12 numbers (3x4 row-major
    matrices such as P0..P3 and Tr) become (4, 4) homogeneous matrices, any
    other count stays a flat (n,) array.

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError: a line lacks "KEY:", repeats a key, or holds a value that is
      not a number (message "path:line: ..."), or the file is not UTF-8 text.
  """
  path = _existing_file(path, "Calibration file")
  calib = {}
  for number, line in enumerate(read_text(path).splitlines(), start=1):
    if not line.strip():
      continue
    where = f"{path}:{number}"
    key, sep, rest = line.partition(":")
    key = key.strip()
    if not sep or not key:
      raise ValueError(f"{where}: expected 'KEY: v1 v2 ...', got {line!r}")
    if key in calib:
      raise ValueError(f"{where}: duplicate key {key!r}")
    values = _parse_floats(rest.split(), where, f"numbers after '{key}:'")
    calib[key] = _to_4x4(values) if values.size == 12 else values
  return calib


def read_velodyne_to_cam(path: PathLike) -> np.ndarray:
  """Reads the Velodyne -> cam0 transform `Tr` from a calib.txt file.

  Args:
    path: a sequences/XX/calib.txt file with a "Tr:" line of 12 numbers.

  Returns:
    (4, 4) float64 transform mapping Velodyne points into the cam0 frame.

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError: there is no `Tr` entry, or it is not a 3x4 matrix.
  """
  calib = read_calib(path)
  if "Tr" not in calib:
    found = ", ".join(sorted(calib)) or "none"
    raise ValueError(f"{path}: no 'Tr' entry (Velodyne -> cam0 transform); keys found: {found}")
  tr = calib["Tr"]
  if tr.shape != (4, 4):
    raise ValueError(f"{path}: 'Tr' has {tr.size} values; expected 12 (a 3x4 row-major matrix)")
  return tr
