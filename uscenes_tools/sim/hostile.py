"""Hostile logs made from good ones, for the tests and benchmarks of bounded memory.

``with_decompression_bomb`` copies an MCAP file and adds one PointCloud2 whose data are
``size`` bytes of zeros: zstd packs 768 MiB of them into a few MiB, which is how a 4-MB log can
ask a reader for gigabytes. Each message gets a chunk of its own, as a recorder writes a
message larger than its chunk size, so the bomb inflates alone.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from mcap.reader import SeekingReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from ..rosio._ros import typestore

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


def with_decompression_bomb(clean: Path, bombed: Path, topic: str, size: int) -> None:
    """``clean`` copied to ``bombed``, with a ``size``-byte PointCloud2 on ``topic`` just before
    the first cloud there (a copy of that cloud's header, width scaled to fill ``size``)."""
    store = typestore(2)
    ids: dict[tuple[str, int], int] = {}
    bombed.parent.mkdir(parents=True, exist_ok=True)
    with Path(clean).open("rb") as source, Path(bombed).open("wb") as target:
        writer = McapWriter(target, compression=CompressionType.ZSTD, chunk_size=1)
        writer.start(profile="ros2", library="uscenes-tools hostile")
        placed = False
        for schema, channel, message in SeekingReader(source).iter_messages():
            if ("s", schema.id) not in ids:
                ids["s", schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if ("c", channel.id) not in ids:
                ids["c", channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, ids["s", schema.id], channel.metadata)
            if channel.topic == topic and not placed:
                msg = store.deserialize_cdr(message.data, POINTCLOUD2)
                msg.width, msg.height = size // msg.point_step, 1
                msg.row_step = msg.width * msg.point_step
                msg.data = np.zeros(size, np.uint8)
                writer.add_message(ids["c", channel.id], message.log_time - 1,
                                   bytes(store.serialize_cdr(msg, POINTCLOUD2)),
                                   message.publish_time - 1)
                placed = True
            writer.add_message(ids["c", channel.id], message.log_time, message.data,
                               message.publish_time)
        writer.finish()
    if not placed:
        raise ValueError(f"{clean}: no message on {topic} to place the bomb before")
