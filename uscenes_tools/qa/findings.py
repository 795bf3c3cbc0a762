"""QA findings as typed records, and the computations that produce them from plain arrays.

Everything here is pure: inputs are numpy arrays of integer-nanosecond stamps, grids and
per-frame columns; outputs are frozen dataclasses with a ``to_dict`` that ``qa.json`` is made
of. The report module gathers the arrays from the logs and the shards; the HTML module renders
the records. Verdicts are ``pass`` / ``warn`` / ``fail``, and ``info`` where a check does not
apply (no simulator truth, say).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..clocks import JUMP_WINDOW, latency_steps
from ..diagnose import Diagnosis
from ..targets_format import FREE, OCCUPIED

VERDICTS = ("info", "pass", "warn", "fail")  # in increasing severity (info: not applicable)


MS_PER_NS = 1e-6

# Quantiles reported for every distribution.
QUANTILES = (0.0, 0.05, 0.5, 0.95, 1.0)


def worst(verdicts: list[str] | tuple[str, ...]) -> str:
    """The most severe of ``verdicts`` (``pass`` for none)."""
    return max(verdicts, key=VERDICTS.index, default="pass")


def _plain(value: Any) -> Any:
    """Dataclasses, tuples and numpy scalars -> JSON-ready Python values."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)
                if not f.name.startswith("_")}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


class Record:
    """Mixin: ``to_dict`` for the frozen dataclasses of this module."""

    def to_dict(self) -> dict[str, Any]:
        return _plain(self)


# --------------------------------------------------------------------------------------------
# Frames, flags, checks


@dataclass(frozen=True)
class FrameRef(Record):
    """One RGB frame, as every artefact identifies it."""

    scene: str
    frame: int
    stamp_ns: int

    @property
    def anchor(self) -> str:
        """HTML id of the frame's row in the report's frames table."""
        return frame_anchor(self.scene, self.frame)


def frame_anchor(scene: str, frame: int) -> str:
    return f"frame-{scene}-{frame}"


@dataclass(frozen=True)
class GalleryPick(Record):
    """A frame shown in the report's gallery, and why it was chosen."""

    frame: FrameRef
    reason: str  # e.g. "fewest points ray cast", "evenly spread over the session"


@dataclass(frozen=True)
class Flag(Record):
    """A condition a dataset engineer should look at, with the frames concerned."""

    kind: str  # e.g. "too_few_points", "pose_gap", "clock_jump", "unknown_fraction"
    severity: str  # "warn" or "fail"
    scene: str  # "" when the flag concerns the whole session
    message: str
    threshold: str  # the rule, with the pipeline key it comes from
    frames: tuple[FrameRef, ...] = ()


@dataclass(frozen=True)
class Check(Record):
    """One line of the summary: a verdict for one aspect of the session."""

    name: str
    verdict: str
    summary: str
    section: str  # HTML id of the section with the evidence


# --------------------------------------------------------------------------------------------
# Distributions


@dataclass(frozen=True)
class Distribution(Record):
    """Count, mean and quantiles of a sample; empty samples have count 0 and NaN values."""

    count: int
    mean: float
    quantiles: dict[str, float]  # "q0", "q5", "q50", "q95", "q100"

    @classmethod
    def of(cls, values: np.ndarray) -> Distribution:
        values = np.asarray(values, dtype=np.float64)
        values = values[np.isfinite(values)]
        if values.size == 0:
            return cls(0, float("nan"), {_qname(q): float("nan") for q in QUANTILES})
        qs = np.quantile(values, QUANTILES)
        return cls(int(values.size), float(values.mean()),
                   {_qname(q): float(v) for q, v in zip(QUANTILES, qs, strict=True)})

    @property
    def median(self) -> float:
        return self.quantiles["q50"]


def _qname(q: float) -> str:
    return f"q{round(q * 100)}"


# --------------------------------------------------------------------------------------------
# Inputs: per-topic timing


