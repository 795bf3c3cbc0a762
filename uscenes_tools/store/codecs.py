"""zstd for our stores, encoded and decoded on the event loop's thread.

zarr-python's ``ZstdCodec`` hands every chunk to a thread (``asyncio.to_thread``) to compress
it. Our grid chunks are one frame (15 KB) each, which zstd compresses in about 0.05 ms, so the
hand-off costs more than the work. ``InlineZstdCodec`` is the same codec (its metadata is
``zstd``'s, and it calls the same numcodecs compressor, so the stored bytes are the same), run
where it is called; zarr's other codecs (bytes, crc32c) already run that way.
"""

from __future__ import annotations

from zarr.codecs import ZstdCodec
from zarr.core.array_spec import ArraySpec
from zarr.core.buffer import Buffer


class InlineZstdCodec(ZstdCodec):
    """``ZstdCodec`` without the thread hand-off per chunk."""

    async def _decode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer:
        return self._decode_sync(chunk_bytes, chunk_spec)

    async def _encode_single(self, chunk_bytes: Buffer, chunk_spec: ArraySpec) -> Buffer | None:
        return self._encode_sync(chunk_bytes, chunk_spec)
