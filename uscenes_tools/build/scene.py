"""One scene: its streams aligned, and every aligned frame turned into targets (``SceneTargets``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..align import AlignedFrame, DropReason, SceneAlignment, align_scene
from ..clocks import MS
from ..config import PipelineConfig
from ..diagnose import Diagnosis, diagnose_scene
from ..errors import (
    StageError,
)
from ..frame_recipe import frame_targets
from ..masks import camera_visible_mask, sector_mask
from ..records import CameraInfo
from ..rosio.reader import LogStreams
from ..store import (
    FrameRow,
)
from ..targets_format import ARRAYS as FORMAT_ARRAYS
from ..targets_format import FREE, NUM_DISTORTION, OCCUPIED, UNKNOWN


@dataclass(frozen=True)
class SceneTargets:
    """The targets of one scene's written frames, stacked, and every frame's index row."""

    grid: np.ndarray  # (n, X, Y) uint8
    observed: np.ndarray  # (n, X, Y) bool
    visible: np.ndarray  # (n, X, Y) bool
    rgb_bytes: np.ndarray  # (total,) uint8
    rgb_offsets: np.ndarray  # (n + 1,) int64
    stamp_ns: np.ndarray  # (n,) int64
    T_world_ref: np.ndarray  # (n, 4, 4) float64
    frame_index: np.ndarray  # (n,) int32
    camera_K: np.ndarray  # (n, 3, 3) float64, at the stored image's pixel size
    camera_D: np.ndarray  # (n, NUM_DISTORTION) float64
    T_ref_camera: np.ndarray  # (n, 4, 4) float64
    rows: list[FrameRow] = field(default_factory=list)  # every RGB frame; row = local index
    clocks: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    diagnoses: list[Diagnosis] = field(default_factory=list)  # why most frames dropped, if so

    # The per-frame arrays of the format, but scene_index: the merge knows a scene's index.
    ARRAYS = tuple(a.name for a in FORMAT_ARRAYS if a.layout != "static" and a.name != "scene_index")

    @property
    def num_written(self) -> int:
        return int(self.grid.shape[0])


class _FrameMaker:
    """Turns aligned frames of one scene into targets; holds what is fixed for the scene."""

    def __init__(self, cfg: PipelineConfig, alignment: SceneAlignment, camera_info: CameraInfo | None,
                 session: int, scene: str, scene_index: int) -> None:
        self.cfg = cfg
        self.alignment = alignment
        self.session, self.scene, self.scene_index = session, scene, scene_index
        self.sector = sector_mask(cfg.grid, cfg.polar)
        self.sector_cells = max(int(self.sector.sum()), 1)
        self.camera_info = camera_info
        self.visible = self._visible(camera_info)
        self.scene_flags = tuple(f"clock_corrected:{c.topic}" for c in alignment.clocks if c.corrected)

    def _visible(self, camera_info: CameraInfo | None) -> np.ndarray:
        ex = self.alignment.extrinsics
        if camera_info is None or ex.T_base_sonar is None or ex.T_base_camera is None:
            return np.zeros_like(self.sector)  # every frame is dropped in this case
        return camera_visible_mask(self.cfg.grid, self.cfg.polar, camera_info, ex.T_ref_camera())

    def camera(self, frame: AlignedFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
        """(K, D, T_ref_camera, distortion model) of a written frame: the camera_info's (a frame
        of another size than camera_info's is dropped as image_size_mismatch)."""
        info = self.camera_info
        assert info is not None  # a frame without camera_info is dropped before it gets here
        D = np.zeros(NUM_DISTORTION)
        coefficients = np.asarray(info.D, dtype=np.float64)[:NUM_DISTORTION]
        D[:coefficients.size] = coefficients
        model = info.distortion_model if np.any(coefficients) else ""
        return np.asarray(info.K, dtype=np.float64), D, self.alignment.extrinsics.T_ref_camera(), model

    def row(self, frame: AlignedFrame, **changes: Any) -> FrameRow:
        """The index row of ``frame`` from what alignment found (``changes`` override)."""
        values: dict[str, Any] = dict(
            session=self.session, scene=self.scene, scene_index=self.scene_index,
            frame_index=frame.frame_index, stamp_ns=frame.stamp_ns, log_time_ns=frame.image.log_time_ns,
            rgb_encoding=frame.image.encoding, rgb_width=frame.width, rgb_height=frame.height,
            sonar_stamp_ns=frame.sonar_stamp_ns, sonar_residual_ns=frame.sonar_residual_ns,
            pose_gap_ns=frame.pose_gap_ns, window_start_ns=frame.window_start_ns,
            window_stop_ns=frame.window_stop_ns,
            drop_reason=frame.drop_reason.value if frame.drop_reason else None,
            flags=self.scene_flags + frame.flags)
        values.update(changes)
        return FrameRow(**values)

    def targets(self, frame: AlignedFrame) -> tuple[np.ndarray | None, FrameRow]:
        """(X, Y) uint8 three-state grid of an aligned frame (None if dropped), and its row."""
        made = frame_targets(self.alignment, frame, self.cfg, self.session, self.scene)
        if made is None:  # alignment gives every frame it keeps a sonar pose
            raise StageError(f"scene {self.scene} frame {frame.frame_index}: kept without a sonar pose")
        cloud = made.cloud
        counts = dict(scans_used=cloud.num_scans, points_before=int(cloud.points_before),
                      points_after=int(cloud.points_after))
        if made.grid is None:
            return None, self.row(frame, drop_reason=DropReason.TOO_FEW_POINTS.value, **counts)
        return made.grid, self.row(frame, flags=self._flags(frame, cloud.points.shape[0]),
                                   **counts, **self._fractions(made.grid))

    def _fractions(self, grid: np.ndarray) -> dict[str, float]:
        in_sector = grid[self.sector]
        occupied = np.count_nonzero(in_sector == OCCUPIED) / self.sector_cells
        free = np.count_nonzero(in_sector == FREE) / self.sector_cells
        return {"frac_occupied": occupied, "frac_free": free, "frac_unknown": 1.0 - occupied - free}

    def _flags(self, frame: AlignedFrame, points: int) -> tuple[str, ...]:
        qa = self.cfg.qa
        flags = self.scene_flags + frame.flags
        if points < qa.min_points_warn:
            flags += ("few_points",)
        if frame.pose_gap_ns is not None and frame.pose_gap_ns > qa.max_pose_gap_warn_ms * MS:
            flags += ("pose_gap_warn",)
        return flags


