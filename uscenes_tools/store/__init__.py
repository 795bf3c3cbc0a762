"""The targets format: ``session_NN/targets.zarr`` (Zarr v3, sharded) + ``frames.parquet``.

Layout (``docs/targets_format.md`` is the prose version, ``schemas/`` the machine one):

- ``targets.zarr`` group attributes: ``format`` ("uscenes-targets"), ``format_version`` (1),
  ``session``, ``scenes``, ``num_frames``, ``grid``, ``polar``, ``pipeline``,
  ``pipeline_digest``, ``provenance``, ``codes``. Validated against
  ``schemas/targets.schema.json``.
- Arrays, N written frames, (X, Y) the grid shape. Per-frame 3-D arrays have one chunk per
  frame and ``store.frames_per_shard`` frames per shard; every chunk is zstd + crc32c, so a
  corrupted shard fails loudly on read instead of returning garbage::

      grid        (N, X, Y) uint8    three-state: 0 unknown, 1 free, 2 occupied
      observed    (N, X, Y) bool     free or occupied
      visible     (N, X, Y) bool     camera horizontal FOV wedge within the polar sector
      sector      (X, Y)    bool     polar-sector validity (same for every frame)
      rgb_bytes   (total,)  uint8    image bytes exactly as they came, concatenated
      rgb_offsets (N + 1,)  int64    frame i is rgb_bytes[rgb_offsets[i]:rgb_offsets[i + 1]]
      stamp_ns    (N,)      int64    RGB header stamp (after clock correction)
      T_world_ref (N, 4, 4) float64  reference (BEV) frame in the world frame
      scene_index (N,)      int32    index into attrs["scenes"]
      frame_index (N,)      int32    RGB frame index within its scene (dropped ones count)

- ``frames.parquet``: one row per RGB frame of the session, written (``row`` >= 0) or dropped
  (``row`` = -1, ``drop_reason`` set), columns as in ``schemas/frames.schema.json``.
- ``_SUCCESS``: JSON written last by the build, holding the manifest (``make_manifest``); a
  session directory without it is incomplete and ``TargetsReader`` refuses it. Every shard
  file is written (even one of fill values only), so the reader and ``validate`` treat a
  missing one as damage instead of reading zeros (``missing_shards``).

One module per job: ``layout`` (names and chunking), ``index`` (frames.parquet and the
attribute schemas), ``records`` (``TargetsBlock``, ``FrameCamera``), ``writer``, ``integrity``
(shard files, the manifest), ``reader`` (``TargetsReader``). Everything public is importable
from ``uscenes_tools.store``.

Writing streams shard-aligned blocks (``TargetsWriter``), so memory does not grow with the
number of frames. Reading whole shards (``TargetsReader.read_block``) is an order of magnitude
faster per frame than single-frame reads, which pay zarr's per-call overhead (~2 ms).
"""

from __future__ import annotations

from .index import (
    FrameRow,
    attrs_problems,
    grid_attrs,
    grid_from_attrs,
    index_problems,
    index_schema,
    polar_attrs,
    rows_to_table,
    write_index,
)
from .integrity import (
    ShardFile,
    attrs_digest,
    make_manifest,
    manifest_problems,
    missing_shards,
    shard_files,
)
from .layout import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
)
from .reader import (
    TargetsReader,
    check_format,
    decode_image,
    read_success,
    session_pipeline,
)
from .records import (
    FrameCamera,
    TargetsBlock,
    concat_blocks,
)
from .writer import (
    TargetsWriter,
    make_attrs,
)

__all__ = [
    "INDEX_NAME",
    "SUCCESS_NAME",
    "ZARR_NAME",
    "FrameCamera",
    "FrameRow",
    "ShardFile",
    "TargetsBlock",
    "TargetsReader",
    "TargetsWriter",
    "attrs_digest",
    "attrs_problems",
    "check_format",
    "concat_blocks",
    "decode_image",
    "grid_attrs",
    "grid_from_attrs",
    "index_problems",
    "index_schema",
    "make_attrs",
    "make_manifest",
    "manifest_problems",
    "missing_shards",
    "polar_attrs",
    "read_success",
    "rows_to_table",
    "session_pipeline",
    "shard_files",
    "write_index",
]
