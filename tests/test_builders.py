"""What every dataset builder shares: one format version, and points stored as raw bytes."""

import json

import numpy as np
import pytest
import tensorflow_datasets as tfds

from slicetr_jax.data import builders, datasets

ALL = {**datasets.BUILT_IN, **datasets.REAL}


@pytest.mark.parametrize("name", sorted(ALL))
def test_every_builder_declares_the_shared_format_and_stores_points_as_bytes(name, tmp_path):
  configs, make = ALL[name]
  builder = make(configs[0], tmp_path)
  assert builder.VERSION == builders.VERSION and str(builder.info.version) == "1.1.0"
  points = builder.info.features["points"]
  assert points.shape == (None, 4) and points.np_dtype == np.float32
  # One string a frame, not a float list of 4·N values.
  assert points.get_serialized_info().np_dtype == np.object_


@pytest.mark.parametrize("rows", [0, 1, 7])
def test_points_survive_the_byte_encoding_bit_for_bit(rows):
  features = builders.localization_features()
  rng = np.random.default_rng(rows)
  points = rng.normal(size=(rows, 4)).astype(np.float32)
  points[:1, :1] = -0.0  # a negative zero and a NaN come back as they went in
  points[1:2, 2:] = np.float32("nan")
  example = {
    "points": points,
    "pose": np.arange(6, dtype=np.float32),
    "pose_matrix": np.eye(4, dtype=np.float32),
    "sequence_id": 3,
    "frame_id": 4,
    "num_points": rows,
    "empty": rows == 0,
  }
  info = features.get_serialized_info()
  record = tfds.core.example_serializer.ExampleSerializer(info).serialize_example(
    features.encode_example(example)
  )
  got = features.decode_example_np(
    tfds.core.example_parser.ExampleParserNp(info).parse_example(record)
  )
  assert got["points"].dtype == np.float32 and got["points"].shape == (rows, 4)
  assert got["points"].tobytes() == points.tobytes()


def test_the_prepared_dataset_records_its_version_and_encoding(tfds_dir):
  folder = tfds_dir / "synthetic_town" / "tiny" / str(builders.VERSION)
  spec = json.loads((folder / "features.json").read_text())
  points = spec["featuresDict"]["features"]["points"]["tensor"]
  assert points["encoding"] == "bytes", points