def targets_from_streams(streams: LogStreams, cfg: PipelineConfig, session: int, scene: str,
                         scene_index: int) -> SceneTargets:
    """A scene's ``LogStreams`` -> its targets (every RGB frame gets a row)."""
    camera_info = streams.camera_info
    alignment = align_scene(streams.images, streams.scans, streams.poses, streams.static_transforms,
                            camera_info, cfg)
    maker = _FrameMaker(cfg, alignment, camera_info, session, scene, scene_index)
    collected = _Collector(cfg.grid.shape, len(alignment.frames))
    for frame in alignment.frames:
        if frame.drop_reason is not None:
            collected.add_row(maker.row(frame))
            continue
        grid, row = maker.targets(frame)
        if grid is None:
            collected.add_row(row)
            continue
        K, D, T_ref_camera, model = maker.camera(frame)
        collected.add(frame, grid, maker.visible, (K, D, T_ref_camera),
                      dataclasses.replace(row, camera_distortion_model=model))
    targets = collected.finish([c.to_dict() for c in alignment.clocks],
                               [*streams.problems, *alignment.problems])
    diagnoses = diagnose_scene(scene, streams, alignment, targets.rows, cfg)
    return dataclasses.replace(targets, diagnoses=diagnoses)


class _Collector:
    """Preallocated per-scene buffers (at most one per RGB frame), trimmed at the end."""

    def __init__(self, shape: tuple[int, int], capacity: int) -> None:
        self.grid = np.zeros((capacity, *shape), np.uint8)
        self.visible = np.zeros((capacity, *shape), bool)
        self.stamps = np.zeros(capacity, np.int64)
        self.T = np.zeros((capacity, 4, 4))
        self.frame_index = np.zeros(capacity, np.int32)
        self.K = np.zeros((capacity, 3, 3))
        self.D = np.zeros((capacity, NUM_DISTORTION))
        self.T_ref_camera = np.zeros((capacity, 4, 4))
        self.images: list[bytes] = []
        self.rows: list[FrameRow] = []
        self.n = 0

    def add_row(self, row: FrameRow) -> None:
        self.rows.append(row)

    def add(self, frame: AlignedFrame, grid: np.ndarray, visible: np.ndarray,
            camera: tuple[np.ndarray, np.ndarray, np.ndarray], row: FrameRow) -> None:
        k = self.n
        self.grid[k], self.visible[k] = grid, visible
        self.K[k], self.D[k], self.T_ref_camera[k] = camera
        self.stamps[k], self.T[k], self.frame_index[k] = frame.stamp_ns, frame.T_world_ref, frame.frame_index
        self.images.append(frame.image.data)
        self.rows.append(with_row(row, k))
        self.n += 1

    def finish(self, clocks: list[dict[str, Any]], problems: list[str]) -> SceneTargets:
        n = self.n
        offsets = np.cumsum([0, *map(len, self.images)], dtype=np.int64)
        return SceneTargets(
            grid=self.grid[:n], observed=self.grid[:n] != UNKNOWN, visible=self.visible[:n],
            rgb_bytes=np.frombuffer(b"".join(self.images), np.uint8), rgb_offsets=offsets,
            stamp_ns=self.stamps[:n], T_world_ref=self.T[:n], frame_index=self.frame_index[:n],
            camera_K=self.K[:n], camera_D=self.D[:n], T_ref_camera=self.T_ref_camera[:n], rows=self.rows, clocks=clocks, problems=problems)


def with_row(row: FrameRow, k: int) -> FrameRow:
    return dataclasses.replace(row, row=k)


