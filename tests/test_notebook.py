"""notebooks/quickstart.ipynb runs top to bottom against a checkpoint, and is committed clean."""

import os
import pathlib
import re

import nbclient
import nbformat
import pytest

import data_paths  # tests/ helper: where the KITTI fixtures live
from checkpoints import make_checkpoint  # tests/ helper: an untrained train.py checkpoint
from slicetr_jax.training import recipe

ROOT = pathlib.Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "notebooks" / "quickstart.ipynb"
# The notebook's last code cell prints this line.
ACCURACY = re.compile(r"24-permutation accuracy: ([0-9.]+)")


def _text(output) -> str:
  if output.get("output_type") == "stream":
    return output.get("text", "")
  return output.get("data", {}).get("text/plain", "")


def test_quickstart_notebook_runs(tmp_path, monkeypatch):
  if not data_paths.kitti_fixture_scans():
    pytest.skip(
      f"KITTI fixture scans not found under {data_paths.data_dir()} (set {data_paths.ENV_VAR})"
    )

  workdir = tmp_path / "run"
  make_checkpoint(workdir, recipe.load("pretext:tiny", ROOT / "configs"))
  monkeypatch.setenv("SLICETR_WORKDIR", str(workdir))
  monkeypatch.setenv("SLICETR_RECIPE", "pretext:tiny")
  monkeypatch.setenv(
    "PYTHONPATH",
    os.pathsep.join(
      [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    ),
  )

  nb = nbformat.read(NOTEBOOK, as_version=4)
  client = nbclient.NotebookClient(
    nb,
    timeout=300,
    kernel_name="python3",
    resources={"metadata": {"path": str(ROOT / "notebooks")}},
  )
  client.execute()  # raises CellExecutionError, with the cell and traceback, on any error

  code_cells = [c for c in nb.cells if c.cell_type == "code"]
  errors = [o for c in code_cells for o in c.outputs if o.output_type == "error"]
  assert not errors, errors
  with_images = [c for c in code_cells if any("image/png" in o.get("data", {}) for o in c.outputs)]
  assert len(with_images) >= 2, f"{len(with_images)} cells drew a figure"

  text = "\n".join(_text(o) for c in code_cells for o in c.outputs)
  found = ACCURACY.findall(text)
  assert found, f"no accuracy line in the outputs:\n{text[-2000:]}"
  assert 0.0 <= float(found[-1]) <= 1.0


def test_committed_notebook_has_no_outputs():
  nb = nbformat.read(NOTEBOOK, as_version=4)
  nbformat.validate(nb)
  for i, cell in enumerate(nb.cells):
    if cell.cell_type == "code":
      assert cell.outputs == [], f"cell {i} has outputs; clear them before committing"
      assert cell.execution_count is None, f"cell {i} has an execution count"
