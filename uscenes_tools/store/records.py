"""The records the store reads and writes: a block of frames (``TargetsBlock``) and a frame's
camera (``FrameCamera``)."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..records import CameraInfo
from .layout import BLOCK_ARRAYS

log = logging.getLogger(__name__)

@dataclass(frozen=True, kw_only=True)
class FrameCamera:
    """A written frame's camera: what projects a BEV cell into its stored image."""

    K: np.ndarray  # (3, 3) float64, pixels of the stored image
    D: np.ndarray  # (NUM_DISTORTION,) float64, zero-padded coefficients of distortion_model
    distortion_model: str  # "plumb_bob", "rational_polynomial", "equidistant", or "" (none)
    width: int
    height: int
    T_ref_camera: np.ndarray  # (4, 4) float64 camera optical frame -> BEV reference frame

    def camera_info(self) -> CameraInfo:
        """As a ``CameraInfo`` record (the visible mask's input)."""
        return CameraInfo(stamp_ns=0, frame_id="camera", width=self.width, height=self.height,
                          K=self.K, D=self.D, distortion_model=self.distortion_model)


@dataclass(frozen=True)
class TargetsBlock:
    """Frames ``[start, start + len)`` of a session, arrays stacked along axis 0.

    ``rgb_offsets`` are relative to this block's ``rgb_bytes`` (they start at 0). The
    ``rgb_encoding`` / ``rgb_width`` / ``rgb_height`` come from the index and may be empty
    when a block is built for writing (the writer does not need them).
    """

    start: int
    grid: np.ndarray  # (B, X, Y) uint8, CODES
    observed: np.ndarray  # (B, X, Y) bool
    visible: np.ndarray  # (B, X, Y) bool
    rgb_bytes: np.ndarray  # (total,) uint8
    rgb_offsets: np.ndarray  # (B + 1,) int64, rgb_offsets[0] == 0
    stamp_ns: np.ndarray  # (B,) int64
    T_world_ref: np.ndarray  # (B, 4, 4) float64
    scene_index: np.ndarray  # (B,) int32
    frame_index: np.ndarray  # (B,) int32
    camera_K: np.ndarray  # (B, 3, 3) float64, at the stored image's pixel size
    camera_D: np.ndarray  # (B, NUM_DISTORTION) float64, zero-padded
    T_ref_camera: np.ndarray  # (B, 4, 4) float64 camera optical frame -> reference frame
    rgb_encoding: tuple[str, ...] = field(default=())
    rgb_width: np.ndarray | None = None  # (B,) int32
    rgb_height: np.ndarray | None = None  # (B,) int32

    def __len__(self) -> int:
        return int(self.grid.shape[0])

    def rgb(self, k: int) -> bytes:
        """Image bytes of the block's k-th frame, as they came from the log."""
        return self.rgb_bytes[self.rgb_offsets[k]:self.rgb_offsets[k + 1]].tobytes()


def concat_blocks(blocks: Sequence[TargetsBlock]) -> TargetsBlock:
    """Blocks of consecutive rows -> one block (offsets rebased)."""
    sizes = [int(b.rgb_offsets[-1]) for b in blocks]
    bases = np.cumsum([0, *sizes[:-1]])
    offsets = np.concatenate([[0], *[b.rgb_offsets[1:] + base for b, base in zip(blocks, bases, strict=True)]])
    cat = {name: np.concatenate([getattr(b, name) for b in blocks]) for name in BLOCK_ARRAYS}
    return TargetsBlock(start=blocks[0].start, rgb_offsets=offsets.astype(np.int64), **cat)


