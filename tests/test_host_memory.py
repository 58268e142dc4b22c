"""The entry points' process settings (slicetr_jax/training/host_memory.py): the re-execution with
glibc's huge-page tunable, and the GC's frozen imports."""

import gc
import os
import sys
import weakref

import pytest

from slicetr_jax.training import host_memory as hm

GLIBC = (2, 36)


@pytest.mark.parametrize(
  "environ, glibc, thp, want",
  [
    ({}, GLIBC, "madvise", "glibc.malloc.hugetlb=1"),
    ({}, GLIBC, "always", "glibc.malloc.hugetlb=1"),
    (
      {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"},
      GLIBC,
      "madvise",
      "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1",
    ),  # the user's tunables are kept
    ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, GLIBC, "madvise", None),  # the opt-out
    ({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, GLIBC, "madvise", None),  # after the re-exec
    ({}, GLIBC, "never", None),
    ({}, GLIBC, None, None),  # no THP file
    ({}, (2, 31), "madvise", None),  # glibc before the tunable
    ({}, None, "madvise", None),  # musl, macOS
  ],
)
def test_the_environment_to_re_execute_with(environ, glibc, thp, want):
  env = hm.huge_page_environment({"PATH": "/bin", **environ}, glibc, thp)
  if want is None:
    assert env is None
  else:
    assert env == {"PATH": "/bin", "GLIBC_TUNABLES": want}


def test_the_thp_mode_is_the_bracketed_word(tmp_path):
  path = tmp_path / "enabled"
  path.write_text("always [madvise] never\n")
  assert hm.thp_mode(path) == "madvise"
  path.write_text("[always] madvise never\n")
  assert hm.thp_mode(path) == "always"
  assert hm.thp_mode(tmp_path / "missing") is None


def test_glibc_version_on_this_machine():
  version = hm.glibc_version()
  if version is None:
    pytest.skip("not glibc")
  assert version >= (2, 17) and all(isinstance(v, int) for v in version)


class _Exec(Exception):
  pass


def test_reexec_replaces_the_process_with_the_same_argv_and_the_tunable(monkeypatch):
  calls = []

  def execve(path, argv, env):
    calls.append((path, argv, env))
    raise _Exec

  monkeypatch.setattr(os, "execve", execve)
  monkeypatch.setattr(sys, "platform", "linux")
  monkeypatch.setattr(sys, "orig_argv", ["python3", "-X", "dev", "train.py", "--workdir=/w"])
  monkeypatch.setattr(hm, "glibc_version", lambda: GLIBC)
  monkeypatch.setattr(hm, "thp_mode", lambda: "madvise")
  monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
  with pytest.raises(_Exec):
    hm.reexec_with_huge_pages()
  ((path, argv, env),) = calls
  # The interpreter's own options survive: sys.orig_argv, not sys.argv.
  assert path == sys.executable and argv == [
    sys.executable,
    "-X",
    "dev",
    "train.py",
    "--workdir=/w",
  ]
  assert env["GLIBC_TUNABLES"] == "glibc.malloc.hugetlb=1"

  # The re-executed process (the variable set) goes on without a second exec.
  monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=1")
  hm.reexec_with_huge_pages()
  assert len(calls) == 1
  monkeypatch.setattr(sys, "platform", "darwin")
  monkeypatch.delenv("GLIBC_TUNABLES")
  hm.reexec_with_huge_pages()
  assert len(calls) == 1


def test_a_failed_exec_runs_on_without_huge_pages(monkeypatch):
  def execve(path, argv, env):
    raise PermissionError(13, "Permission denied")

  monkeypatch.setattr(os, "execve", execve)
  monkeypatch.setattr(sys, "platform", "linux")
  monkeypatch.setattr(hm, "glibc_version", lambda: GLIBC)
  monkeypatch.setattr(hm, "thp_mode", lambda: "madvise")
  monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
  hm.reexec_with_huge_pages()  # returns: the entry point goes on as it is
  assert "GLIBC_TUNABLES" not in os.environ


def test_freeze_gc_freezes_what_is_alive_and_still_collects_new_cycles():
  class Node:
    pass

  threshold = gc.get_threshold()
  before = Node()  # tracked by the GC, alive at the call
  try:
    frozen = gc.get_freeze_count()
    hm.freeze_gc(young=12_345)
    assert gc.get_freeze_count() > frozen
    assert not any(o is before for o in gc.get_objects())  # out of every generation's walk
    assert gc.get_threshold() == (12_345, *threshold[1:])
    after = Node()
    after.self = after  # a cycle: only the GC frees it
    ref = weakref.ref(after)
    del after
    gc.collect()
    assert ref() is None
  finally:
    gc.set_threshold(*threshold)
