"""``uscenes-tools export-mcap``: a scene's targets as an MCAP for Foxglove / RViz.

One ROS 2 MCAP (profile ``ros2``, ``ros2msg`` schemas, CDR messages) per scene, on the
original timeline: every message of a frame is logged at the RGB message's log time and
stamped with the frame's (clock-corrected) stamp, so the file can be opened beside the raw log
and scrubbed together with it. Topics:

- ``/uscenes/camera/image`` (``sensor_msgs/CompressedImage`` or ``Image``): the stored RGB
  bytes, unchanged; ``/uscenes/camera/camera_info`` the intrinsics of the log.
- ``/uscenes/target/grid`` (``nav_msgs/OccupancyGrid``): the three-state target, -1 unknown,
  0 free, 100 occupied; ``/uscenes/target/visible`` the camera-visible mask (100 inside).
- ``/uscenes/target/points`` (``sensor_msgs/PointCloud2``): the accumulated points, when given.
- ``/tf``: ``world -> base`` at each frame stamp, derived from the target's ``T_world_ref``;
  ``/tf_static``: the rig's static transforms and ``sonar -> uscenes_ref`` (the REP-103 axes
  of the reference frame). One tree, the same parents as the raw log's.

OccupancyGrid layout: ``data[row * width + col]`` with columns along the map's x axis and
rows along its y axis. Our grid is (X, Y) with i along x, so ``width = X``, ``height = Y``
and ``data = grid.T.ravel()``; the origin is the corner of cell (0, 0): ``(x_min, y_min)``.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

import click
import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapFileWriter

from .. import __version__
from ..config import GridConfig, PipelineConfig
from ..errors import ConfigError, LogWriteError, format_stamp
from ..geometry import invert_transform, make_transform, split_transform
from ..records import CameraInfo, ImageFrame, Transform
from ..rosio._ros import MessageBuilder, stamp_parts
from ..rosio.pointcloud2 import encode_pointcloud2
from ..sessions import parse_sessions, session_dirname
from ..store import TargetsReader, session_pipeline
from ..targets_format import FREE, OCCUPIED, UNKNOWN
from .inputs import scene_logs
from .render import SceneReplay, replay_scene, scene_options

log = logging.getLogger(__name__)

REF_FRAME = "uscenes_ref"
TOPIC_IMAGE = "/uscenes/camera/image"
TOPIC_CAMERA_INFO = "/uscenes/camera/camera_info"
TOPIC_GRID = "/uscenes/target/grid"
TOPIC_VISIBLE = "/uscenes/target/visible"
TOPIC_POINTS = "/uscenes/target/points"
TOPIC_TF = "/tf"
TOPIC_TF_STATIC = "/tf_static"
OCCUPANCY_OF_STATE = {UNKNOWN: -1, FREE: 0, OCCUPIED: 100}
MCAP_CHUNK_SIZE = 4 * 1024 * 1024


@dataclass(frozen=True)
class ExportFrame:
    """What is written for one target frame."""

    stamp_ns: int  # header stamp of every message of the frame
    log_time_ns: int  # log time of every message of the frame (the RGB message's)
    image: ImageFrame
    grid: np.ndarray  # (X, Y) uint8 three-state
    visible: np.ndarray  # (X, Y) bool
    T_world_base: np.ndarray  # (4, 4) float64 at stamp_ns
    points_ref: np.ndarray | None  # (N, 3) float32 in the reference frame, or None


# --------------------------------------------------------------------------------------------
# Grid <-> OccupancyGrid


def occupancy_values(grid: np.ndarray) -> np.ndarray:
    """(X, Y) uint8 three-state -> (Y * X,) int8 OccupancyGrid data (row-major, rows along y)."""
    lut = np.zeros(256, dtype=np.int8)
    for state, value in OCCUPANCY_OF_STATE.items():
        lut[state] = value
    return lut[np.asarray(grid, dtype=np.uint8).T].ravel()


def grid_from_occupancy(data: np.ndarray, width: int, height: int) -> np.ndarray:
    """OccupancyGrid data (height * width,) int8 -> (X=width, Y=height) uint8 three-state."""
    values = np.asarray(data, dtype=np.int8).reshape(height, width).T
    grid = np.full(values.shape, UNKNOWN, dtype=np.uint8)
    grid[values == 0] = FREE
    grid[values >= 50] = OCCUPIED
    return grid


def mask_values(mask: np.ndarray) -> np.ndarray:
    """(X, Y) bool -> OccupancyGrid data: 100 inside the mask, 0 outside."""
    return (np.asarray(mask, dtype=bool).T.ravel() * 100).astype(np.int8)


def occupancy_grid_message(builder: MessageBuilder, topic: str, data: np.ndarray,
                           stamp_ns: int, grid: GridConfig) -> Any:
    """``nav_msgs/msg/OccupancyGrid`` in the reference frame holding ``data`` (Y * X,) int8."""
    types = builder.types
    sec, nanosec = stamp_parts(stamp_ns)
    X, Y = grid.shape
    origin = types["geometry_msgs/msg/Pose"](
        position=types["geometry_msgs/msg/Point"](x=grid.x_min, y=grid.y_min, z=0.0),
        orientation=types["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
    info = types["nav_msgs/msg/MapMetaData"](
        map_load_time=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
        resolution=grid.resolution, width=X, height=Y, origin=origin)
    return types["nav_msgs/msg/OccupancyGrid"](
        header=builder.header(topic, stamp_ns, REF_FRAME), info=info, data=data)


def transform_record(T_parent_child: np.ndarray, parent: str, child: str, stamp_ns: int) -> Transform:
    translation, rotation = split_transform(T_parent_child)
    return Transform(int(stamp_ns), parent, child, translation, rotation)


# --------------------------------------------------------------------------------------------
# The MCAP file


class SceneMcapWriter:
    """A ROS 2 MCAP written message by message; output is atomic (``.partial`` then rename)."""

    def __init__(self, path: Path, grid: GridConfig) -> None:
        self.path = Path(path)
        self.grid = grid
        self.builder = MessageBuilder(2)
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._file: BinaryIO | None = None
        self._writer: McapFileWriter | None = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> Self:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self._partial.open("wb")
        self._writer = McapFileWriter(self._file, chunk_size=MCAP_CHUNK_SIZE,
                                      compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=f"uscenes-tools/{__version__}")
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        writer, file = self._require_open(), self._file
        self._writer = self._file = None
        if exc_type is None:
            writer.finish()
        if file is not None:
            file.close()
        if exc_type is None:
            self._partial.replace(self.path)
        else:
            self._partial.unlink(missing_ok=True)

    def _require_open(self) -> McapFileWriter:
        if self._writer is None:
            raise LogWriteError(f"{self.path}: writer is not open (use it as a context manager)")
        return self._writer

    def write(self, topic: str, msgtype: str, msg: Any, log_time_ns: int) -> None:
        writer = self._require_open()
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._register(topic, msgtype)
        sequence = self.counts.get(topic, 0)
        self.counts[topic] = sequence + 1
        data = self.builder.store.serialize_cdr(msg, msgtype)
        writer.add_message(channel, log_time=int(log_time_ns), publish_time=int(log_time_ns),
                                 data=bytes(data), sequence=sequence)

    def _register(self, topic: str, msgtype: str) -> int:
        writer = self._require_open()
        schema = self._schemas.get(msgtype)
        if schema is None:
            text, _ = self.builder.store.generate_msgdef(msgtype, ros_version=2)
            schema = self._schemas[msgtype] = writer.register_schema(msgtype, "ros2msg", text.encode())
        return writer.register_channel(topic, "cdr", schema)

    def write_static(self, transforms: Sequence[Transform], log_time_ns: int) -> None:
        """The rig's static transforms, once, on /tf_static (latched in ROS terms)."""
        self.write(TOPIC_TF_STATIC, *self.builder.tf(TOPIC_TF_STATIC, transforms), log_time_ns)

    def write_camera_info(self, info: CameraInfo, log_time_ns: int) -> None:
        self.write(TOPIC_CAMERA_INFO, *self.builder.camera_info(TOPIC_CAMERA_INFO, info), log_time_ns)

    def write_frame(self, frame: ExportFrame, world: str, base: str) -> None:
        """Image, TF, target grid, visible mask and (if any) points of one frame."""
        t, log_time = frame.stamp_ns, frame.log_time_ns
        tf = transform_record(frame.T_world_base, world, base, t)
        self.write(TOPIC_TF, *self.builder.tf(TOPIC_TF, [tf]), log_time)
        self.write(TOPIC_IMAGE, *self.builder.image(TOPIC_IMAGE, frame.image), log_time)
        grid_msg = occupancy_grid_message(self.builder, TOPIC_GRID, occupancy_values(frame.grid), t, self.grid)
        self.write(TOPIC_GRID, "nav_msgs/msg/OccupancyGrid", grid_msg, log_time)
        mask_msg = occupancy_grid_message(self.builder, TOPIC_VISIBLE, mask_values(frame.visible), t, self.grid)
        self.write(TOPIC_VISIBLE, "nav_msgs/msg/OccupancyGrid", mask_msg, log_time)
        if frame.points_ref is not None:
            cloud = encode_pointcloud2(np.asarray(frame.points_ref, dtype=np.float32), None)
            self.write(TOPIC_POINTS, *self.builder.pointcloud2(TOPIC_POINTS, t, REF_FRAME, cloud), log_time)
        log.debug("exported frame at t=%s", format_stamp(t))


