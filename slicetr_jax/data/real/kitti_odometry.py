"""TFDS builder ``kitti_odometry``: the KITTI odometry benchmark's Velodyne scans with poses.

    python -m slicetr_jax.data.real.kitti_odometry --manual_dir=DIR --config=default \\
        [--data_dir=~/tensorflow_datasets] [--bad_input=skip]
    source = tfds.data_source("kitti_odometry/default", data_dir=...)["train"]

Where to get the data: https://www.cvlibs.net/datasets/kitti/eval_odometry.php (free
registration). Download ``data_odometry_velodyne.zip`` (about 80 GB), ``data_odometry_calib.zip``
and ``data_odometry_poses.zip`` and unpack all three into one folder; each unpacks into
``dataset/``, and that ``dataset/`` folder is the manual_dir:

    dataset/
      sequences/XX/velodyne/NNNNNN.bin   float32 little-endian rows x, y, z, intensity
      sequences/XX/calib.txt             the ``Tr:`` line: Velodyne -> cam0, 3x4 row-major
      poses/XX.txt                       line i: cam0 of frame i -> world, 3x4 row-major

Only sequences 00-10 have poses (11-21 are the benchmark's hidden test set), so only they can
be in a split. Only the sequences of the chosen config need to be present.

What is read and how it is converted:

- ``points``: the .bin file as is, (N, 4) float32 x, y, z, intensity in the Velodyne frame.
- ``pose_matrix``: the Velodyne -> world transform inv(Tr) @ P_i @ Tr (4, 4) float32, where
  P_i is line i of poses/XX.txt as 4x4 and Tr the calib.txt ``Tr``
  (:func:`slicetr_jax.geometry.kitti_camera_to_velodyne`). The world is the Velodyne frame of
  frame 0, so x is forward, y left, z up: cam0's world rotated into the Velodyne axes.
- ``pose``: [x, y, z, roll, pitch, yaw] of that matrix (:func:`slicetr_jax.geometry
  .matrix_to_pose`, R = Rz(yaw) Ry(pitch) Rx(roll)).
- ``sequence_id``: int(XX); ``frame_id``: NNNNNN from the file name (= the poses line, from 0);
  ``num_points``: N; ``empty``: N == 0 (an empty scan is stored and flagged).

Splits come from the config (:class:`KittiOdometryConfig`): ``default`` has ``train`` = 00-07
and ``test`` = 08-10; ``per_sequence`` one split ``seq_XX`` per sequence 00-10; ``seq00`` a single
``train`` = 00 (the shared test fixture). A custom config maps any split names to sequences.

Bad input (:mod:`slicetr_jax.data.real.bad_input`; policy ``'strict'`` by default, or ``'skip'``):

- ``truncated_scan``: a .bin whose size is not a multiple of 16 bytes; the frame is left out.
- ``unreadable_scan``: a .bin the OS cannot read; the frame is left out.
- ``nan_rows``: rows of a scan holding NaN or inf; only those rows are dropped, counted by row.
- ``scan_without_pose``: a .bin whose frame number is beyond the last line of poses/XX.txt.
- ``bad_pose_line``: a poses line holding NaN or inf; its frame is left out, counted by line.
- ``pose_without_scan``: poses lines without a .bin; reported once per sequence, counted by
  pose. Strict raises here whenever a sequence is incomplete (e.g. a partial download).
- ``bad_scan_name``, ``duplicate_scan``: a .bin whose name is not a frame number, or a second
  .bin of the same frame number (``1.bin`` beside ``000001.bin``); left out.

Strict raises :class:`~slicetr_jax.data.real.bad_input.BadInputError` at the first problem,
naming the file; skip leaves the input out and writes the tally to ``bad_input.json`` beside
the records. Not bad input but errors under both policies: a missing sequence, velodyne
folder, calib.txt or poses file (FileNotFoundError naming it), and an unparseable poses or
calib line (ValueError naming ``file:line``): poses are matched to frames by line number, so
a line cannot be dropped without shifting every later frame's pose. A ``Tr`` holding NaN or inf
is an error too (ValueError naming calib.txt).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys
from typing import Iterator, Mapping, Sequence

import numpy as np
import tensorflow_datasets as tfds

from slicetr_jax import geometry
from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input as bad_input_lib
from slicetr_jax.data.real import kitti

DEFAULT_CONFIG = "default"
# Sequences whose ground-truth poses KITTI publishes; 11-21 are the hidden test set.
SEQUENCES_WITH_POSES = tuple(f"{i:02d}" for i in range(11))
_ALL_SEQUENCES = tuple(f"{i:02d}" for i in range(22))


def _sequence_name(sequence: str | int, config: str) -> str:
  """'00'..'10' for '0', 0, '00'...; ValueError for anything else."""
  if isinstance(sequence, (int, np.integer)) and not isinstance(sequence, bool):
    name = f"{int(sequence):02d}"
  elif isinstance(sequence, str) and sequence.isdigit():
    name = f"{int(sequence):02d}"
  else:
    raise ValueError(
      f"kitti_odometry config {config!r}: sequence {sequence!r} is not a "
      "sequence number such as '00'"
    )
  if name not in _ALL_SEQUENCES:
    raise ValueError(
      f"kitti_odometry config {config!r}: no sequence {name}; KITTI odometry has 00-21"
    )
  return name


def _check_splits(
  config: str, splits: Mapping[str, Sequence[str | int]]
) -> dict[str, tuple[str, ...]]:
  """``splits`` with sequence names normalized to '00'..'10'; ValueError on a bad mapping."""
  if not isinstance(splits, Mapping) or not splits:
    raise ValueError(
      f"kitti_odometry config {config!r}: splits must map split names to sequences, got {splits!r}"
    )
  out = {}
  for split, sequences in splits.items():
    if not isinstance(split, str) or not split.isidentifier():
      raise ValueError(
        f"kitti_odometry config {config!r}: split name {split!r} is not an "
        "identifier such as 'train'"
      )
    if isinstance(sequences, (str, int)):  # ("00") is a string, not a tuple: a common slip
      raise ValueError(
        f"kitti_odometry config {config!r}: split {split!r} must list "
        f"sequences, e.g. ('00',), got {sequences!r}"
      )
    names = tuple(_sequence_name(s, config) for s in sequences)
    if not names:
      raise ValueError(f"kitti_odometry config {config!r}: split {split!r} has no sequences")
    if len(set(names)) != len(names):
      raise ValueError(
        f"kitti_odometry config {config!r}: split {split!r} lists a sequence twice: {names}"
      )
    hidden = [s for s in names if s not in SEQUENCES_WITH_POSES]
    if hidden:
      raise ValueError(
        f"kitti_odometry config {config!r}: split {split!r} has sequences "
        f"{', '.join(hidden)}, which have no ground-truth poses (KITTI publishes "
        "poses for 00-10 only)"
      )
    out[split] = names
  return out


class KittiOdometryConfig(tfds.core.BuilderConfig):
  """A BuilderConfig mapping split names to KITTI odometry sequences.

  Attributes:
    splits: split name -> sequences, e.g. {"train": ("00", "01"), "test": ("08",)}. Sequences
      may be given as '0', '00' or 0; they are stored as '00'. Only 00-10 have poses.
  """

  def __init__(self, *, splits: Mapping[str, Sequence[str | int]], **kwargs):
    super().__init__(**kwargs)
    self.splits = _check_splits(self.name, splits)


CONFIGS: dict[str, KittiOdometryConfig] = {
  "default": KittiOdometryConfig(
    name="default",
    description="train: sequences 00-07; test: 08-10.",
    splits={"train": SEQUENCES_WITH_POSES[:8], "test": SEQUENCES_WITH_POSES[8:]},
  ),
  "per_sequence": KittiOdometryConfig(
    name="per_sequence",
    description="One split seq_XX per sequence 00-10.",
    splits={f"seq_{s}": (s,) for s in SEQUENCES_WITH_POSES},
  ),
  "seq00": KittiOdometryConfig(
    name="seq00", description="train: sequence 00 only.", splits={"train": ("00",)}
  ),
}


@dataclasses.dataclass
class _IndexedSequence:
  """One sequence after the up-front checks: which frames to read, and every frame's pose."""

  name: str
  frames: list[tuple[int, pathlib.Path]]  # (frame number, .bin) with a pose, in frame order
  matrices: np.ndarray  # (T, 4, 4) float32 Velodyne -> world, T = lines of poses/XX.txt
  poses: np.ndarray  # (T, 6) float32 [x, y, z, roll, pitch, yaw]


