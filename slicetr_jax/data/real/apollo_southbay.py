"""TFDS builder ``apollo_southbay``: Baidu's Apollo-SouthBay LiDAR localization data (L3-Net,
CVPR 2019) as ``array_record``, read from files the user downloaded (no TensorFlow).

    python -m slicetr_jax.data.real.apollo_southbay --manual_dir=DIR --config=ColumbiaPark \\
        [--data_dir=~/tensorflow_datasets] [--bad_input=skip]
    b = builders.prepare_manual(apollo_southbay.builder("ColumbiaPark", data_dir), DIR)
    source = b.as_data_source()["train"]

Where to get it: Baidu's Apollo open data platform (apollo.auto, "Apollo-SouthBay"), after a
free registration and a licence agreement. It cannot be downloaded automatically.

Layout. ``manual_dir`` holds, for each route, its kinds of data (``TrainData``, ``TestData``,
``MapData``) in either nesting; folder names match case-insensitively (``Highway237`` and
``HighWay237`` are the same route):

    DIR/TrainData/ColumbiaPark/2018-10-03/...     the release's own nesting (kind first), or
    DIR/ColumbiaPark/TrainData/2018-10-03/...     route first

Under a route's kind folder sit its sessions: every folder (at most 3 levels down, e.g.
``2018-09-21/2``) holding ``pcds/`` or ``poses/``. A session holds

    pcds/<index>.pcd        one LiDAR scan per file, index an integer (1.pcd, 2.pcd, ...)
    poses/gt_poses.txt      lines "index timestamp x y z qx qy qz qw", space-separated

What is read and how it is converted:

- ``points``: x, y, z and intensity of each PCD (:mod:`slicetr_jax.data.real.pcd`), in the LiDAR
  frame as stored; intensity as stored, not rescaled (its range is the sensor driver's; it was
  not checked on the release).
- A pose line is the LiDAR's pose in the world: translation (x, y, z) meters and the unit
  quaternion (qx, qy, qz, qw), Hamilton convention, scalar last. :func:`quaternion_to_matrix`
  turns it into R; ``pose_matrix`` is [[R, t - origin], [0, 0, 0, 1]] and ``pose`` is
  ``geometry.matrix_to_pose`` of it: [x, y, z, roll, pitch, yaw] with
  R = Rz(yaw)·Ry(pitch)·Rx(roll).
- ``origin``: the world coordinates are UTM-sized (millions of meters), where float32 keeps
  only about half a meter, so every translation is stored relative to one origin, subtracted in
  float64. It is the config's ``origin`` or, by default, the translation of the first frame
  (of the first split in train, test, map order, its first route in ``routes`` order, first
  session, lowest index) rounded to whole kilometers, z = 0. It is recorded in
  ``builder.info.metadata["origin"]`` (see :func:`world_origin`); add it back for world
  coordinates. Different configs may pick different origins.
- ``frame_id`` is the PCD index. ``sequence_id`` = 1000 · route + 100 · split + session: route
  the index in :data:`ROUTES` (BaylandsToSeafood 0 ... SunnyvaleBigloop 5), split 0 for
  TrainData, 1 for TestData, 2 for MapData, session the index of the session folder within
  that route and kind, its relative paths sorted (so ColumbiaPark's test data is 1100). The same
  frame gets the same sequence_id in every config.
- ``num_points`` and ``empty`` as in ``synthetic_town`` (a scan with no points is kept, flagged).

Configs (:data:`CONFIGS`): one per route, named as the release's folders (``ColumbiaPark``,
``HighWay237``, ...), and ``all`` (every route). Splits: ``train`` (TrainData) and ``test``
(TestData). SunnyvaleBigloop has no TrainData in the release (it tests generalization to an
unseen area), so its config has ``test`` only and ``all`` trains on the other five routes.
MapData (the mapping drives) is not read by default; a custom config with
``splits=("train", "test", "map")`` adds it as a ``map`` split.

Bad input (:mod:`slicetr_jax.data.real.bad_input`, policy ``bad_input='strict'`` by default, or
``'skip'``): a missing route, kind folder, ``pcds/`` or ``poses/gt_poses.txt`` always raises
FileNotFoundError naming the path. Otherwise, under 'strict' the first problem raises naming
the file (and line); under 'skip' it is left out and counted in ``bad_input.json`` beside the
records:

=====================  =====================================================  ===============
kind                   what                                                   left out
=====================  =====================================================  ===============
``bad_pose_line``      a pose line without 9 fields, a non-number, a non-     that frame
                       integer index, non-finite values, a zero quaternion
``duplicate_pose``     a second line for an index                             that frame
``scan_without_pose``  a PCD whose index has no pose line (one report per     those scans
                       session, counting them)
``pose_without_scan``  a pose line without its PCD (one report per session)   those lines
``bad_frame_name``     a ``.pcd`` in ``pcds/`` whose name is not an integer   that file
``unreadable_pcd``     a PCD pypcd4 cannot parse, or that cannot be read      that frame
``nan_rows``           points holding NaN or Inf (counted per point)          those points
=====================  =====================================================  ===============
"""

