"""Accumulation: the scans of a frame's window, moved into the reference frame, to N points.

Policy (issue 3): scans nearest in time to the RGB stamp first (ties: earlier stamp first),
taken one by one until ``cfg.num_points`` points have passed the filters or ``cfg.max_scans``
scans are used; each scan's points are moved into the reference frame (the sonar frame at the
RGB stamp, REP-103 axes) with the transform the aligner computed, then the optional height band
and radius outlier filter apply; finally a deterministic subsample (seeded by the frame
identity, indices sorted so the order is stable: nearest scan first) keeps exactly
``cfg.num_points``. Every point keeps the index of its scan, whose origin is the translation of
``T_ref_sonar``: the ray caster casts from there.
"""

from __future__ import annotations

import hashlib
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .config import AccumulateConfig
from .errors import ConfigError, StageError, format_stamp
from .geometry import transform_points
from .records import SonarScan

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class AccumulatedCloud:
    """The points of one frame in the reference frame, each with the scan it came from."""

    points: np.ndarray  # (num_points, 3) float32 in the reference frame
    origins: np.ndarray  # (S, 3) float32, origin of each used scan in the reference frame
    scan_index: np.ndarray  # (num_points,) int16, which origin each point came from
    scan_stamps_ns: np.ndarray  # (S,) int64, in the order of ``origins`` (nearest first)
    points_before: int  # points available in the used scans (after filters), before subsampling
    points_after: int  # == num_points unless fewer were available

    @property
    def num_scans(self) -> int:
        return int(self.origins.shape[0])


def accumulate(
    scans: Sequence[SonarScan],
    T_ref_sonar: Sequence[np.ndarray],
    ref_stamp_ns: int,
    cfg: AccumulateConfig,
    seed: int,
) -> AccumulatedCloud:
    """Accumulate the window's scans into one cloud of at most ``cfg.num_points`` points.

    scans: the scans of the window, any order; points (N_i, 3) float32 in the sonar frame.
    T_ref_sonar: for each scan, (4, 4) float64 ``T_ref_sonar_i = T_ref_world(t_rgb) @
        T_world_sonar(t_scan_i)``.
    ref_stamp_ns: the RGB stamp the reference frame belongs to.
    seed: subsampling seed, from ``frame_seed`` (the frame identity).
    Fewer points than ``cfg.num_points`` available: all are kept (``points_after`` says so).
    """
    _check_config(cfg)
    transforms = _checked_transforms(scans, T_ref_sonar)
    order = nearest_first([s.stamp_ns for s in scans], ref_stamp_ns)
    if _nothing_filtered(order[: cfg.max_scans], scans, transforms, cfg):
        taken, points, scan_index, available = _take_unfiltered(order, scans, transforms, cfg, seed)
    else:
        taken, every_point, every_index = _take_scans(order, scans, transforms, cfg)
        keep = _subsample(every_point.shape[0], cfg.num_points, seed)
        points, scan_index, available = every_point[keep], every_index[keep], every_point.shape[0]
    cloud = AccumulatedCloud(
        points=points,
        origins=np.array([transforms[k][:3, 3] for k in taken], dtype=np.float32).reshape(-1, 3),
        scan_index=scan_index,
        scan_stamps_ns=np.array([scans[k].stamp_ns for k in taken], dtype=np.int64),
        points_before=int(available),
        points_after=int(points.shape[0]),
    )
    logger.debug("accumulated t=%s: %d scans, %d -> %d points", format_stamp(ref_stamp_ns),
                 cloud.num_scans, cloud.points_before, cloud.points_after)
    return cloud


def nearest_first(stamps_ns: Sequence[int], ref_stamp_ns: int) -> list[int]:
    """Indices of ``stamps_ns`` by |stamp - ref|, ties by earlier stamp, then by position."""
    return sorted(range(len(stamps_ns)),
                  key=lambda k: (abs(int(stamps_ns[k]) - int(ref_stamp_ns)), int(stamps_ns[k]), k))


def frame_seed(session: int, scene: str, frame_index: int, stamp_ns: int) -> int:
    """Subsampling seed of a frame, in [0, 2**63): sha256 of its identity, stable everywhere."""
    identity = f"uscenes-frame-seed/v1|{int(session)}|{scene}|{int(frame_index)}|{int(stamp_ns)}"
    digest = hashlib.sha256(identity.encode("utf-8")).digest()
    return int.from_bytes(digest[:8], "little") >> 1


def _take_scans(order, scans, transforms, cfg) -> tuple[list[int], np.ndarray, np.ndarray]:
    """Take scans in ``order`` until enough points pass the filters -> taken, points, index."""
    taken: list[int] = []
    clouds: list[np.ndarray] = []
    points, scan_index = _union(clouds, cfg)
    candidates = order[: cfg.max_scans]
    for k in candidates:
        taken.append(k)
        clouds.append(_height_band(_to_reference(scans[k], transforms[k]), cfg))
        more = len(taken) < len(candidates)
        if more and sum(c.shape[0] for c in clouds) < cfg.num_points:
            continue  # not enough even before the outlier filter: no need to run it yet
        points, scan_index = _union(clouds, cfg)
        if points.shape[0] >= cfg.num_points:
            break
    return taken, points, scan_index


def _nothing_filtered(candidates: Sequence[int], scans: Sequence[SonarScan], transforms: Sequence[np.ndarray],
                      cfg: AccumulateConfig) -> bool:
    """Whether no filter can remove a point of the candidate scans: the outlier filter is off and
    every point's height in the reference frame lies well inside the height band (bounded by
    the point's distance from the sonar plus the scan origin's height, with room for rounding)."""
    if cfg.outlier_radius > 0.0 and cfg.outlier_min_neighbours > 0:
        return False
    if not cfg.z_min < 0.0 < cfg.z_max:
        return False
    room = 0.5 * min(-cfg.z_min, cfg.z_max)
    for k in candidates:
        points = scans[k].points
        reach = math.sqrt(3.0) * max(float(points.max()), -float(points.min())) if points.size else 0.0
        if not reach + abs(float(transforms[k][2, 3])) <= room:  # NaN: not within the band either
            return False
    return True