class KittiOdometry(builders.ManualDataMixin, tfds.core.GeneratorBasedBuilder):
  """KITTI odometry Velodyne scans with ground-truth poses (see the module docstring)."""

  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  MANUAL_DOWNLOAD_INSTRUCTIONS = """\
Register at https://www.cvlibs.net/datasets/kitti/eval_odometry.php and download
data_odometry_velodyne.zip, data_odometry_calib.zip and data_odometry_poses.zip. Unpack all
three into the same folder: each makes dataset/. Pass that dataset/ folder as manual_dir:
  dataset/sequences/XX/velodyne/NNNNNN.bin
  dataset/sequences/XX/calib.txt
  dataset/poses/XX.txt   (00-10 only)
Only the sequences of the chosen config are needed.
"""
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = DEFAULT_CONFIG

  def _info(self) -> tfds.core.DatasetInfo:
    return builders.localization_info(
      self,
      __doc__,
      homepage="https://www.cvlibs.net/datasets/kitti/eval_odometry.php",
      citation="""@inproceedings{Geiger2012CVPR,
  author = {Andreas Geiger and Philip Lenz and Raquel Urtasun},
  title = {Are we ready for Autonomous Driving? The KITTI Vision Benchmark Suite},
  booktitle = {Conference on Computer Vision and Pattern Recognition (CVPR)},
  year = {2012}}""",
    )

  def _split_generators(self, dl_manager):
    root = self._manual_root(dl_manager, "sequences")
    splits = self.builder_config.splits
    sequences = list(dict.fromkeys(s for names in splits.values() for s in names))
    # The whole layout first, so a missing folder fails before anything is read.
    builders.require(
      root / "sequences",
      self.name,
      "sequences/XX/ from data_odometry_velodyne.zip and data_odometry_calib.zip",
    )
    builders.require(root / "poses", self.name, "poses/XX.txt from data_odometry_poses.zip")
    for seq in sequences:
      builders.require(root / "sequences" / seq, self.name, f"sequence {seq}")
      builders.require(
        root / "sequences" / seq / "velodyne",
        self.name,
        f"the NNNNNN.bin scans of sequence {seq}, from data_odometry_velodyne.zip",
      )
      builders.require(
        root / "sequences" / seq / "calib.txt",
        self.name,
        f"the calibration of sequence {seq}, from data_odometry_calib.zip",
      )
      builders.require(
        root / "poses" / f"{seq}.txt",
        self.name,
        f"the ground-truth poses of sequence {seq}, from data_odometry_poses.zip",
      )
    # Frame/pose matching for every sequence before writing: under strict, a partial
    # download fails here at once rather than after hours of writing train.
    checker = bad_input_lib.InputChecker(self.name, self.bad_input)
    indexed = {seq: _index_sequence(root, seq, checker) for seq in sequences}
    return self.tallied(
      {split: _examples([indexed[s] for s in names], checker) for split, names in splits.items()},
      checker,
      sources={split: "sequences " + ", ".join(names) for split, names in splits.items()},
    )