from __future__ import annotations

import math
import os
import pathlib
import sys
from typing import Sequence

import numpy as np
import tensorflow_datasets as tfds

from slicetr_jax.data import builders
from slicetr_jax.data.real import bad_input as bad_input_lib
from slicetr_jax.data.real import pcd

NAME = "apollo_southbay"
# The release's route folders, in sequence_id order.
ROUTES = (
  "BaylandsToSeafood",
  "ColumbiaPark",
  "HighWay237",
  "MathildaAVE",
  "SanJoseDowntown",
  "SunnyvaleBigloop",
)
# split -> the kind folder it reads.
KINDS = {"train": "TrainData", "test": "TestData", "map": "MapData"}
# The kinds each route has in the release: SunnyvaleBigloop has no TrainData (an unseen area).
ROUTE_SPLITS = {route: ("train", "test", "map") for route in ROUTES}
ROUTE_SPLITS["SunnyvaleBigloop"] = ("test", "map")
POSES_FILE = pathlib.Path("poses") / "gt_poses.txt"
_SESSION_DEPTH = 3  # session folders sit at most this deep under a route's kind folder
_MAX_SESSIONS = 100  # sessions per route and kind that sequence_id can tell apart


class ApolloSouthBayConfig(tfds.core.BuilderConfig):
  """A BuilderConfig naming the routes and splits to read.

  Attributes:
    routes: route folder names, a subset of :data:`ROUTES`.
    splits: any of 'train', 'test', 'map'; a route contributes to the splits it has
      (:data:`ROUTE_SPLITS`).
    origin: (x, y, z) meters subtracted from every translation, or None to take it from the
      first pose read (see the module docstring).
  """

  def __init__(
    self,
    *,
    routes: Sequence[str] = ROUTES,
    splits: Sequence[str] = ("train", "test"),
    origin: Sequence[float] | None = None,
    **kwargs,
  ):
    super().__init__(**kwargs)
    unknown = [r for r in routes if r not in ROUTES]
    if unknown or not routes:
      raise ValueError(f"ApolloSouthBayConfig.routes: expected some of {ROUTES}, got {routes!r}")
    bad = [s for s in splits if s not in KINDS]
    if bad or not splits:
      raise ValueError(
        f"ApolloSouthBayConfig.splits: expected some of {tuple(KINDS)}, got {splits!r}"
      )
    if origin is not None and (len(origin) != 3 or not all(math.isfinite(v) for v in origin)):
      raise ValueError(f"ApolloSouthBayConfig.origin: expected (x, y, z) meters, got {origin!r}")
    self.routes = tuple(routes)
    self.splits = tuple(s for s in KINDS if s in splits)  # a fixed order: train, test, map
    self.origin = None if origin is None else tuple(float(v) for v in origin)
    if not self.split_routes():
      raise ValueError(
        f"ApolloSouthBayConfig: routes {self.routes} have none of the splits "
        f"{self.splits} (ROUTE_SPLITS says which they have)"
      )

  def split_routes(self) -> dict[str, tuple[str, ...]]:
    """split -> the routes it reads, for the splits that read any."""
    out = {s: tuple(r for r in self.routes if s in ROUTE_SPLITS[r]) for s in self.splits}
    return {s: routes for s, routes in out.items() if routes}


CONFIGS: dict[str, ApolloSouthBayConfig] = {
  route: ApolloSouthBayConfig(
    name=route,
    routes=(route,),
    description=f"The {route} route: "
    + " and ".join(KINDS[s] for s in ("train", "test") if s in ROUTE_SPLITS[route])
    + ".",
  )
  for route in ROUTES
}
CONFIGS["all"] = ApolloSouthBayConfig(name="all", description="Every route.")