@dataclass(frozen=True)
class Gap(Record):
    """A stretch without messages: ``[start_ns, stop_ns)`` between two consecutive stamps."""

    start_ns: int
    stop_ns: int
    missing: int  # messages the nominal period would have put there


@dataclass(frozen=True)
class TopicTiming(Record):
    """Counts, rate, gaps and duplicates of one topic in one file (header stamps)."""

    topic: str
    msgtype: str
    count: int
    start_ns: int  # first header stamp
    stop_ns: int  # last header stamp + 1 (half-open)
    rate_hz: float
    median_period_ns: int
    duplicates: int  # messages whose header stamp repeats an earlier one
    gaps: tuple[Gap, ...]

    @property
    def missing(self) -> int:
        return sum(g.missing for g in self.gaps)


def topic_timing(topic: str, msgtype: str, stamps_ns: np.ndarray, gap_factor: float) -> TopicTiming:
    """Timing of one topic from its header stamps (N,) int64, in log order.

    A gap is an interval between consecutive distinct stamps longer than ``gap_factor`` times
    the median period; its ``missing`` count is how many periods fit in it, less one.
    """
    stamps = np.sort(np.asarray(stamps_ns, dtype=np.int64))
    unique = np.unique(stamps)
    duplicates = int(stamps.size - unique.size)
    if unique.size < 2:
        start = int(unique[0]) if unique.size else 0
        return TopicTiming(topic, msgtype, int(stamps.size), start, start + int(unique.size > 0),
                           0.0, 0, duplicates, ())
    periods = np.diff(unique)
    median_period = int(np.median(periods))
    gaps = tuple(
        Gap(int(unique[i]), int(unique[i + 1]), max(1, round(periods[i] / median_period) - 1))
        for i in np.flatnonzero(periods > gap_factor * median_period)
    )
    span_s = (unique[-1] - unique[0]) * 1e-9
    return TopicTiming(topic, msgtype, int(stamps.size), int(unique[0]), int(unique[-1]) + 1,
                       float((unique.size - 1) / span_s), median_period, duplicates, gaps)


@dataclass(frozen=True)
class FileInputs(Record):
    """One raw log file of the session."""

    scene: str
    path: str
    size_bytes: int
    topics: tuple[TopicTiming, ...]
    problems: tuple[str, ...] = ()  # what the reader reported (undecodable messages, ...)


# --------------------------------------------------------------------------------------------
# Clocks


@dataclass(frozen=True)
class ClockJump(Record):
    """A step in (log time - header stamp) of a topic."""

    stamp_ns: int  # header stamp of the first message after the step
    step_ns: int  # change of the median latency across the step


@dataclass(frozen=True)
class TopicClock(Record):
    """How a topic's header clock relates to the recorder's clock, in one scene.

    ``offset_ns`` and ``corrected`` are what alignment applied (``uscenes_tools.clocks``):
    the shift added to the header stamps when the median latency is beyond
    ``time.clock_offset_threshold_ms``. ``jumps`` locate the steps of the latency series.
    """

    scene: str
    topic: str
    latency: Distribution  # of (log time - header stamp), ns
    corrected: bool
    offset_ns: int
    jumps: tuple[ClockJump, ...]
    non_monotonic: int  # header stamps earlier than the previous one, in arrival order
    duplicates: int  # header stamps equal to an earlier one


def clock_jumps(stamps_ns: np.ndarray, latency_ns: np.ndarray, jump_ns: int,
                window: int = JUMP_WINDOW) -> tuple[ClockJump, ...]:
    """Steps larger than ``jump_ns`` in a latency series in arrival order, each at the header
    stamp of the first message after it: ``clocks.latency_steps``, the definition alignment
    segments a topic's clock with."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    return tuple(ClockJump(int(stamps[s.index]), s.step_ns) for s in latency_steps(latency_ns, jump_ns, window))


def topic_clock(scene: str, topic: str, stamps_ns: np.ndarray, log_times_ns: np.ndarray,
                offset_ns: int, jump_ns: int) -> TopicClock:
    """Latency statistics and jumps of one topic; stamps and log times (N,) int64 in log order.

    ``offset_ns`` is the correction alignment applied to the topic (0 for none).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    latency = np.asarray(log_times_ns, dtype=np.int64) - stamps
    arrival = np.argsort(np.asarray(log_times_ns, dtype=np.int64), kind="stable")
    return TopicClock(scene, topic, Distribution.of(latency), offset_ns != 0, int(offset_ns),
                      clock_jumps(stamps[arrival], latency[arrival], jump_ns),
                      int(np.count_nonzero(np.diff(stamps) < 0)),
                      int(stamps.size - np.unique(stamps).size))


