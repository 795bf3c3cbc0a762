"""AquaBEV: monocular underwater BEV occupancy learned from 3D-sonar targets.

Reads the shards that ``uscenes-tools build-targets`` writes (``targets.zarr`` +
``frames.parquet``) and knows nothing of ROS. Entry points: ``aquabev.train.train``,
``aquabev.evaluate.evaluate``, ``aquabev.predict.predict_images`` and the ``aquabev`` CLI.
"""

from importlib.metadata import version as _version

# One distribution (uscenes-tools) ships both packages. The tests live in tests/model/: a test
# folder named aquabev/ would shadow this package under plain `pytest` (tests/test_packaging.py).
__version__ = _version("uscenes-tools")
