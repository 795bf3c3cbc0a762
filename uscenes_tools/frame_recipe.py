"""The frame recipe: an aligned frame -> its accumulated cloud -> its three-state BEV grid.

The build writes what ``frame_targets`` returns, and QA's gallery and MCAP export draw the
cloud of ``frame_cloud``: one definition, so the pictures show the very points the build used,
whatever changes in the build.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .accumulate import AccumulatedCloud, accumulate, frame_seed
from .align import AlignedFrame, SceneAlignment
from .config import PipelineConfig
from .raycast import raycast_bev_indexed


@dataclass(frozen=True, kw_only=True)
class FrameTargets:
    """What the build derives from one aligned frame."""

    cloud: AccumulatedCloud
    grid: np.ndarray | None  # (X, Y) uint8 cell codes; None when the cloud has too few points


def frame_cloud(alignment: SceneAlignment, frame: AlignedFrame, cfg: PipelineConfig, session: int,
                scene: str) -> AccumulatedCloud | None:
    """The frame's scans moved into its reference frame and subsampled (deterministically, by
    the frame's identity), or None when alignment gave it no sonar pose (a dropped frame)."""
    if frame.T_ref_sonar is None:
        return None
    scans = [alignment.scans[k] for k in frame.scan_indices]
    seed = frame_seed(session, scene, frame.frame_index, frame.stamp_ns)
    return accumulate(scans, list(frame.T_ref_sonar), frame.stamp_ns, cfg.accumulate, seed)


def frame_targets(alignment: SceneAlignment, frame: AlignedFrame, cfg: PipelineConfig, session: int,
                  scene: str) -> FrameTargets | None:
    """The cloud and, when it has ``accumulate.min_points``, the ray-cast grid of a frame."""
    cloud = frame_cloud(alignment, frame, cfg, session, scene)
    if cloud is None:
        return None
    if cloud.points.shape[0] < cfg.accumulate.min_points:
        return FrameTargets(cloud=cloud, grid=None)
    bev = raycast_bev_indexed(cloud.points[:, :2], cloud.origins[:, :2], cloud.scan_index, cfg.grid)
    return FrameTargets(cloud=cloud, grid=bev.three_state())
