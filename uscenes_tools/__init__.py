"""uscenes-tools: raw underwater RGB + 3D-sonar logs to BEV occupancy training targets.

Stages (one module each): ``rosio`` (read/write logs) -> ``align`` -> ``accumulate`` ->
``raycast`` -> ``store``; ``sim`` writes realistic raw logs with known truth.

The public API is importable from here (``from uscenes_tools import TargetsReader``) and
described in docs/api.md. The names are loaded on first use, so ``import uscenes_tools``
costs no zarr, numba or open3d import: a tool that only reads logs, or the torch-free
deployment path, pays for what it uses.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .lazy import Exports, lazy_exports

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS: Exports = {
    "open_log": "uscenes_tools.rosio.reader",
    "read_streams": "uscenes_tools.rosio.reader",
    "ReaderOptions": "uscenes_tools.rosio.source",
    "LogWriter": "uscenes_tools.rosio.writer",
    "inspect_log": "uscenes_tools.rosio.inspect",
    "load_pipeline": "uscenes_tools.config",
    "PipelineConfig": "uscenes_tools.config",
    "build_session": "uscenes_tools.build",
    "TargetsReader": "uscenes_tools.store",
    "validate_session": "uscenes_tools.validate",
    "run_qa": "uscenes_tools.qa.report",
    "synthesize": "uscenes_tools.sim.synth",
    "SynthParams": "uscenes_tools.sim.params",
    "UScenesError": "uscenes_tools.errors",
    "ConfigError": "uscenes_tools.errors",
    "LogReadError": "uscenes_tools.errors",
    "FormatError": "uscenes_tools.errors",
}
__all__ = [  # the names of _EXPORTS (tests/test_public_api.py checks)
    "ConfigError",
    "FormatError",
    "LogReadError",
    "LogWriter",
    "PipelineConfig",
    "ReaderOptions",
    "SynthParams",
    "TargetsReader",
    "UScenesError",
    "build_session",
    "inspect_log",
    "load_pipeline",
    "open_log",
    "read_streams",
    "run_qa",
    "synthesize",
    "validate_session",
]

if TYPE_CHECKING:  # what editors and type checkers see; at run time __getattr__ loads these
    from .build import build_session
    from .config import PipelineConfig, load_pipeline
    from .errors import ConfigError, FormatError, LogReadError, UScenesError
    from .qa.report import run_qa
    from .rosio.inspect import inspect_log
    from .rosio.reader import open_log, read_streams
    from .rosio.source import ReaderOptions
    from .rosio.writer import LogWriter
    from .sim.params import SynthParams
    from .sim.synth import synthesize
    from .store import TargetsReader
    from .validate import validate_session


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