# --------------------------------------------------------------------------------------------
# Targets


@dataclass(frozen=True)
class CellFractions(Record):
    """Mean fractions of the grid's cells in each state (over the frames of a scene)."""

    occupied: float
    free: float
    unknown: float


def unknown_fraction_outliers(unknown_by_scene: dict[str, float], z_max: float) -> dict[str, float]:
    """Scenes whose unknown fraction is more than ``z_max`` robust sigmas from the median.

    The spread is the median absolute deviation scaled to a Gaussian sigma (x 1.4826), so one
    bad scene does not hide itself by inflating the standard deviation. Returns scene -> z.
    """
    if len(unknown_by_scene) < 3:
        return {}
    values = np.array(list(unknown_by_scene.values()), dtype=np.float64)
    median = float(np.median(values))
    sigma = max(1.4826 * float(np.median(np.abs(values - median))), 1e-3)
    z = {s: (v - median) / sigma for s, v in unknown_by_scene.items()}
    return {s: float(v) for s, v in z.items() if abs(v) > z_max}


# --------------------------------------------------------------------------------------------
# Agreement with simulator truth


@dataclass(frozen=True)
class OracleAgreement(Record):
    """Targets of one scene against the oracle occupancy of the simulator."""

    scene: str
    frames: int
    iou_occupied: float  # |target occ & oracle occ| / |target occ | oracle occ|, over the sector
    occupied_precision: float  # target-occupied cells that are truly occupied
    free_truly_occupied: float  # fraction of target-free cells that the oracle says occupied


def oracle_agreement(scene: str, grids: np.ndarray, oracle_occupied: np.ndarray,
                     sector: np.ndarray) -> OracleAgreement:
    """Compare (N, H, W) target grids with (N, H, W) bool oracle occupancy inside (H, W) ``sector``."""
    inside = np.broadcast_to(sector.astype(bool), grids.shape)
    target_occ = (grids == OCCUPIED) & inside
    target_free = (grids == FREE) & inside
    truth = oracle_occupied.astype(bool) & inside
    union = np.count_nonzero(target_occ | truth)
    both = np.count_nonzero(target_occ & truth)
    n_occ, n_free = np.count_nonzero(target_occ), np.count_nonzero(target_free)
    return OracleAgreement(
        scene, int(grids.shape[0]),
        float(both / union) if union else float("nan"),
        float(both / n_occ) if n_occ else float("nan"),
        float(np.count_nonzero(target_free & truth) / n_free) if n_free else float("nan"),
    )


@dataclass(frozen=True)
class FaultCheck(Record):
    """One fault the simulator injected, and what QA found of it."""

    scene: str
    fault: str  # "dropped_messages", "duplicate_messages", "clock_offset"
    topic: str
    injected: float
    found: float
    tolerance: float
    found_ok: bool


def fault_check(scene: str, fault: str, topic: str, injected: float, found: float,
                tolerance: float) -> FaultCheck:
    return FaultCheck(scene, fault, topic, float(injected), float(found), float(tolerance),
                      bool(abs(found - injected) <= tolerance))


# --------------------------------------------------------------------------------------------
# Per-frame columns of frames.parquet


