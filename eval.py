"""Evaluates a trained checkpoint: ``python eval.py --config=... --workdir=...``.

Evaluation needs trained checkpoints, which need the training loop; neither is built yet.
Until then this entry point says so and exits, rather than pretending.
"""

import sys

MESSAGE = """\
eval.py: evaluation is not built yet (it needs checkpoints from train.py, also not built).
  Built so far: slicing, the pretext task, geometry, KITTI readers, the network. Try:  python bench/slicing.py"""


def main() -> int:
  print(MESSAGE, file=sys.stderr)
  return 2


if __name__ == "__main__":
  sys.exit(main())
