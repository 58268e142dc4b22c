"""The recipe configs."""

import importlib.util
import pathlib

import pytest

from slicetr_jax.slicing import SliceConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]


def load_config(name, arg=None):
  spec = importlib.util.spec_from_file_location(name, ROOT / "configs" / f"{name}.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config(arg)


def test_pretext_recipe_matches_the_design():
  c = load_config("pretext")
  assert (c.optimizer.name, c.optimizer.learning_rate, c.batch_size, c.num_epochs) == (
    "adam",
    1e-3,
    8,
    100,
  )
  assert SliceConfig(**c.slicing) == SliceConfig()  # the paper geometry
  tiny = load_config("pretext", "tiny")
  assert SliceConfig(**tiny.slicing).num_slices == 36  # presets shrink D, never the geometry
  with pytest.raises(ValueError, match="unknown variant"):
    load_config("pretext", "huge")
