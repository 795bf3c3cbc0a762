"""The ``aquabev-predictions`` format, defined once: a session's per-frame BEV predictions.

One Zarr v3 group per session (``preds.zarr``), written by ``aquabev predict --shards`` or by
anyone's code (docs/predictions_format.md has a numpy + zarr example), scored by
``aquabev score`` against the session's targets::

    attrs        format, format_version, session, scenes, grid, encoding, producer
                 (``schemas/predictions.schema.json``)
    occupancy    (frame, x, y)  per ENCODINGS: probabilities or binary decisions
    scene_index  (frame,) int32 index into attrs.scenes  } the targets' frame identity,
    frame_index  (frame,) int32 frame within its scene   } matched row by row, stamp
    stamp_ns     (frame,) int64 RGB stamp                } checked
    valid        (x, y) bool, optional: the cells the model predicts (default: the sector)

Quantised encodings keep the decision: a stored value reads as occupied exactly when the
probability it came from is above ``THRESHOLD``, so a score from ``uint8`` predictions equals
the score of the float32 model output, metric for metric (``logit_spread`` aside, which the
quantisation moves by its step).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import zarr

from uscenes_tools.config import GridConfig
from uscenes_tools.errors import FormatError
from uscenes_tools.package_data import load_schema

from .metrics import THRESHOLD

FORMAT_NAME = "aquabev-predictions"
FORMAT_VERSION = 1

# encoding -> dtype of ``occupancy``. uint8 holds round(255 p), float16 / float32 p, binary the
# decision itself. USCenes at uint8 is 1.4 GB, at float32 5.8 GB.
ENCODINGS: dict[str, str] = {"uint8": "uint8", "float16": "float16", "float32": "float32", "binary": "bool"}
UINT8_OCCUPIED_FROM = 128  # uint8 value q reads as occupied when q >= 128, i.e. q / 255 > 0.5
FRAMES_PER_CHUNK = 32
IDENTITY_ARRAYS = {"scene_index": "int32", "frame_index": "int32", "stamp_ns": "int64"}


@dataclass(frozen=True)
class PredictionsHeader:
    """The group attributes: what the predictions are of, and how they are stored."""

    session: int
    scenes: list[str]
    grid: GridConfig
    encoding: str = "uint8"
    producer: dict[str, Any] | None = None  # free: model, config, checkpoint, ...

    def attrs(self) -> dict[str, Any]:
        g = self.grid
        return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "session": self.session,
                "scenes": list(self.scenes), "encoding": self.encoding, "producer": self.producer or {},
                "grid": {"resolution": g.resolution, "x_min": g.x_min, "x_max": g.x_max,
                         "y_min": g.y_min, "y_max": g.y_max}}

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any], where: Path) -> PredictionsHeader:
        problems = attrs_problems(attrs)
        if problems:
            raise FormatError(f"{where}: not {FORMAT_NAME} version {FORMAT_VERSION}: {problems[0]}"
                              + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""))
        return cls(session=attrs["session"], scenes=list(attrs["scenes"]), grid=GridConfig(**attrs["grid"]),
                   encoding=attrs["encoding"], producer=attrs.get("producer") or {})


def attrs_problems(attrs: dict[str, Any]) -> list[str]:
    """Every violation of ``schemas/predictions.schema.json`` by group attributes ``attrs``."""
    validator = jsonschema.Draft202012Validator(load_schema("predictions"))
    errors = sorted(validator.iter_errors(attrs), key=lambda e: list(e.absolute_path))
    return [f"attrs.{'.'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}" for e in errors]


def encode(probabilities: np.ndarray, encoding: str) -> np.ndarray:
    """Float probabilities -> the stored values, each keeping the decision ``p > THRESHOLD``."""
    p = np.asarray(probabilities)
    occupied = p > THRESHOLD
    if encoding == "binary":
        return occupied
    if encoding == "uint8":
        q = np.clip(np.rint(p.astype(np.float64) * 255), 0, 255).astype(np.uint8)
        # The nearest step of p = 0.5 is 128, which reads as occupied: pin the decision, not
        # the nearest step, at the threshold.
        return np.where(occupied, np.maximum(q, UINT8_OCCUPIED_FROM), np.minimum(q, UINT8_OCCUPIED_FROM - 1))
    if encoding in ("float16", "float32"):
        stored = p.astype(encoding)
        above = np.nextafter(np.array(THRESHOLD, encoding), np.array(1.0, encoding))
        # float16 rounds p slightly above 0.5 down to 0.5: nudge to the next value up.
        return np.where(occupied & (stored <= THRESHOLD), above, np.where(~occupied & (stored > THRESHOLD),
                                                                          np.array(THRESHOLD, encoding), stored))
    raise FormatError(f"predictions encoding {encoding!r}: expected one of {', '.join(ENCODINGS)}")


def decisions(stored: np.ndarray, encoding: str) -> np.ndarray:
    """Stored values -> occupied (bool), exactly the decisions they were encoded from."""
    if encoding == "binary":
        return stored.astype(bool)
    if encoding == "uint8":
        return stored >= UINT8_OCCUPIED_FROM
    return stored > THRESHOLD


def probabilities(stored: np.ndarray, encoding: str) -> np.ndarray | None:
    """Stored values -> float32 probabilities; None for binary predictions (they hold none)."""
    if encoding == "binary":
        return None
    if encoding == "uint8":
        return stored.astype(np.float32) / 255.0
    return stored.astype(np.float32)


class PredictionsWriter:
    """Writes ``path`` atomically: frames go to ``<path>.tmp``, renamed when ``close`` is reached
    with every frame written, so an interrupted run leaves no store that looks complete."""

    def __init__(self, path: Path, header: PredictionsHeader, num_frames: int,
                 valid: np.ndarray | None = None) -> None:
        if header.encoding not in ENCODINGS:
            raise FormatError(f"predictions encoding {header.encoding!r}: expected one of {', '.join(ENCODINGS)}")
        self.path, self.header, self.num_frames = Path(path), header, num_frames
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.group = zarr.open_group(self.tmp, mode="w", zarr_format=3)
        self.group.attrs.update(header.attrs())
        nx, ny = header.grid.shape
        self.group.create_array("occupancy", shape=(num_frames, nx, ny), dtype=ENCODINGS[header.encoding],
                                chunks=(FRAMES_PER_CHUNK, nx, ny), dimension_names=("frame", "x", "y"))
        for name, dtype in IDENTITY_ARRAYS.items():
            self.group.create_array(name, shape=(num_frames,), dtype=dtype, chunks=(max(num_frames, 1),),
                                    dimension_names=("frame",))
        if valid is not None:
            self.group.create_array("valid", data=np.asarray(valid, dtype=bool), dimension_names=("x", "y"))
        self.written = 0
        self._identity: dict[str, list[np.ndarray]] = {name: [] for name in IDENTITY_ARRAYS}

    def write(self, probs: np.ndarray, scene_index: np.ndarray, frame_index: np.ndarray,
              stamp_ns: np.ndarray) -> None:
        """The next ``len(probs)`` frames: probabilities ``(B, X, Y)`` (or decisions for binary)."""
        stop = self.written + len(probs)
        if stop > self.num_frames:
            raise FormatError(f"{self.path}: {stop} frames written, {self.num_frames} announced")
        self.group["occupancy"][self.written:stop] = encode(probs, self.header.encoding)
        for name, values in zip(IDENTITY_ARRAYS, (scene_index, frame_index, stamp_ns), strict=True):
            self._identity[name].append(np.asarray(values))
        self.written = stop

    def close(self) -> Path:
        if self.written != self.num_frames:
            raise FormatError(f"{self.path}: {self.written} of {self.num_frames} frames written; not finished")
        for name, dtype in IDENTITY_ARRAYS.items():
            values = np.concatenate(self._identity[name]) if self._identity[name] else np.zeros(0)
            self.group[name][:] = values.astype(dtype)
        if self.path.exists():
            shutil.rmtree(self.path)
        self.tmp.rename(self.path)
        return self.path


@dataclass(frozen=True)
class Predictions:
    """A predictions store, opened and checked: header, identity columns, optional valid mask.
    ``occupancy`` is the zarr array (read frames with ``decisions_of`` / ``probabilities_of``)."""

    path: Path
    header: PredictionsHeader
    occupancy: Any  # zarr.Array (frame, x, y)
    scene_index: np.ndarray
    frame_index: np.ndarray
    stamp_ns: np.ndarray
    valid: np.ndarray | None

    @classmethod
    def open(cls, path: Path) -> Predictions:
        path = Path(path)
        if not path.is_dir():
            raise FormatError(f"{path}: no predictions store here (expected a Zarr v3 group directory)")
        try:
            group = zarr.open_group(path, mode="r", zarr_format=3)
        except Exception as exc:  # zarr raises several types for a directory that is not a group
            raise FormatError(f"{path}: not a Zarr v3 group ({exc})") from exc
        header = PredictionsHeader.from_attrs(dict(group.attrs), path)
        missing = [name for name in ("occupancy", *IDENTITY_ARRAYS) if name not in group]
        if missing:
            raise FormatError(f"{path}: array(s) {', '.join(missing)} missing; expected occupancy, "
                              f"{', '.join(IDENTITY_ARRAYS)} (docs/predictions_format.md)")
        occupancy = group["occupancy"]
        expected = (occupancy.shape[0], *header.grid.shape)
        if occupancy.ndim != 3 or tuple(occupancy.shape) != expected:
            raise FormatError(f"{path}: occupancy has shape {tuple(occupancy.shape)}, the grid of attrs.grid "
                              f"needs (frames, {header.grid.shape[0]}, {header.grid.shape[1]})")
        if str(occupancy.dtype) != ENCODINGS[header.encoding]:
            raise FormatError(f"{path}: occupancy is {occupancy.dtype}, encoding {header.encoding!r} "
                              f"is stored as {ENCODINGS[header.encoding]}")
        identity = {name: np.asarray(group[name][...]) for name in IDENTITY_ARRAYS}
        for name, values in identity.items():
            if values.shape != (occupancy.shape[0],):
                raise FormatError(f"{path}: {name} has shape {values.shape}, expected ({occupancy.shape[0]},), "
                                  "one value per frame of occupancy")
        valid = np.asarray(group["valid"][...], dtype=bool) if "valid" in group else None
        if valid is not None and valid.shape != header.grid.shape:
            raise FormatError(f"{path}: valid has shape {valid.shape}, expected {header.grid.shape}")
        return cls(path, header, occupancy, valid=valid, **identity)

    def __len__(self) -> int:
        return int(self.occupancy.shape[0])

    def decisions_of(self, start: int, stop: int) -> np.ndarray:
        return decisions(np.asarray(self.occupancy[start:stop]), self.header.encoding)

    def probabilities_of(self, start: int, stop: int) -> np.ndarray | None:
        return probabilities(np.asarray(self.occupancy[start:stop]), self.header.encoding)
