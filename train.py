"""Trains a Slice Transformer: ``python train.py --config=pretext``.

The training loop (mesh, data, model, step, loop) is not built yet; it is the project's
"Training" issue. Until then this entry point says so and exits, rather than pretending.
"""

import sys

MESSAGE = """\
train.py: training is not built yet.
  Built so far: slicing, the pretext task, geometry, KITTI readers, and the network with its
  losses (slicetr_jax.model: pure init/apply). Try:  python bench/slicing.py
  The built-in synthetic world and the training loop are the next issues."""


def main() -> int:
  print(MESSAGE, file=sys.stderr)
  return 2


if __name__ == "__main__":
  sys.exit(main())
