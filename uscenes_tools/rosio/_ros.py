"""ROS message types: rosbags typestores and record -> message builders.

ROS 2 logs use the Humble definitions, ROS 1 logs the Noetic ones. The two differ in ways the
builders hide: the ROS 1 ``std_msgs/Header`` has a ``seq``, ``CameraInfo`` spells its matrices
``D, K, R, P`` (ROS 2: ``d, k, r, p``), and the Noetic store of rosbags lacks
``tf2_msgs/TFMessage``, which we register from its (one-line) ROS 1 definition.

Frame ids are written as tf2 reads them (``records.tf2_frame_id``: no leading ``/``), unless
``leading_slash`` asks for the ``/base_link`` spelling of older ROS 1 drivers.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from ..errors import LogWriteError, format_stamp
from ..records import (
    COMPRESSED_ENCODINGS,
    RAW_ENCODINGS,
    CameraInfo,
    ImageFrame,
    PoseSample,
    Transform,
    tf2_frame_id,
)
from .pointcloud2 import EncodedCloud

ROS2_STORE = Stores.ROS2_HUMBLE
ROS1_STORE = Stores.ROS1_NOETIC
TFMESSAGE = "tf2_msgs/msg/TFMessage"
_TFMESSAGE_ROS1_DEFINITION = "geometry_msgs/TransformStamped[] transforms\n"
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


@functools.cache
def typestore(ros_version: int) -> Typestore:
    """The shared typestore of ROS 1 (Noetic, + TFMessage) or ROS 2 (Humble) messages."""
    if ros_version == 2:
        return get_typestore(ROS2_STORE)
    store = get_typestore(ROS1_STORE)
    store.register(get_types_from_msg(_TFMESSAGE_ROS1_DEFINITION, TFMESSAGE))
    return store


def stamp_parts(stamp_ns: int) -> tuple[int, int]:
    """Nanoseconds -> (sec, nanosec) of ``builtin_interfaces/Time``; rejects negative stamps."""
    if stamp_ns < 0:
        raise LogWriteError(f"stamp {format_stamp(stamp_ns)} is negative; ROS time starts at 0")
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return sec, nanosec


class MessageBuilder:
    """Builds rosbags message objects of one ROS version from the project's records."""

    def __init__(self, ros_version: int, *, leading_slash: bool = False) -> None:
        self.ros_version = ros_version
        self.store = typestore(ros_version)
        self.types = self.store.types
        self.leading_slash = leading_slash
        self._seq: dict[str, int] = {}

    def frame(self, frame_id: str) -> str:
        """``frame_id`` normalised as tf2 does, with a ``/`` in front if ``leading_slash``."""
        frame_id = tf2_frame_id(frame_id)
        return f"/{frame_id}" if self.leading_slash and frame_id else frame_id

    def header(self, topic: str, stamp_ns: int, frame_id: str) -> Any:
        sec, nanosec = stamp_parts(stamp_ns)
        stamp = self.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        frame_id = self.frame(frame_id)
        if self.ros_version == 2:
            return self.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id)
        seq = self._seq.get(topic, 0)
        self._seq[topic] = seq + 1  # ROS 1 publishers number each topic's messages from 0
        return self.types["std_msgs/msg/Header"](seq=seq, stamp=stamp, frame_id=frame_id)

    def image(self, topic: str, image: ImageFrame) -> tuple[str, Any]:
        """CompressedImage (jpeg/png) or Image (rgb8/bgr8/mono8)."""
        header = self.header(topic, image.stamp_ns, image.frame_id)
        data = np.frombuffer(image.data, dtype=np.uint8)
        if image.encoding in COMPRESSED_ENCODINGS:
            msg = self.types["sensor_msgs/msg/CompressedImage"](
                header=header, format=image.encoding, data=data)
            return "sensor_msgs/msg/CompressedImage", msg
        if image.encoding not in RAW_ENCODINGS:
            raise LogWriteError(
                f"{topic}: image encoding {image.encoding!r} at t={format_stamp(image.stamp_ns)}; "
                f"expected one of {', '.join(COMPRESSED_ENCODINGS + RAW_ENCODINGS)}")
        step = image.width * _RAW_CHANNELS[image.encoding]
        if image.width <= 0 or image.height <= 0 or data.size != step * image.height:
            raise LogWriteError(
                f"{topic}: raw {image.encoding} image at t={format_stamp(image.stamp_ns)} has "
                f"{data.size} bytes, expected width*channels*height = {step * image.height} "
                f"(width {image.width}, height {image.height})")
        msg = self.types["sensor_msgs/msg/Image"](
            header=header, height=image.height, width=image.width, encoding=image.encoding,
            is_bigendian=0, step=step, data=data)
        return "sensor_msgs/msg/Image", msg

    def camera_info(self, topic: str, info: CameraInfo) -> tuple[str, Any]:
        matrices = {
            "d": np.asarray(info.D, dtype=np.float64).reshape(-1),
            "k": _sized(info.K, 9, "K", topic),
            "r": _sized(info.R, 9, "R", topic),
            "p": _sized(info.P, 12, "P", topic),
        }
        if self.ros_version == 1:
            matrices = {name.upper(): value for name, value in matrices.items()}
        roi = self.types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        msg = self.types["sensor_msgs/msg/CameraInfo"](
            header=self.header(topic, info.stamp_ns, info.frame_id), height=info.height,
            width=info.width, distortion_model=info.distortion_model, binning_x=0, binning_y=0,
            roi=roi, **matrices)
        return "sensor_msgs/msg/CameraInfo", msg

    def pointcloud2(self, topic: str, stamp_ns: int, frame_id: str,
                    cloud: EncodedCloud) -> tuple[str, Any]:
        fields = [self.types["sensor_msgs/msg/PointField"](
            name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
            for f in cloud.fields]
        msg = self.types["sensor_msgs/msg/PointCloud2"](
            header=self.header(topic, stamp_ns, frame_id), height=cloud.height, width=cloud.width,
            fields=fields, is_bigendian=cloud.is_bigendian, point_step=cloud.point_step,
            row_step=cloud.row_step, data=cloud.data, is_dense=cloud.is_dense)
        return "sensor_msgs/msg/PointCloud2", msg

    def pose(self, topic: str, pose: PoseSample, msgtype: str) -> tuple[str, Any]:
        """``nav_msgs/msg/Odometry`` or ``geometry_msgs/msg/PoseStamped`` of ``T_world_base``."""
        header = self.header(topic, pose.stamp_ns, pose.frame_id)
        geometry = self._pose(pose.translation, pose.rotation)
        if msgtype == "geometry_msgs/msg/PoseStamped":
            return msgtype, self.types[msgtype](header=header, pose=geometry)
        if msgtype != "nav_msgs/msg/Odometry":
            raise LogWriteError(f"{topic}: pose message type {msgtype!r}; expected "
                                "nav_msgs/msg/Odometry or geometry_msgs/msg/PoseStamped")
        zero = self.types["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = self.types["geometry_msgs/msg/Twist"](linear=zero, angular=zero)
        msg = self.types[msgtype](
            header=header, child_frame_id=self.frame(pose.child_frame_id),
            pose=self.types["geometry_msgs/msg/PoseWithCovariance"](
                pose=geometry, covariance=np.zeros(36)),
            twist=self.types["geometry_msgs/msg/TwistWithCovariance"](
                twist=twist, covariance=np.zeros(36)))
        return msgtype, msg

    def tf(self, topic: str, transforms: Sequence[Transform]) -> tuple[str, Any]:
        stamped = [self.types["geometry_msgs/msg/TransformStamped"](
            header=self.header(topic, t.stamp_ns, t.parent), child_frame_id=self.frame(t.child),
            transform=self._transform(t.translation, t.rotation)) for t in transforms]
        return TFMESSAGE, self.types[TFMESSAGE](transforms=stamped)

    def _pose(self, translation: np.ndarray, rotation: np.ndarray) -> Any:
        x, y, z = (float(v) for v in np.asarray(translation, dtype=np.float64).reshape(3))
        return self.types["geometry_msgs/msg/Pose"](
            position=self.types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
            orientation=self._quaternion(rotation))

    def _transform(self, translation: np.ndarray, rotation: np.ndarray) -> Any:
        x, y, z = (float(v) for v in np.asarray(translation, dtype=np.float64).reshape(3))
        return self.types["geometry_msgs/msg/Transform"](
            translation=self.types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
            rotation=self._quaternion(rotation))

    def _quaternion(self, rotation: np.ndarray) -> Any:
        x, y, z, w = (float(v) for v in np.asarray(rotation, dtype=np.float64).reshape(4))
        return self.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def _sized(values: np.ndarray, size: int, name: str, topic: str) -> np.ndarray:
    flat = np.asarray(values, dtype=np.float64).reshape(-1)
    if flat.size != size:
        raise LogWriteError(f"{topic}: CameraInfo.{name} has {flat.size} values, expected {size}")
    return flat
