"""One entry point for every raw log format, and the typed streams the pipeline ingests.

``open_log(path)`` picks the reader from what ``path`` is (a ``.mcap`` file, a rosbag2
directory with sqlite3 or mcap storage, a ROS 1 ``.bag``, a native ``.sonar`` file);
``read_streams(path, cfg)`` reads the topics named by the pipeline definition into
``LogStreams``: images, camera info, sonar scans, poses and transforms, each sorted by header
stamp.

Failure policy:

- The log cannot serve the pipeline (unreadable or damaged container, required image or sonar
  topic missing, a topic with another message type than the definition expects): a
  ``LogReadError`` naming the file, the topic and what was found / expected.
- One bad message does not cost the log. A message that does not deserialise, an image of an
  unknown encoding, or a second message with the same header stamp on a topic is left out; a
  PointCloud2 whose buffer is inconsistent is kept as a scan with 0 points (so that the aligner
  drops its frame with a reason, like an empty or NaN-only cloud). Each is counted in
  ``LogStreams.problems``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..camera_checks import intrinsics_problem, transform_problem
from ..config import PipelineConfig
from ..errors import LogReadError, format_stamp
from ..names import set_key, topic_suggestions
from ..records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform
from . import convert
from ._ros import typestore
from .mcap_source import McapSource
from .pointcloud2 import PointCloud2Error
from .rosbag1_source import Rosbag1Source
from .rosbag2_source import Rosbag2Source
from .sonar_source import BITMAP_IMAGE, RANGE_IMAGE, NativeSonarSource, range_image_to_scan
from .source import DEFAULT_OPTIONS, LogSource, RawMessage, ReaderOptions, TopicInfo, shortfalls
from .transforms import complete_static, poses_from_tf, tf_cycle, unique_static

__all__ = ["LogSource", "LogStreams", "RawMessage", "TopicInfo", "open_log", "read_streams"]

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TFMESSAGE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
SUPPORTED = ".mcap file, rosbag2 directory (metadata.yaml), ROS 1 .bag or native .sonar file"


# -- opening ---------------------------------------------------------------------------------
def open_log(path: Path, options: ReaderOptions = DEFAULT_OPTIONS) -> LogSource:
    """The reader for ``path`` (not yet open: use it as a context manager)."""
    path = Path(path)
    if path.is_dir():
        return Rosbag2Source(path, options)
    if not path.exists():
        raise LogReadError(f"{path}: no such file or directory (expected a {SUPPORTED})")
    if path.name == "metadata.yaml" or path.suffix == ".db3":
        return Rosbag2Source(path.parent, options)
    readers = {".mcap": McapSource, ".bag": Rosbag1Source, ".sonar": NativeSonarSource}
    reader = readers.get(path.suffix)
    if reader is None:
        raise LogReadError(f"{path}: unknown log format {path.suffix or '(no suffix)'!r}; "
                           f"expected a {SUPPORTED}")
    return reader(path, options=options)


# -- streams ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class LogStreams:
    """Everything the pipeline ingests from one log; every list sorted by header stamp."""

    images: list[ImageFrame]
    camera_info: CameraInfo | None
    scans: list[SonarScan]
    poses: list[PoseSample]  # T_world_base
    static_transforms: list[Transform]  # from /tf_static, completed by cfg.static_transforms
    dynamic_transforms: list[Transform]  # everything on /tf
    source: Path
    topic_counts: dict[str, int]  # every topic of the log, read or not
    problems: list[str] = field(default_factory=list)  # non-fatal issues, one line each
    topic_types: dict[str, str] = field(default_factory=dict)  # every topic -> message type
    frame_ids: tuple[str, ...] = ()  # every frame the log names (TF and headers), tf2 ids


def read_streams(path: Path, cfg: PipelineConfig,
                 options: ReaderOptions = DEFAULT_OPTIONS) -> LogStreams:
    """Read the streams named by ``cfg.topics`` from the log at ``path``."""
    with open_log(path, options) as source:
        if isinstance(source, NativeSonarSource):
            return _native_streams(source, cfg)
        topics = source.topics()
        plan = _topic_plan(source.path, topics, cfg)
        collector = _Collector(cfg, plan, options)
        for message in source.messages(plan.roles):
            collector.add(message)
        collector.problems.extend(_check_read(source, topics, plan))
        return collector.finish(source, topics)


def _check_read(source: LogSource, topics: dict[str, TopicInfo], plan: _TopicPlan) -> list[str]:
    """A line per planned topic that read fewer (or more) messages than its container holds;
    a ``LogReadError`` for one that read none of them: the cause is the reader's, not the log
    lacking the data (which is what the frames' drop reasons would say)."""
    lines = []
    for short in shortfalls(source, topics, plan.roles):
        if short.read == 0 and short.expected > 0:
            raise LogReadError(f"{source.path}: {plan.roles[short.topic]} {short.line()}")
        lines.append(short.line())
    return lines


@dataclass
class _TopicPlan:
    roles: dict[str, str]  # topic -> "image" | "camera_info" | "sonar" | "pose" | "tf" | ...
    problems: list[str]


def _topic_plan(path: Path, topics: dict[str, TopicInfo], cfg: PipelineConfig) -> _TopicPlan:
    """Which topics to read as what; checks presence and message types against ``cfg``."""
    t = cfg.topics
    pose_from_tf = t.pose_type == "tf"
    expected = [("image", t.image, (t.image_type,), True), ("sonar", t.sonar, (POINTCLOUD2,), True),
                ("camera_info", t.camera_info, (CAMERA_INFO,), False),
                ("tf", t.tf, (TFMESSAGE,), pose_from_tf), ("tf_static", t.tf_static, (TFMESSAGE,),
                                                           False)]
    if not pose_from_tf:
        expected.append(("pose", t.pose, (t.pose_type,), False))
    plan = _TopicPlan({}, [])
    for role, topic, msgtypes, needed in expected:
        info = topics.get(topic)
        if info is None:
            _missing_topic(path, topics, role, topic, msgtypes[0], needed, plan)
            continue
        if info.msgtype not in msgtypes:
            raise LogReadError(f"{path}: topic {topic} ({role}) has message type "
                               f"{info.msgtype or 'unknown'}, expected {' or '.join(msgtypes)}; "
                               f"{_type_fix(role, topic, info.msgtype, msgtypes[0], topics)}")
        plan.roles[topic] = role
    return plan


# The definition keys that name each role's topic and message type.
_TOPIC_KEYS = {"image": ("topics.image", "topics.image_type"), "sonar": ("topics.sonar", ""),
               "camera_info": ("topics.camera_info", ""), "pose": ("topics.pose", "topics.pose_type"),
               "tf": ("topics.tf", ""), "tf_static": ("topics.tf_static", "")}
_ROLE_TYPES = {"image": ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"),
               "pose": POSE_TYPES}


def _type_fix(role: str, topic: str, found: str, expected: str,
              topics: dict[str, TopicInfo]) -> str:
    """What to change for a topic of the wrong type: the type key, or the topic key."""
    topic_key, type_key = _TOPIC_KEYS[role]
    if type_key and found in _ROLE_TYPES.get(role, ()):
        return f'set {type_key} = "{found}"'
    types = {n: i.msgtype for n, i in topics.items()}
    return set_key(topic_key, topic_suggestions(topic, expected, types))


def _missing_topic(path: Path, topics: dict[str, TopicInfo], role: str, topic: str,
                   msgtype: str, needed: bool, plan: _TopicPlan) -> None:
    present = ", ".join(f"{n} ({i.msgtype})" for n, i in sorted(topics.items())) or "none"
    if role in ("image", "sonar"):
        types = {n: i.msgtype for n, i in topics.items()}
        fix = set_key(_TOPIC_KEYS[role][0], topic_suggestions(topic, msgtype, types))
        raise LogReadError(f"{path}: required {role} topic {topic} is not in the log; "
                           f"topics present: {present}; {fix}")
    if needed or role in ("camera_info", "pose"):
        plan.problems.append(f"no {role} topic {topic} in the log")


class _Collector:
    """Turns the planned topics' messages into records and collects non-fatal problems."""

    def __init__(self, cfg: PipelineConfig, plan: _TopicPlan,
                 options: ReaderOptions = DEFAULT_OPTIONS) -> None:
        self.cfg = cfg
        self.plan = plan
        self.options = options
        self.problems = list(plan.problems)
        self.images: list[ImageFrame] = []
        self.camera_info: CameraInfo | None = None
        self.scans: list[SonarScan] = []
        self.poses: list[PoseSample] = []
        self.dynamic: list[tuple[Transform, int]] = []  # with the log time of its message
        self.static: list[Transform] = []
        self.counts: Counter[str] = Counter()  # problem kind -> occurrences

    def add(self, message: RawMessage) -> None:
        role = self.plan.roles[message.topic]
        try:
            getattr(self, f"_add_{role}")(message)
        except convert.MessageError as exc:
            self.problems.append(f"skipped {role} message on {message.topic} at log time "
                                 f"{format_stamp(message.log_time_ns)}: {exc}")
        # A log may embed its own definition of a standard type name, whose messages lack a
        # field or hold another shape (a CameraInfo K of 8 values): that costs the message. A
        # message that fits the standard definition makes the same errors a bug of ours: raised.
        except (AttributeError, TypeError, ValueError) as exc:
            if _fits_standard_definition(message):
                raise
            self.problems.append(f"skipped {role} message on {message.topic} at log time "
                                 f"{format_stamp(message.log_time_ns)}: it does not fit the "
                                 f"standard {message.msgtype} ({type(exc).__name__}: {exc})")

    def _add_image(self, message: RawMessage) -> None:
        self.images.append(convert.image_frame(message.msg, message.msgtype, message.topic,
                                               message.log_time_ns))

    def _add_camera_info(self, message: RawMessage) -> None:
        if self.camera_info is not None:  # drivers repeat the same intrinsics with every image
            return
        info = convert.camera_info(message.msg)  # a bad shape: add()'s standard-definition rule
        # the checks validate applies to a store: what it would reject never reaches one
        problem = intrinsics_problem(info.K, info.D, info.width, info.height)
        if problem:  # the first refusal is described, the others counted
            refused = f"camera_info messages on {message.topic} refused"
            self.counts[refused] += 1
            if self.counts[refused] > 1:
                return
            raise convert.MessageError(f"{problem} (K = {np.asarray(info.K).ravel().tolist()}, "
                                       f"{info.width} x {info.height}); its frames are dropped")
        self.camera_info = info

    def _add_sonar(self, message: RawMessage) -> None:
        limit = self.options.max_cloud_points
        if int(message.msg.height) * int(message.msg.width) > limit:  # before any decoding
            self.counts[f"scans on {message.topic} over max_cloud_points = {limit:,} "
                        "(skipped)"] += 1
            return
        try:
            scan = convert.sonar_scan(message.msg, message.topic, message.log_time_ns)
        except PointCloud2Error as exc:
            scan = convert.empty_scan(message.msg, message.topic, message.log_time_ns)
            self.problems.append(f"{message.topic} at t={format_stamp(scan.stamp_ns)}: {exc}; "
                                 "kept as a scan with 0 points")
        if scan.num_points == 0:
            self.counts[f"scans on {message.topic} with no finite points"] += 1
        self.scans.append(scan)

    def _add_pose(self, message: RawMessage) -> None:
        self.poses.append(convert.pose_sample(message.msg, message.msgtype, message.log_time_ns,
                                              self.cfg.frames.base))

    def _add_tf(self, message: RawMessage) -> None:
        self.dynamic.extend((t, message.log_time_ns) for t in self._rigid(message))

    def _add_tf_static(self, message: RawMessage) -> None:
        self.static.extend(self._rigid(message))

    def _rigid(self, message: RawMessage) -> list[Transform]:
        """The message's transforms that are rigid; each other one left out, described once
        per link and counted (validate would reject the poses built from it)."""
        kept = []
        for t in convert.transforms(message.msg):
            problem = transform_problem(t.translation, t.rotation)
            if not problem:
                kept.append(t)
                continue
            refused = f"transforms {t.parent} -> {t.child} on {message.topic} refused"
            self.counts[refused] += 1
            if self.counts[refused] == 1:
                self.problems.append(f"{t.parent} -> {t.child} on {message.topic} at log time "
                                     f"{format_stamp(message.log_time_ns)}: {problem}; left out")
        return kept

    def finish(self, source: LogSource, topics: dict[str, TopicInfo]) -> LogStreams:
        frames = self.cfg.frames
        static = complete_static(unique_static(self.static, self.problems), self.cfg)
        links = {(t.parent, t.child) for t in static} | {(t.parent, t.child) for t, _ in self.dynamic}
        cycle = tf_cycle(sorted(links))
        if cycle is not None:
            raise LogReadError(f"{source.path}: the TF tree has a cycle {' -> '.join(cycle)} "
                               f"(on {self.cfg.topics.tf_static}, {self.cfg.topics.tf} or the "
                               "definition's static_transforms); tf2 needs a tree: remove one "
                               "of these transforms")
        dynamic = sorted(self.dynamic, key=lambda item: item[0].stamp_ns)
        poses = self.poses
        if self.cfg.topics.pose_type == "tf":
            poses = poses_from_tf(dynamic, static, frames.world, frames.base, self.problems)
        self._check_frames(self.scans, frames.sonar, "sonar")
        self._check_frames(self.images, frames.camera, "camera")
        self.problems.extend(f"{n} {what}" for what, n in self.counts.items())
        return LogStreams(
            images=_by_stamp(self.images, "images", self.problems),
            camera_info=self.camera_info,
            scans=_by_stamp(self.scans, "scans", self.problems),
            poses=_by_stamp(poses, "poses", self.problems),
            static_transforms=static, dynamic_transforms=[t for t, _ in dynamic],
            source=source.path, topic_counts={n: i.count for n, i in sorted(topics.items())},
            problems=source.problems + self.problems,
            topic_types={n: i.msgtype for n, i in sorted(topics.items())},
            frame_ids=self._frame_ids())

    def _frame_ids(self) -> tuple[str, ...]:
        """Every frame the log itself names (not the definition's fallbacks), sorted."""
        named = {f for t in [*self.static, *(t for t, _ in self.dynamic)] for f in (t.parent, t.child)}
        named |= {r.frame_id for r in [*self.images, *self.scans]}
        named |= {f for p in self.poses for f in (p.frame_id, p.child_frame_id)}
        if self.camera_info is not None:
            named.add(self.camera_info.frame_id)
        return tuple(sorted(named - {""}))

    def _check_frames(self, records: Iterable[ImageFrame | SonarScan], expected: str,
                      what: str) -> None:
        found = Counter(r.frame_id for r in records)
        others = {f: n for f, n in found.items() if f != expected}
        if expected and others:
            listed = ", ".join(f"{f!r} ({n})" for f, n in sorted(others.items()))
            self.problems.append(f"{what} messages in frame {listed}; the pipeline's "
                                 f"frames.{what} is {expected!r}")


def _by_stamp(records: list[Any], what: str, problems: list[str]) -> list[Any]:
    """Records sorted by header stamp; repeats of a (topic, stamp) are dropped and counted."""
    ordered = sorted(records, key=lambda r: r.stamp_ns)
    kept: list[Any] = []
    seen: set[tuple[str, int]] = set()
    for record in ordered:
        key = (getattr(record, "topic", ""), record.stamp_ns)
        if key not in seen:
            seen.add(key)
            kept.append(record)
    duplicates = Counter(getattr(r, "topic", "") for r in ordered) - Counter(
        getattr(r, "topic", "") for r in kept)
    for topic, n in sorted(duplicates.items()):
        problems.append(f"{n} duplicate {what} (same header stamp) on {topic or 'the pose topic'}"
                        "; kept the first of each")
    return kept


# -- native .sonar ---------------------------------------------------------------------------
def _native_streams(source: NativeSonarSource, cfg: PipelineConfig) -> LogStreams:
    """Scans of a .sonar file (sonar frame ``cfg.frames.sonar``); no images or poses."""
    range_images, strengths = [], {}
    counts: Counter[str] = Counter()
    for message in source.messages():
        counts[message.topic] += 1
        if message.topic == RANGE_IMAGE:
            range_images.append(message.msg)
        elif message.topic == BITMAP_IMAGE and message.msg.type == 0:  # SIGNAL_STRENGTH_IMAGE
            strengths[message.msg.header.sequence_id] = message.msg
    problems: list[str] = []
    scans = []
    for image in range_images:
        try:
            scans.append(range_image_to_scan(image, cfg.frames.sonar,
                                             strength=strengths.get(image.header.sequence_id)))
        except LogReadError as exc:
            problems.append(f"skipped a range image: {exc}")
    return LogStreams(images=[], camera_info=None, scans=_by_stamp(scans, "scans", problems),
                      poses=[], static_transforms=complete_static([], cfg),
                      dynamic_transforms=[], source=source.path,
                      topic_counts=dict(sorted(counts.items())),
                      problems=source.problems + problems,
                      frame_ids=(cfg.frames.sonar,) if scans else ())


def _fits_standard_definition(message: RawMessage) -> bool:
    """Whether the standard ROS 2 (Humble) or ROS 1 (Noetic) definition of the message's type
    can serialise it, i.e. it has every field of that definition, each of the right shape."""
    for version in (2, 1):
        store = typestore(version)
        if message.msgtype not in store.types:
            continue
        serialize = store.serialize_cdr if version == 2 else store.serialize_ros1
        try:
            serialize(message.msg, message.msgtype)
        except Exception:  # a probe: any failure to serialise means "does not fit"
            continue
        return True
    return False
