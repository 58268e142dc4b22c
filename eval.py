"""Evaluates a train.py checkpoint on whole splits and writes the report, or localizes scans.

    python eval.py --workdir=/tmp/loc                                  # the run's eval_split
    python eval.py --workdir=/tmp/loc --split=test,test_far --step=600
    python eval.py --workdir=/tmp/loc --scans=DIR --out=poses.csv
    python eval.py --workdir=/tmp/loc --refine                         # + registration to the map
    python eval.py --workdir=/tmp/loc --scans=DIR --map=town.npz       # scans, refined
    python eval.py --config=localize:tiny --config.data_dir=D --workdir=/tmp/loc

The run's resolved config is saved with its checkpoints, so ``--workdir`` alone is enough;
``--config`` (a recipe and its overrides) replaces it. For every split, it writes
``<workdir>/eval/<split>/``: ``metrics.json``, ``report.md`` (the paper's table layouts),
``predictions.csv`` and PNG plots. With ``--scans`` it instead localizes every ``*.bin`` scan
(KITTI Velodyne format: float32 x, y, z, intensity) of a folder into a CSV, each scan on its
own: a ``status`` column flags the scans given no pose (no point to slice; under
``--bad_input=skip``, a file that cannot be read), ``points`` says how many points each pose
used (docs/evaluation.md). ``--refine``
registers every regressed pose against the map (``--map``, else one built from the dataset's
training frames) and reports both side by side. The work itself is
``slicetr_jax.evaluation.runner.evaluate`` and ``runner.localize_scans``.
"""

from __future__ import annotations

import pathlib
import sys
import time

from slicetr_jax.training import host_memory

if __name__ == "__main__":
  # First, before JAX: glibc reads its tunables only when a process starts.
  host_memory.reexec_with_huge_pages()

from absl import app, flags, logging  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from slicetr_jax.evaluation import runner  # noqa: E402
from slicetr_jax.training import compile_cache, monitor, recipe  # noqa: E402

CONFIGS_DIR = pathlib.Path(__file__).resolve().parent / "configs"
FLAGS = flags.FLAGS
config_flags.DEFINE_config_file(
  "config",
  None,
  "The recipe the run trained with: NAME[:VARIANT] "
  "or path/to/file.py[:VARIANT], and its --config.key=value "
  "overrides (default: the config saved in the checkpoint).",
  lock_config=True,
)
flags.DEFINE_string("workdir", None, "The run's --workdir.")
flags.DEFINE_list("split", None, "Splits to evaluate (default: the config's eval_split).")
flags.DEFINE_integer("step", None, "The checkpoint step (default: the latest).")
flags.DEFINE_integer("batch_size", None, "Frames per call (default: the config's eval_batch_size).")
flags.DEFINE_string("out_dir", None, "Where reports go (default: <workdir>/eval).")
flags.DEFINE_string("scans", None, "Localize the *.bin scans of this folder instead.")
flags.DEFINE_string("out", None, "With --scans: the CSV to write (default: <scans>/poses.csv).")
flags.DEFINE_bool(
  "refine",
  False,
  "Register the regressed poses against the map and report both (localization runs).",
)
flags.DEFINE_enum(
  "bad_input",
  None,
  ["strict", "skip"],
  "With --scans: a truncated or "
  "unreadable scan stops the run, naming it ('strict'), or gets a row with its "
  "status and no pose ('skip'); default: the config's bad_input.",
)
flags.DEFINE_string(
  "map",
  None,
  "The map for --refine or --scans (a build_map .npz; default for "
  "--refine: built from the dataset's refine.map_split).",
)
flags.DEFINE_string("compilation_cache", None, compile_cache.FLAG_HELP)
flags.mark_flags_as_required(["workdir"])


def main(argv: list[str]) -> None:
  del argv
  host_memory.freeze_gc()  # everything is imported
  logging.set_verbosity(logging.WARNING)
  started = time.perf_counter()
  if FLAGS.batch_size is not None and FLAGS.batch_size < 1:
    raise SystemExit(f"eval.py: --batch_size={FLAGS.batch_size} must be a positive integer")
  if not FLAGS.scans and (FLAGS.out or FLAGS.bad_input):
    raise SystemExit("eval.py: --out and --bad_input go with --scans")
  compile_cache.enable(FLAGS.compilation_cache)  # after the usage errors, before any compile
  try:
    if FLAGS.scans:
      runner.localize_scans(
        FLAGS.config,
        FLAGS.workdir,
        FLAGS.scans,
        FLAGS.out,
        step=FLAGS.step,
        batch_size=FLAGS.batch_size,
        map_path=FLAGS.map,
        bad_input=FLAGS.bad_input,
      )
    else:
      runner.evaluate(
        FLAGS.config,
        FLAGS.workdir,
        FLAGS.split,
        step=FLAGS.step,
        batch_size=FLAGS.batch_size,
        out_dir=FLAGS.out_dir,
        refine=FLAGS.refine,
        map_path=FLAGS.map,
      )
  except (ValueError, OSError) as e:  # a mistake in the flags or the files: one line, no traceback
    raise SystemExit(f"eval.py: {e}") from None
  print(f"eval.py: {monitor.duration(time.perf_counter() - started)}", file=sys.stderr)


if __name__ == "__main__":
  app.run(main, argv=recipe.resolve_argv(sys.argv, CONFIGS_DIR, "eval.py"))
