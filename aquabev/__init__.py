"""AquaBEV: monocular underwater BEV occupancy learned from 3D-sonar targets.

Reads the shards that ``uscenes-tools build-targets`` writes (``targets.zarr`` +
``frames.parquet``) and knows nothing of ROS. The public API is importable from here
(``from aquabev import train, evaluate``; docs/api.md), loaded on first use: ``import aquabev``
imports no torch until a name that needs it is used.
"""

from __future__ import annotations

import importlib
from importlib.metadata import version as _version
from typing import TYPE_CHECKING, Any

# One distribution (uscenes-tools) ships both packages. The tests live in tests/model/: a test
# folder named aquabev/ would shadow this package under plain `pytest` (tests/test_packaging.py).
__version__ = _version("uscenes-tools")

_EXPORTS = {
    "load_config": "aquabev.config",
    "ExperimentConfig": "aquabev.config",
    "train": "aquabev.train",
    "evaluate": "aquabev.evaluate",
    "predict_images": "aquabev.predict",
}
__all__ = [  # the names of _EXPORTS (tests/test_public_api.py checks)
    "ExperimentConfig",
    "evaluate",
    "load_config",
    "predict_images",
    "train",
]

if TYPE_CHECKING:  # what editors and type checkers see; at run time __getattr__ loads these
    from .config import ExperimentConfig, load_config
    from .evaluate import evaluate
    from .predict import predict_images
    from .train import train


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'aquabev' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # loaded once
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