@dataclass(frozen=True)
class FrameColumns:
    """The columns of ``frames.parquet`` that QA reads, as numpy arrays (one entry per RGB frame).

    Nullable integer columns hold ``NaN`` (float64) where the index has null.
    """

    scene: np.ndarray  # (F,) object str
    frame_index: np.ndarray  # (F,) int64
    row: np.ndarray  # (F,) int64, -1 for dropped frames
    stamp_ns: np.ndarray  # (F,) int64
    log_time_ns: np.ndarray  # (F,) int64
    sonar_residual_ns: np.ndarray  # (F,) float64 (NaN: no scan paired)
    pose_gap_ns: np.ndarray  # (F,) float64 (NaN: not interpolated)
    scans_used: np.ndarray  # (F,) int64
    points_before: np.ndarray  # (F,) int64
    points_after: np.ndarray  # (F,) int64
    window_start_ns: np.ndarray  # (F,) int64
    window_stop_ns: np.ndarray  # (F,) int64
    frac_occupied: np.ndarray  # (F,) float64 (NaN for dropped frames)
    frac_free: np.ndarray
    frac_unknown: np.ndarray
    drop_reason: np.ndarray  # (F,) object: str or None
    flags: tuple[tuple[str, ...], ...]

    @classmethod
    def from_table(cls, table: Any) -> FrameColumns:
        """From a pyarrow table with the ``frames.parquet`` schema."""
        def num(name: str, dtype: Any = np.float64) -> np.ndarray:
            return np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=dtype)

        return cls(
            scene=np.asarray(table.column("scene").to_pylist(), dtype=object),
            frame_index=num("frame_index", np.int64), row=num("row", np.int64),
            stamp_ns=num("stamp_ns", np.int64), log_time_ns=num("log_time_ns", np.int64),
            sonar_residual_ns=num("sonar_residual_ns"), pose_gap_ns=num("pose_gap_ns"),
            scans_used=num("scans_used", np.int64), points_before=num("points_before", np.int64),
            points_after=num("points_after", np.int64),
            window_start_ns=num("window_start_ns", np.int64), window_stop_ns=num("window_stop_ns", np.int64),
            frac_occupied=num("frac_occupied"), frac_free=num("frac_free"),
            frac_unknown=num("frac_unknown"),
            drop_reason=np.asarray(table.column("drop_reason").to_pylist(), dtype=object),
            flags=tuple(tuple(f) for f in table.column("flags").to_pylist()),
        )

    def __len__(self) -> int:
        return int(self.row.shape[0])

    @property
    def written(self) -> np.ndarray:
        return self.row >= 0

    def ref(self, k: int) -> FrameRef:
        """FrameRef of the k-th row."""
        return FrameRef(str(self.scene[k]), int(self.frame_index[k]), int(self.stamp_ns[k]))

    def refs(self, mask: np.ndarray) -> tuple[FrameRef, ...]:
        """FrameRefs of the frames where ``mask`` (F,) bool holds, in index order."""
        return tuple(self.ref(k) for k in np.flatnonzero(mask))

    def scenes(self) -> tuple[str, ...]:
        """Scene names in order of first appearance."""
        return tuple(dict.fromkeys(str(s) for s in self.scene))


@dataclass(frozen=True)
class AlignmentFindings(Record):
    """Residuals of the RGB-to-sonar pairing and spans of the pose interpolation."""

    sonar_tolerance_ns: int
    max_pose_gap_ns: int
    sonar_residual_ns: Distribution  # written frames: t_sonar - t_rgb
    abs_sonar_residual_ns: Distribution  # written frames: |t_sonar - t_rgb|
    pose_gap_ns: Distribution  # written frames: span of the two bracketing pose samples
    by_scene: dict[str, dict[str, float]]  # scene -> median |residual| and median pose gap, ns


def alignment_findings(cols: FrameColumns, tolerance_ns: int, max_pose_gap_ns: int) -> AlignmentFindings:
    w = cols.written
    residual = cols.sonar_residual_ns[w]
    by_scene = {}
    for scene in cols.scenes():
        m = w & (cols.scene == scene)
        by_scene[scene] = {"abs_sonar_residual_median_ns": _median(np.abs(cols.sonar_residual_ns[m])),
                           "pose_gap_median_ns": _median(cols.pose_gap_ns[m])}
    return AlignmentFindings(tolerance_ns, max_pose_gap_ns, Distribution.of(residual),
                             Distribution.of(np.abs(residual)), Distribution.of(cols.pose_gap_ns[w]),
                             by_scene)


