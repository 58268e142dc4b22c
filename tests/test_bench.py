"""The benchmark scripts' own logic (not their timings): variants and the profile's attribution."""

import pathlib
import sys

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))

import profile_step  # noqa: E402
import slicing as bench_slicing  # noqa: E402 (bench/slicing.py)
import train_step  # noqa: E402


def test_parse_variant():
  assert train_step.parse_variant("base") == {}
  assert train_step.parse_variant("remat=blocks, fused_bn=false,attention=none") == {
    "remat": "blocks",
    "fused_bn": False,
    "attention": None,
  }
  assert train_step.parse_variant("num_pairs=1") == {"num_pairs": 1}
  with pytest.raises(ValueError, match="unknown key 'colour'"):
    train_step.parse_variant("colour=red")
  with pytest.raises(ValueError, match="key=value"):
    train_step.parse_variant("remat")


def test_variant_settings_split_run_keys_from_model_fields():
  class Args:
    sort, dtype = "xla", "float32"

  run, model = train_step.variant_settings(Args, "sort=auto,donate=false,remat=dots")
  assert run == {"sort": "auto", "dtype": "float32", "donate": False}
  assert model == {"remat": "dots"}


@pytest.mark.parametrize(
  "op_name, phase",
  [
    ("jit(pretext_train_step)/slicing/vmap()/sort", "slicing"),
    ("jit(pretext_train_step)/optimizer/add", "optimizer"),
    ("jit(pretext_train_step)/jvp(SliceTransformerNet)/backbone/x/dot_general", "forward"),
    (
      "jit(pretext_train_step)/transpose(jvp(SliceTransformerNet))/backbone/x/dot_general",
      "backward",
    ),
    ("jit(pretext_train_step)/reduce_max", "other"),
  ],
)
def test_phase_of(op_name, phase):
  assert profile_step.phase_of(op_name) == phase


def test_hlo_instructions_read_opcodes_and_jax_names():
  def f(a, b):
    with jax.named_scope("slicing"):
      c = jnp.sort(a)
    return jnp.tanh(c @ b)

  text = jax.jit(f).lower(jnp.ones((64, 64)), jnp.ones((64, 64))).compile().as_text()
  info = profile_step.hlo_instructions(text)
  kinds = {profile_step.kind_of(name, *info[name]) for name in info}
  assert "sort" in kinds and "matmul" in kinds
  phases = {profile_step.phase_of(op_name) for _, _, op_name in info.values() if op_name}
  assert "slicing" in phases


@pytest.mark.parametrize(
  "tunables, said",
  [
    (None, "off"),
    ("glibc.malloc.hugetlb=1", "hugetlb=1"),
    ("glibc.malloc.arena_max=2:glibc.malloc.hugetlb=0", "off"),
    ("glibc.malloc.hugetlb=2:glibc.malloc.arena_max=2", "hugetlb=2"),
  ],
)
def test_headers_name_the_huge_page_setting(monkeypatch, tunables, said):
  import _measure

  if tunables is None:
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
  else:
    monkeypatch.setenv("GLIBC_TUNABLES", tunables)
  assert _measure.huge_pages() == said


def test_busy_cores_reads_what_ran_between_two_reads_of_proc_stat(tmp_path, monkeypatch):
  import _measure

  stat = tmp_path / "stat"
  # user nice system idle iowait irq softirq steal guest guest_nice
  stat.write_text("cpu  100 0 50 800 50 0 0 0 0 0\ncpu0 50 0 25 400 25 0 0 0 0 0\n")
  assert _measure._cpu_jiffies(str(stat)) == (150, 1000)
  assert _measure.busy_cores(0.0, str(stat)) == 0.0  # nothing changed in between
  assert _measure.busy_cores(0.0, str(tmp_path / "missing")) is None
  reads = iter([(150, 1000), (200, 1100)])  # half of the 100 jiffies in between were busy
  monkeypatch.setattr(_measure, "_cpu_jiffies", lambda _: next(reads))
  monkeypatch.setattr(_measure.os, "cpu_count", lambda: 2)
  assert _measure.busy_cores(0.0) == 1.0


def test_slicing_bench_interleaves_rounds_in_alternating_order():
  calls = []
  timers = {name: (lambda name=name: calls.append(name) or float(len(calls))) for name in "abc"}
  seconds = bench_slicing.interleaved_rounds(timers, rounds=3)
  assert calls == list("abccbaabc")
  assert seconds == {"a": [1.0, 6.0, 7.0], "b": [2.0, 5.0, 8.0], "c": [3.0, 4.0, 9.0]}


