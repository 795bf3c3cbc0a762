"""A hand-made built session whose every QA number is known in advance.

One scene: a raw MCAP written with the project's ``LogWriter`` (camera 10 Hz with a gap of
three images and one duplicate, sonar 5 Hz with its clock 2 s behind, odometry 20 Hz with a
gap) and a targets store written with ``TargetsWriter`` whose index rows carry chosen drop
reasons, point counts, pose gaps and residuals. QA must find exactly what was put there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from helpers.frame_cameras import level_camera

from uscenes_tools.config import PipelineConfig, load_pipeline
from uscenes_tools.geometry import rpy_to_quat
from uscenes_tools.records import CameraInfo, ImageFrame, PoseSample, SonarScan, Transform
from uscenes_tools.rosio import LogWriter
from uscenes_tools.store import (
    INDEX_NAME,
    SUCCESS_NAME,
    ZARR_NAME,
    FrameRow,
    TargetsBlock,
    TargetsWriter,
    make_attrs,
    write_index,
)

MS = 1_000_000
T0 = 1_700_000_000 * 1_000_000_000
SCENE = "scene_000"
POSE_JUMP_NS = 400 * MS  # odometry latency step at POSE_JUMP_AT_NS
POSE_JUMP_AT_NS = T0 + 90 * 50 * MS


@dataclass(frozen=True)
class Handmade:
    """Where the session is, and what was put into it."""

    raw_dir: Path  # <root>/raw/session_04
    session_dir: Path  # <root>/targets/session_04
    cfg: PipelineConfig
    image_stamps: np.ndarray  # (57,) unique camera stamps written
    camera_gap_missing: int  # 3
    camera_duplicates: int  # 1
    sonar_offset_ns: int  # log - header median minus expected latency
    pose_gap_missing: int
    rows: list[FrameRow]
    grids: np.ndarray  # (N, X, Y) uint8 written targets
    visible: np.ndarray  # (N, X, Y) bool
    sector: np.ndarray  # (X, Y) bool


def sector_and_visible(cfg: PipelineConfig) -> tuple[np.ndarray, np.ndarray]:
    from uscenes_tools.masks import sector_mask

    sector = sector_mask(cfg.grid, cfg.polar)
    X, Y = cfg.grid.shape
    xs = cfg.grid.x_min + (np.arange(X) + 0.5) * cfg.grid.resolution
    ys = cfg.grid.y_min + (np.arange(Y) + 0.5) * cfg.grid.resolution
    azimuth = np.degrees(np.arctan2(ys[None, :], xs[:, None]))
    return sector, sector & (np.abs(azimuth) < 35.0)


def _jpeg(k: int) -> bytes:
    image = np.full((36, 64, 3), 40 + 2 * k, dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", image)
    if not ok:
        raise RuntimeError("cv2.imencode failed")
    return data.tobytes()


def write_raw_log(path: Path, cfg: PipelineConfig) -> tuple[np.ndarray, int]:
    """The scene's MCAP; returns the unique camera stamps and the sonar clock offset."""
    t = cfg.topics
    camera_k = [k for k in range(60) if k not in (20, 21, 22)]
    info = CameraInfo(T0, cfg.frames.camera, 64, 36, np.array([[50.0, 0, 32], [0, 50.0, 18], [0, 0, 1]]),
                      np.zeros(5))
    sonar_behind_ns = 2_000 * MS
    with LogWriter(path, "mcap") as out:
        statics = [Transform(0, cfg.frames.base, cfg.frames.sonar, np.array([0.4, 0, -0.1]),
                             rpy_to_quat(np.pi, 0.2, 0.0)),
                   Transform(0, cfg.frames.base, cfg.frames.camera, np.array([0.4, 0, 0.1]),
                             rpy_to_quat(-np.pi / 2, 0.0, -np.pi / 2))]
        out.write_tf(t.tf_static, statics, T0)
        for k in range(120):
            if 60 <= k < 68:  # 8 odometry messages lost
                continue
            stamp = T0 + k * 50 * MS
            # From 4.5 s on the recorder receives odometry 400 ms later: a clock jump.
            log_time = stamp + 10 * MS + (POSE_JUMP_NS if k >= 90 else 0)
            pose = PoseSample(stamp, log_time, cfg.frames.world, cfg.frames.base,
                              np.array([0.02 * k, 0.0, -5.0]), np.array([0.0, 0.0, 0.0, 1.0]))
            out.write_pose(t.pose, pose, log_time)
        for k in range(30):
            true_stamp = T0 + k * 200 * MS
            points = np.random.default_rng(k).uniform([1, -2, -1], [8, 2, 1], (100, 3)).astype(np.float32)
            scan = SonarScan(true_stamp - sonar_behind_ns, 0, cfg.frames.sonar, points)
            out.write_scan(t.sonar, scan, true_stamp + 40 * MS)
        for k in camera_k:
            stamp = T0 + k * 100 * MS
            image = ImageFrame(stamp, stamp + 30 * MS, cfg.frames.camera, "jpeg", _jpeg(k))
            out.write_camera_info(t.camera_info, dataclasses.replace(info, stamp_ns=stamp), stamp + 30 * MS)
            out.write_image(t.image, image, stamp + 30 * MS)
            if k == 30:  # the driver published this frame twice
                out.write_image(t.image, image, stamp + 35 * MS)
    stamps = np.array([T0 + k * 100 * MS for k in camera_k], dtype=np.int64)
    return stamps, sonar_behind_ns + 40 * MS - cfg.time.expected_latency_ms * MS