def _median(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else float("nan")


@dataclass(frozen=True)
class DropFindings(Record):
    """RGB frames that got no target, by reason and by scene."""

    frames: int
    written: int
    dropped: int
    by_reason: dict[str, int]
    by_scene: dict[str, dict[str, int]]  # scene -> reason -> count ("written" included)

    @property
    def drop_fraction(self) -> float:
        return self.dropped / self.frames if self.frames else float("nan")


def drop_findings(cols: FrameColumns) -> DropFindings:
    reasons = [r for r in cols.drop_reason if r is not None]
    by_reason = {r: reasons.count(r) for r in sorted(set(reasons))}
    by_scene: dict[str, dict[str, int]] = {}
    for scene in cols.scenes():
        m = cols.scene == scene
        scene_reasons = [r for r in cols.drop_reason[m] if r is not None]
        by_scene[scene] = {"written": int(np.count_nonzero(cols.written & m)),
                           **{r: scene_reasons.count(r) for r in sorted(set(scene_reasons))}}
    written = int(np.count_nonzero(cols.written))
    return DropFindings(len(cols), written, len(cols) - written, by_reason, by_scene)


@dataclass(frozen=True)
class AccumulationFindings(Record):
    """How many scans and points went into each written target, and over which window.

    ``window_ns`` is the configured window; ``used_span_ns`` / ``used_reach_ns`` are the time
    the used scans actually cover and the farthest of them from the RGB stamp, reconstructed
    from the log's sonar stamps: accumulation takes the window's scans nearest first, so the
    used ones are the ``scans_used`` nearest to the frame.
    """

    num_points: int  # accumulate.num_points: the target per frame
    min_points_warn: int  # qa.min_points_warn
    scans_used: Distribution
    points_before: Distribution  # points of the used scans before subsampling
    points_after: Distribution  # points ray cast
    window_ns: Distribution  # stop - start of the accumulation window
    used_span_ns: Distribution  # last - first stamp of the used scans
    used_reach_ns: Distribution  # max |t_scan - t_rgb| of the used scans
    frames_below_warn: int


def used_window(frame_stamps_ns: np.ndarray, scans_used: np.ndarray, window_start_ns: np.ndarray,
                window_stop_ns: np.ndarray, scan_stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Span and reach (F,) float64 ns of the ``scans_used`` scans nearest to each frame.

    Scans are those of (S,) int64 ``scan_stamps_ns`` (sorted, corrected) inside each frame's
    half-open window, nearest first with ties to the earlier one, as ``accumulate`` orders them.
    NaN where a frame used no scan.
    """
    span = np.full(frame_stamps_ns.shape, np.nan)
    reach = np.full(frame_stamps_ns.shape, np.nan)
    lo = np.searchsorted(scan_stamps_ns, window_start_ns, side="left")
    hi = np.searchsorted(scan_stamps_ns, window_stop_ns, side="left")
    for k, (t, n) in enumerate(zip(frame_stamps_ns, scans_used, strict=True)):
        inside = scan_stamps_ns[lo[k]:hi[k]]
        if n <= 0 or inside.size == 0:
            continue
        used = inside[np.lexsort((inside, np.abs(inside - t)))][: int(n)]
        span[k] = float(used.max() - used.min())
        reach[k] = float(np.abs(used - t).max())
    return span, reach


def accumulation_findings(cols: FrameColumns, num_points: int, min_points_warn: int,
                          scan_stamps_by_scene: dict[str, np.ndarray] | None = None) -> AccumulationFindings:
    """``scan_stamps_by_scene``: each scene's sorted corrected sonar stamps (for the used window)."""
    w = cols.written
    span = np.full(len(cols), np.nan)
    reach = np.full(len(cols), np.nan)
    for scene, stamps in (scan_stamps_by_scene or {}).items():
        m = w & (cols.scene == scene)
        span[m], reach[m] = used_window(cols.stamp_ns[m], cols.scans_used[m], cols.window_start_ns[m],
                                        cols.window_stop_ns[m], stamps)
    return AccumulationFindings(
        num_points, min_points_warn, Distribution.of(cols.scans_used[w]),
        Distribution.of(cols.points_before[w]), Distribution.of(cols.points_after[w]),
        Distribution.of((cols.window_stop_ns - cols.window_start_ns)[w]),
        Distribution.of(span[w]), Distribution.of(reach[w]),
        int(np.count_nonzero(w & (cols.points_after < min_points_warn))))


@dataclass(frozen=True)
class TargetFindings(Record):
    """Cell states of the written targets, per scene, over the polar-sector cells."""

    frames: int
    session: CellFractions  # from frames.parquet
    by_scene: dict[str, CellFractions]  # from frames.parquet
    recomputed: CellFractions  # from the grids themselves (cross-check of the index)
    visible_fraction: float  # mean fraction of sector cells that are camera-visible
    observed_visible_fraction: float  # mean fraction of visible cells that are observed
    unknown_outliers: dict[str, float]  # scene -> robust z of its unknown fraction


def index_fractions(cols: FrameColumns, mask: np.ndarray) -> CellFractions:
    """Mean of the index's per-frame fractions over the frames in ``mask``."""
    m = mask & cols.written
    if not m.any():
        return CellFractions(float("nan"), float("nan"), float("nan"))
    return CellFractions(float(np.nanmean(cols.frac_occupied[m])), float(np.nanmean(cols.frac_free[m])),
                         float(np.nanmean(cols.frac_unknown[m])))


@dataclass(frozen=True)
class InvariantFindings(Record):
    """The checks ``validate`` runs, as run by QA."""

    ok: bool
    checked: tuple[str, ...]  # names of the checks
    problems: tuple[str, ...]


@dataclass(frozen=True)
class SimulationFindings(Record):
    """Targets against the simulator's truth, and the injected faults against QA's findings."""

    manifest: str
    agreement: tuple[OracleAgreement, ...]
    faults: tuple[FaultCheck, ...]


# --------------------------------------------------------------------------------------------
# The whole report


@dataclass(frozen=True, kw_only=True)
class QAReport(Record):
    """Everything ``qa.json`` holds."""

    format: str  # "uscenes-qa"
    format_version: int
    session: int
    session_dir: str
    raw_dir: str
    pipeline: str  # name of the pipeline definition
    pipeline_digest: str
    provenance: dict[str, Any]
    verdict: str  # the worst verdict of the checks
    checks: tuple[Check, ...]
    flags: tuple[Flag, ...]
    inputs: tuple[FileInputs, ...]
    clocks: tuple[TopicClock, ...]
    alignment: AlignmentFindings
    drops: DropFindings
    accumulation: AccumulationFindings
    targets: TargetFindings
    invariants: InvariantFindings
    simulation: SimulationFindings | None
    gallery: tuple[GalleryPick, ...]
    diagnoses: tuple[Diagnosis, ...] = ()  # the build's: why a scene dropped most frames


def diagnosis_flags(diagnoses: tuple[Diagnosis, ...], cols: FrameColumns,
                    fail_fraction: float) -> list[Flag]:
    """One flag per build diagnosis: its one line, and the frames it dropped."""
    flags = []
    for d in diagnoses:
        mask = (cols.scene == d.scene) & np.array([r == d.reason for r in cols.drop_reason], bool)
        severity = "fail" if d.dropped / max(d.frames, 1) > fail_fraction else "warn"
        flags.append(Flag("drop_diagnosis", severity, d.scene, d.line(),
                          "one drop reason for >= 50 % of a scene's frames "
                          f"(qa.max_drop_fraction_fail = {fail_fraction})", cols.refs(mask)))
    return flags