def test_slicing_bench_takes_the_speed_up_round_by_round():
  # Per round 10×, 10×, 20×: the median is 10×, where the ratio of the medians would be 20×.
  numpy_s, jax_s = [10.0, 40.0, 20.0], [1.0, 4.0, 1.0]
  assert bench_slicing.speedups(numpy_s, jax_s) == (10.0, 10.0, 20.0)
  with pytest.raises(ValueError, match="one time a round on both sides"):
    bench_slicing.speedups(numpy_s, jax_s[:2])
  rows = [(bench_slicing.NUMPY, "eval", 1), ("JAX", "eval", 8)]
  lines = bench_slicing.table(rows, {rows[0]: numpy_s, rows[1]: jax_s}).splitlines()
  assert lines[0].startswith("| implementation | mode | batch | ms/frame |")
  assert lines[2] == f"| {bench_slicing.NUMPY} | eval | 1 | 20000.00 | 0.1 | 1.0 (1.0-1.0) |"
  assert lines[3] == "| JAX | eval | 8 | 1000.00 | 1.0 | 10.0 (10.0-20.0) |"


def test_vs_pytorch_takes_the_run_s_best_matmul_peak():
  # Importable without PyTorch (its --help and the missing-torch line need no torch).
  import vs_pytorch

  samples = [
    {"slicetr_jax": 200e9, "torch": 110e9, "peak": 200e9},
    {"slicetr_jax": 340e9, "torch": 100e9, "peak": 340e9},
    {"slicetr_jax": 250e9, "torch": 160e9, "peak": 250e9},
  ]
  assert vs_pytorch.best_peaks(samples) == {
    "slicetr_jax": 340e9,
    "torch": 160e9,
    "peak": 340e9,
    "samples": 3,
    "lowest": 200e9,
  }
  with pytest.raises(ValueError, match="no matmul_peaks"):
    vs_pytorch.best_peaks([])


def test_vs_pytorch_mfu_per_round_uses_each_round_s_own_peak():
  import vs_pytorch

  # 2 rounds of 2 steps; 100 GFLOP a step. Round 1: jax 1 s, torch 2 s, peak 200 GFLOP/s;
  # round 2: jax 2 s, torch 4 s, peak 100 GFLOP/s (a slow moment slows everything alike).
  result = {
    "xla_flops_per_step": 100e9,
    "slicetr_jax": {"median_s": 1.5, "times_s": [1.0, 1.0, 2.0, 2.0]},
    "torch": {"median_s": 3.0, "times_s": [2.0, 2.0, 4.0, 4.0]},
    "peak_samples": [{"peak": 200e9}, {"peak": 100e9}],
  }
  out = vs_pytorch.with_floor(result, peak=200e9, target=2.0)
  assert out["mfu"] == pytest.approx({"slicetr_jax": 1 / 3, "torch": 1 / 6})  # the best peak's
  assert out["mfu_per_round"] == pytest.approx({"slicetr_jax": 0.5, "torch": 0.25})
  assert out["floor_s"] == pytest.approx(0.5) and out["target_mfu"] == pytest.approx(1 / 3)


def test_train_step_takes_the_run_s_best_matmul_peak_per_dtype():
  # Three measurements ({dtype: {n: FLOP/s}}). float32: the second the fastest, the first the
  # slowest; bfloat16: the best single rate in the third, the lowest best in the second.
  measurements = [
    {"float32": {"2048": 200e9, "4096": 190e9}, "bfloat16": {"2048": 20e9, "4096": 30e9}},
    {"float32": {"2048": 300e9, "4096": 340e9}, "bfloat16": {"2048": 25e9, "4096": 26e9}},
    {"float32": {"2048": 250e9, "4096": 260e9}, "bfloat16": {"2048": 40e9, "4096": 10e9}},
  ]
  assert train_step.best_peaks(measurements) == {
    "float32": {"peak": 340e9, "lowest": 200e9, "samples": 3},
    "bfloat16": {"peak": 40e9, "lowest": 26e9, "samples": 3},
  }
  with pytest.raises(ValueError, match="no matmul measurements"):
    train_step.best_peaks([])
