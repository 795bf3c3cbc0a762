"""The ``uscenes-targets`` format, defined once: cell codes, the arrays, the version.

Writer (``store``, ``raycast``), reader, validator, QA, the model's loader and metrics and the
docs table (``docs/targets_format.md``, checked by a test) all read the format from here, so a
change of encoding or a new array is made in one place. ``ARRAYS`` is read when it is used,
not copied at import: a new per-frame array is one entry there plus its producer (the value of
a written frame, ``build.producers.PRODUCERS``), and the build collects, writes and merges it,
``TargetsReader`` reads it and ``validate`` checks it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FORMAT_NAME = "uscenes-targets"
FORMAT_VERSION = 2

# Grid cell states of the targets: never observed, observed free (a ray crossed it before its
# return), occupied (a return fell in it; occupied wins over free).
UNKNOWN, FREE, OCCUPIED = 0, 1, 2
CODES = {"unknown": UNKNOWN, "free": FREE, "occupied": OCCUPIED}

# Distortion coefficients are stored padded to this many (rational_polynomial has 8;
# plumb_bob 5, equidistant 4); ``frames.parquet``'s ``camera_distortion_model`` says which.
NUM_DISTORTION = 8

# Fixed sizes of the non-frame, non-grid dimensions.
FIXED_DIMS = {"pose_row": 4, "pose_col": 4, "k_row": 3, "k_col": 3,
              "distortion_coeff": NUM_DISTORTION}


@dataclass(frozen=True, kw_only=True)
class ArraySpec:
    """One array of ``targets.zarr``.

    ``layout`` says how it is chunked: ``grid`` one chunk per frame, ``store.frames_per_shard``
    frames per shard; ``frame`` small per-frame values, many frames per chunk; ``bytes`` the
    concatenated image bytes; ``static`` one chunk (the same for every frame).
    """

    name: str
    dtype: str
    dims: tuple[str, ...]  # Zarr v3 dimension_names (xarray reads them)
    layout: str
    meaning: str
    fill_value: int | float | bool = 0

    @property
    def per_frame(self) -> bool:
        return self.dims[0] in ("frame", "frame_edge")

    def shape(self, *, frames: int, grid_shape: tuple[int, int], rgb_bytes: int = 0) -> tuple[int, ...]:
        sizes = {"frame": frames, "frame_edge": frames + 1, "x": grid_shape[0], "y": grid_shape[1],
                 "byte": rgb_bytes, **FIXED_DIMS}
        return tuple(sizes[d] for d in self.dims)


ARRAYS: tuple[ArraySpec, ...] = (
    ArraySpec(name="grid", dtype="uint8", dims=("frame", "x", "y"), layout="grid",
              meaning="three-state cell code: 0 unknown, 1 free, 2 occupied"),
    ArraySpec(name="observed", dtype="bool", dims=("frame", "x", "y"), layout="grid",
              meaning="free or occupied", fill_value=False),
    ArraySpec(name="visible", dtype="bool", dims=("frame", "x", "y"), layout="grid",
              meaning="camera horizontal FOV wedge within the polar sector", fill_value=False),
    ArraySpec(name="sector", dtype="bool", dims=("x", "y"), layout="static",
              meaning="polar-sector validity (the same for every frame)", fill_value=False),
    ArraySpec(name="x", dtype="float64", dims=("x",), layout="static",
              meaning="cell centre x (m, forward), coordinate"),
    ArraySpec(name="y", dtype="float64", dims=("y",), layout="static",
              meaning="cell centre y (m, left), coordinate"),
    ArraySpec(name="rgb_bytes", dtype="uint8", dims=("byte",), layout="bytes",
              meaning="image bytes exactly as they came, concatenated"),
    ArraySpec(name="rgb_offsets", dtype="int64", dims=("frame_edge",), layout="frame",
              meaning="frame i is rgb_bytes[rgb_offsets[i]:rgb_offsets[i + 1]]"),
    ArraySpec(name="stamp_ns", dtype="int64", dims=("frame",), layout="frame",
              meaning="RGB header stamp, ns (after clock correction)"),
    ArraySpec(name="T_world_ref", dtype="float64", dims=("frame", "pose_row", "pose_col"),
              layout="frame", meaning="reference (BEV) frame in the world frame"),
    ArraySpec(name="scene_index", dtype="int32", dims=("frame",), layout="frame",
              meaning='index into attrs["scenes"]'),
    ArraySpec(name="frame_index", dtype="int32", dims=("frame",), layout="frame",
              meaning="RGB frame index within its scene (dropped ones count)"),
    ArraySpec(name="camera_K", dtype="float64", dims=("frame", "k_row", "k_col"), layout="frame",
              meaning="intrinsics at the stored image's pixel size"),
    ArraySpec(name="camera_D", dtype="float64", dims=("frame", "distortion_coeff"),
              layout="frame", meaning="distortion coefficients, zero-padded (model in the index)"),
    ArraySpec(name="T_ref_camera", dtype="float64", dims=("frame", "pose_row", "pose_col"),
              layout="frame", meaning="camera optical frame in the BEV reference frame at the RGB stamp"),
)
# Copies taken at import, for callers that read the format as it ships; the store, the build
# and validate iterate ARRAYS itself, so that the table stays the one place an array is added.
ARRAY_NAMES = tuple(spec.name for spec in ARRAYS)
ARRAY_SPECS = {spec.name: spec for spec in ARRAYS}
# Arrays xarray should show as coordinates of the per-frame data (CF "coordinates" attribute).
FRAME_COORDINATES = ("stamp_ns", "scene_index", "frame_index")


def encode_cells(occupied: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """(..., X, Y) uint8 codes of cells from the occupied and observed (occupied or free) masks."""
    codes = np.where(observed, FREE, UNKNOWN).astype(np.uint8)
    codes[np.asarray(occupied, dtype=bool)] = OCCUPIED
    return codes


_CHUNKING_DOC = {"grid": "1 frame / `store.frames_per_shard` frames (fps)", "frame": "fps / 16 fps",
                 "bytes": "128 KiB / 16 MiB", "static": "one chunk"}
_DIM_DOC = {"frame": "N", "frame_edge": "N+1", "x": "X", "y": "Y", "byte": "total"}


def markdown_table() -> str:
    """The array table of ``docs/targets_format.md`` (a test checks that the docs hold it)."""
    lines = ["| array | dimensions (shape) | dtype | chunk / shard | meaning |", "|---|---|---|---|---|"]
    for spec in ARRAYS:
        shape = ", ".join(_DIM_DOC.get(d, str(FIXED_DIMS.get(d, d))) for d in spec.dims)
        lines.append(f"| `{spec.name}` | {', '.join(spec.dims)} ({shape}) | {spec.dtype} | "
                     f"{_CHUNKING_DOC[spec.layout]} | {spec.meaning} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":  # python -m uscenes_tools.targets_format: the docs table
    print(markdown_table(), end="")