def quaternion_to_matrix(q: Sequence[float] | np.ndarray) -> np.ndarray:
  """Rotation matrices of Hamilton quaternions, scalar last.

  Args:
    q: (..., 4) [qx, qy, qz, qw]; normalized here (gt_poses.txt rounds them).

  Returns:
    (..., 3, 3) float64 rotation matrices (rotating vectors of the child frame into the parent:
    q = (0, 0, sin 45°, cos 45°) is a +90° yaw, mapping x to y).

  Raises:
    ValueError: a quaternion with a zero or non-finite norm.
  """
  q = np.asarray(q, np.float64)
  norm = np.linalg.norm(q, axis=-1, keepdims=True)
  if not np.all(np.isfinite(norm) & (norm > 1e-12)):
    raise ValueError(f"quaternion with a zero or non-finite norm: {q}")
  x, y, z, w = np.moveaxis(q / norm, -1, 0)
  return np.stack(
    [
      np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ],
    -2,
  )


def read_poses(
  path: pathlib.Path, checker: bad_input_lib.InputChecker
) -> tuple[dict[int, tuple[int, np.ndarray]], set[int]]:
  """Reads one gt_poses.txt under a bad-input policy.

  Args:
    path: the file ("index timestamp x y z qx qy qz qw" lines; blank lines are skipped).
    checker: 'bad_pose_line' and 'duplicate_pose' go to it.

  Returns:
    index -> (line number, (4, 4) float64 LiDAR-to-world matrix) of the good lines, and the
    indices of lines left out (so that their scans are not reported a second time).
  """
  poses: dict[int, tuple[int, np.ndarray]] = {}
  left_out: set[int] = set()
  expected = "9 fields: index timestamp x y z qx qy qz qw"
  for number, line in enumerate(bad_input_lib.read_text(path).splitlines(), start=1):
    tokens = line.split()
    if not tokens:
      continue
    where = f"{path}:{number}"
    index = pcd.parse_index(tokens[0])
    problem = None
    if len(tokens) != 9:
      problem = f"{len(tokens)} fields; expected {expected}"
    elif index is None:
      problem = f"the index {tokens[0]!r} is not an integer"
    elif not all(pcd.is_number(t) for t in tokens):
      problem = (
        f"{next(t for t in tokens if not pcd.is_number(t))!r} is not a number; expected {expected}"
      )
    else:
      values = [float(t) for t in tokens]
      if not all(math.isfinite(v) for v in values[2:]):
        problem = "a pose value is not finite"
      elif not np.linalg.norm(values[5:9]) > 1e-12:
        problem = "the quaternion (qx, qy, qz, qw) has norm 0"
    if problem is not None:
      if index is not None:
        left_out.add(index)  # its scan, if any, is then not also reported as without a pose
      checker.bad("bad_pose_line", where, problem)
      continue
    rotation = quaternion_to_matrix(values[5:9])
    if index in poses or index in left_out:
      first = poses.pop(index, (None,))[0]
      left_out.add(index)
      checker.bad(
        "duplicate_pose",
        where,
        f"a second pose for index {index}"
        + (f" (the first is on line {first})" if first else "")
        + "; the frame is left out",
      )
      continue
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = values[2:5]
    poses[index] = (number, matrix)
  return poses, left_out


def _child(directory: pathlib.Path, name: str) -> pathlib.Path | None:
  """The child of ``directory`` called ``name``, ignoring case; None when there is none."""
  exact = directory / name
  if exact.is_dir():
    return exact
  if not directory.is_dir():
    return None
  matches = sorted(p for p in directory.iterdir() if p.is_dir() and p.name.lower() == name.lower())
  return matches[0] if matches else None


def kind_dir(root: pathlib.Path, route: str, split: str) -> pathlib.Path:
  """The folder of one route's TrainData / TestData / MapData, in either nesting.

  Raises:
    FileNotFoundError: neither DIR/<kind>/<route> nor DIR/<route>/<kind> exists; names both.
  """
  kind = KINDS[split]
  for first, second in ((kind, route), (route, kind)):
    outer = _child(root, first)
    inner = _child(outer, second) if outer is not None else None
    if inner is not None:
      return inner
  raise FileNotFoundError(
    f"{NAME}: missing {root / kind / route} (or {root / route / kind}): the {kind} of route "
    f"{route}, folders of sessions holding pcds/ and {POSES_FILE}"
  )


def find_sessions(directory: pathlib.Path) -> list[pathlib.Path]:
  """The session folders under a route's kind folder (those holding ``pcds`` or ``poses``),
  sorted by relative path; the walk does not enter them (a pcds/ folder holds thousands).

  Raises:
    FileNotFoundError: there is none.
  """
  if (directory / "pcds").is_dir():
    return [directory]  # a kind folder that is itself the only session
  found, frontier = [], [directory]
  for _ in range(_SESSION_DEPTH):
    children = sorted(c for d in frontier for c in d.iterdir() if c.is_dir())
    frontier = []
    for child in children:
      if (child / "pcds").is_dir() or (child / "poses").is_dir():
        found.append(child)
      else:
        frontier.append(child)
  if not found:
    raise FileNotFoundError(
      f"{NAME}: missing session folders under {directory}: folders "
      f"(e.g. <date>/) holding pcds/<index>.pcd and {POSES_FILE}"
    )
  return sorted(found, key=lambda p: p.relative_to(directory).as_posix())


