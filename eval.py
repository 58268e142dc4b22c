"""Evaluates a trained checkpoint: ``python eval.py --config=... --workdir=...``.

Evaluation (reports, plots, the reproduction study) is the project's Evaluation issue; until it
lands this entry point says so and exits, rather than pretending.
"""

import sys

MESSAGE = """\
eval.py: evaluation is not built yet (the Evaluation issue).
  Built so far: slicing, the pretext task, geometry, KITTI readers, the network. Try:  python bench/slicing.py"""


def main() -> int:
  print(MESSAGE, file=sys.stderr)
  return 2


if __name__ == "__main__":
  sys.exit(main())