# --------------------------------------------------------------------------------------------
# A scene of a built session


@dataclass(frozen=True)
class ExportSummary:
    path: Path
    scene: str
    frames: int
    counts: dict[str, int]  # messages per topic


def static_tree(replay: SceneReplay, cfg: PipelineConfig) -> list[Transform]:
    """The rig's static links (as the log gives them) plus ``sonar -> uscenes_ref``."""
    ex = replay.alignment.extrinsics
    out = [transform_record(make_transform(t.translation, t.rotation), t.parent, t.child, 0)
           for t in replay.static_transforms]
    if ex.T_base_sonar is not None:
        out.append(transform_record(ex.T_sonar_ref, cfg.frames.sonar, REF_FRAME, 0))
    return out


def export_frames(reader: TargetsReader, replay: SceneReplay, cfg: PipelineConfig,
                  with_points: bool) -> Iterator[ExportFrame]:
    """The scene's written frames, in stamp order, as ``ExportFrame`` records."""
    ex = replay.alignment.extrinsics
    if ex.T_base_sonar is None:
        return
    T_ref_base = invert_transform(ex.T_base_sonar @ ex.T_sonar_ref)
    scene_index = reader.scenes.index(replay.scene)
    for row in np.flatnonzero(reader.scene_index == scene_index):
        frame_index, stamp = int(reader.frame_index[row]), int(reader.stamp_ns[row])
        aligned = replay.frame(frame_index, stamp)
        grid, _observed, visible = reader.targets(int(row))
        data, encoding = reader.rgb(int(row))
        image = dataclasses.replace(aligned.image, stamp_ns=stamp, data=data, encoding=encoding)
        points = replay.points_ref(aligned, cfg) if with_points else None
        yield ExportFrame(stamp, aligned.image.log_time_ns, image, grid, visible,
                          reader.T_world_ref[row] @ T_ref_base, points)


