"""Oracle BEV occupancy: what a perfect sonar would mark for one RGB frame.

Same definition as the target builder (``accumulate`` + ``raycast``), with everything
imperfect taken out: the scans are re-cast from the truth mesh at their *true* times and
*true* poses, with all 16,384 beams, exact first returns (no noise, no dropouts, no outliers,
no quantisation), up to the sonar's range setting. Then, as in the builder: the reference
frame is the sonar frame at the RGB stamp in REP-103 axes; the scans of the accumulation
window ``[t - window_before, t + window_after)`` are taken nearest in time first, at most
``max_scans``; points go through the height band; each return marks its cell occupied and
the cells from its scan's origin free (``raycast.raycast_bev_indexed``). The oracle keeps all
points (no subsampling to ``num_points``).

By default the window holds the scans the log actually recorded (``recorded_only``), so that
a comparison with the builder's targets isolates sensor noise, dropouts and pose drift from
the message drops; pass ``recorded_only=False`` for every ping the sonar made.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..accumulate import nearest_first
from ..config import PipelineConfig
from ..errors import StageError, format_stamp
from ..geometry import flu_reference_rotation, invert_transform, transform_points
from ..raycast import BevGrid, raycast_bev_indexed
from .caster import MeshCaster
from .sonar import beam_directions, first_returns
from .truth import SceneTruth

NS_PER_MS = 1_000_000


@dataclass(frozen=True)
class OracleCloud:
    """Perfect returns of one frame's window in the reference frame."""

    points: np.ndarray  # (N, 3) float32, reference frame (REP-103 axes, origin at the sonar)
    origins: np.ndarray  # (S, 3) float32, scan origins in the reference frame
    scan_index: np.ndarray  # (N,) int16, row of ``origins`` of each point
    scan_true_ns: np.ndarray  # (S,) int64 true acquisition times, nearest first


class Oracle:
    """Oracle of one scene; holds the ray caster of its mesh (build once, query many)."""

    def __init__(self, truth: SceneTruth) -> None:
        self.truth = truth
        self.caster = MeshCaster(truth.vertices, truth.triangles)
        self.range_max = float(truth.meta["sonar_model"]["range_max"])

    def T_world_ref(self, stamp_ns: int) -> np.ndarray:
        """(4, 4) true reference frame at the RGB stamp: the sonar frame in REP-103 axes."""
        T_base_sonar = self.truth.T_base_sonar
        return (self.truth.T_world_base_at(np.array([stamp_ns]))[0] @ T_base_sonar
                @ flu_reference_rotation(T_base_sonar))

    def window_scans(self, stamp_ns: int, cfg: PipelineConfig,
                     recorded_only: bool = True) -> np.ndarray:
        """(S,) int64 true scan times used for the frame, nearest first."""
        stream = self.truth.stream("sonar")
        times = stream.true_ns[stream.kept] if recorded_only else stream.true_ns
        lo = stamp_ns - cfg.time.window_before_ms * NS_PER_MS
        hi = stamp_ns + cfg.time.window_after_ms * NS_PER_MS
        inside = times[(times >= lo) & (times < hi)]
        order = nearest_first(inside.tolist(), stamp_ns)[: cfg.accumulate.max_scans]
        return inside[order]

    def cloud(self, stamp_ns: int, cfg: PipelineConfig, recorded_only: bool = True) -> OracleCloud:
        times = self.window_scans(stamp_ns, cfg, recorded_only)
        if times.size == 0:
            raise StageError(f"oracle of {self.truth.meta.get('scene')} at "
                             f"t={format_stamp(stamp_ns)}: no sonar scan in the window")
        T_ref_world = invert_transform(self.T_world_ref(stamp_ns))
        clouds, origins = [], []
        for T_world_sonar in self.truth.T_world_sonar_at(times):
            t, _, _ = first_returns(self.caster, T_world_sonar, self.range_max)
            points_sonar = _beam_points(t)
            T_ref_sonar = T_ref_world @ T_world_sonar
            clouds.append(transform_points(T_ref_sonar, points_sonar))
            origins.append(T_ref_sonar[:3, 3])
        band = cfg.accumulate
        kept = [c[(c[:, 2] >= band.z_min) & (c[:, 2] <= band.z_max)] for c in clouds]
        index = np.repeat(np.arange(len(kept), dtype=np.int16), [c.shape[0] for c in kept])
        return OracleCloud(np.concatenate(kept).astype(np.float32),
                           np.asarray(origins, dtype=np.float32), index, times)

    def bev(self, stamp_ns: int, cfg: PipelineConfig, recorded_only: bool = True) -> BevGrid:
        cloud = self.cloud(stamp_ns, cfg, recorded_only)
        return raycast_bev_indexed(cloud.points[:, :2], cloud.origins[:, :2], cloud.scan_index,
                                   cfg.grid)


def _beam_points(t: np.ndarray) -> np.ndarray:
    """(64, 256) first-return ranges (inf = none) -> (N, 3) float64 points, sonar frame."""
    hit = np.isfinite(t)
    return beam_directions()[hit] * t[hit, None].astype(np.float64)


def oracle_bev(truth: SceneTruth, stamp_ns: int, cfg: PipelineConfig,
               recorded_only: bool = True) -> BevGrid:
    """Oracle occupancy of the RGB frame at ``stamp_ns``; use ``Oracle`` for many frames."""
    return Oracle(truth).bev(stamp_ns, cfg, recorded_only)
