"""Diagnoses that point at the fix: why a scene lost most of its frames, and what to change.

When one drop reason takes at least ``DIAGNOSE_FRACTION`` of a scene's RGB frames, the cause
is nearly always one thing: a frame id or topic of the pipeline definition that the log
spells differently, a missing ``camera_info``, a pose topic without messages, a clock or a
tolerance. ``diagnose_scene`` turns what the reader (topics, message types, frame ids) and the
aligner (per-frame drop details, extrinsics) found into one ``Diagnosis`` per such reason, and
``Diagnosis.line`` into one line for the build summary and the QA report, e.g.::

    scene scene_000: 40/40 frames dropped (missing_extrinsics): no TF path base_link ->
    sonar_frame; frames in the log: base_link, camera_optical_frame, odom, sonar_link;
    set frames.sonar (nearest in the log: sonar_link)

``nearest_names`` is the look-up shared with ``inspect --pipeline``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .config import PipelineConfig
from .errors import format_stamp
from .names import listed, nearest_names, set_key, topic_suggestions

if TYPE_CHECKING:  # annotations only: the reader and the aligner do not depend on this module
    from .align import SceneAlignment
    from .rosio.reader import LogStreams
    from .store import FrameRow

DIAGNOSE_FRACTION = 0.5  # a reason dropping at least this share of a scene's frames is diagnosed
MS = 1_000_000
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")
POINTCLOUD2_TYPE = "sensor_msgs/msg/PointCloud2"


@dataclass(frozen=True, kw_only=True)
class Diagnosis:
    """One scene's dominant drop reason, what caused it and what to change."""

    scene: str
    reason: str  # a DropReason value
    dropped: int  # frames dropped for ``reason``
    frames: int  # RGB frames of the scene
    cause: str  # e.g. "no TF path base_link -> sonar_frame"
    evidence: str  # what the log has instead, e.g. "frames in the log: odom, base_link, ..."
    fix: str  # e.g. "set frames.sonar (nearest in the log: sonar_link)"

    def line(self) -> str:
        parts = [p for p in (self.cause, self.evidence, self.fix) if p]
        return (f"scene {self.scene}: {self.dropped}/{self.frames} frames dropped "
                f"({self.reason}): {'; '.join(parts)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Diagnosis:
        return cls(**data)


# ---------------------------------------------------------------------------------------------


def diagnose_scene(scene: str, streams: LogStreams, alignment: SceneAlignment,
                   rows: Sequence[FrameRow], cfg: PipelineConfig) -> list[Diagnosis]:
    """A ``Diagnosis`` for every drop reason with >= ``DIAGNOSE_FRACTION`` of ``rows``."""
    total = len(rows)
    counts = Counter(r.drop_reason for r in rows if r.drop_reason is not None)
    out = []
    for reason, n in sorted(counts.items()):
        if total == 0 or n / total < DIAGNOSE_FRACTION:
            continue
        dropped = [r for r in rows if r.drop_reason == reason]
        cause, evidence, fix = _EXPLAIN[reason](streams, alignment, dropped, cfg)
        out.append(Diagnosis(scene=scene, reason=reason, dropped=n, frames=total, cause=cause,
                             evidence=evidence, fix=fix))
    return out


def _missing_extrinsics(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                        cfg: PipelineConfig) -> tuple[str, str, str]:
    f, ex = cfg.frames, alignment.extrinsics
    frames = list(streams.frame_ids)
    header_frames = {"sonar": {s.frame_id for s in streams.scans},
                     "camera": {i.frame_id for i in streams.images}}
    fixes = []
    if f.base not in frames:
        fixes.append(set_key("frames.base", nearest_names(f.base, frames)))
    for key, frame, T in (("sonar", f.sonar, ex.T_base_sonar), ("camera", f.camera, ex.T_base_camera)):
        if T is not None:
            continue
        if frame in frames:
            if f.base in frames:  # both frames exist, no static link joins them
                fixes.append(f"add a static transform {f.base} -> {frame} to "
                             f"{cfg.topics.tf_static} or the definition's static_transforms")
            continue
        # the sensor's own header frame id is the best guess for what the definition means
        guess = sorted(header_frames[key] - {frame, ""}) or nearest_names(frame, frames)
        fixes.append(set_key(f"frames.{key}", guess))
    return alignment.extrinsics.missing(cfg), listed(frames, "frames in the log"), "; ".join(fixes)


def _missing_camera_info(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                         cfg: PipelineConfig) -> tuple[str, str, str]:
    topic = cfg.topics.camera_info
    refused = [p for p in streams.problems if p.startswith(f"skipped camera_info message on {topic}")]
    if refused and streams.topic_counts.get(topic):
        return (f"every camera_info message on {topic} was refused", refused[0],
                "fix the camera calibration (K, D, width, height) the driver publishes")
    return _empty_or_missing(topic, "camera_info", CAMERA_INFO_TYPE, streams,
                             "topics.camera_info")


def _empty_or_missing(topic: str, role: str, msgtype: str, streams: LogStreams,
                      key: str) -> tuple[str, str, str]:
    types = streams.topic_types
    suggestions = topic_suggestions(topic, msgtype, types)
    if topic not in types:
        cause = f"no {role} topic {topic} in the log"
    else:
        cause = f"{role} topic {topic} has no messages"
    evidence = listed(sorted(types), "topics in the log")
    return cause, evidence, set_key(key, suggestions)


def _pose_out_of_range(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                       cfg: PipelineConfig) -> tuple[str, str, str]:
    t = cfg.topics
    if not streams.poses:
        if t.pose_type == "tf" and not streams.topic_counts.get(t.tf):
            types = streams.topic_types
            odometry = [f"{n} ({m})" for n, m in sorted(types.items()) if m in POSE_TYPES]
            dynamic = {n: m for n, m in types.items() if n != t.tf_static}  # never a pose source
            fix = set_key("topics.tf", topic_suggestions(t.tf, "tf2_msgs/msg/TFMessage", dynamic))
            if odometry:
                fix += f", or read poses from {', '.join(odometry)} (set topics.pose and topics.pose_type)"
            return f"pose_type is tf and {t.tf} has no messages", listed(sorted(types), "topics in the log"), fix
        if t.pose_type == "tf":
            f = cfg.frames
            frames = list(streams.frame_ids)
            fixes = [set_key(f"frames.{k}", nearest_names(v, frames))
                     for k, v in (("world", f.world), ("base", f.base)) if v not in frames]
            return (f"no TF chain {f.world} -> {f.base} on {t.tf}", listed(frames, "frames in the log"),
                    "; ".join(fixes) or f"publish {f.world} -> {f.base} on {t.tf}")
        return _empty_or_missing(t.pose, "pose", t.pose_type, streams, "topics.pose")
    stamps = np.array([p.stamp_ns for p in streams.poses], dtype=np.int64)
    frames = np.array([r.stamp_ns for r in rows], dtype=np.int64)
    cause = (f"poses on {t.pose} cover t={format_stamp(int(stamps.min()))}..{format_stamp(int(stamps.max()))}, "
             f"the dropped frames t={format_stamp(int(frames.min()))}..{format_stamp(int(frames.max()))}")
    return cause, "", "check the pose topic's clock, or set time.stamp_source = \"log\""


def _pose_gap(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
              cfg: PipelineConfig) -> tuple[str, str, str]:
    gaps = np.array([r.pose_gap_ns for r in rows if r.pose_gap_ns is not None], dtype=np.float64)
    median = float(np.median(gaps)) / MS if gaps.size else float("nan")
    return (f"poses on {cfg.topics.pose} are {median:.0f} ms apart around the dropped frames "
            f"(time.max_pose_gap_ms = {cfg.time.max_pose_gap_ms})", "",
            f"set time.max_pose_gap_ms above {median:.0f} if the poses may be interpolated")


def _no_sonar(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
              cfg: PipelineConfig) -> tuple[str, str, str]:
    if not alignment.scans:
        return _empty_or_missing(cfg.topics.sonar, "sonar", POINTCLOUD2_TYPE, streams, "topics.sonar")
    residual = np.array([r.sonar_residual_ns for r in rows if r.sonar_residual_ns is not None],
                        dtype=np.float64)
    median = float(np.median(residual)) / MS if residual.size else float("nan")
    return (f"the nearest scan is a median {median:+.0f} ms away "
            f"(time.sonar_tolerance_ms = {cfg.time.sonar_tolerance_ms})", "",
            "check the sonar clock (inspect's latency column) or set time.sonar_tolerance_ms")


def _too_few_points(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                    cfg: PipelineConfig) -> tuple[str, str, str]:
    points = np.array([r.points_after for r in rows], dtype=np.float64)
    median = float(np.median(points)) if points.size else 0.0
    no_pose = sum(r.scans_used == 0 and "window_scan_without_pose" in r.flags for r in rows)
    if no_pose >= len(rows) / 2:  # the window had scans, none of them with a pose
        return (f"no scan in the accumulation window has a pose (pose gap > "
                f"time.max_pose_gap_ms = {cfg.time.max_pose_gap_ms} at the scan stamps)", "",
                "set time.max_pose_gap_ms above the pose period, or check the pose topic")
    return (f"a median {median:.0f} points in the window (accumulate.min_points = "
            f"{cfg.accumulate.min_points})", "",
            "set accumulate.min_points, or widen time.window_before_ms / window_after_ms")


def _undecodable(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                 cfg: PipelineConfig) -> tuple[str, str, str]:
    details = Counter(f.detail for f in alignment.frames
                      if f.drop_reason == "undecodable_image")
    detail = details.most_common(1)[0][0] if details else ""
    return (f"images on {cfg.topics.image} do not decode ({detail})", "",
            "check the camera topic (topics.image, topics.image_type) and its encoding")


def _duplicates(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                cfg: PipelineConfig) -> tuple[str, str, str]:
    return (f"images on {cfg.topics.image} repeat the previous header stamp", "",
            "check the camera driver's stamps, or set time.stamp_source = \"log\"")


def _image_size(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                cfg: PipelineConfig) -> tuple[str, str, str]:
    sizes = Counter(f"{r.rgb_width} x {r.rgb_height}" for r in rows)
    info = streams.camera_info
    calibrated = f"{info.width} x {info.height}" if info is not None else "?"
    return (f"images on {cfg.topics.image} are {sizes.most_common(1)[0][0] if sizes else '?'}, "
            f"camera_info on {cfg.topics.camera_info} calibrates {calibrated}",
            listed(sorted(sizes), "image sizes in the log"),
            "publish the camera_info of the images' size (image_proc's resize publishes one), "
            "or record the images at the calibrated size")


def _clock_jump(streams: LogStreams, alignment: SceneAlignment, rows: Sequence[FrameRow],
                cfg: PipelineConfig) -> tuple[str, str, str]:
    steps = [(c.topic, step) for c in alignment.clocks for step in c.steps]
    if not steps:
        return ("the frames' windows reach a clock jump", "", "check the recorder's clocks")
    topic, step = max(steps, key=lambda item: (item[1].frames_dropped, abs(item[1].step_ns)))
    jumps = "; ".join(f"{t} at log time {format_stamp(s.log_time_ns)}: {s.step_ns / MS:+.0f} ms "
                      f"({s.frames_dropped} frames)" for t, s in steps)
    return (f"the clock of {topic} jumps by {step.step_ns / MS:+.0f} ms at log time "
            f"{format_stamp(step.log_time_ns)}, and frames whose windows reach a jump are dropped",
            f"clock jumps: {jumps}",
            "fix the sensor's clock (NTP/PTP), or set time.stamp_source = \"log\" if the log "
            "times are trustworthy")


# DropReason value -> its explanation (keys are align.DropReason's values; a test walks them all)
_EXPLAIN = {
    "missing_extrinsics": _missing_extrinsics,
    "missing_camera_info": _missing_camera_info,
    "pose_out_of_range": _pose_out_of_range,
    "pose_gap": _pose_gap,
    "no_sonar_in_tolerance": _no_sonar,
    "too_few_points": _too_few_points,
    "undecodable_image": _undecodable,
    "duplicate_frame": _duplicates,
    "clock_jump": _clock_jump,
    "image_size_mismatch": _image_size,
}
