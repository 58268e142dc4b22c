"""PCD scans as (N, 4) float32 x, y, z, intensity, read with the maintained parser ``pypcd4``.

    points = pcd.read_points("pcds/1.pcd")          # (N, 4) float32
    pcd.write_points("1.pcd", points, "binary_compressed")

Any PCD that ``pypcd4`` parses is accepted: ``ascii``, ``binary`` or ``binary_compressed`` data,
organized (``HEIGHT`` > 1) or not, any numeric field types (they are cast to float32), and any
extra fields (ring, timestamp, ...: they are ignored). ``x``, ``y`` and ``z`` must be present.
Intensity is the first of :data:`INTENSITY_FIELDS` the file has, as stored (no rescaling:
drivers write 0-1 or 0-255); a file with none of them gets intensity 0.

A file that cannot be parsed (garbage bytes, a header pypcd4 rejects, fewer points than the
header declares, no x/y/z) raises ``ValueError`` naming it. :func:`read_checked` turns that
into the bad-input policy of :mod:`slicetr_jax.data.real.bad_input` (kind ``'unreadable_pcd'``) and
also handles rows holding NaN (kind ``'nan_rows'``), for the real-data builders.

The PCD localization builders (``apollo_southbay``, ``perth_wa``) share the rest: a folder of
``<index>.pcd`` scans (:func:`index_scans`), paired with the poses read from a text file
(:func:`pair`), becomes TFDS examples with ``builders.localization_features``
(:func:`examples`, :func:`split_examples`), translations relative to an origin
(:func:`auto_origin`, recorded in the builder's metadata: :func:`world_origin`).
"""

from __future__ import annotations

import os
import pathlib
import re
from typing import Iterable, Iterator, Mapping, Sequence

import numpy as np
from pypcd4 import Encoding, PointCloud

from slicetr_jax import geometry
from slicetr_jax.data.real import bad_input

PathLike = str | os.PathLike

# Field names taken as intensity, in order of preference (PCL writes 'intensity'; some tools
# shorten it to 'i'; KITTI-derived clouds say 'reflectance'; SemanticKITTI says 'remission').
INTENSITY_FIELDS = ("intensity", "i", "reflectance", "remission")
ENCODINGS = ("ascii", "binary", "binary_compressed")


def read_points(path: PathLike) -> np.ndarray:
  """Reads one PCD scan.

  Args:
    path: a ``.pcd`` file.

  Returns:
    (N, 4) float32 rows x, y, z, intensity, in the file's order (NaN rows are kept: a dense
    organized cloud marks missing returns so, and what to do with them is the caller's call).

  Raises:
    FileNotFoundError: the file does not exist.
    ValueError: the file is not a PCD pypcd4 can parse, holds fewer points than its header
      says, or has no x, y, z fields; the message names the file.
  """
  path = pathlib.Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"PCD file not found: {path}")
  try:
    cloud = PointCloud.from_path(path)
    # A 0-d record array when an ascii file holds a single point.
    data = np.atleast_1d(cloud.pc_data)
    declared = cloud.points
  except Exception as e:  # pypcd4 raises many kinds here (pydantic, lzf, numpy, unicode ...)
    detail = (str(e).splitlines() or [""])[0][:200]  # pydantic's messages run to many lines
    raise ValueError(f"{path}: unreadable PCD file ({type(e).__name__}: {detail})") from None
  names = data.dtype.names or ()
  if len(data) != declared:
    # A truncated binary body that is still a whole number of rows reads back short.
    raise ValueError(
      f"{path}: unreadable PCD file (the header declares {declared} points, "
      f"the data holds {len(data)}; the file is truncated)"
    )
  missing = [f for f in ("x", "y", "z") if f not in names]
  if missing:
    raise ValueError(
      f"{path}: unreadable PCD file (no field {', '.join(missing)}; fields: "
      f"{', '.join(cloud.metadata.fields)})"
    )
  out = np.zeros((len(data), 4), np.float32)
  for column, field in enumerate(("x", "y", "z")):
    out[:, column] = data[field]
  intensity = next((f for f in INTENSITY_FIELDS if f in names), None)
  if intensity is not None:
    out[:, 3] = data[intensity]
  return out


