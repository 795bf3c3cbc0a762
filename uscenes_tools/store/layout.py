"""Where a session's store lives and how its arrays are chunked: names shared by every part of
``store`` (the format itself, names, dtypes and meaning, is ``targets_format``).
"""

from __future__ import annotations

from .. import targets_format
from ..targets_format import ArraySpec

ZARR_NAME = "targets.zarr"
INDEX_NAME = "frames.parquet"
SUCCESS_NAME = "_SUCCESS"

# 1-D per-frame arrays and the image bytes are tiny per frame: bigger chunks keep the number
# of chunk files and index entries small.
SMALL_SHARDS_PER_BIG = 16
RGB_CHUNK_BYTES = 128 * 1024
RGB_CHUNKS_PER_SHARD = 128
# Frames read at once from a store whose grid arrays have no shards to align reads with (one
# not written by TargetsWriter): enough to amortise zarr's per-call overhead.
UNSHARDED_BLOCK_FRAMES = 64
# zarr's default codec pipeline encodes and decodes one chunk per task (batch_size 1) on a
# thread pool; our shards hold 64 one-frame chunks, so batching a whole shard into one call and
# staying on the calling thread is ~2-3x faster for both writes and reads (bench_build.py --read).
ZARR_IO = {"codec_pipeline.batch_size": 256, "threading.max_workers": 1}
# zarr skips (and reads back as the fill value) a shard whose values all equal the fill value,
# so a deleted shard file would be indistinguishable from an all-zero one. Writing every shard
# makes "every shard the shape implies exists" a check readers can make (``missing_shards``).
WRITE_EVERY_CHUNK = {"write_empty_chunks": True}


def block_specs() -> tuple[ArraySpec, ...]:
    """The arrays a block of frames holds (``TargetsBlock``): every array of the format but the
    static ones. Read from ``targets_format.ARRAYS`` when called, so that the format's table is
    the one place an array is added."""
    return tuple(spec for spec in targets_format.ARRAYS if spec.layout != "static")