def _take_unfiltered(order, scans, transforms, cfg, seed) -> tuple[list[int], np.ndarray, np.ndarray, int]:
    """``_take_scans`` then ``_subsample`` when no filter applies, moving only the points kept
    into the reference frame (the same points, bit for bit: each is transformed on its own).

    -> taken scans, (n, 3) float32 points, (n,) int16 scan index, points available.
    """
    taken, sizes = [], []
    for k in order[: cfg.max_scans]:
        taken.append(k)
        sizes.append(scans[k].points.shape[0])
        if sum(sizes) >= cfg.num_points:
            break
    offsets = np.cumsum([0, *sizes])
    keep = _subsample(int(offsets[-1]), cfg.num_points, seed)
    bounds = np.searchsorted(keep, offsets)  # keep is sorted: scan j's points are one slice
    clouds = [_to_reference(scans[k], transforms[k], keep[bounds[j]:bounds[j + 1]] - offsets[j])
              for j, k in enumerate(taken)]
    points = np.concatenate(clouds, axis=0) if clouds else np.empty((0, 3), dtype=np.float32)
    scan_index = np.repeat(np.arange(len(taken), dtype=np.int16), np.diff(bounds))
    return taken, points, scan_index, int(offsets[-1])


def _to_reference(scan: SonarScan, T_ref_sonar: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) float32 sonar frame (``rows`` of it) -> float32 reference frame (computed in float64)."""
    points = scan.points if rows is None else scan.points[rows]
    return transform_points(T_ref_sonar, points.astype(np.float64)).astype(np.float32)


def _height_band(points: np.ndarray, cfg: AccumulateConfig) -> np.ndarray:
    """Points with z in [z_min, z_max] (reference frame); all of them with the default band."""
    z = points[:, 2]
    if z.size == 0 or (z.min() >= cfg.z_min and z.max() <= cfg.z_max):
        return points  # nothing to cut: no mask, no copy
    return points[(z >= cfg.z_min) & (z <= cfg.z_max)]


def _union(clouds: list[np.ndarray], cfg: AccumulateConfig) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate per-scan clouds -> (M, 3) float32, (M,) int16 scan index; outliers removed."""
    if not clouds:
        return np.empty((0, 3), dtype=np.float32), np.empty(0, dtype=np.int16)
    points = np.concatenate(clouds, axis=0)
    scan_index = np.repeat(np.arange(len(clouds), dtype=np.int16), [c.shape[0] for c in clouds])
    if cfg.outlier_radius > 0.0 and points.shape[0] > 0:
        keep = _radius_inliers(points, cfg.outlier_radius, cfg.outlier_min_neighbours)
        points, scan_index = points[keep], scan_index[keep]
    return points, scan_index


def _radius_inliers(points: np.ndarray, radius: float, min_neighbours: int) -> np.ndarray:
    """(M,) bool: points with at least ``min_neighbours`` others within ``radius`` metres.

    The (min_neighbours + 1)-th nearest point, the point itself being the first, must be within
    the radius: a bounded k-nearest query, 2-3x faster than counting whole balls.
    """
    if min_neighbours <= 0:
        return np.ones(points.shape[0], dtype=bool)
    from scipy.spatial import cKDTree  # here: the filter is off by default

    distance, _ = cKDTree(points).query(points, k=[min_neighbours + 1],
                                        distance_upper_bound=radius)
    return distance[:, 0] <= radius  # inf where fewer neighbours were found in range


def _subsample(available: int, wanted: int, seed: int) -> np.ndarray:
    """Sorted indices of ``min(available, wanted)`` points drawn without replacement.

    Draws the points to drop (usually far fewer than those kept) and keeps the rest: a uniform
    subset whose indices come out sorted.
    """
    if available <= wanted:
        return np.arange(available)
    rng = np.random.default_rng(seed)
    keep = np.ones(available, dtype=bool)
    keep[rng.choice(available, size=available - wanted, replace=False)] = False
    return np.flatnonzero(keep)


def _check_config(cfg: AccumulateConfig) -> None:
    if cfg.num_points <= 0 or cfg.max_scans <= 0 or cfg.max_scans > np.iinfo(np.int16).max:
        raise ConfigError(
            f"accumulate.num_points must be > 0 and accumulate.max_scans in [1, 32767], got "
            f"{cfg.num_points} and {cfg.max_scans}"
        )
    if cfg.z_min > cfg.z_max:
        raise ConfigError(f"accumulate.z_min {cfg.z_min} is above accumulate.z_max {cfg.z_max}")


def _checked_transforms(scans: Sequence[SonarScan], transforms: Sequence[np.ndarray]) -> list:
    if len(scans) != len(transforms):
        raise StageError(f"accumulate: {len(scans)} scans but {len(transforms)} transforms")
    checked = []
    for scan, T in zip(scans, transforms, strict=True):
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise StageError(
                f"accumulate: T_ref_sonar of the scan at t={format_stamp(scan.stamp_ns)} "
                f"({scan.topic or scan.frame_id}) must be a finite (4, 4) matrix, got {T.shape}"
            )
        if scan.points.ndim != 2 or scan.points.shape[1] != 3:
            raise StageError(
                f"accumulate: scan at t={format_stamp(scan.stamp_ns)} has points of shape "
                f"{scan.points.shape}, expected (N, 3)"
            )
        checked.append(T)
    return checked