def write_points(path: PathLike, points: np.ndarray, encoding: str = "binary_compressed") -> None:
  """Writes (N, 4) x, y, z, intensity (or (N, 3) x, y, z) as a float32 PCD file.

  Args:
    path: the ``.pcd`` file to write.
    points: (N, 3) or (N, 4) numbers.
    encoding: 'ascii', 'binary' or 'binary_compressed'.
  """
  if encoding not in ENCODINGS:
    raise ValueError(f"encoding: expected one of {ENCODINGS}, got {encoding!r}")
  points = np.asarray(points, np.float32)
  if points.ndim != 2 or points.shape[1] not in (3, 4):
    raise ValueError(f"points: expected (N, 3) or (N, 4), got shape {points.shape}")
  cloud = (
    PointCloud.from_xyzi_points(points)
    if points.shape[1] == 4
    else PointCloud.from_xyz_points(points)
  )
  cloud.save(pathlib.Path(path), encoding=Encoding(encoding))


def read_checked(path: pathlib.Path, checker: bad_input.InputChecker) -> np.ndarray | None:
  """:func:`read_points` under a bad-input policy.

  Args:
    path: a ``.pcd`` file.
    checker: the builder's checker. Under 'strict' an unreadable file (unparseable, or not a
      readable file at all) or a NaN row raises ``BadInputError`` naming the file; under
      'skip' an unreadable file is counted (``'unreadable_pcd'``) and None returned, and NaN
      rows are dropped and counted (``'nan_rows'``, one per row).

  Returns:
    (N, 4) float32 points without NaN, or None for an unreadable file under 'skip'.
  """
  try:
    points = read_points(path)
  except ValueError as e:
    checker.bad("unreadable_pcd", str(path), str(e).removeprefix(f"{path}: "))
    return None
  except OSError as e:  # listed by the folder's glob, yet not a readable file (a dangling link)
    checker.bad("unreadable_pcd", str(path), f"cannot read it: {e}")
    return None
  nan = ~np.isfinite(points).all(axis=1)
  if nan.any():
    first = int(np.argmax(nan))
    checker.bad(
      "nan_rows",
      str(path),
      f"{int(nan.sum())} of {len(points)} points hold NaN or Inf (the first is point {first})",
      count=int(nan.sum()),
      hint="a dense organized cloud marks missing returns so",
    )
    points = points[~nan]
  return points


# --- scan folders paired with poses, for the localization builders ---------------------------

Frame = tuple[int, pathlib.Path, np.ndarray]  # (index, scan, (4, 4) float64 sensor-to-world)


def is_number(token: str) -> bool:
  """Whether a pose file's field parses as a float ('nan' and 'inf' do)."""
  try:
    float(token)
  except ValueError:
    return False
  return True


def parse_index(token: str) -> int | None:
  """A frame index from a pose file ('12', '000012', '12.0'), or None when it is not one."""
  try:
    value = float(token)
  except ValueError:
    return None
  return int(value) if value.is_integer() and 0 <= value < 2**31 else None


def index_scans(
  directory: pathlib.Path, checker: bad_input.InputChecker, ext: str = ".pcd"
) -> dict[int, pathlib.Path]:
  """The ``<index><ext>`` scans of a folder (index a non-negative integer, zero padding allowed).

  Other files are ignored; a file with the extension whose name is not an integer is bad
  input (``'bad_frame_name'``), left out under 'skip'.

  Returns:
    index -> path, sorted by index.
  """
  scans: dict[int, pathlib.Path] = {}
  for path in sorted(directory.glob(f"*{ext}")):
    stem = path.name[: -len(ext)]
    if not checker.ok(
      re.fullmatch(r"[0-9]{1,9}", stem) is not None,
      "bad_frame_name",
      str(path),
      f"the name is not an integer frame index (<index>{ext})",
    ):
      continue
    if checker.ok(
      int(stem) not in scans,
      "bad_frame_name",
      str(path),
      f"a second file for frame {int(stem)} (the first is {scans.get(int(stem))})",
    ):
      scans[int(stem)] = path
  return dict(sorted(scans.items()))


