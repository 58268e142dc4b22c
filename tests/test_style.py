"""The style is kept by tools: ruff's linter and formatter, as pyproject.toml configures them
(2-space indent, 100 columns). Run ``ruff format . && ruff check .`` before committing."""

import pathlib
import subprocess

import pytest

ruff = pytest.importorskip(
  "ruff.__main__", reason="ruff is in the test extra: pip install -e '.[test]'"
)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _ruff(*args: str) -> subprocess.CompletedProcess:
  return subprocess.run(
    [ruff.find_ruff_bin(), *args], cwd=ROOT, capture_output=True, text=True, timeout=120
  )


def test_the_linter_finds_nothing():
  result = _ruff("check", "--no-cache", ".")
  assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-2000:]


def test_the_code_is_as_the_formatter_writes_it():
  result = _ruff("format", "--check", "--diff", "--no-cache", ".")
  assert result.returncode == 0, (
    "run `ruff format .`; it would change:\n" + result.stdout[-4000:] + result.stderr[-2000:]
  )
