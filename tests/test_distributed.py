"""Multi-host start-up: the plan from flags and environment, and two real processes (gloo)."""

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


def test_no_settings_and_no_cluster_is_one_process():
  assert distributed.plan(env={}).mode == "single"


def test_explicit_flags_win_and_environment_fills_in():
  p = distributed.plan("10.0.0.1:1234", 4, 2, env={})
  assert (p.mode, p.coordinator_address, p.num_processes, p.process_id) == (
      "explicit", "10.0.0.1:1234", 4, 2)
  env = {"SLICETR_COORDINATOR_ADDRESS": "h:1", "SLICETR_NUM_PROCESSES": "2",
         "SLICETR_PROCESS_ID": "1"}
  p = distributed.plan(env=env)
  assert (p.mode, p.coordinator_address, p.num_processes, p.process_id) == ("explicit", "h:1", 2, 1)
  assert distributed.plan(process_id=0, env=env).process_id == 0  # a flag beats the environment


def test_cluster_detection_is_left_to_jax():
  slurm = distributed.plan(env={"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"})
  assert slurm.mode == "auto" and "SLURM" in slurm.reason
  assert distributed.plan(env={"SLURM_JOB_ID": "7", "SLURM_NTASKS": "1"}).mode == "single"
  tpu = distributed.plan(env={"TPU_WORKER_HOSTNAMES": "a,b"})
  assert tpu.mode == "auto"


@pytest.mark.parametrize("kwargs, message", [
    (dict(coordinator_address="h:1"), "num_processes, process_id missing"),
    (dict(coordinator_address="h:1", num_processes=2, process_id=2), "0 <= process_id"),
    (dict(coordinator_address="h:1", num_processes="two", process_id=0), "must be an integer"),
])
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


def _run(*args, devices=1):
  env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu",
             XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
  return subprocess.Popen([sys.executable, str(WORKER), *map(str, args)], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _losses(proc) -> np.ndarray:
  out, err = proc.communicate(timeout=600)
  assert proc.returncode == 0, err[-4000:]
  line = [l for l in out.splitlines() if l.startswith("LOSSES")][-1]
  return np.array([float(v) for v in line.split()[1:]])


def test_two_processes_equal_one_process_on_the_same_global_batch():
  """Two processes on localhost (gloo), one CPU device each, each feeding half of every global
  batch, give the losses of one process with two devices fed the whole batch. (Against one
  *device*, see tests/test_training.py: the batch is then reduced in another order.)
  """
  port = _free_port()
  workers = [_run("--coordinator", f"localhost:{port}", "--num_processes", 2,
                  "--process_id", i) for i in range(2)]
  single = _run(devices=2)  # at the same time: compiling is mostly single-threaded
  two = [_losses(w) for w in workers]
  one_process = _losses(single)
  np.testing.assert_array_equal(two[0], two[1])  # every process sees the global loss
  np.testing.assert_allclose(two[0], one_process, rtol=1e-6)
