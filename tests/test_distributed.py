"""Multi-host start-up: the plan from flags, environment and JAX's cluster detection, and two
real processes (gloo) that train, checkpoint and resume."""

import json
import os
import pathlib
import socket
import subprocess
import sys

import numpy as np
import pytest

from slicetr_jax.training import distributed

ROOT = pathlib.Path(__file__).resolve().parent.parent
WORKER = pathlib.Path(__file__).resolve().parent / "multihost_worker.py"


SLURM = {
  "SLURM_JOB_ID": "7",
  "SLURM_STEP_NODELIST": "localhost",
  "SLURM_PROCID": "0",
  "SLURM_LOCALID": "0",
}


@pytest.fixture
def no_cluster(monkeypatch):
  """os.environ without the variables of the clusters JAX detects (JAX reads os.environ)."""
  for name in list(os.environ):
    if name.startswith(("SLURM_", "OMPI_", "SLICETR_")):
      monkeypatch.delenv(name)
  return monkeypatch


def test_no_settings_and_no_cluster_is_one_process(no_cluster):
  assert distributed.plan(env={}).mode == "single"


def test_explicit_flags_win_and_environment_fills_in():
  p = distributed.plan("10.0.0.1:1234", 4, 2, env={})
  assert (p.mode, p.coordinator_address, p.num_processes, p.process_id) == (
    "explicit",
    "10.0.0.1:1234",
    4,
    2,
  )
  env = {
    "SLICETR_COORDINATOR_ADDRESS": "h:1",
    "SLICETR_NUM_PROCESSES": "2",
    "SLICETR_PROCESS_ID": "1",
  }
  p = distributed.plan(env=env)
  assert (p.mode, p.coordinator_address, p.num_processes, p.process_id) == ("explicit", "h:1", 2, 1)
  assert distributed.plan(process_id=0, env=env).process_id == 0  # a flag beats the environment


def test_cluster_detection_is_jax_s_and_one_process_starts_nothing(no_cluster):
  assert distributed.detected_cluster() is None
  for name, value in {**SLURM, "SLURM_NTASKS": "4"}.items():
    no_cluster.setenv(name, value)
  assert distributed.detected_cluster() == ("slurm", 4)
  p = distributed.plan(env={})
  assert (p.mode, p.num_processes, p.reason) == ("auto", 4, "slurm: 4 processes")
  no_cluster.setenv("SLURM_NTASKS", "1")  # a one-task job: no coordinator for one process
  assert distributed.plan(env={}).mode == "single"
  no_cluster.delenv("SLURM_STEP_NODELIST")  # not in a job step: JAX would not detect it
  assert distributed.plan(env={}).mode == "single"
  no_cluster.setenv("OMPI_MCA_orte_hnp_uri", "1531576320.0;tcp://10.96.0.1:34911")
  no_cluster.setenv("OMPI_COMM_WORLD_SIZE", "2")
  assert distributed.plan(env={}).reason == "ompi: 2 processes"
  assert distributed.plan("h:1", 2, 0, env={}).mode == "explicit"  # settings win


@pytest.mark.parametrize(
  "kwargs, message",
  [
    (dict(coordinator_address="h:1"), "num_processes, process_id missing"),
    (dict(coordinator_address="h:1", num_processes=2, process_id=2), "0 <= process_id"),
    (dict(coordinator_address="h:1", num_processes="two", process_id=0), "must be an integer"),
  ],
)
def test_incomplete_settings_are_refused(kwargs, message):
  if isinstance(kwargs.get("num_processes"), str):
    kwargs = dict(kwargs, num_processes=None)
    env = {"SLICETR_NUM_PROCESSES": "two"}
  else:
    env = {}
  with pytest.raises(ValueError, match=message):
    distributed.plan(**kwargs, env=env)


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("localhost", 0))
    return s.getsockname()[1]


def _run(*args, devices=1, env=None):
  env = dict(
    {k: v for k, v in os.environ.items() if not k.startswith(("SLURM_", "OMPI_"))},
    PYTHONPATH=str(ROOT),
    JAX_PLATFORMS="cpu",
    XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}",
    **(env or {}),
  )
  return subprocess.Popen(
    [sys.executable, str(WORKER), *map(str, args)],
    env=env,
    stdout=subprocess.PIPE,
    stderr=subprocess.PIPE,
    text=True,
  )


def _output(proc) -> tuple[np.ndarray, dict]:
  """(the losses, the RESUME record) a worker printed."""
  out, err = proc.communicate(timeout=600)
  assert proc.returncode == 0, err[-4000:]
  # Nothing raised at exit either: the worker still holds its Prefetchers then.
  assert "Exception ignored" not in err, err[-4000:]
  lines = {
    line.split(" ", 1)[0]: line.split(" ", 1)[1]
    for line in out.splitlines()
    if line.startswith(("LOSSES", "RESUME", "PLAN"))
  }
  return np.array([float(v) for v in lines["LOSSES"].split()]), {
    "plan": lines["PLAN"],
    **json.loads(lines["RESUME"]),
  }


def test_two_processes_equal_one_process_and_each_resumes_its_own_shard(tmp_path):
  """Two processes on localhost (gloo), one CPU device each, each feeding half of every global
  batch, give the losses of one process with two devices fed the whole batch. (Against one
  *device*, see tests/test_training.py: the batch is then reduced in another order.)

  Process 0 starts from the flags, process 1 from a SLURM job step's environment through
  JAX's detection: both ways meet in one run. Each then checkpoints its own iterator position
  (Grain's handler: one file per process) and resumes on its own next batch.
  """
  port = _free_port()
  workers = [
    _run(
      "--coordinator",
      f"localhost:{port}",
      "--num_processes",
      2,
      "--process_id",
      0,
      "--workdir",
      tmp_path / "two",
    ),
    _run(
      "--workdir",
      tmp_path / "two",
      env={**SLURM, "SLURM_NTASKS": "2", "SLURM_PROCID": "1", "JAX_COORDINATOR_PORT": str(port)},
    ),
  ]
  single = _run("--workdir", tmp_path / "one", devices=2)  # at once: compiling is serial anyway
  (loss0, run0), (loss1, run1) = [_output(w) for w in workers]
  one_process, run = _output(single)
  assert (run0["plan"], run1["plan"], run["plan"]) == ("explicit 2", "auto 2", "single 1")
  np.testing.assert_array_equal(loss0, loss1)  # every process sees the global loss
  np.testing.assert_allclose(loss0, one_process, rtol=1e-6)
  for r in (run0, run1, run):
    assert r["got"] == r["expected"] and r["step"] == 3
  assert run0["expected"] != run1["expected"]  # two shards, two positions
  assert run0["files"] == run1["files"] == ["process_0-of-2.json", "process_1-of-2.json"]
  assert run["files"] == ["process_0-of-1.json"]
  assert run0["meta"] == run1["meta"] == {"config": {"mesh": {"shape": [2, 1]}}}
