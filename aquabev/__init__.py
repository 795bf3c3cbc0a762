"""AquaBEV: monocular underwater BEV occupancy learned from 3D-sonar targets.

Reads the shards that ``uscenes-tools build-targets`` writes (``targets.zarr`` +
``frames.parquet``) and knows nothing of ROS. Entry points: ``aquabev.train.train``,
``aquabev.evaluate.evaluate``, ``aquabev.predict.predict_images`` and the ``aquabev`` CLI.
"""

__version__ = "0.1.0"
