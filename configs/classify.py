"""Object classification recipe (paper Sec. V-B): fine-tune the pretext backbone on objects.

    python train.py --config=classify:tiny --config.init_from=/tmp/pretext_tiny
    python train.py --config=classify --config.dataset=modelnet40   # once its builder exists

Objects are centred, scaled into the unit ball and sliced about their up axis with no radius
cut-off (``slicing.normalize_objects``, ``max_radius = OBJECT_MAX_RADIUS``).
"""

import ml_collections

from slicetr_jax.slicing import OBJECT_MAX_RADIUS
from slicetr_jax.training import recipe


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  variant = recipe.check_variant("classify", arg)
  tiny = variant == "tiny"
  c = recipe.base("classify", variant)
  c.dataset = "synthetic_objects/tiny" if tiny else "synthetic_objects/default"
  c.max_points = 2048  # ModelNet40's points per object
  c.slicing.max_radius = OBJECT_MAX_RADIUS
  c.optimizer.weight_decay = 1e-5
  c.batch_size = 16
  c.eval_batch_size = 16  # the paper tests with 4; eval-mode results do not depend on it
  c.num_epochs = 30 if tiny else 60
  return c