def frame_rows(stamps: np.ndarray, cfg: PipelineConfig) -> list[FrameRow]:
    """57 rows: 3 without sonar, 2 with too few points, the rest written with chosen values."""
    rows, written = [], 0
    for i, stamp in enumerate(stamps):
        common = dict(session=4, scene=SCENE, scene_index=0, frame_index=i, stamp_ns=int(stamp),
                      log_time_ns=int(stamp) + 30 * MS, rgb_encoding="jpeg", rgb_width=64, rgb_height=36,
                      window_start_ns=int(stamp) - 1000 * MS, window_stop_ns=int(stamp) + 1000 * MS,
                      flags=(f"clock_corrected:{cfg.topics.sonar}",))  # as the build marks a scene
        if i in (5, 6, 7):
            rows.append(FrameRow(**common, sonar_stamp_ns=int(stamp) + 150 * MS,
                                 sonar_residual_ns=150 * MS, drop_reason="no_sonar_in_tolerance"))
            continue
        points = 5000 if i in (10, 11, 12, 13) else 16384
        gap = 200 * MS if i in (40, 41, 42) else 50 * MS
        residual = ((i * 7) % 11 - 5) * 10 * MS
        values = dict(common, sonar_stamp_ns=int(stamp) + residual, sonar_residual_ns=residual,
                      pose_gap_ns=gap, scans_used=8, points_before=80_000, points_after=points)
        if i in (50, 51):
            rows.append(FrameRow(**dict(values, points_after=900), drop_reason="too_few_points"))
            continue
        rows.append(FrameRow(**values, row=written))
        written += 1
    return rows


def targets(rows: list[FrameRow], sector: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, list[FrameRow]]:
    """Random three-state grids inside the sector, and the rows with their fractions."""
    written = [r for r in rows if r.row >= 0]
    rng = np.random.default_rng(4)
    grids = rng.choice(np.array([0, 1, 2], np.uint8), size=(len(written), *sector.shape), p=[0.5, 0.4, 0.1])
    grids[:, ~sector] = 0
    cells = int(sector.sum())
    out = []
    for r in rows:
        if r.row < 0:
            out.append(r)
            continue
        g = grids[r.row][sector]
        occ, free = np.count_nonzero(g == 2) / cells, np.count_nonzero(g == 1) / cells
        out.append(FrameRow(**{**r.to_dict(), "flags": tuple(r.flags), "frac_occupied": occ,
                               "frac_free": free, "frac_unknown": 1.0 - occ - free}))
    return grids, out


def write_store(session_dir: Path, raw_log: Path, rows: list[FrameRow], grids: np.ndarray,
                visible: np.ndarray, sector: np.ndarray, cfg: PipelineConfig) -> None:
    session_dir.mkdir(parents=True)
    written = [r for r in rows if r.row >= 0]
    images = [_jpeg((r.stamp_ns - T0) // (100 * MS)) for r in written]
    n = len(written)
    provenance = {"inputs": [{"path": str(raw_log), "size": raw_log.stat().st_size, "sha256": hashlib.sha256(raw_log.read_bytes()).hexdigest()}],
                  "code_version": "test", "command": "handmade"}
    attrs = make_attrs(session=4, scenes=[SCENE], num_frames=n, cfg=cfg, provenance=provenance)
    writer = TargetsWriter(session_dir / ZARR_NAME, num_frames=n, rgb_total_bytes=sum(map(len, images)),
                           grid=cfg.grid, sector=sector, attrs=attrs, store_cfg=cfg.store)
    writer.append(TargetsBlock(start=0, arrays=dict(
        grid=grids, observed=grids != 0, visible=np.broadcast_to(visible, grids.shape).copy(),
        rgb_bytes=np.frombuffer(b"".join(images), np.uint8),
        rgb_offsets=np.cumsum([0, *map(len, images)]).astype(np.int64),
        stamp_ns=np.array([r.stamp_ns for r in written], np.int64), T_world_ref=np.tile(np.eye(4), (n, 1, 1)),
        scene_index=np.zeros(n, np.int32), frame_index=np.array([r.frame_index for r in written], np.int32),
        **level_camera(n, 64, 36))))
    writer.close()
    write_index(session_dir / INDEX_NAME, rows)
    (session_dir / SUCCESS_NAME).write_text(json.dumps({"num_frames": n}))


def make_handmade(root: Path) -> Handmade:
    cfg = load_pipeline()
    raw_dir = root / "raw" / "session_04"
    raw_dir.mkdir(parents=True)
    raw_log = raw_dir / f"{SCENE}.mcap"
    stamps, offset = write_raw_log(raw_log, cfg)
    sector, visible = sector_and_visible(cfg)
    grids, rows = targets(frame_rows(stamps, cfg), sector, visible)
    session_dir = root / "targets" / "session_04"
    write_store(session_dir, raw_log, rows, grids, visible, sector, cfg)
    return Handmade(raw_dir, session_dir, cfg, stamps, 3, 1, offset, 8, rows, grids,
                    np.broadcast_to(visible, grids.shape), sector)
