"""bench/vs_pytorch.py: its PyTorch network is the project's (same parameters, same outputs from
the same weights), and --quick prints the table. Skipped without PyTorch (the [bench] extra)."""

import functools
import pathlib
import sys

import jax
import numpy as np
import pytest

torch = pytest.importorskip("torch")

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

import vs_pytorch  # noqa: E402
from slicetr_jax import model as model_lib  # noqa: E402


@pytest.mark.parametrize("preset", ["tiny", "small", "paper"])
def test_parameter_counts_agree(preset):
  # The torch side is built on the meta device: even paper allocates nothing.
  config = model_lib.get_preset(preset)
  assert vs_pytorch.torch_param_count(config) == model_lib.param_count(config)


@pytest.fixture(scope="module")
def tiny():
  """(config, variables, slices, eval-mode logits) of the tiny preset."""
  config = model_lib.get_preset("tiny")
  variables = model_lib.init(config, jax.random.key(0))
  slices, _ = vs_pytorch.inputs(config, 2)
  forward = jax.jit(functools.partial(model_lib.apply, model_config=config))
  return config, variables, slices, np.asarray(forward(variables, slices)["logits"])


@pytest.mark.parametrize("pointwise", ["conv", "matmul"])
def test_same_outputs_from_the_same_weights(tiny, pointwise, monkeypatch):
  # Eval mode (running statistics, no dropout): the flax weights loaded into torch give the
  # same logits, so the layer order, the layouts and the 1×3 conv's weight mapping agree.
  monkeypatch.setitem(vs_pytorch.POINTWISE, "matmul", pointwise == "matmul")
  config, variables, slices, want = tiny
  net = vs_pytorch.TorchSliceTransformer(config)
  vs_pytorch.load_jax_params(net, variables["params"])
  net.eval()
  with torch.no_grad():
    got = net(torch.from_numpy(slices)).numpy()
  np.testing.assert_allclose(got, want, atol=2e-4)


def test_quick_prints_the_table(capsys, monkeypatch):
  # In this process: the script's main as `python bench/vs_pytorch.py --quick` runs it, without
  # a second interpreter's start. Its set_num_threads is undone after.
  monkeypatch.setitem(vs_pytorch.POINTWISE, "matmul", False)
  threads = torch.get_num_threads()
  try:
    assert vs_pytorch.main(["--quick"]) == 0
  finally:
    torch.set_num_threads(threads)
  out = capsys.readouterr().out
  assert (
    "| preset | params | slicetr_jax ms | PyTorch ms | speed ratio (torch / jax) | "
    "GFLOP/step | MFU jax / torch (per round) | floor ms | ratio bound | "
    "target: the jax MFU it needs | K steps a call, as train.py: slicetr_jax ms | ratio |"
  ) in out
  # --quick runs 2 rounds: the peak is the best of the 2 measurements taken after them.
  assert "the best of 2 measurements, one after every round" in out
  row = next(line for line in out.splitlines() if line.startswith("| tiny |"))
  cells = [c.strip() for c in row.strip("| \n").split("|")]
  assert cells[1] == f"{model_lib.param_count(model_lib.get_preset('tiny')):,}"
  ratio, gflop, floor, bound = (
    float(cells[4][:-1]),
    float(cells[5]),
    float(cells[7]),
    float(cells[8][:-1]),
  )
  # The floor is XLA's count at the peak: tiny's train step is ~5 GFLOP at batch 8
  # (docs/performance.md), and no step runs faster than its floor.
  assert 3 < gflop < 8, row
  jax_ms = float(cells[2].split()[0])
  # The MFU against the run's best peak, then per round against each round's own.
  best, per_round = cells[6].split(" (")
  assert best.count("%") == 2 and per_round.endswith("%)"), row
  assert 0 < floor < jax_ms and bound > ratio, row
  # tiny's target is 2×: the MFU it needs is the floor over half of PyTorch's time.
  target, need = cells[9].split(": ")
  torch_ms = float(cells[3].split()[0])
  assert target == "2.0×", row
  assert abs(float(need[:-1]) - 100 * floor * 2 / torch_ms) < 1.5, row
  # The last two: the tiny recipe's 5 steps a call, timed a step, and PyTorch's time over it.
  k, scanned = cells[10].split(": ")
  assert k == "K = 5", row
  assert abs(float(cells[11][:-1]) - torch_ms / float(scanned.split()[0])) < 0.02, row