def _examples(
  sequences: list[_IndexedSequence], checker: bad_input_lib.InputChecker
) -> Iterator[tuple[str, dict]]:
  """One split's examples."""
  for seq in sequences:
    for frame, path in seq.frames:
      points = _read_scan(path, checker)
      if points is None:
        continue
      yield (
        f"{seq.name}/{frame:06d}",
        {
          "points": points,
          "pose": seq.poses[frame],
          "pose_matrix": seq.matrices[frame],
          "sequence_id": int(seq.name),
          "frame_id": frame,
          "num_points": len(points),
          "empty": len(points) == 0,
        },
      )


def _index_sequence(
  root: pathlib.Path, seq: str, checker: bad_input_lib.InputChecker
) -> _IndexedSequence:
  """Reads one sequence's poses and calibration and matches its scans to poses."""
  poses_path = root / "poses" / f"{seq}.txt"
  calib_path = root / "sequences" / seq / "calib.txt"
  velodyne = root / "sequences" / seq / "velodyne"
  try:
    cam_poses = kitti.read_poses(poses_path)
    tr = kitti.read_velodyne_to_cam(calib_path)
  except ValueError as e:
    # Not bad input to skip: poses are matched to scans by line number, and without Tr no
    # pose of the sequence can be converted.
    raise ValueError(
      f"kitti_odometry: {e} (an error under every bad_input policy: poses are "
      "matched to frames by line number, so a line cannot be left out)"
    ) from e
  if not np.isfinite(tr).all():
    raise ValueError(
      f"kitti_odometry: {calib_path}: 'Tr' holds NaN or inf (an error under "
      f"every bad_input policy: no pose of sequence {seq} converts without it)"
    )
  num_poses = len(cam_poses)
  # float() reads 'nan' and 'inf', so read_poses lets them through. Such a pose is bad input:
  # its frame is left out (the other frames keep their line numbers), never stored as a label.
  finite = np.isfinite(cam_poses).all(axis=(1, 2))
  bad_lines = np.flatnonzero(~finite) + 1
  if len(bad_lines):
    checker.bad(
      "bad_pose_line",
      f"{poses_path}:{bad_lines[0]}",
      f"{len(bad_lines)} of {num_poses} poses hold NaN or inf (lines "
      f"{bad_input_lib.first(map(str, bad_lines))})",
      count=len(bad_lines),
    )

  frames: dict[int, pathlib.Path] = {}
  # Canonical NNNNNN.bin names first, so a stray '1.bin' is the duplicate, not '000001.bin'.
  for path in sorted(velodyne.glob("*.bin"), key=lambda p: (len(p.stem) != 6, p.name)):
    if not path.stem.isdigit():
      checker.bad("bad_scan_name", str(path), "the file name is not a frame number (NNNNNN.bin)")
      continue
    frame = int(path.stem)
    if frame in frames:
      checker.bad(
        "duplicate_scan", str(path), f"a second scan of frame {frame}, beside {frames[frame].name}"
      )
      continue
    if frame >= num_poses:
      checker.bad(
        "scan_without_pose",
        str(path),
        f"frame {frame} has no pose: {poses_path} has {num_poses} lines (frames 0-{num_poses - 1})",
      )
      continue
    if not finite[frame]:
      continue  # counted with its pose line
    frames[frame] = path

  missing = [i for i in range(num_poses) if i not in frames and finite[i]]
  if missing:
    checker.bad(
      "pose_without_scan",
      str(poses_path),
      f"{len(missing)} of {num_poses} poses have no scan in {velodyne} (frames "
      f"{bad_input_lib.first(map(str, missing))})",
      count=len(missing),
      hint="is data_odometry_velodyne.zip fully unpacked?",
    )

  # One batched call per sequence; float32, as stored (JAX runs without x64 here).
  matrices = np.asarray(geometry.kitti_camera_to_velodyne(cam_poses, tr), dtype=np.float32)
  poses = np.asarray(geometry.matrix_to_pose(matrices), dtype=np.float32)
  return _IndexedSequence(seq, sorted(frames.items()), matrices, poses)


