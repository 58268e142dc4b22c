"""TFDS builder ``perth_wa``: the Perth-WA LiDAR localization data of the Slice Transformer paper
(Ibrahim et al.) as ``array_record``, read from files the user downloaded (no TensorFlow).

    python -m slicetr_jax.data.real.perth_wa --manual_dir=DIR [--config=default] \\
        [--data_dir=~/tensorflow_datasets] [--bad_input=skip]
    b = builders.prepare_manual(perth_wa.builder("default", data_dir), DIR)
    source = b.as_data_source()["test"]

Where to get it: from the paper's authors (University of Western Australia), who announced
its public release with the code. The paper describes about 30K LiDAR frames of the Perth
CBD (a map of about 4 km²) with 6DoF poses, 20K for training and 10K for testing (2,200 of them
from regions away from the training drives), poses as rotation angles in degrees and
translations in meters.

The release's layout is not known here, so the reader is configurable (:class:`PerthWAConfig`)
and by default assumes the most plausible one:

    DIR/train/pcds/<frame>.pcd        (or frames/<frame>.pcd) one scan per frame, <frame> an
                                      integer, zero padding allowed (000123.pcd)
    DIR/train/poses.txt               (or poses.csv) one line per frame:
                                      frame x y z roll pitch yaw
    DIR/test/...                      the same

A poses file: fields split on whitespace, or on commas for a ``.csv`` file (``delimiter``
overrides); blank lines and lines starting with ``#`` are skipped; a first line in which no
field is a number is taken as a header (``has_header`` overrides). ``pose_columns``
maps frame, x, y, z, roll, pitch, yaw to column indices (0-based) or header names (matched
case-insensitively), so another column order or extra columns (a timestamp) need only a
custom config::

    perth_wa.PerthWAConfig(name="mine", poses_file="gt.csv", frames_subdir="clouds",
                           pose_columns={"frame": "scan", "x": "tx", "y": "ty", "z": "tz",
                                         "roll": "rx", "pitch": "ry", "yaw": "rz"},
                           angles_in="rad")

A frame field may also be a file name (``000123.pcd``, ``pcds/000123.pcd``): its folder and
extension are dropped.

Conversion: angles in degrees (``angles_in='deg'``, per the paper) or radians; the rotation
is taken as R = Rz(yaw)·Ry(pitch)·Rx(roll), the project's convention (an assumption: the
paper does not spell it out). ``pose_matrix`` is [[R, t - origin], [0, 0, 0, 1]], the
sensor-to-world transform, and ``pose`` = ``geometry.matrix_to_pose`` of it (angles in
radians, in that function's ranges). ``origin`` is the config's or, by default, the translation
of the first frame (lowest frame of the first split built) rounded to whole kilometers (z = 0),
subtracted in float64 so that float32 keeps millimeters whatever the world frame (UTM
northings run to 6.5 million meters here); it is recorded in ``builder.info.metadata["origin"]``
(:func:`world_origin`). ``points`` are x, y, z, intensity of each PCD
(:mod:`slicetr_jax.data.real.pcd`), as stored. ``frame_id`` is the frame number, ``sequence_id`` 0
for train and 1 for test (the paper names no drives).

Relative poses (``poses_are='relative'``, the ``relative`` config): the paper builds the ground
truth by chaining each frame's registration, T_g(i) = T_g(i-1)·T_i, from T_0 (identity, or
``initial_pose``). A release that ships the T_i is chained here in float64, in frame order,
over the whole recording (``chain='recording'``: the test frames were skipped from the same
drives) or per split (``chain='split'``). A left-out line breaks the chain: the later frames
of its chain are left out too (``broken_chain``).

Splits: ``train`` and ``test`` (``splits`` may name one), and ``test_widespread``: the test
frames "taken from widespread regions" (the paper's 2,200), when the test folder holds a list
of them (``widespread_file``, default ``widespread.txt``: one frame per line) or when
``widespread_distance`` is set (the test frames farther than that many meters, horizontally,
from every training frame). There is no ``unlabeled`` split: every example must carry a pose,
and frames without one are bad input.

Bad input (:mod:`slicetr_jax.data.real.bad_input`, ``bad_input='strict'`` by default, or
``'skip'``). A missing split folder, scans folder or poses file raises FileNotFoundError naming
it; a poses file that does not fit the config (named columns without a header, a name the
header lacks) raises ValueError naming it. Otherwise, under 'strict' the first problem raises
naming the file (and line); under 'skip' it is left out and counted in ``bad_input.json``:
``bad_pose_line`` (wrong field count, a non-number, a non-integer frame, a non-finite value:
that frame), ``duplicate_pose`` (a second line for a frame: that frame), ``scan_without_pose``
and ``pose_without_scan`` (one report per split, with the count), ``bad_frame_name`` (a scan
whose name is not an integer, or a second file for a frame), ``unreadable_pcd`` (that frame),
``nan_rows`` (those points), ``broken_chain`` (relative poses: the frames after a left-out line),
``widespread_not_in_test`` (a listed frame that is not a test frame with a scan and a pose).
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
from typing import Mapping, Sequence

import jax
import numpy as np
import tensorflow_datasets as tfds

from slicetr_jax import geometry
from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input as bad_input_lib
from slicetr_jax.data.real import pcd

NAME = "perth_wa"
SPLITS = ("train", "test")  # sequence_id = the index here
WIDESPREAD = "test_widespread"  # a subset of test (sequence_id 1)
POSE_KEYS = ("frame", "x", "y", "z", "roll", "pitch", "yaw")
DEFAULT_COLUMNS = {key: index for index, key in enumerate(POSE_KEYS)}


def _names(value: str | Sequence[str], field: str) -> tuple[str, ...]:
  names = (value,) if isinstance(value, str) else tuple(value)
  if not names or not all(isinstance(n, str) and n for n in names):
    raise ValueError(
      f"PerthWAConfig.{field}: expected a name or a sequence of names, got {value!r}"
    )
  return names


class PerthWAConfig(tfds.core.BuilderConfig):
  """Where a Perth-WA copy keeps its scans and poses (see the module docstring).

  Attributes:
    train_dir, test_dir: the split folders, relative to manual_dir.
    frames_subdir: the scans folder inside a split folder, or candidates tried in order.
    frame_ext: the scans' file extension.
    poses_file: the poses file inside a split folder (may be '../poses_train.txt'), or
      candidates tried in order.
    pose_columns: frame, x, y, z, roll, pitch, yaw -> a 0-based column index or a header name.
    angles_in: 'deg' or 'rad'.
    delimiter: the field separator; None splits on whitespace, or on ',' for a '.csv' file.
    has_header: whether the first line is a header; None: when none of its fields is a number.
    splits: the splits to build, of 'train' and 'test'.
    origin: (x, y, z) meters stored as (0, 0, 0), or None for the first frame's translation,
      rounded to kilometers.
    poses_are: 'absolute' (each line is the frame's pose) or 'relative' (each line is T_i, the
      transform from the previous frame's pose, chained T_g(i) = T_g(i-1)·T_i).
    chain: with relative poses, 'recording' (train and test lines together, in frame order) or
      'split' (each split's lines on their own).
    initial_pose: with relative poses, T_0 as (x, y, z, roll, pitch, yaw) in meters and
      ``angles_in``; None is the identity.
    widespread_file: the list of widespread test frames in the test folder, or candidates
      tried in order; when none exists there is no ``test_widespread`` split. None: never.
    widespread_distance: meters; when set, ``test_widespread`` is instead the test frames
      farther than this from every training frame (needs the train split).
  """

  def __init__(
    self,
    *,
    train_dir: str = "train",
    test_dir: str = "test",
    frames_subdir: str | Sequence[str] = ("pcds", "frames"),
    frame_ext: str = ".pcd",
    poses_file: str | Sequence[str] = ("poses.txt", "poses.csv"),
    pose_columns: Mapping[str, int | str] = DEFAULT_COLUMNS,
    angles_in: str = "deg",
    delimiter: str | None = None,
    has_header: bool | None = None,
    splits: Sequence[str] = SPLITS,
    origin: Sequence[float] | None = None,
    poses_are: str = "absolute",
    chain: str = "recording",
    initial_pose: Sequence[float] | None = None,
    widespread_file: str | Sequence[str] | None = ("widespread.txt", "widespread.csv"),
    widespread_distance: float | None = None,
    **kwargs,
  ):
    super().__init__(**kwargs)
    self.split_dirs = {
      "train": _names(train_dir, "train_dir")[0],
      "test": _names(test_dir, "test_dir")[0],
    }
    self.frames_subdir = _names(frames_subdir, "frames_subdir")
    self.poses_file = _names(poses_file, "poses_file")
    if not (isinstance(frame_ext, str) and frame_ext.startswith(".") and len(frame_ext) > 1):
      raise ValueError(f"PerthWAConfig.frame_ext: expected e.g. '.pcd', got {frame_ext!r}")
    self.frame_ext = frame_ext
    if set(pose_columns) != set(POSE_KEYS):
      raise ValueError(
        f"PerthWAConfig.pose_columns: expected the keys {POSE_KEYS}, got {tuple(pose_columns)}"
      )
    for key, column in pose_columns.items():
      ok = (isinstance(column, int) and not isinstance(column, bool) and column >= 0) or (
        isinstance(column, str) and column.strip()
      )
      if not ok:
        raise ValueError(
          f"PerthWAConfig.pose_columns[{key!r}]: expected a column index >= 0 "
          f"or a header name, got {column!r}"
        )
    self.pose_columns = {key: pose_columns[key] for key in POSE_KEYS}
    if angles_in not in ("deg", "rad"):
      raise ValueError(f"PerthWAConfig.angles_in: expected 'deg' or 'rad', got {angles_in!r}")
    self.angles_in = angles_in
    if delimiter is not None and (
      not isinstance(delimiter, str) or not delimiter or delimiter.isspace()
    ):
      raise ValueError(
        f"PerthWAConfig.delimiter: expected None (whitespace) or a separator "
        f"such as ',', got {delimiter!r}"
      )
    self.delimiter = delimiter
    if has_header not in (None, True, False):
      raise ValueError(
        f"PerthWAConfig.has_header: expected None, True or False, got {has_header!r}"
      )
    self.has_header = has_header
    if not splits or any(s not in SPLITS for s in splits):
      raise ValueError(f"PerthWAConfig.splits: expected some of {SPLITS}, got {splits!r}")
    self.splits = tuple(s for s in SPLITS if s in splits)
    if origin is not None and (len(origin) != 3 or not all(math.isfinite(v) for v in origin)):
      raise ValueError(f"PerthWAConfig.origin: expected (x, y, z) meters, got {origin!r}")
    self.origin = None if origin is None else tuple(float(v) for v in origin)
    if poses_are not in ("absolute", "relative"):
      raise ValueError(
        f"PerthWAConfig.poses_are: expected 'absolute' or 'relative', got {poses_are!r}"
      )
    self.poses_are = poses_are
    if chain not in ("recording", "split"):
      raise ValueError(f"PerthWAConfig.chain: expected 'recording' or 'split', got {chain!r}")
    self.chain = chain
    if poses_are == "relative" and chain == "recording" and set(self.splits) != set(SPLITS):
      # One chain runs through both splits' lines: the test poses need every train transform.
      raise ValueError(
        "PerthWAConfig.chain='recording': a chain through the whole recording "
        f"needs both splits, got splits={self.splits}; chain='split' chains each "
        "split on its own"
      )
    if initial_pose is not None and (
      poses_are != "relative"
      or len(initial_pose) != 6
      or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in initial_pose)
    ):
      raise ValueError(
        "PerthWAConfig.initial_pose: expected (x, y, z, roll, pitch, yaw) with "
        f"poses_are='relative', got {initial_pose!r}"
      )
    self.initial_pose = None if initial_pose is None else tuple(float(v) for v in initial_pose)
    self.widespread_file = (
      None if widespread_file is None else _names(widespread_file, "widespread_file")
    )
    if widespread_distance is not None and not (
      isinstance(widespread_distance, (int, float))
      and widespread_distance > 0
      and math.isfinite(widespread_distance)
    ):
      raise ValueError(
        f"PerthWAConfig.widespread_distance: expected meters > 0 or None, got "
        f"{widespread_distance!r}"
      )
    if widespread_distance is not None and set(self.splits) != set(SPLITS):
      raise ValueError(
        "PerthWAConfig.widespread_distance: needs both splits (the distance is "
        f"to the training frames), got splits={self.splits}"
      )
    self.widespread_distance = None if widespread_distance is None else float(widespread_distance)


CONFIGS: dict[str, PerthWAConfig] = {
  "default": PerthWAConfig(
    name="default",
    description="train/ and test/, each with pcds/ (or frames/) and "
    "poses.txt (or poses.csv): frame x y z roll pitch yaw, degrees.",
  ),
  "relative": PerthWAConfig(
    name="relative",
    poses_are="relative",
    description="The default layout, each line "
    "the transform from the previous frame's pose (T_i), chained over the recording.",
  ),
}


def _first(base: pathlib.Path, names: Sequence[str], what: str) -> pathlib.Path:
  """The first of ``base / name`` that exists, else FileNotFoundError naming them all."""
  for name in names:
    if (base / name).exists():
      return base / name
  tried = " or ".join(str(base / n) for n in names)
  raise FileNotFoundError(f"{NAME}: missing {tried} ({what}; set PerthWAConfig to your layout)")


def _frame_token(token: str, ext: str) -> str:
  """'pcds/000123.pcd' -> '000123': a frame field may name the scan's file."""
  token = token.replace("\\", "/").rsplit("/", 1)[-1]
  return token[: -len(ext)] if token.lower().endswith(ext.lower()) else token


def read_poses(
  path: pathlib.Path, config: PerthWAConfig, checker: bad_input_lib.InputChecker
) -> tuple[dict[int, tuple[int, np.ndarray]], set[int]]:
  """Reads one poses file as ``config`` describes it.

  Args:
    path: the poses file.
    config: its delimiter, header, columns and angle unit.
    checker: 'bad_pose_line' and 'duplicate_pose' go to it.

  Returns:
    frame -> (line number, (4, 4) float64 sensor-to-world), and the frames whose lines were
    left out.

  Raises:
    ValueError: the file does not fit the config (named columns without a header, a name the
      header lacks), naming it.
  """
  delimiter = config.delimiter
  if delimiter is None and path.suffix.lower() == ".csv":
    delimiter = ","

  def fields(line: str) -> list[str]:
    if delimiter is None:
      return line.split()
    tokens = [t.strip() for t in line.split(delimiter)]
    while tokens and not tokens[-1]:  # a trailing separator
      tokens.pop()
    return tokens

  rows = [
    (number, fields(line))
    for number, line in enumerate(bad_input_lib.read_text(path).splitlines(), start=1)
    if line.strip() and not line.lstrip().startswith("#")
  ]
  has_header = config.has_header
  if has_header is None:
    # Not 'any field is a non-number': a malformed first data line must be reported as such.
    has_header = bool(rows) and not any(pcd.is_number(t) for t in rows[0][1])
  columns = dict(config.pose_columns)
  width = None
  if has_header:
    if not rows:
      raise ValueError(f"{path}: empty; expected a header line and one line per frame")
    header_line, header = rows.pop(0)
    width = len(header)
    lowered = [h.strip().lower() for h in header]
    for key, column in columns.items():
      if isinstance(column, str):
        if column.strip().lower() not in lowered:
          raise ValueError(
            f"{path}:{header_line}: no column {column!r} (pose_columns"
            f"[{key!r}]) in the header {header}"
          )
        columns[key] = lowered.index(column.strip().lower())
  elif any(isinstance(c, str) for c in columns.values()):
    raise ValueError(
      f"{path}: pose_columns name header columns, but the file has no header "
      f"line (its first line holds only numbers)"
    )
  need = max(columns.values()) + 1
  order = ", ".join(f"{k} = column {columns[k]}" for k in POSE_KEYS)

  parsed: list[tuple[int, int, list[float]]] = []  # (line, frame, [x, y, z, r, p, y])
  left_out: set[int] = set()
  seen: dict[int, int] = {}
  for number, tokens in rows:
    where = f"{path}:{number}"
    frame = (
      pcd.parse_index(_frame_token(tokens[columns["frame"]], config.frame_ext))
      if len(tokens) > columns["frame"]
      else None
    )
    problem = None
    if width is not None and len(tokens) != width:
      problem = f"{len(tokens)} fields; the header has {width}"
    elif len(tokens) < need:
      problem = f"{len(tokens)} fields; expected at least {need} ({order})"
    elif frame is None:
      problem = f"the frame {tokens[columns['frame']]!r} is not an integer"
    else:
      numbers = [tokens[columns[k]] for k in POSE_KEYS[1:]]
      bad = next((v for v in numbers if not pcd.is_number(v)), None)
      if bad is not None:
        problem = f"{bad!r} is not a number ({order})"
      elif not all(math.isfinite(float(v)) for v in numbers):
        problem = "a pose value is not finite"
    if problem is not None:
      if frame is not None:
        left_out.add(frame)  # its scan is then not also reported as without a pose
      checker.bad("bad_pose_line", where, problem)
      continue
    if frame in seen or frame in left_out:
      left_out.add(frame)
      checker.bad(
        "duplicate_pose",
        where,
        f"a second pose for frame {frame}"
        + (f" (the first is on line {seen[frame]})" if frame in seen else "")
        + "; the frame is left out",
      )
      continue
    seen[frame] = number
    parsed.append((number, frame, [float(v) for v in numbers]))

  poses: dict[int, tuple[int, np.ndarray]] = {}
  parsed = [p for p in parsed if p[1] not in left_out]  # both lines of a duplicate go
  if parsed:
    matrices = _matrices(np.array([v for _, _, v in parsed], np.float64), config.angles_in)
    poses = {frame: (number, m) for (number, frame, _), m in zip(parsed, matrices)}
  return poses, left_out


def _matrices(values: np.ndarray, angles_in: str) -> np.ndarray:
  """(K, 4, 4) float64 of (K, 6) rows x, y, z, roll, pitch, yaw, angles in ``angles_in``."""
  angles = np.deg2rad(values[:, 3:]) if angles_in == "deg" else values[:, 3:]
  matrices = np.tile(np.eye(4), (len(values), 1, 1))
  with jax.enable_x64(True):  # float64 rotations: relative poses are multiplied in chains
    matrices[:, :3, :3] = np.asarray(geometry.euler_to_matrix(angles), np.float64)
  matrices[:, :3, 3] = values[:, :3]
  return matrices


def chain_poses(
  relative: Mapping[str, Mapping[int, tuple[int, np.ndarray]]],
  left_out: Mapping[str, set[int]],
  config: PerthWAConfig,
  poses_paths: Mapping[str, pathlib.Path],
  checker: bad_input_lib.InputChecker,
) -> dict[str, dict[int, tuple[int, np.ndarray]]]:
  """Global poses from relative ones, T_g(i) = T_g(i-1)·T_i, T_g(-1) = ``initial_pose``.

  Args:
    relative: split -> frame -> (line number, (4, 4) float64 T_i), from :func:`read_poses`.
    left_out: split -> frames whose lines were left out; the frames after one, in its chain,
      are added (``broken_chain``: their pose is unknown).
    config: ``chain`` ('recording': every split's lines in one chain, in frame order; 'split':
      one chain per split), ``initial_pose`` and ``angles_in``.
    poses_paths: split -> its poses file, for the messages.
    checker: 'duplicate_pose' (a frame in two splits of one chain) and 'broken_chain' go to it.

  Returns:
    split -> frame -> (line number, (4, 4) float64 sensor-to-world).

  The product is ``geometry.chain_transforms`` in float64: in float32 the chain would drift
  by about a millimeter per hundred frames at city scale.
  """
  start = (
    np.eye(4)
    if config.initial_pose is None
    else _matrices(np.array([config.initial_pose], np.float64), config.angles_in)[0]
  )
  groups = [list(relative)] if config.chain == "recording" else [[s] for s in relative]
  out: dict[str, dict[int, tuple[int, np.ndarray]]] = {split: {} for split in relative}
  for group in groups:
    owner: dict[int, str] = {}
    for split in group:
      for frame in sorted(set(relative[split]) | left_out[split]):
        if frame in owner:
          line = relative[split][frame][0] if frame in relative[split] else "?"
          checker.bad(
            "duplicate_pose",
            f"{poses_paths[split]}:{line}",
            f"frame {frame} also has a line in {poses_paths[owner[frame]]}; a chained "
            "recording numbers every frame once",
          )
          left_out[split].add(frame)
          left_out[owner[frame]].add(frame)
        else:
          owner[frame] = split
    broken = None
    kept: list[tuple[str, int]] = []
    dropped: list[tuple[str, int]] = []
    for frame in sorted(owner):
      split = owner[frame]
      if broken is None and frame in left_out[split]:
        broken = (split, frame)
      if broken is None:
        kept.append((split, frame))
      elif frame not in left_out[split]:
        dropped.append((split, frame))
    if kept:
      with jax.enable_x64(True):
        chained = np.asarray(
          geometry.chain_transforms(np.stack([relative[s][f][1] for s, f in kept]), start),
          np.float64,
        )
      for (split, frame), pose in zip(kept, chained):
        out[split][frame] = (relative[split][frame][0], pose)
    if dropped:
      split, frame = dropped[0]
      checker.bad(
        "broken_chain",
        f"{poses_paths[split]}:{relative[split][frame][0]}",
        f"{len(dropped)} frame(s) from frame {frame} on have no pose: relative poses "
        f"chain through every earlier line, and frame {broken[1]}'s "
        f"({poses_paths[broken[0]]}) was left out",
        count=len(dropped),
      )
      for split, frame in dropped:
        left_out[split].add(frame)
  return out


def read_frame_list(
  path: pathlib.Path, ext: str, checker: bad_input_lib.InputChecker
) -> dict[int, int]:
  """frame -> line number of a list of frames: the first field of each line (whitespace or
  commas), a number or a scan's file name; blank lines, ``#`` lines and a header skipped."""
  frames: dict[int, int] = {}
  lines = bad_input_lib.read_text(path).splitlines()
  for number, line in enumerate(lines, start=1):
    token = line.replace(",", " ").split()[0] if line.strip() else ""
    if not token or token.startswith("#"):
      continue
    frame = pcd.parse_index(_frame_token(token, ext))
    if frame is None:
      if not frames and not pcd.is_number(token):
        continue  # a header
      checker.bad("bad_pose_line", f"{path}:{number}", f"{token!r} is not a frame number")
      continue
    frames.setdefault(frame, number)
  return frames


def widespread(
  frames: Mapping[str, list[pcd.Frame]],
  config: PerthWAConfig,
  test_dir: pathlib.Path,
  checker: bad_input_lib.InputChecker,
) -> list[pcd.Frame] | None:
  """The test frames of the ``test_widespread`` split, or None when there is no such split.

  By ``widespread_distance``: the test frames whose horizontal distance to every training
  frame exceeds it. Else by the first ``widespread_file`` in ``test_dir``.
  """
  if "test" not in frames:
    return None
  test = frames["test"]
  if config.widespread_distance is not None:
    train_xy = np.array([m[:2, 3] for _, _, m in frames["train"]], np.float64).reshape(-1, 2)
    test_xy = np.array([m[:2, 3] for _, _, m in test], np.float64).reshape(-1, 2)
    far = np.ones(len(test), bool)
    for lo in range(0, len(test), 1024):  # 1024 x 20K distances at a time: 160 MB at most
      d2 = ((test_xy[lo : lo + 1024, None] - train_xy[None]) ** 2).sum(-1)
      far[lo : lo + 1024] = (d2.min(-1) if len(train_xy) else np.inf) > (
        config.widespread_distance**2
      )
    return [f for f, keep in zip(test, far) if keep]
  path = next(
    (test_dir / n for n in config.widespread_file or () if (test_dir / n).is_file()), None
  )
  if path is None:
    return None
  listed = read_frame_list(path, config.frame_ext, checker)
  have = {index for index, _, _ in test}
  missing = [f for f in listed if f not in have]
  if missing:
    checker.bad(
      "widespread_not_in_test",
      f"{path}:{listed[missing[0]]}",
      f"{len(missing)} listed frame(s) are not test frames with a scan and a pose: "
      + bad_input_lib.first(map(str, missing)),
      count=len(missing),
    )
  return [f for f in test if f[0] in listed]


class PerthWA(builders.ManualDataMixin, tfds.core.GeneratorBasedBuilder):
  """Perth-WA LiDAR scans with 6DoF poses (see the module docstring)."""

  name = NAME
  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = "default"
  MANUAL_DOWNLOAD_INSTRUCTIONS = """\
Get Perth-WA from the Slice Transformer authors (University of Western Australia). The default
config expects manual_dir/train/ and manual_dir/test/, each holding pcds/<frame>.pcd (or
frames/) and poses.txt (or poses.csv) with lines "frame x y z roll pitch yaw" (meters,
degrees). For another layout, build a perth_wa.PerthWAConfig (folders, file names, columns,
delimiter, header, angle unit) and pass it to perth_wa.builder().
"""

  def _info(self) -> tfds.core.DatasetInfo:
    # metadata: the origin, set by _split_generators.
    return builders.localization_info(self, __doc__, metadata=tfds.core.MetadataDict())

  def _split_generators(self, dl_manager):
    config = self.builder_config
    root = self._manual_root(dl_manager, config.split_dirs[config.splits[0]])
    checker = bad_input_lib.InputChecker(self.name, self.bad_input)
    # The whole layout first, so that a missing folder fails before any scan is read.
    layout = {}
    for split in config.splits:
      directory = builders.require(
        root / config.split_dirs[split], NAME, f"the {split} split: a scans folder and a poses file"
      )
      layout[split] = (
        _first(directory, config.frames_subdir, f"the {split} scans, <frame>{config.frame_ext}"),
        _first(directory, config.poses_file, f"the {split} poses, one line per frame"),
      )
    poses, left_out = {}, {}
    for split, (_, poses_path) in layout.items():
      poses[split], left_out[split] = read_poses(poses_path, config, checker)
    if config.poses_are == "relative":
      poses = chain_poses(poses, left_out, config, {s: p for s, (_, p) in layout.items()}, checker)
    frames: dict[str, list[pcd.Frame]] = {}
    for split, (scans_dir, poses_path) in layout.items():
      scans = pcd.index_scans(scans_dir, checker, config.frame_ext)
      frames[split] = pcd.pair(scans, poses[split], left_out[split], scans_dir, poses_path, checker)
    wide = widespread(frames, config, root / config.split_dirs["test"], checker)
    if wide is not None:
      frames[WIDESPREAD] = wide
    # One sequence per split (the paper names no drives); widespread frames keep test's id.
    sequences = {split: [(SPLITS.index(split.split("_")[0]), f)] for split, f in frames.items()}
    origin, examples = pcd.split_examples(sequences, config.origin, checker, f"{NAME}: {root}")
    self.info.metadata["origin"] = list(origin)
    return self.tallied(examples, checker)


def builder(
  config: str | PerthWAConfig = "default",
  data_dir: str | os.PathLike | None = None,
  bad_input: str = "strict",
) -> PerthWA:
  """The builder for a config name ('default') or a custom :class:`PerthWAConfig`.
  Generate it with ``builders.prepare_manual(builder(...), manual_dir)``."""
  return builders.make(PerthWA, CONFIGS, config, data_dir, bad_input=bad_input)


# (3,) float64: the world coordinates of a prepared config's (0, 0, 0).
world_origin = pcd.world_origin


def main(argv: list[str]) -> int:
  """``python -m slicetr_jax.data.real.perth_wa --manual_dir=DIR [--config=default]``."""
  return builders.manual_main(PerthWA, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
