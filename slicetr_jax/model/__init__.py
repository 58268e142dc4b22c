"""The networks (Flax linen) and their pure ``init`` / ``apply`` API: the Slice Transformer
(:class:`ModelConfig`) and PointLoc (:class:`PointLocConfig`, ``model.pointloc``), dispatched on
the config's type (``model.api``)."""

from slicetr_jax.model import pointloc
from slicetr_jax.model.api import (
  NETWORKS,
  Network,
  NetworkConfig,
  abstract_variables,
  apply,
  init,
  init_boxed,
  logical_axes,
  network_of,
  param_count,
  sample_input,
)
from slicetr_jax.model.backbone import (
  Backbone,
  InputEmbedding,
  LocalFeatureBlock,
  SlicePositionalEmbedding,
  SliceTransformer,
)
from slicetr_jax.model.config import HEADS, PRESETS, ModelConfig, get_preset
from slicetr_jax.model.heads import (
  ClassificationHead,
  FeatureFilter,
  LocalizationHead,
  PoseLossWeights,
)
from slicetr_jax.model.layers import SliceAttention, SliceMLP
from slicetr_jax.model.network import SliceTransformerNet
from slicetr_jax.model.pointloc import PointLocConfig, PointLocNet

__all__ = [
  "Backbone",
  "ClassificationHead",
  "FeatureFilter",
  "InputEmbedding",
  "LocalFeatureBlock",
  "LocalizationHead",
  "ModelConfig",
  "NETWORKS",
  "Network",
  "NetworkConfig",
  "PRESETS",
  "PointLocConfig",
  "PointLocNet",
  "PoseLossWeights",
  "SliceAttention",
  "SliceMLP",
  "SlicePositionalEmbedding",
  "SliceTransformer",
  "SliceTransformerNet",
  "HEADS",
  "abstract_variables",
  "apply",
  "get_preset",
  "init",
  "init_boxed",
  "logical_axes",
  "network_of",
  "param_count",
  "pointloc",
  "sample_input",
]
