"""The per-frame arrays of a scene: what each array of ``targets_format.ARRAYS`` holds for a
written frame (``PRODUCERS``), and the buffers that collect them (``FrameArrays``).

A new per-frame array is an entry in ``targets_format.ARRAYS`` and its producer here; the
collector, the scene parts, the merge, the writer, the reader and ``validate`` iterate the
format's table and need no change.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import targets_format
from ..align import AlignedFrame
from ..errors import StageError
from ..store import TargetsBlock
from ..targets_format import UNKNOWN


@dataclass(frozen=True, kw_only=True)
class WrittenFrame:
    """A frame that is written, as the producers see it."""

    aligned: AlignedFrame
    grid: np.ndarray  # (X, Y) uint8, targets_format.CODES
    visible: np.ndarray  # (X, Y) bool, the camera's wedge within the polar sector
    camera_K: np.ndarray  # (3, 3) float64, at the stored image's pixel size
    camera_D: np.ndarray  # (NUM_DISTORTION,) float64, zero-padded
    T_ref_camera: np.ndarray  # (4, 4) float64 camera optical frame -> reference frame
    scene_index: int


Producer = Callable[[WrittenFrame], Any]

# A written frame's value of each non-static array, in the array's dtype and per-frame shape
# (``rgb_bytes``: the frame's image bytes as they came; their offsets, ``rgb_offsets``, follow
# from the bytes and are no frame's value).
PRODUCERS: dict[str, Producer] = {
    "grid": lambda frame: frame.grid,
    "observed": lambda frame: frame.grid != UNKNOWN,
    "visible": lambda frame: frame.visible,
    "rgb_bytes": lambda frame: frame.aligned.image.data,
    "stamp_ns": lambda frame: frame.aligned.stamp_ns,
    "T_world_ref": lambda frame: frame.aligned.T_world_ref,
    "scene_index": lambda frame: frame.scene_index,
    "frame_index": lambda frame: frame.aligned.frame_index,
    "camera_K": lambda frame: frame.camera_K,
    "camera_D": lambda frame: frame.camera_D,
    "T_ref_camera": lambda frame: frame.T_ref_camera,
}


class FrameArrays:
    """Preallocated per-scene buffers of every per-frame array (at most one row per RGB frame),
    filled by ``PRODUCERS`` and trimmed into a ``TargetsBlock`` at the end."""

    def __init__(self, grid_shape: tuple[int, int], capacity: int) -> None:
        stacked = [spec for spec in targets_format.ARRAYS if spec.dims[0] == "frame"]
        missing = [spec.name for spec in stacked if spec.name not in PRODUCERS]
        if missing:
            raise StageError(f"no producer for the per-frame array(s) {', '.join(missing)} of "
                             "targets_format.ARRAYS: add one to build.producers.PRODUCERS")
        self._buffers = {spec.name: np.zeros(spec.shape(frames=capacity, grid_shape=grid_shape), spec.dtype)
                         for spec in stacked}
        self._images: list[bytes] = []

    def __len__(self) -> int:
        return len(self._images)

    def add(self, frame: WrittenFrame) -> int:
        """Store ``frame``'s value of every array; returns its row within the scene."""
        k = len(self)
        for name, buffer in self._buffers.items():
            buffer[k] = PRODUCERS[name](frame)
        self._images.append(PRODUCERS["rgb_bytes"](frame))
        return k

    def block(self) -> TargetsBlock:
        """The frames added, as a block from row 0 of the scene."""
        arrays = {name: buffer[:len(self)] for name, buffer in self._buffers.items()}
        arrays["rgb_bytes"] = np.frombuffer(b"".join(self._images), np.uint8)
        arrays["rgb_offsets"] = np.cumsum([0, *map(len, self._images)], dtype=np.int64)
        return TargetsBlock(start=0, arrays=arrays)
