"""slicetr_jax: the Slice Transformer for LiDAR localization, as pure JAX functions."""

__version__ = "0.1.0"
