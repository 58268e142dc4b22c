"""The Slice Transformer network (Flax linen) and its pure ``init`` / ``apply`` API."""

from slicetr_jax.model.backbone import (Backbone, InputEmbedding, LocalFeatureBlock,
                                        SlicePositionalEmbedding, SliceTransformer)
from slicetr_jax.model.config import HEADS, PRESETS, ModelConfig, get_preset
from slicetr_jax.model.heads import (ClassificationHead, FeatureFilter, LocalizationHead,
                                     PoseLossWeights)
from slicetr_jax.model.layers import SliceAttention, SliceMLP
from slicetr_jax.model.network import (SliceTransformerNet, abstract_variables, apply, init,
                                       init_boxed, logical_axes, param_count, sample_input)

__all__ = [
    "Backbone", "ClassificationHead", "FeatureFilter", "InputEmbedding", "LocalFeatureBlock",
    "LocalizationHead", "ModelConfig", "PRESETS", "PoseLossWeights", "SliceAttention", "SliceMLP",
    "SlicePositionalEmbedding", "SliceTransformer", "SliceTransformerNet", "HEADS",
    "abstract_variables", "apply", "get_preset", "init", "init_boxed", "logical_axes",
    "param_count", "sample_input",
]
