"""The records the store reads and writes: a block of frames (``TargetsBlock``) and a frame's
camera (``FrameCamera``)."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..errors import FormatError
from ..records import CameraInfo
from .layout import block_specs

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


@dataclass(frozen=True, kw_only=True)
class TargetsBlock:
    """Frames ``[start, start + len)`` of a session: every array of the format that is not
    static (``block_specs()``, from ``targets_format.ARRAYS``), by name, stacked along axis 0.

    The arrays read as attributes too: ``block.grid`` is ``block.arrays["grid"]`` ((B, X, Y)
    uint8), ``block.camera_K`` (B, 3, 3), ... ``rgb_offsets`` (B + 1,) are relative to this
    block's ``rgb_bytes`` (they start at 0). The ``rgb_encoding`` / ``rgb_width`` /
    ``rgb_height`` come from the index and may be empty when a block is built for writing (the
    writer does not need them).
    """

    start: int
    arrays: Mapping[str, np.ndarray]
    rgb_encoding: tuple[str, ...] = field(default=())
    rgb_width: np.ndarray | None = None  # (B,) int32
    rgb_height: np.ndarray | None = None  # (B,) int32

    def __post_init__(self) -> None:
        names = [spec.name for spec in block_specs()]
        missing = [n for n in names if n not in self.arrays]
        extra = sorted(set(self.arrays) - set(names))
        if missing or extra:
            raise FormatError(f"a block of frames from row {self.start} holds the arrays "
                              f"{sorted(self.arrays)}; missing {missing}, unexpected {extra} "
                              "(targets_format.ARRAYS names those a block holds)")
        frames = len(self)
        uneven = [spec.name for spec in block_specs() if spec.dims[0] == "frame"
                  and len(self.arrays[spec.name]) != frames]
        if uneven:
            raise FormatError(f"a block of {frames} frames from row {self.start} (its rgb_offsets) "
                              f"has arrays of other lengths: {uneven}")

    def __getattr__(self, name: str) -> np.ndarray:
        # Only called when normal lookup fails; ``__dict__`` (not ``self.arrays``), because
        # copy and pickle look attributes up before ``arrays`` is set.
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __len__(self) -> int:
        return int(self.arrays["rgb_offsets"].shape[0]) - 1

    def rgb(self, k: int) -> bytes:
        """Image bytes of the block's k-th frame, as they came from the log."""
        offsets = self.arrays["rgb_offsets"]
        return self.arrays["rgb_bytes"][offsets[k]:offsets[k + 1]].tobytes()


def concat_blocks(blocks: Sequence[TargetsBlock]) -> TargetsBlock:
    """Blocks of consecutive rows -> one block (offsets rebased)."""
    arrays = {}
    for spec in block_specs():
        values = [block.arrays[spec.name] for block in blocks]
        arrays[spec.name] = _joined_offsets(values) if spec.dims[0] == "frame_edge" else np.concatenate(values)
    return TargetsBlock(start=blocks[0].start, arrays=arrays)


def _joined_offsets(offsets: Sequence[np.ndarray]) -> np.ndarray:
    """Offsets of consecutive blocks, each starting at 0 -> those of the blocks' bytes joined."""
    bases = np.cumsum([0, *[int(o[-1]) for o in offsets[:-1]]])
    return np.concatenate([[0], *[o[1:] + base for o, base in zip(offsets, bases, strict=True)]]).astype(np.int64)
