"""QA findings as typed records, and the computations that produce them from plain arrays.

Everything here is pure: inputs are numpy arrays of integer-nanosecond stamps, grids and
per-frame columns; outputs are frozen dataclasses with a ``to_dict`` that ``qa.json`` is made
of. The report module gathers the arrays from the logs and the shards; the HTML module renders
the records. Verdicts are ``pass`` / ``warn`` / ``fail``, and ``info`` where a check does not
apply (no simulator truth, say).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import format_stamp

VERDICTS = ("pass", "info", "warn", "fail")  # in increasing severity

# Grid cell states of the targets (contract of the "uscenes-targets" format).
UNKNOWN, FREE, OCCUPIED = 0, 1, 2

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
    step_ns: int  # change of the median offset across the step


@dataclass(frozen=True)
class TopicClock(Record):
    """How a topic's header clock relates to the recorder's clock."""

    scene: str
    topic: str
    latency: Distribution  # of (log time - header stamp), ns
    offset_detected: bool  # median latency beyond time.clock_offset_threshold_ms
    offset_ns: int  # estimated clock offset (median latency - expected latency), 0 if none
    jumps: tuple[ClockJump, ...]


def clock_jumps(stamps_ns: np.ndarray, latency_ns: np.ndarray, jump_ns: int,
                window: int = 5) -> tuple[ClockJump, ...]:
    """Steps in a latency series larger than ``jump_ns``.

    Compares the median of ``window`` messages before each index with the median of
    ``window`` messages from it on: medians ignore single late messages, which are latency
    spikes rather than clock changes. One jump is reported per step (the largest change in a
    run of indices above the threshold).
    """
    order = np.argsort(stamps_ns, kind="stable")
    stamps = np.asarray(stamps_ns, dtype=np.int64)[order]
    lat = np.asarray(latency_ns, dtype=np.int64)[order]
    if lat.size < 2 * window:
        return ()
    windows = np.lib.stride_tricks.sliding_window_view(lat, window)
    medians = np.median(windows, axis=1)  # medians[k] = median of lat[k : k + window]
    steps = medians[window:] - medians[: medians.size - window]  # at index k + window
    above = np.abs(steps) > jump_ns
    jumps = []
    for run in _runs(above):
        best = run[np.argmax(np.abs(steps[run]))]
        jumps.append(ClockJump(int(stamps[best + window]), round(float(steps[best]))))
    return tuple(jumps)


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive True values."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)


def topic_clock(scene: str, topic: str, stamps_ns: np.ndarray, log_times_ns: np.ndarray,
                offset_threshold_ns: int, expected_latency_ns: int, jump_ns: int) -> TopicClock:
    """Latency statistics, offset and jumps of one topic (stamps and log times (N,) int64)."""
    latency = np.asarray(log_times_ns, dtype=np.int64) - np.asarray(stamps_ns, dtype=np.int64)
    dist = Distribution.of(latency)
    detected = bool(dist.count and abs(dist.median) > offset_threshold_ns)
    offset = round(dist.median - expected_latency_ns) if detected else 0
    return TopicClock(scene, topic, dist, detected, offset,
                      clock_jumps(stamps_ns, latency, jump_ns))


# --------------------------------------------------------------------------------------------
# Targets


@dataclass(frozen=True)
class CellFractions(Record):
    """Mean fractions of the grid's cells in each state (over the frames of a scene)."""

    occupied: float
    free: float
    unknown: float

    @classmethod
    def of(cls, grids: np.ndarray) -> CellFractions:
        """``grids`` (N, H, W) uint8 in {UNKNOWN, FREE, OCCUPIED}."""
        if grids.shape[0] == 0:
            return cls(float("nan"), float("nan"), float("nan"))
        cells = grids[0].size * grids.shape[0]
        return cls(float(np.count_nonzero(grids == OCCUPIED) / cells),
                   float(np.count_nonzero(grids == FREE) / cells),
                   float(np.count_nonzero(grids == UNKNOWN) / cells))


@dataclass(frozen=True)
class GridFrequencies:
    """Per-cell frequencies over the frames of a session (for heatmaps; not in qa.json)."""

    occupied: np.ndarray  # (H, W) float32 in [0, 1]: fraction of frames with the cell occupied
    observed: np.ndarray  # (H, W) float32: fraction of frames with the cell occupied or free
    visible: np.ndarray  # (H, W) float32: fraction of frames with the cell camera-visible
    num_frames: int


def accumulate_frequencies(grids: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Counts (H, W) int64 of occupied, observed and visible cells in (N, H, W) arrays."""
    return (np.count_nonzero(grids == OCCUPIED, axis=0),
            np.count_nonzero(grids != UNKNOWN, axis=0),
            np.count_nonzero(visible, axis=0))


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
# The whole report


@dataclass(frozen=True)
class QAReport(Record):
    """Everything ``qa.json`` holds. Sections are JSON-ready dicts of the records above."""

    format: str
    version: int
    session: int
    session_dir: str
    raw_dir: str
    pipeline: dict[str, Any]
    provenance: dict[str, Any]
    checks: tuple[Check, ...]
    flags: tuple[Flag, ...]
    inputs: tuple[FileInputs, ...]
    clocks: tuple[TopicClock, ...]
    alignment: dict[str, Any]
    drops: dict[str, Any]
    accumulation: dict[str, Any]
    targets: dict[str, Any]
    invariants: dict[str, Any]
    simulation: dict[str, Any] | None
    gallery: tuple[FrameRef, ...]
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        return worst([c.verdict for c in self.checks])


def describe_frame(ref: FrameRef) -> str:
    """``scene_000 #12 (t=1716815835.840639990)`` for messages and tables."""
    return f"{ref.scene} #{ref.frame} (t={format_stamp(ref.stamp_ns)})"