def _read_scan(path: pathlib.Path, checker: bad_input_lib.InputChecker) -> np.ndarray | None:
  """The (N, 4) float32 finite rows of one scan, or None when it has to be left out."""
  try:
    points = kitti.read_velodyne_bin(path)
  except ValueError as e:  # the size is not a multiple of 16 bytes
    checker.bad("truncated_scan", str(path), str(e).removeprefix(f"{path}: "))
    return None
  except OSError as e:
    checker.bad("unreadable_scan", str(path), f"cannot read it: {e}")
    return None
  finite = np.isfinite(points).all(axis=1)
  if not finite.all():
    bad_rows = np.flatnonzero(~finite)
    checker.bad(
      "nan_rows",
      str(path),
      f"{len(bad_rows)} of {len(points)} rows hold NaN or inf (rows "
      f"{bad_input_lib.first(map(str, bad_rows))})",
      count=len(bad_rows),
    )
    points = points[finite]
  return np.ascontiguousarray(points, dtype=np.float32)


def builder(
  config: str | KittiOdometryConfig = DEFAULT_CONFIG,
  data_dir: str | os.PathLike | None = None,
  bad_input: str = "strict",
) -> KittiOdometry:
  """The builder for a config name (``'default'``, ``'per_sequence'``, ``'seq00'``) or a custom
  :class:`KittiOdometryConfig`. Generate it with ``builders.prepare_manual(b, manual_dir)``."""
  return builders.make(KittiOdometry, CONFIGS, config, data_dir, bad_input=bad_input)


def main(argv: list[str]) -> int:
  """``python -m slicetr_jax.data.real.kitti_odometry --manual_dir=DIR [--config=...]``."""
  return builders.manual_main(KittiOdometry, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