def export_scene(session_dir: Path, scene: str, out_path: Path, raw_session_dir: Path | None = None,
                 with_points: bool = True, overrides: Sequence[str] = ()) -> ExportSummary:
    """Write the MCAP of one scene of the built session at ``session_dir``."""
    reader = TargetsReader(session_dir)
    cfg = session_pipeline(reader, overrides)
    logs = [s for s in scene_logs(reader.attrs, raw_session_dir) if s.scene == scene]
    if not logs:
        raise ConfigError(f"{session_dir}: no scene {scene!r}; scenes: {', '.join(reader.scenes)}")
    replay = replay_scene(logs[0], cfg, int(reader.session))
    frames = 0
    with SceneMcapWriter(out_path, cfg.grid) as out:
        for frame in export_frames(reader, replay, cfg, with_points):
            if frames == 0:
                out.write_static(static_tree(replay, cfg), frame.log_time_ns)
                if replay.camera_info is not None:
                    out.write_camera_info(replay.camera_info, frame.log_time_ns)
            out.write_frame(frame, cfg.frames.world, cfg.frames.base)
            frames += 1
    return ExportSummary(out_path, scene, frames, dict(out.counts))


@click.command("export-mcap")
@scene_options
@click.option("--out", "out_path", type=click.Path(path_type=Path), default=None,
              help="MCAP to write (default: <targets>/session_NN/qa/<scene>.targets.mcap).")
@click.option("--points/--no-points", default=True, show_default=True,
              help="Re-accumulate and export each target's sonar points (PointCloud2).")
def export_mcap_command(session_spec: str, scene: str, out_path: Path | None, targets_root: Path,
                        raw_root: Path | None, points: bool) -> None:
    """Export a scene's targets to MCAP for Foxglove / RViz."""
    sessions = parse_sessions(session_spec)
    if len(sessions) != 1:
        raise click.BadParameter("export-mcap takes one session", param_hint="--session")
    name = session_dirname(sessions[0])
    path = out_path or targets_root / name / "qa" / f"{scene}.targets.mcap"
    summary = export_scene(targets_root / name, scene, path, raw_root / name if raw_root else None, points)
    topics = ", ".join(f"{t} {n}" for t, n in sorted(summary.counts.items()))
    click.echo(f"wrote {summary.path} ({summary.frames} frames; {topics})")
