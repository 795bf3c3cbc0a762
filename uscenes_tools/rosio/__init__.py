"""Raw ROV logs in and out: ROS 2 MCAP, ROS 2 rosbag2 (sqlite3 / mcap), ROS 1 bag, native .sonar.

``LogWriter`` writes logs (used by the simulator); ``pointcloud2`` converts PointCloud2 buffers.
"""

from .pointcloud2 import PointCloud2Error, decode_pointcloud2, encode_pointcloud2
from .writer import LogWriter

__all__ = ["LogWriter", "PointCloud2Error", "decode_pointcloud2", "encode_pointcloud2"]
