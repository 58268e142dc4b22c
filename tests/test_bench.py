"""The benchmark scripts' own logic (not their timings): variants and the profile's attribution."""

import pathlib
import sys

import jax
import jax.numpy as jnp
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "bench"))

import profile_step  # noqa: E402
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
