"""AquaBEV: monocular underwater BEV occupancy learned from 3D-sonar targets.

Reads the shards that ``uscenes-tools build-targets`` writes (``targets.zarr`` +
``frames.parquet``) and knows nothing of ROS. Entry points: ``aquabev.train.train``,
``aquabev.evaluate.evaluate``, ``aquabev.predict.predict_images`` and the ``aquabev`` CLI.
"""

from importlib.metadata import version as _version

# One distribution (uscenes-tools) ships both packages. The tests live in tests/aquabev/,
# which pytest can put first on sys.path, so nothing may rely on this module having run.
__version__ = _version("uscenes-tools")
