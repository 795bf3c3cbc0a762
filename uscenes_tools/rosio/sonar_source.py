"""Native Water Linked ``.sonar`` recordings (Range Image Protocol packets), via ``wlsonar``.

A ``.sonar`` file is a stream of RIP packets (``RIP2`` magic, u32 total length, snappy
protobuf ``Packet{Any msg}``, CRC-32), decoded with ``wlsonar.range_image_protocol.unpack``.
Messages are named by their protobuf type: topic ``RangeImage`` (msgtype
``waterlinked.sonar.protocol.RangeImage``), ``BitmapImageGreyscale8``, ``ImuBatch``. The file
has no receive times: ``log_time_ns`` is the sonar's header timestamp. A packet with a bad CRC
is skipped (``problems``); lost framing or a cut-off packet is a ``LogReadError``.
"""

from __future__ import annotations

import struct
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from ..errors import LogReadError, format_stamp
from ..records import SonarScan
from .source import DEFAULT_OPTIONS, LogSource, RawMessage, ReaderOptions, TopicInfo

RANGE_IMAGE = "RangeImage"
BITMAP_IMAGE = "BitmapImageGreyscale8"
MAX_PACKET_BYTES = 64 * 1024 * 1024  # files are not limited to a UDP datagram
_PACKET_HEADER = struct.Struct("<4sI")


class NativeSonarSource(LogSource):
    """A ``.sonar`` file of the Water Linked Sonar 3D-15."""

    kind = "sonar"

    def __init__(self, path: Path, options: ReaderOptions = DEFAULT_OPTIONS) -> None:
        super().__init__(path, options)
        self._stream: IO[bytes] | None = None

    def open(self) -> None:
        try:
            self._stream = self.path.open("rb")
        except OSError as exc:
            raise self.corrupt("cannot open the .sonar file", exc) from None

    def close(self) -> None:
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.close()

    def topics(self) -> dict[str, TopicInfo]:
        counts: dict[str, list[Any]] = {}  # the file has no index: its packets are counted
        for message in self._packets():
            counts.setdefault(message.topic, [message.msgtype, 0])[1] += 1
        return {name: TopicInfo(name, msgtype, n) for name, (msgtype, n) in counts.items()}

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RawMessage]:
        """Packets in file order (the sonar writes them in time order)."""
        for message in self._packets():
            if topics is None or message.topic in topics:
                yield self.handed(message)

    def _packets(self) -> Iterator[RawMessage]:
        stream = self._stream
        if stream is None:
            raise self.corrupt("file is not open (use open_log(...) as a context manager)")
        stream.seek(0)
        last: RawMessage | None = None
        while (packet := self._next_packet(stream, last)) is not None:
            if packet is _SKIPPED:
                continue
            message = _raw_message(packet)
            last = message
            yield message

    def _next_packet(self, stream: IO[bytes], last: RawMessage | None) -> Any:
        """The next protobuf message, ``_SKIPPED`` for a bad packet, ``None`` at the end."""
        from wlsonar import range_image_protocol as rip  # here: ~0.15 s, for .sonar files only

        start = stream.tell()
        try:
            return rip.unpack(stream, max_packet_size=MAX_PACKET_BYTES)
        except EOFError:
            return None
        except rip.UnknownProtobufTypeError:
            return _SKIPPED  # internal messages the protocol documents as "ignore"
        except (ValueError, struct.error) as exc:
            if not _consumed_whole_packet(stream, start):
                raise self.corrupt(f"broken Range Image Protocol packet at byte {start}", exc,
                                   last) from None
            stamp = "" if last is None else f" after t={format_stamp(last.log_time_ns)}"
            self._problems.append(
                f"skipped a damaged packet at byte {start}{stamp} ({type(exc).__name__}: {exc})")
            return _SKIPPED


_SKIPPED = object()


def _consumed_whole_packet(stream: IO[bytes], start: int) -> bool:
    """Whether a failed ``unpack`` read exactly one framed packet (so the next one is intact)."""
    end = stream.tell()
    stream.seek(start)
    header = stream.read(_PACKET_HEADER.size)
    stream.seek(end)
    if len(header) < _PACKET_HEADER.size:
        return False
    magic, total_length = _PACKET_HEADER.unpack(header)
    return magic in (b"RIP1", b"RIP2") and end - start == total_length


def _raw_message(packet: Any) -> RawMessage:
    name = type(packet).__name__
    return RawMessage(name, packet.DESCRIPTOR.full_name, header_stamp_ns(packet), packet)


def header_stamp_ns(packet: Any) -> int:
    """The sonar's acquisition time of a RangeImage / BitmapImage / ImuBatch header, in ns."""
    stamp = packet.header.timestamp
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)


def range_image_points(range_image: Any) -> tuple[np.ndarray, np.ndarray]:
    """Points of a ``RangeImage`` in the sonar frame (x forward, y right, z down).

    Vectorised ``wlsonar.range_image_to_xyz``: pixel (px, py) at distance d has
    ``yaw = px / (W - 1) * fov_h - fov_h / 2`` (pitch likewise with py, H, fov_v) and
    ``x = d cos(pitch) cos(yaw), y = d cos(pitch) sin(yaw), z = -d sin(pitch)``. Returns
    ``points`` (N, 3) float32 of the N pixels with a return (value != 0), row-major order, and
    their flat pixel indices (N,) int64.
    """
    width, height = int(range_image.width), int(range_image.height)
    pixels = np.asarray(range_image.image_pixel_data, dtype=np.float64)
    if pixels.size != width * height or width < 2 or height < 2:
        raise LogReadError(f"RangeImage at t={format_stamp(header_stamp_ns(range_image))} has "
                           f"{pixels.size} pixels, expected width {width} * height {height}")
    index = np.flatnonzero(pixels)
    fov_h = np.radians(float(range_image.fov_horizontal))
    fov_v = np.radians(float(range_image.fov_vertical))
    yaw = (index % width) / (width - 1) * fov_h - fov_h / 2
    pitch = (index // width) / (height - 1) * fov_v - fov_v / 2
    distance = pixels[index] * float(range_image.image_pixel_scale)
    cos_pitch = np.cos(pitch)
    points = np.stack([distance * cos_pitch * np.cos(yaw), distance * cos_pitch * np.sin(yaw),
                       -distance * np.sin(pitch)], axis=1)
    return points.astype(np.float32), index


def range_image_to_scan(range_image: Any, frame_id: str, *,
                        strength: Any | None = None) -> SonarScan:
    """A ``SonarScan`` of a ``RangeImage``; ``strength`` (the SIGNAL_STRENGTH
    ``BitmapImageGreyscale8`` of the same ping, if given) becomes the per-point intensity
    (the sonar's 8-bit log-scale strength, as float32)."""
    points, index = range_image_points(range_image)
    intensity = None
    if strength is not None and len(strength.image_pixel_data) == int(range_image.width) * int(
            range_image.height):
        intensity = np.frombuffer(strength.image_pixel_data, dtype=np.uint8)[index].astype(
            np.float32)
    stamp = header_stamp_ns(range_image)
    return SonarScan(stamp_ns=stamp, log_time_ns=stamp, frame_id=frame_id, points=points,
                     intensity=intensity,
                     beams_total=int(range_image.width) * int(range_image.height),
                     topic=RANGE_IMAGE)
