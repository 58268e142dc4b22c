"""Real datasets, read from a user's download: readers, the bad-input policy, TFDS builders.

- Readers: :mod:`.kitti` (KITTI odometry ``.bin`` scans, poses, calib), :mod:`.pcd` (PCD scans
  via ``pypcd4``), :mod:`.h5_objects` (the HDF5 object-classification releases).
- :mod:`.bad_input`: what the builders do with bad input, ``'strict'`` or ``'skip'``.
- TFDS builders, each a module named after its dataset: :mod:`.kitti_odometry`,
  :mod:`.apollo_southbay`, :mod:`.perth_wa` (localization), :mod:`.modelnet40`,
  :mod:`.scanobjectnn` (classification). Each runs as
  ``python -m slicetr_jax.data.real.<name> --manual_dir=DIR``.
"""
