"""The targets format: ``session_NN/targets.zarr`` (Zarr v3, sharded) + ``frames.parquet``.

Layout (``docs/targets_format.md`` is the prose version, ``schemas/`` the machine one):

- ``targets.zarr`` group attributes: ``format`` and ``format_version``
  (``targets_format.FORMAT_NAME`` / ``FORMAT_VERSION``), ``session``, ``scenes``,
  ``num_frames``, ``grid``, ``polar``, ``pipeline``, ``pipeline_digest``, ``provenance``,
  ``codes``. Validated against ``schemas/targets.schema.json``.
- Arrays: those of ``targets_format.ARRAYS``, the one table of their names, dtypes,
  dimensions and chunking, which the writer, the reader, ``validate`` and the build iterate.
  Per-frame grids have one chunk per frame and ``store.frames_per_shard`` frames per shard;
  every chunk is zstd + crc32c, so a corrupted shard fails loudly on read instead of
  returning garbage.
- ``frames.parquet``: one row per RGB frame of the session, written (``row`` >= 0) or dropped
  (``row`` = -1, ``drop_reason`` set), columns as in ``schemas/frames.schema.json``.
- ``_SUCCESS``: JSON written last by the build, holding the manifest (``make_manifest``); a
  session directory without it is incomplete and ``TargetsReader`` refuses it. Every shard
  file is written (even one of fill values only), so the reader and ``validate`` treat a
  missing one as damage instead of reading zeros (``missing_shards``, ``DamagedStoreError``).

One module per job: ``layout`` (names and chunking), ``index`` (frames.parquet and the
attribute schemas), ``records`` (``TargetsBlock``, ``FrameCamera``), ``writer`` (with ``codecs``: zstd on the
calling thread), ``arrays``
(the arrays opened for reading, their shard files, reads that locate damage: the one way the
reader and ``validate`` read), ``integrity`` (the manifest), ``reader`` (``TargetsReader``).
Everything public is importable from ``uscenes_tools.store``.

Writing streams shard-aligned blocks (``TargetsWriter``), so memory does not grow with the
number of frames. Reading whole shards (``TargetsReader.read_block``) is an order of magnitude
faster per frame than single-frame reads, which pay zarr's per-call overhead (~2 ms).
"""

from __future__ import annotations

from .arrays import (
    ShardFile,
    StoreArrays,
    frame_rows,
    missing_shards,
    shard_files,
)
from .index import (
    FrameRow,
    attrs_problems,
    grid_attrs,
    grid_from_attrs,
    index_problems,
    index_schema,
    polar_attrs,
    polar_from_attrs,
    rows_to_table,
    write_index,
)
from .integrity import (
    attrs_digest,
    make_manifest,
    manifest_problems,
)
from .layout import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
    block_specs,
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
    "StoreArrays",
    "TargetsBlock",
    "TargetsReader",
    "TargetsWriter",
    "attrs_digest",
    "attrs_problems",
    "block_specs",
    "check_format",
    "concat_blocks",
    "decode_image",
    "frame_rows",
    "grid_attrs",
    "grid_from_attrs",
    "index_problems",
    "index_schema",
    "make_attrs",
    "make_manifest",
    "manifest_problems",
    "missing_shards",
    "polar_attrs",
    "polar_from_attrs",
    "read_success",
    "rows_to_table",
    "session_pipeline",
    "shard_files",
    "write_index",
]
