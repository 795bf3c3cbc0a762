"""Time alignment: one ``AlignedFrame`` per RGB frame of a scene, written or dropped.

For each RGB frame (stamps corrected per topic by ``clocks``):

- the paired sonar scan: the nearest scan in time, ``|t_sonar - t_rgb| <= sonar_tolerance_ms``;
- the pose ``T_world_base`` at the RGB stamp: linear translation, slerp rotation
  (``rotations.QuaternionSlerp``, scipy's) between the two samples around it, never
  extrapolated, refused across gaps larger than ``max_pose_gap_ms``;
- the scans in the half-open window ``[t - window_before_ms, t + window_after_ms)``, each with
  ``T_ref_sonar`` (the scan's sonar frame in the reference frame). Scans whose own pose cannot
  be interpolated are left out of the window (flag ``window_scan_without_pose``).

The reference (BEV) frame is the sonar frame at the RGB stamp turned to REP-103 axes:
``T_world_ref = T_world_base(t) @ T_base_sonar @ T_sonar_ref`` with
``T_sonar_ref = flu_reference_rotation(T_base_sonar)``.

Frames that cannot be aligned keep their row in the index with a ``DropReason``. Images are
sorted by stamp first (out-of-order arrivals are reported by ``clocks``); a repeated stamp is a
duplicate message and is dropped, not paired twice.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import struct
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .clocks import MS, ClockReport, aligned_stamps, clock_report
from .config import PipelineConfig, StaticTransformConfig
from .errors import format_stamp
from .geometry import flu_reference_rotation, invert_transform, make_transform, rpy_to_quat
from .records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform, tf2_frame_id
from .rotations import QuaternionSlerp, quat_to_matrix

log = logging.getLogger(__name__)


class DropReason(enum.StrEnum):
    """Why an RGB frame has no targets. Values are written to ``frames.parquet``."""

    DUPLICATE_FRAME = "duplicate_frame"
    UNDECODABLE_IMAGE = "undecodable_image"
    MISSING_EXTRINSICS = "missing_extrinsics"
    MISSING_CAMERA_INFO = "missing_camera_info"
    NO_SONAR_IN_TOLERANCE = "no_sonar_in_tolerance"
    POSE_OUT_OF_RANGE = "pose_out_of_range"
    POSE_GAP = "pose_gap"
    IMAGE_SIZE_MISMATCH = "image_size_mismatch"  # not the size camera_info calibrates
    CLOCK_JUMP = "clock_jump"  # its window holds a jump of a topic's clock (``clocks``)
    TOO_FEW_POINTS = "too_few_points"  # decided after accumulation (build)


# ---------------------------------------------------------------------------------------------
# Image check


@dataclass(frozen=True)
class ImageCheck:
    """Whether an image decodes, and its size in pixels (0 when unknown)."""

    ok: bool
    width: int = 0
    height: int = 0
    problem: str = ""
    size_mismatch: bool = False  # decodable maybe, but not of the expected size (not decoded)


_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_RAW_CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}


def check_image(frame: ImageFrame, expected_size: tuple[int, int] | None = None) -> ImageCheck:
    """Cheap decodability check: container header and end marker, then a 1/8-scale decode.

    A full 640 x 360 JPEG decode costs ~1.6 ms, the 1/8-scale one ~0.3 ms and still runs the
    entropy decoder over the whole stream, so truncated or garbage data fail. Dimensions come
    from the header (SOF / IHDR). Raw images must hold exactly width x height x channels bytes.
    An image whose header gives another size than ``expected_size`` (camera_info's) is not
    decoded at all: a 20000 x 20000 JPEG under a 640 x 360 calibration costs no memory.
    """
    if frame.encoding in _RAW_CHANNELS:
        expected = frame.width * frame.height * _RAW_CHANNELS[frame.encoding]
        if frame.width <= 0 or frame.height <= 0 or len(frame.data) != expected:
            return ImageCheck(False, problem=f"{frame.encoding} {frame.width}x{frame.height}: "
                                             f"{len(frame.data)} bytes, expected {expected}")
        return _sized(ImageCheck(True, frame.width, frame.height), expected_size)
    if frame.encoding == "jpeg":
        size = _jpeg_size(frame.data)
    elif frame.encoding == "png":
        size = _png_size(frame.data)
    else:
        return ImageCheck(False, problem=f"unknown encoding {frame.encoding!r}")
    if size is None:
        return ImageCheck(False, problem=f"{frame.encoding} header or end marker missing")
    if (mismatch := _sized(ImageCheck(True, *size), expected_size)).size_mismatch:
        return mismatch
    # libjpeg decodes at 1/8 scale natively; for PNG the reduced modes only resize afterwards.
    flag = cv2.IMREAD_REDUCED_GRAYSCALE_8 if frame.encoding == "jpeg" else cv2.IMREAD_UNCHANGED
    try:
        decoded = cv2.imdecode(np.frombuffer(frame.data, np.uint8), flag)
    except cv2.error:
        decoded = None
    if decoded is None:
        return ImageCheck(False, problem=f"{frame.encoding} data does not decode")
    return ImageCheck(True, *size)


def _sized(check: ImageCheck, expected_size: tuple[int, int] | None) -> ImageCheck:
    """``check``, failed as a size mismatch where its size is not ``expected_size``."""
    if expected_size is None or (check.width, check.height) == tuple(expected_size):
        return check
    w, h = expected_size
    return ImageCheck(False, check.width, check.height, size_mismatch=True,
                      problem=f"image {check.width} x {check.height}, camera_info {w} x {h}")


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from the SOF segment, or None when SOI/EOI/SOF are missing."""
    if not data.startswith(b"\xff\xd8") or not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        length = struct.unpack_from(">H", data, pos + 2)[0]
        if marker in _JPEG_SOF and pos + 9 <= len(data):
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return (width, height) if width and height else None
        pos += 2 + length
    return None


def _png_size(data: bytes) -> tuple[int, int] | None:
    if not data.startswith(_PNG_SIGNATURE) or len(data) < 24 or b"IEND" not in data[-12:]:
        return None
    width, height = struct.unpack_from(">II", data, 16)
    return (width, height) if width and height else None


# ---------------------------------------------------------------------------------------------
# Static extrinsics


def config_transforms(statics: Sequence[StaticTransformConfig]) -> list[Transform]:
    """Static extrinsics of the pipeline definition as ``Transform`` records (tf2 frame ids)."""
    return [Transform(0, tf2_frame_id(s.parent), tf2_frame_id(s.child), np.asarray(s.translation, dtype=np.float64),
                      rpy_to_quat(*np.deg2rad(np.asarray(s.rpy_deg, dtype=np.float64))))
            for s in statics]


def static_transform(transforms: Sequence[Transform], parent: str, child: str) -> np.ndarray | None:
    """``T_parent_child`` (4, 4) through a chain of static transforms, or None if unconnected.

    Edges may be walked in either direction (inverted). Earlier records win over later ones
    for the same edge, so pass the log's ``/tf_static`` before the definition's fallbacks.
    """
    edges: dict[str, list[tuple[str, np.ndarray]]] = {}
    seen: set[tuple[str, str]] = set()
    for tf in transforms:
        if (tf.parent, tf.child) in seen or (tf.child, tf.parent) in seen:
            continue
        seen.add((tf.parent, tf.child))
        T = make_transform(tf.translation, tf.rotation)
        edges.setdefault(tf.parent, []).append((tf.child, T))
        edges.setdefault(tf.child, []).append((tf.parent, invert_transform(T)))
    return _walk(edges, parent, child)


def _walk(edges: dict[str, list[tuple[str, np.ndarray]]], start: str, goal: str) -> np.ndarray | None:
    """Breadth-first search for ``T_start_goal`` in a graph of ``T_a_b`` edges."""
    found: dict[str, np.ndarray] = {start: np.eye(4)}
    queue = deque([start])
    while queue:
        frame = queue.popleft()
        if frame == goal:
            return found[frame]
        for nxt, T_frame_next in edges.get(frame, []):
            if nxt not in found:
                found[nxt] = found[frame] @ T_frame_next
                queue.append(nxt)
    return None


@dataclass(frozen=True)
class Extrinsics:
    """The rig's static transforms that alignment needs (None when not found)."""

    T_base_sonar: np.ndarray | None  # (4, 4)
    T_base_camera: np.ndarray | None  # (4, 4)

    @property
    def T_sonar_ref(self) -> np.ndarray:
        """(4, 4) rotation from the sonar driver's axes to REP-103."""
        return flu_reference_rotation(self.T_base_sonar)

    def missing(self, cfg: PipelineConfig) -> str:
        """What is not found, e.g. ``no TF path base_link -> sonar_link`` ("" when complete)."""
        f = cfg.frames
        gone = [f"{f.base} -> {child}" for child, T in ((f.sonar, self.T_base_sonar),
                                                         (f.camera, self.T_base_camera)) if T is None]
        return f"no TF path {' or '.join(gone)}" if gone else ""

    def T_ref_camera(self) -> np.ndarray:
        """(4, 4) camera frame in the reference frame (both fixed on the rig)."""
        T_base_ref = self.T_base_sonar @ self.T_sonar_ref
        return invert_transform(T_base_ref) @ self.T_base_camera


def find_extrinsics(log_statics: Sequence[Transform], cfg: PipelineConfig) -> Extrinsics:
    """Static extrinsics from the log's ``/tf_static``, the definition filling missing edges."""
    transforms = [*log_statics, *config_transforms(cfg.static_transforms)]
    base = cfg.frames.base
    return Extrinsics(static_transform(transforms, base, cfg.frames.sonar),
                      static_transform(transforms, base, cfg.frames.camera))


# ---------------------------------------------------------------------------------------------
# Poses


@dataclass(frozen=True)
class PoseAt:
    """Poses interpolated at K query stamps."""

    T_world_base: np.ndarray  # (K, 4, 4) float64, identity where not ok
    gap_ns: np.ndarray  # (K,) int64, span of the bracketing samples (0 on an exact sample)
    status: np.ndarray  # (K,) object: None (ok), DropReason.POSE_OUT_OF_RANGE or POSE_GAP

    def ok(self) -> np.ndarray:
        return np.array([s is None for s in self.status], dtype=bool)


class PoseTrack:
    """A vehicle trajectory ``T_world_base(t)`` from pose samples (sorted, duplicates dropped)."""

    def __init__(self, stamps_ns: np.ndarray, poses: Sequence[PoseSample], max_gap_ns: int) -> None:
        order = np.argsort(stamps_ns, kind="stable")
        stamps = np.asarray(stamps_ns, dtype=np.int64)[order]
        keep = np.concatenate([[True], np.diff(stamps) > 0]) if stamps.size else np.zeros(0, bool)
        self.stamps_ns = stamps[keep]
        chosen = order[keep]
        self.translations = np.array([poses[i].translation for i in chosen], dtype=np.float64).reshape(-1, 3)
        self._quats = np.array([poses[i].rotation for i in chosen], dtype=np.float64).reshape(-1, 4)
        self.max_gap_ns = int(max_gap_ns)
        self._slerp = self._make_slerp()

    def _make_slerp(self) -> QuaternionSlerp | None:
        if self.stamps_ns.size < 2:
            return None
        rel = (self.stamps_ns - self.stamps_ns[0]).astype(np.float64)  # exact: small offsets
        return QuaternionSlerp(rel, self._quats)

    def __len__(self) -> int:
        return int(self.stamps_ns.size)

    def at(self, query_ns: np.ndarray) -> PoseAt:
        """Interpolate at (K,) int64 stamps; never extrapolates, refuses large gaps."""
        query = np.asarray(query_ns, dtype=np.int64).reshape(-1)
        T = np.tile(np.eye(4), (query.size, 1, 1))
        status = np.full(query.size, None, dtype=object)
        n, s = len(self), self.stamps_ns
        if n == 0:
            status[:] = DropReason.POSE_OUT_OF_RANGE
            return PoseAt(T, np.zeros(query.size, np.int64), status)
        first_ge = np.searchsorted(s, query, side="left")
        exact = (first_ge < n) & (s[np.minimum(first_ge, n - 1)] == query)
        inside = (query >= s[0]) & (query <= s[-1])
        hi = np.clip(first_ge, 1, max(n - 1, 1))  # right bracket; exact hits get weight 0 or 1
        gap = np.where(exact, 0, s[hi] - s[hi - 1]) if n > 1 else np.zeros(query.size, np.int64)
        status[~inside] = DropReason.POSE_OUT_OF_RANGE
        status[inside & (gap > self.max_gap_ns)] = DropReason.POSE_GAP
        ok = inside & (gap <= self.max_gap_ns)
        if ok.any():
            T[ok] = self._interpolate(query[ok], hi[ok])
        return PoseAt(T, gap.astype(np.int64), status)

    def _interpolate(self, query: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """(K,) stamps inside the track, (K,) right bracket indices -> (K, 4, 4)."""
        T = np.tile(np.eye(4), (query.size, 1, 1))
        if self._slerp is None:  # a single sample, hit exactly
            T[:, :3, :3] = quat_to_matrix(self._quats[0])
            T[:, :3, 3] = self.translations[0]
            return T
        t0, t1 = self.stamps_ns[hi - 1], self.stamps_ns[hi]
        w = ((query - t0) / (t1 - t0).astype(np.float64))[:, None]
        T[:, :3, 3] = (1.0 - w) * self.translations[hi - 1] + w * self.translations[hi]
        rel = (query - self.stamps_ns[0]).astype(np.float64)
        T[:, :3, :3] = self._slerp.matrices(rel)
        return T


# ---------------------------------------------------------------------------------------------
# Alignment


@dataclass(frozen=True)
class AlignedFrame:
    """One RGB frame after alignment; ``drop_reason`` None means it goes on to accumulation.

    ``scan_indices`` index ``SceneAlignment.scans`` (sorted by stamp); they and
    ``T_ref_sonar`` list the window's scans nearest in time first.
    """

    frame_index: int  # in stamp order within the scene, dropped frames included
    image: ImageFrame
    stamp_ns: int  # corrected stamp used for alignment
    width: int
    height: int
    drop_reason: DropReason | None = None
    detail: str = ""
    sonar_index: int = -1
    sonar_stamp_ns: int | None = None
    sonar_residual_ns: int | None = None
    pose_gap_ns: int | None = None
    T_world_ref: np.ndarray | None = None  # (4, 4)
    window_start_ns: int = 0
    window_stop_ns: int = 0
    scan_indices: tuple[int, ...] = ()
    T_ref_sonar: np.ndarray | None = None  # (S, 4, 4), row k for scan_indices[k]
    flags: tuple[str, ...] = ()


@dataclass(frozen=True)
class SceneAlignment:
    """Every RGB frame of a scene, aligned or dropped, plus what alignment found."""

    frames: tuple[AlignedFrame, ...]
    scans: tuple[SonarScan, ...]  # sorted by corrected stamp, duplicates removed
    scan_stamps_ns: np.ndarray  # (S,) int64 corrected
    clocks: tuple[ClockReport, ...]
    extrinsics: Extrinsics
    problems: tuple[str, ...]

    def counts(self) -> dict[str, int]:
        """Dropped frames by reason."""
        out: dict[str, int] = {}
        for f in self.frames:
            if f.drop_reason is not None:
                out[f.drop_reason.value] = out.get(f.drop_reason.value, 0) + 1
        return out


@dataclass(frozen=True)
class _JumpSpan:
    """Where a clock jump lies on the aligned timeline: between the corrected stamps of the
    last message before it and the first after it (``lo`` <= ``hi``)."""

    clock: int  # index into SceneAlignment.clocks
    step: int  # index into that ClockReport's steps
    lo_ns: int
    hi_ns: int


def _clock(topic: str, records: Sequence[ImageFrame | SonarScan | PoseSample],
           cfg: PipelineConfig) -> tuple[ClockReport, np.ndarray]:
    stamps = np.fromiter((r.stamp_ns for r in records), dtype=np.int64, count=len(records))
    logs = np.fromiter((r.log_time_ns for r in records), dtype=np.int64, count=len(records))
    report = clock_report(topic, stamps, logs, cfg.time, cfg.qa.clock_jump_ms * MS)
    return report, aligned_stamps(stamps, logs, report, cfg.time)


def _jump_spans(clocks: Sequence[tuple[ClockReport, np.ndarray, Sequence[ImageFrame | SonarScan | PoseSample]]],
                cfg: PipelineConfig) -> list[_JumpSpan]:
    """The jumps of every topic on the aligned timeline. With ``stamp_source = "log"`` a jump
    of a header clock does not touch the stamps alignment uses: none."""
    if cfg.time.stamp_source != "header":
        return []
    spans = []
    for c, (report, aligned, records) in enumerate(clocks):
        if not report.steps:
            continue
        logs = np.fromiter((r.log_time_ns for r in records), dtype=np.int64, count=len(records))
        arrival = np.argsort(logs, kind="stable")
        logs, aligned = logs[arrival], aligned[arrival]
        for k, step in enumerate(report.steps):
            after = int(np.searchsorted(logs, step.log_time_ns, side="left"))
            around = aligned[max(after - 1, 0): after + 1]
            spans.append(_JumpSpan(c, k, int(around.min()), int(around.max())))
    return spans


def _with_dropped(clocks: tuple[ClockReport, ...], spans: Sequence[_JumpSpan],
                  frames: Sequence[AlignedFrame], near: Callable[[int, _JumpSpan], bool]) -> tuple[ClockReport, ...]:
    """The clock reports with each step's count of frames dropped as ``clock_jump``."""
    out = list(clocks)
    for span in spans:
        n = sum(f.drop_reason is DropReason.CLOCK_JUMP and near(f.stamp_ns, span) for f in frames)
        report = out[span.clock]
        steps = list(report.steps)
        steps[span.step] = dataclasses.replace(steps[span.step], frames_dropped=n)
        out[span.clock] = dataclasses.replace(report, steps=tuple(steps))
    return tuple(out)


def _sorted_unique(stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order by stamp, and a mask of entries that repeat the previous stamp."""
    order = np.argsort(stamps, kind="stable")
    sorted_stamps = stamps[order]
    repeat = np.concatenate([[False], np.diff(sorted_stamps) == 0]) if stamps.size else np.zeros(0, bool)
    return order, repeat


def align_scene(images: Sequence[ImageFrame], scans: Sequence[SonarScan],
                poses: Sequence[PoseSample], static_transforms: Sequence[Transform],
                camera_info: CameraInfo | None, cfg: PipelineConfig) -> SceneAlignment:
    """Align every RGB frame of one scene (records in arrival order, as read from the log)."""
    image_clock, image_stamps = _clock(cfg.topics.image, images, cfg)
    scan_clock, scan_stamps = _clock(cfg.topics.sonar, scans, cfg)
    pose_clock, pose_stamps = _clock(cfg.topics.pose, poses, cfg)
    spans = _jump_spans([(image_clock, image_stamps, images), (scan_clock, scan_stamps, scans),
                         (pose_clock, pose_stamps, poses)], cfg)
    scan_order, scan_repeat = _sorted_unique(scan_stamps)
    kept_scans = scan_order[~scan_repeat]
    sorted_scans = tuple(scans[i] for i in kept_scans)
    scan_stamps = scan_stamps[kept_scans]
    track = PoseTrack(pose_stamps, poses, cfg.time.max_pose_gap_ms * MS)
    extrinsics = find_extrinsics(static_transforms, cfg)
    order, repeat = _sorted_unique(image_stamps)
    context = _Context(cfg, track, scan_stamps, extrinsics, camera_info, spans, image_stamps[order])
    frames = tuple(context.align(k, images[i], int(image_stamps[i]), bool(repeat[k]))
                   for k, i in enumerate(order))
    problems = _problems(extrinsics, camera_info, track, cfg)
    clocks = _with_dropped((image_clock, scan_clock, pose_clock), spans, frames, context.near_jump)
    return SceneAlignment(frames, sorted_scans, scan_stamps, clocks, extrinsics, problems)


def _problems(extrinsics: Extrinsics, camera_info: CameraInfo | None, track: PoseTrack,
              cfg: PipelineConfig) -> tuple[str, ...]:
    f = cfg.frames
    out = []
    if extrinsics.T_base_sonar is None:
        out.append(f"no static transform {f.base} -> {f.sonar} in {cfg.topics.tf_static} or the definition")
    if extrinsics.T_base_camera is None:
        out.append(f"no static transform {f.base} -> {f.camera} in {cfg.topics.tf_static} or the definition")
    if camera_info is None:
        out.append(f"no camera info on {cfg.topics.camera_info}")
    if len(track) == 0:
        out.append(f"no poses on {cfg.topics.pose}")
    return tuple(out)


class _Context:
    """What aligning one frame needs from its scene; scan and frame poses are interpolated once.

    ``frame_stamps``: the (corrected) stamps of the scene's frames, in frame-index order."""

    def __init__(self, cfg: PipelineConfig, track: PoseTrack, scan_stamps: np.ndarray,
                 extrinsics: Extrinsics, camera_info: CameraInfo | None,
                 jump_spans: Sequence[_JumpSpan], frame_stamps: np.ndarray) -> None:
        self.cfg = cfg
        self.jump_spans = tuple(jump_spans)
        self.track = track
        self.scan_stamps = scan_stamps
        self.extrinsics = extrinsics
        self.camera_info = camera_info
        self.tolerance_ns = cfg.time.sonar_tolerance_ms * MS
        self.before_ns = cfg.time.window_before_ms * MS
        self.after_ns = cfg.time.window_after_ms * MS
        self.T_world_sonar, self.scan_pose_ok = self._scan_poses()
        # The vehicle's pose at every frame's stamp (frame k at row k), in one interpolation:
        # per frame, the call would cost more than the interpolation itself.
        self.frame_poses = track.at(frame_stamps)

    def near_jump(self, stamp_ns: int, span: _JumpSpan) -> bool:
        """Whether a frame at ``stamp_ns`` may use data from both sides of a clock jump: its
        window (or its sonar pairing, if wider) reaches the jump."""
        before, after = max(self.before_ns, self.tolerance_ns), max(self.after_ns, self.tolerance_ns)
        return stamp_ns - before <= span.hi_ns and span.lo_ns < stamp_ns + after

    def _scan_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(S, 4, 4) ``T_world_sonar`` of every scan, and (S,) whether it has a pose."""
        at = self.track.at(self.scan_stamps)
        if self.extrinsics.T_base_sonar is None:
            return at.T_world_base, np.zeros(self.scan_stamps.size, bool)
        return at.T_world_base @ self.extrinsics.T_base_sonar, at.ok()

    def align(self, frame_index: int, image: ImageFrame, stamp_ns: int, repeat: bool) -> AlignedFrame:
        info = self.camera_info
        check = check_image(image, (info.width, info.height) if info is not None else None)
        base = AlignedFrame(frame_index, image, stamp_ns, check.width, check.height,
                            window_start_ns=stamp_ns - self.before_ns,
                            window_stop_ns=stamp_ns + self.after_ns)
        reason, detail = self._static_reason(repeat, check)
        if reason is None:
            reason, detail = self._jump_reason(stamp_ns)
        if reason is not None:
            return _replace(base, drop_reason=reason, detail=detail)
        return self._pair(base)

    def _static_reason(self, repeat: bool, check: ImageCheck) -> tuple[DropReason | None, str]:
        if repeat:
            return DropReason.DUPLICATE_FRAME, "same stamp as the previous image"
        if not check.ok and not check.size_mismatch:
            return DropReason.UNDECODABLE_IMAGE, check.problem
        if self.extrinsics.T_base_sonar is None or self.extrinsics.T_base_camera is None:
            return DropReason.MISSING_EXTRINSICS, self.extrinsics.missing(self.cfg)
        if self.camera_info is None:
            return DropReason.MISSING_CAMERA_INFO, f"nothing on {self.cfg.topics.camera_info}"
        if check.size_mismatch:  # the targets' K is only right at camera_info's size
            return DropReason.IMAGE_SIZE_MISMATCH, check.problem
        return None, ""

    def _jump_reason(self, stamp_ns: int) -> tuple[DropReason | None, str]:
        for span in self.jump_spans:
            if self.near_jump(stamp_ns, span):
                return DropReason.CLOCK_JUMP, f"its window reaches a clock jump near t={format_stamp(span.lo_ns)}"
        return None, ""

    def _pair(self, base: AlignedFrame) -> AlignedFrame:
        t = base.stamp_ns
        nearest = self._nearest_scan(t)
        if nearest < 0:
            return _replace(base, drop_reason=DropReason.NO_SONAR_IN_TOLERANCE, detail="no scans")
        residual = int(self.scan_stamps[nearest]) - t
        paired = _replace(base, sonar_index=nearest, sonar_stamp_ns=int(self.scan_stamps[nearest]),
                          sonar_residual_ns=residual)
        if abs(residual) > self.tolerance_ns:
            return _replace(paired, drop_reason=DropReason.NO_SONAR_IN_TOLERANCE,
                            detail=f"nearest scan {residual / MS:+.1f} ms away")
        poses, k = self.frame_poses, base.frame_index
        status, gap_ns, T_world_base = poses.status[k], int(poses.gap_ns[k]), poses.T_world_base[k]
        if status is not None:
            return _replace(paired, drop_reason=status, pose_gap_ns=gap_ns,
                            detail=f"pose at the RGB stamp: {status.value}")
        T_world_ref = T_world_base @ self.extrinsics.T_base_sonar @ self.extrinsics.T_sonar_ref
        return self._window(_replace(paired, pose_gap_ns=gap_ns, T_world_ref=T_world_ref))

    def _nearest_scan(self, t: int) -> int:
        if self.scan_stamps.size == 0:
            return -1
        hi = int(np.searchsorted(self.scan_stamps, t))
        candidates = [k for k in (hi - 1, hi) if 0 <= k < self.scan_stamps.size]
        return min(candidates, key=lambda k: (abs(int(self.scan_stamps[k]) - t), k))

    def _window(self, frame: AlignedFrame) -> AlignedFrame:
        """Scans in [start, stop) with a pose, nearest first, and their ``T_ref_sonar``."""
        lo = int(np.searchsorted(self.scan_stamps, frame.window_start_ns, side="left"))
        hi = int(np.searchsorted(self.scan_stamps, frame.window_stop_ns, side="left"))
        inside = np.arange(lo, hi)
        with_pose = inside[self.scan_pose_ok[inside]]
        distance = np.abs(self.scan_stamps[with_pose] - frame.stamp_ns)
        nearest_first = with_pose[np.lexsort((with_pose, distance))]
        T_ref_world = invert_transform(frame.T_world_ref)
        T_ref_sonar = T_ref_world @ self.T_world_sonar[nearest_first]
        flags = ("window_scan_without_pose",) if with_pose.size < inside.size else ()
        return _replace(frame, scan_indices=tuple(int(k) for k in nearest_first),
                        T_ref_sonar=T_ref_sonar, flags=frame.flags + flags)


def _replace(frame: AlignedFrame, **changes: object) -> AlignedFrame:
    return dataclasses.replace(frame, **changes)
