"""Raw ROV logs in and out: ROS 2 MCAP, ROS 2 rosbag2 (sqlite3 / mcap), ROS 1 bag, native .sonar.

- ``LogWriter`` writes logs (the simulator's output) with the real container libraries.
- ``open_log(path)`` opens any supported log as a ``LogSource`` (topics, decoded messages).
- ``read_streams(path, cfg)`` reads the pipeline's streams into typed ``LogStreams``.
- ``decode_pointcloud2`` / ``encode_pointcloud2`` convert PointCloud2 buffers.

Formats and failure policy: docs/formats_raw.md.
"""

from ..lazy import lazy_exports
from .pointcloud2 import PointCloud2Error, decode_pointcloud2, encode_pointcloud2
from .reader import LogSource, LogStreams, RawMessage, TopicInfo, open_log, read_streams

# The writer (mcap's and rosbags' writers) only when used: reading a log never needs it.
__getattr__, __dir__ = lazy_exports(__name__, {"LogWriter": "uscenes_tools.rosio.writer"})

__all__ = [
    "LogSource",
    "LogStreams",
    "LogWriter",
    "PointCloud2Error",
    "RawMessage",
    "TopicInfo",
    "decode_pointcloud2",
    "encode_pointcloud2",
    "open_log",
    "read_streams",
]
