"""Trains a Slice Transformer: the pretext task, localization or classification.

    python train.py --config=pretext:tiny --workdir=/tmp/pretext_tiny
    python train.py --config=localize:tiny --config.init_from=/tmp/pretext_tiny --workdir=...
    python train.py --config=configs/classify.py:tiny --config.batch_size=32 --workdir=...

``--config`` takes a recipe name (``pretext``, ``localize``, ``classify``), ``name:variant`` or
a path with an optional ``:variant``; ``--config.key=value`` overrides any field. A run resumes
from the latest checkpoint in ``--workdir``. Several processes (a cluster job) start with
``--coordinator_address``, ``--num_processes`` and ``--process_id``, or find SLURM or a TPU
slice themselves (``slicetr_jax/training/distributed.py``). The run itself is
``slicetr_jax.training.loop.train_and_evaluate(config, workdir)``.
"""

from __future__ import annotations

import pathlib
import sys

from slicetr_jax.training import host_memory

if __name__ == "__main__":
  # First, before JAX: glibc reads its tunables only when a process starts.
  host_memory.reexec_with_huge_pages()

from absl import app, flags, logging  # noqa: E402
import jax  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from slicetr_jax.training import (  # noqa: E402
  compile_cache,
  distributed,
  interrupts,
  loop,
  monitor,
  recipe,
)

CONFIGS_DIR = pathlib.Path(__file__).resolve().parent / "configs"
FLAGS = flags.FLAGS
config_flags.DEFINE_config_file(
  "config", None, "Recipe: NAME, NAME:VARIANT or path/to/file.py[:VARIANT].", lock_config=True
)
flags.DEFINE_string("workdir", None, "Checkpoints and metrics go here; a run resumes from it.")
flags.DEFINE_string("coordinator_address", None, "Multi-host: host:port of process 0.")
flags.DEFINE_integer("num_processes", None, "Multi-host: number of processes.")
flags.DEFINE_integer("process_id", None, "Multi-host: this process's index.")
flags.DEFINE_string("compilation_cache", None, compile_cache.FLAG_HELP)
flags.mark_flags_as_required(["config", "workdir"])


def main(argv: list[str]) -> None:
  del argv
  host_memory.freeze_gc()  # everything is imported
  logging.set_verbosity(logging.WARNING)  # Orbax logs every file it writes at INFO
  try:
    plan = distributed.plan(FLAGS.coordinator_address, FLAGS.num_processes, FLAGS.process_id)
  except ValueError as e:  # the multi-host flags: a usage error, one line
    raise SystemExit(f"train.py: {e}") from None
  compile_cache.enable(FLAGS.compilation_cache)  # after the usage errors, before any compile
  try:
    distributed.initialize(plan)
    summary = loop.train_and_evaluate(FLAGS.config, FLAGS.workdir)
  except (loop.ConfigError, interrupts.Diverged) as e:
    raise SystemExit(f"train.py: {e}") from None
  if jax.process_index() == 0:
    print(monitor.format_summary(summary))
  if summary["stopped_by"]:
    sys.exit(128 + summary["stopped_by"])


if __name__ == "__main__":
  app.run(main, argv=recipe.resolve_argv(sys.argv, CONFIGS_DIR, "train.py"))
