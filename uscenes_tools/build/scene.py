"""One scene: its streams aligned, and every aligned frame turned into targets (``SceneTargets``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..align import AlignedFrame, DropReason, Extrinsics, SceneAlignment, align_scene
from ..clocks import MS
from ..config import PipelineConfig
from ..diagnose import Diagnosis, diagnose_scene
from ..errors import StageError
from ..frame_recipe import frame_targets
from ..masks import camera_visible_mask, sector_mask
from ..records import CameraInfo
from ..rosio.reader import LogStreams
from ..store import FrameCamera, FrameRow, TargetsBlock
from ..targets_format import FREE, NUM_DISTORTION, OCCUPIED
from .producers import FrameArrays, WrittenFrame


@dataclass(frozen=True, kw_only=True)
class SceneTargets:
    """One scene's targets: its written frames (``frames``, every per-frame array of the format
    from row 0 of the scene) and every RGB frame's index row."""

    frames: TargetsBlock
    rows: list[FrameRow] = field(default_factory=list)  # every RGB frame; row = local index
    clocks: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    diagnoses: list[Diagnosis] = field(default_factory=list)  # why most frames dropped, if so

    @property
    def num_written(self) -> int:
        return len(self.frames)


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

    def camera(self, frame: AlignedFrame) -> FrameCamera:
        """The camera of a written frame (``scene_camera``; a frame without one is dropped
        before it gets here)."""
        camera = scene_camera(self.camera_info, self.alignment.extrinsics)
        assert camera is not None and frame_has_camera(frame)
        return camera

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
    arrays = FrameArrays(cfg.grid.shape, len(alignment.frames))
    rows: list[FrameRow] = []
    for frame in alignment.frames:
        if frame.drop_reason is not None:
            rows.append(maker.row(frame))
            continue
        grid, row = maker.targets(frame)
        if grid is None:
            rows.append(row)
            continue
        camera = maker.camera(frame)
        k = arrays.add(WrittenFrame(aligned=frame, grid=grid, visible=maker.visible, camera_K=camera.K,
                                    camera_D=camera.D, T_ref_camera=camera.T_ref_camera, scene_index=scene_index))
        rows.append(with_row(dataclasses.replace(row, camera_distortion_model=camera.distortion_model), k))
    return SceneTargets(frames=arrays.block(), rows=rows, clocks=[c.to_dict() for c in alignment.clocks],
                        problems=[*streams.problems, *alignment.problems],
                        diagnoses=diagnose_scene(scene, streams, alignment, rows, cfg))


# Frames dropped for these reasons have no camera to project with: no image of the calibrated
# size, or no calibration, or no TF path to the camera. Every other frame has one.
NO_CAMERA = frozenset({DropReason.UNDECODABLE_IMAGE, DropReason.IMAGE_SIZE_MISMATCH,
                       DropReason.MISSING_CAMERA_INFO, DropReason.MISSING_EXTRINSICS})


def scene_camera(camera_info: CameraInfo | None, extrinsics: Extrinsics) -> FrameCamera | None:
    """The camera of a scene's frames, as the build stores it: K, D (zero-padded) and distortion
    model of the camera_info, ``T_ref_camera`` from the TF tree (the rig is fixed: one camera
    per scene). None without camera_info or without a TF path to the camera or the sonar."""
    if camera_info is None or extrinsics.T_base_sonar is None or extrinsics.T_base_camera is None:
        return None
    D = np.zeros(NUM_DISTORTION)
    coefficients = np.asarray(camera_info.D, dtype=np.float64)[:NUM_DISTORTION]
    D[:coefficients.size] = coefficients
    model = camera_info.distortion_model if np.any(coefficients) else ""
    return FrameCamera(K=np.asarray(camera_info.K, dtype=np.float64), D=D, distortion_model=model,
                       width=camera_info.width, height=camera_info.height, T_ref_camera=extrinsics.T_ref_camera())


def frame_has_camera(frame: AlignedFrame) -> bool:
    """Whether the scene's camera (``scene_camera``) projects into this frame's image."""
    return frame.drop_reason not in NO_CAMERA


def with_row(row: FrameRow, k: int) -> FrameRow:
    return dataclasses.replace(row, row=k)
