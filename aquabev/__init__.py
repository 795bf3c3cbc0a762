"""AquaBEV: monocular underwater BEV occupancy learned from 3D-sonar targets.

Reads the shards that ``uscenes-tools build-targets`` writes (``targets.zarr`` +
``frames.parquet``) and knows nothing of ROS. The public API is importable from here
(``from aquabev import train_model, evaluate_checkpoint, load_model``; docs/api.md), loaded on first use:
``import aquabev`` imports no torch until a name that needs it is used. No public name is a
submodule's name: importing ``aquabev.train`` sets the package's ``train`` attribute to the
module, so an export called ``train`` would be the function or the module by import order.
"""

from __future__ import annotations

from importlib.metadata import version as _version
from typing import TYPE_CHECKING

from uscenes_tools.lazy import Exports, lazy_exports

# One distribution (uscenes-tools) ships both packages. The tests live in tests/model/: a test
# folder named aquabev/ would shadow this package under plain `pytest` (tests/test_packaging.py).
__version__ = _version("uscenes-tools")

_EXPORTS: Exports = {  # public name -> (module, the name there)
    "load_config": ("aquabev.config", "load_config"),
    "ExperimentConfig": ("aquabev.config", "ExperimentConfig"),
    "train_model": ("aquabev.train", "train"),
    "evaluate_checkpoint": ("aquabev.evaluate", "evaluate"),
    "predict_images": ("aquabev.predict", "predict_images"),
    "load_model": ("aquabev.checkpoint", "load_model"),
    "ShardDataset": ("aquabev.data", "ShardDataset"),
}
__all__ = [  # the names of _EXPORTS (tests/test_public_api.py checks)
    "ExperimentConfig",
    "ShardDataset",
    "evaluate_checkpoint",
    "load_config",
    "load_model",
    "predict_images",
    "train_model",
]

if TYPE_CHECKING:  # what editors and type checkers see; at run time __getattr__ loads these
    from .checkpoint import load_model
    from .config import ExperimentConfig, load_config
    from .data import ShardDataset
    from .evaluate import evaluate as evaluate_checkpoint
    from .predict import predict_images
    from .train import train as train_model


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