def pair(
  scans: Mapping[int, pathlib.Path],
  poses: Mapping[int, tuple[int, np.ndarray]],
  left_out: Iterable[int],
  scans_dir: pathlib.Path,
  poses_path: pathlib.Path,
  checker: bad_input.InputChecker,
) -> list[Frame]:
  """The frames that have both a scan and a pose.

  Args:
    scans: index -> scan file (:func:`index_scans`).
    poses: index -> (line number, (4, 4) pose) of the good pose lines.
    left_out: indices of pose lines already reported as bad: their scans are not reported again.
    scans_dir, poses_path: the scans' folder and the pose file, for the messages.
    checker: scans without a pose (``'scan_without_pose'``) and pose lines without a scan
      (``'pose_without_scan'``) are reported to it, once per kind with the count.

  Returns:
    (index, scan, pose) sorted by index.
  """
  left_out = set(left_out)
  no_pose = [i for i in scans if i not in poses and i not in left_out]
  if no_pose:
    checker.bad(
      "scan_without_pose",
      str(scans[no_pose[0]]),
      f"{len(no_pose)} scan(s) have no line in {poses_path.name}: "
      + bad_input.first(scans[i].name for i in no_pose),
      count=len(no_pose),
    )
  no_scan = [i for i in sorted(poses) if i not in scans]
  if no_scan:
    checker.bad(
      "pose_without_scan",
      f"{poses_path}:{poses[no_scan[0]][0]}",
      f"{len(no_scan)} pose line(s) have no scan in {scans_dir}: frame "
      + bad_input.first(str(i) for i in no_scan),
      count=len(no_scan),
    )
  return [(i, path, poses[i][1]) for i, path in scans.items() if i in poses]


def auto_origin(frames: Iterable[Frame]) -> tuple[float, float, float]:
  """The first frame's translation rounded to whole kilometers, z = 0: an origin that keeps
  float32 translations at millimeters (UTM coordinates run to millions of meters).

  Raises:
    ValueError: there is no frame.
  """
  for _, _, matrix in frames:
    return (float(round(matrix[0, 3], -3)), float(round(matrix[1, 3], -3)), 0.0)
  raise ValueError("no frame with both a scan and a pose to take the origin from")


def examples(
  frames: list[Frame], sequence_id: int, origin: np.ndarray, checker: bad_input.InputChecker
) -> Iterator[tuple[str, dict]]:
  """TFDS examples of one sequence, with ``synthetic_town``'s features.

  Args:
    frames: (index, scan, (4, 4) float64 sensor-to-world) of the sequence.
    sequence_id: its ``sequence_id``.
    origin: (3,) float64 world point stored as (0, 0, 0).
    checker: for :func:`read_checked`.

  Yields:
    (key "<sequence_id:05d>_<index:06d>", example): ``points`` (N, 4) float32, ``pose`` (6,)
    [x, y, z, roll, pitch, yaw] of ``pose_matrix`` (4, 4) float32 (translation minus
    ``origin``, subtracted in float64), ``sequence_id``, ``frame_id`` = index, ``num_points``,
    ``empty``.
  """
  if not frames:
    return
  matrices = np.stack([m for _, _, m in frames])
  matrices[:, :3, 3] -= origin  # in float64, before float32 rounds meters away
  poses = np.asarray(geometry.matrix_to_pose(matrices.astype(np.float32)))
  for (index, path, _), matrix, pose in zip(frames, matrices, poses):
    points = read_checked(path, checker)
    if points is None:
      continue
    yield (
      f"{sequence_id:05d}_{index:06d}",
      {
        "points": points,
        "pose": pose.astype(np.float32),
        "pose_matrix": matrix.astype(np.float32),
        "sequence_id": sequence_id,
        "frame_id": index,
        "num_points": len(points),
        "empty": len(points) == 0,
      },
    )


def split_examples(
  splits: Mapping[str, Sequence[tuple[int, list[Frame]]]],
  origin: Sequence[float] | None,
  checker: bad_input.InputChecker,
  where: str,
) -> tuple[tuple[float, float, float], dict[str, Iterator[tuple[str, dict]]]]:
  """The origin and each split's examples.

  Args:
    splits: split -> its sequences, (sequence_id, frames), in order.
    origin: the config's (x, y, z), or None for :func:`auto_origin` of the first frame.
    checker: for :func:`read_checked`.
    where: the dataset and folder, for the error when there is no frame to take the origin from.

  Returns:
    The origin, and split -> the :func:`examples` of its sequences one after another.
  """
  if origin is None:
    try:
      origin = auto_origin(
        f for sequences in splits.values() for _, frames in sequences for f in frames
      )
    except ValueError as e:
      raise ValueError(f"{where}: {e}") from None
  origin = tuple(float(v) for v in origin)

  def split(sequences: Sequence[tuple[int, list[Frame]]]) -> Iterator[tuple[str, dict]]:
    for sequence_id, frames in sequences:
      yield from examples(frames, sequence_id, np.asarray(origin, np.float64), checker)

  return origin, {name: split(sequences) for name, sequences in splits.items()}


def world_origin(b) -> np.ndarray:
  """(3,) float64: the world coordinates of a prepared PCD localization builder's (0, 0, 0)."""
  return np.asarray(b.info.metadata["origin"], np.float64)