def _index_session(
  session: pathlib.Path, seq_id: int, checker: bad_input_lib.InputChecker
) -> tuple[int, list[pcd.Frame]]:
  """(seq_id, the session's scans paired with its poses); the problems go to ``checker``."""
  pcds = builders.require(session / "pcds", NAME, "one <index>.pcd LiDAR scan per frame")
  poses_path = builders.require(
    session / POSES_FILE, NAME, "lines 'index timestamp x y z qx qy qz qw'"
  )
  poses, left_out = read_poses(poses_path, checker)
  return seq_id, pcd.pair(
    pcd.index_scans(pcds, checker), poses, left_out, pcds, poses_path, checker
  )


def sequence_id(route: str, split: str, session: int) -> int:
  """The documented sequence_id: 1000 · route + 100 · split + session."""
  return 1000 * ROUTES.index(route) + 100 * tuple(KINDS).index(split) + session


class ApolloSouthBay(builders.ManualDataMixin, tfds.core.GeneratorBasedBuilder):
  """Apollo-SouthBay LiDAR scans with ground-truth poses (see the module docstring)."""

  name = NAME
  VERSION = builders.VERSION
  RELEASE_NOTES = builders.RELEASE_NOTES
  BUILDER_CONFIGS = list(CONFIGS.values())
  DEFAULT_CONFIG_NAME = "ColumbiaPark"
  MANUAL_DOWNLOAD_INSTRUCTIONS = """\
Register on Baidu's Apollo open data platform (apollo.auto, "Apollo-SouthBay"), accept the
licence and download the routes you need. Extract them so that manual_dir holds
<Kind>/<Route>/<session>/ (the release's nesting, e.g. TrainData/ColumbiaPark/2018-10-03/) or
<Route>/<Kind>/<session>/, where Kind is TrainData, TestData or MapData and each session holds
pcds/<index>.pcd and poses/gt_poses.txt ("index timestamp x y z qx qy qz qw" lines).
"""

  def _info(self) -> tfds.core.DatasetInfo:
    # metadata: the origin, set by _split_generators.
    return builders.localization_info(
      self, __doc__, metadata=tfds.core.MetadataDict(), homepage="https://apollo.auto"
    )

  def _split_generators(self, dl_manager):
    root = self._manual_root(dl_manager, "<Kind>/<Route>/<session>")
    config = self.builder_config
    checker = bad_input_lib.InputChecker(self.name, self.bad_input)
    # The whole layout first, so that a missing folder fails before any scan is read.
    folders = {
      split: [(route, kind_dir(root, route, split)) for route in routes]
      for split, routes in config.split_routes().items()
    }
    sessions: dict[str, list[tuple[int, list[pcd.Frame]]]] = {}
    for split, routes in folders.items():
      sessions[split] = []
      for route, directory in routes:
        found = find_sessions(directory)
        if len(found) > _MAX_SESSIONS:
          raise ValueError(
            f"{NAME}: {directory} holds {len(found)} sessions; sequence_id "
            f"tells only {_MAX_SESSIONS} apart"
          )
        sessions[split] += [
          _index_session(s, sequence_id(route, split, i), checker) for i, s in enumerate(found)
        ]
    origin, examples = pcd.split_examples(sessions, config.origin, checker, f"{NAME}: {root}")
    self.info.metadata["origin"] = list(origin)
    return self.tallied(examples, checker)


def builder(
  config: str | ApolloSouthBayConfig = "ColumbiaPark",
  data_dir: str | os.PathLike | None = None,
  bad_input: str = "strict",
) -> ApolloSouthBay:
  """The builder for a config name (a route of :data:`ROUTES`, or 'all') or a custom config.
  Generate it with ``builders.prepare_manual(builder(...), manual_dir)``."""
  return builders.make(ApolloSouthBay, CONFIGS, config, data_dir, bad_input=bad_input)


# (3,) float64: the world coordinates of a prepared config's (0, 0, 0).
world_origin = pcd.world_origin


def main(argv: list[str]) -> int:
  """``python -m slicetr_jax.data.real.apollo_southbay --manual_dir=DIR --config=NAME``."""
  return builders.manual_main(ApolloSouthBay, CONFIGS, argv)


if __name__ == "__main__":
  sys.exit(main(sys.argv[1:]))
