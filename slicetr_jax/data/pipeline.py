"""The host input pipeline: Grain over a random-access source, to static-shape numpy batches.

    loader = make_loader(tfds.data_source("synthetic_town/tiny")["train"], PipelineConfig(...))
    for batch in loader: ...  # {'points': (B, Nmax, 4), 'valid': (B, Nmax), 'pose': (B, 6), ...}

The host only reads, pads and batches: slicing happens on the device. Every frame is padded,
or subsampled, to ``max_points`` rows with a validity mask, so one compiled step serves every
batch. Subsampling keeps the chosen rows in their input (scan) order, which slicing uses to
order points inside an azimuth cell.

Each process reads only its shard of the records (``shard_index`` / ``shard_count``, by default
``jax.process_index()`` / ``jax.process_count()``); with ``drop_remainder`` every process gets
the same number of batches, which multi-host training needs to stay in lock step. The
iterator's state (``iter(loader).get_state()``) resumes on the exact next batch.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Protocol, Sequence

import grain
import jax
import numpy as np

POINTS, VALID = "points", "valid"


class RandomAccessSource(Protocol):
  """What Grain reads: ``tfds.data_source(...)[split]`` or any list-like of example dicts."""

  def __len__(self) -> int: ...

  def __getitem__(self, index: int) -> Mapping[str, Any]: ...


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
  """Input pipeline settings.

  Attributes:
    batch_size: examples per batch, on this process (the global batch divided by processes).
    max_points: Nmax, the static number of rows of every frame.
    shuffle: reshuffle the records every epoch, from ``seed``.
    seed: the shuffle and subsampling seed.
    num_epochs: passes over the data; None repeats forever.
    shard_index, shard_count: this process's shard; None means jax.process_index/count.
    drop_remainder: drop the last partial batch (and uneven shard tails), keeping shapes static.
    worker_count: Grain worker processes; 0 reads in the main process.
  """

  batch_size: int
  max_points: int
  shuffle: bool = True
  seed: int = 0
  num_epochs: int | None = None
  shard_index: int | None = None
  shard_count: int | None = None
  drop_remainder: bool = True
  worker_count: int = 0

  def __post_init__(self):
    for field in ("batch_size", "max_points"):
      value = getattr(self, field)
      if not isinstance(value, int) or value <= 0:
        raise ValueError(f"PipelineConfig.{field}: expected a positive integer, got {value!r}")
    if self.num_epochs is not None and self.num_epochs <= 0:
      raise ValueError(f"PipelineConfig.num_epochs: expected None or > 0, got {self.num_epochs!r}")
    index, count = self.shard
    if not 0 <= index < count:
      raise ValueError(
        f"PipelineConfig.shard_index: expected 0 <= index < shard_count = {count}, got {index}"
      )

  @property
  def shard(self) -> tuple[int, int]:
    index = jax.process_index() if self.shard_index is None else self.shard_index
    count = jax.process_count() if self.shard_count is None else self.shard_count
    return index, count


def pad_or_subsample(
  points: np.ndarray, max_points: int, rng: np.random.Generator | None = None
) -> tuple[np.ndarray, np.ndarray]:
  """Fits a frame to exactly ``max_points`` rows.

  Args:
    points: (N, C) rows; N may be 0.
    max_points: Nmax.
    rng: picks the rows kept when N > Nmax; None keeps an even stride (deterministic).

  Returns:
    points (Nmax, C) float32, zero-padded; valid (Nmax,) bool, True on the real rows. Kept rows
    stay in input order.
  """
  points = np.asarray(points, np.float32)
  if points.ndim != 2:
    raise ValueError(f"pad_or_subsample expects points of shape (N, C), got {points.shape}")
  n = len(points)
  if n > max_points:
    if rng is None:
      keep = (np.arange(max_points) * n) // max_points
    else:
      keep = np.sort(rng.choice(n, max_points, replace=False))
    return points[keep], np.ones(max_points, bool)
  out = np.zeros((max_points, points.shape[1]), np.float32)
  out[:n] = points
  valid = np.zeros(max_points, bool)
  valid[:n] = True
  return out, valid


class _FitFrame(grain.transforms.RandomMap):
  """Pads or subsamples ``points`` and adds ``valid``; other features pass through."""

  def __init__(self, max_points: int):
    self.max_points = max_points

  def random_map(self, element: Mapping[str, Any], rng: np.random.Generator) -> dict[str, Any]:
    element = dict(element)
    element[POINTS], element[VALID] = pad_or_subsample(element[POINTS], self.max_points, rng)
    return element


def make_loader(
  source: RandomAccessSource, config: PipelineConfig, operations: Sequence[Any] = ()
) -> grain.DataLoader:
  """A Grain DataLoader yielding dicts of numpy arrays with a leading batch axis.

  Args:
    source: random-access examples with a ``points`` (N, C) feature.
    config: the pipeline settings.
    operations: extra Grain transformations, applied per example before batching.
  """
  if len(source) == 0:
    raise ValueError("make_loader: the source has no records")
  index, count = config.shard
  sampler = grain.samplers.IndexSampler(
    num_records=len(source),
    shard_options=grain.sharding.ShardOptions(index, count, drop_remainder=config.drop_remainder),
    shuffle=config.shuffle,
    num_epochs=config.num_epochs,
    seed=config.seed,
  )
  ops = [
    _FitFrame(config.max_points),
    *operations,
    grain.transforms.Batch(config.batch_size, drop_remainder=config.drop_remainder),
  ]
  return grain.DataLoader(
    data_source=source, sampler=sampler, operations=ops, worker_count=config.worker_count
  )
