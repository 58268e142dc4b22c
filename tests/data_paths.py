"""Where real data lives: ``$SLICETR_DATA_DIR``, else ``../shared/data`` beside the checkout.

A tests/ helper, not part of the package: the tests import it directly (tests/ is on their
path), and bench/ scripts put tests/ on ``sys.path`` first.
"""

from __future__ import annotations

import os
import pathlib

ENV_VAR = "SLICETR_DATA_DIR"
_CHECKOUT = pathlib.Path(__file__).resolve().parents[1]  # tests/ -> the checkout


def data_dir() -> pathlib.Path:
  """The data root. Set ``SLICETR_DATA_DIR`` to override the default ``<checkout>/../shared/data``."""
  return pathlib.Path(os.environ.get(ENV_VAR, _CHECKOUT.parent / "shared" / "data"))


def kitti_fixture_scans(root: pathlib.Path | None = None) -> list[pathlib.Path]:
  """The real KITTI scans of ``<data>/kitti/sequences/00/velodyne``, sorted; [] when absent."""
  folder = (root or data_dir()) / "kitti" / "sequences" / "00" / "velodyne"
  return sorted(folder.glob("*.bin")) if folder.is_dir() else []
