"""Per-topic clock analysis: latency statistics, clock offsets, jumps, order problems.

Time policy (``time.stamp_source = "header"``, the default): header stamps are the acquisition
times and are what we align on. A driver whose clock is not synchronised with the recorder's
shows up as a median ``log_time - stamp`` far from the usual few tens of milliseconds of
transport latency. When that median is beyond ``time.clock_offset_threshold_ms`` (either
sign) we shift the topic's stamps so that its median latency becomes
``time.expected_latency_ms``, and report the shift. Stamps of topics within the threshold are
used unchanged. A clock jump (a persistent step of the latency, ``latency_steps``) splits the
topic into segments, each corrected on its own, and alignment drops the RGB frames whose
window holds a jump (``clock_jump``). With ``stamp_source = "log"`` the recorder's receive
times are used as stamps (no correction: a common clock by construction, at the cost of
transport jitter).

Everything works on ``int64`` nanosecond arrays; nothing here touches message payloads.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .config import TimeConfig

MS = 1_000_000
# Latency steps are found by comparing the median of the JUMP_WINDOW messages before each
# message with the median of the JUMP_WINDOW from it on: a single late message (a spike) is
# not a clock jump; a real jump is a step that persists.
JUMP_WINDOW = 5


@dataclass(frozen=True)
class LatencyStep:
    """A persistent step of a latency series: ``index`` is the first message after it."""

    index: int
    step_ns: int  # change of the median latency across the step


def latency_steps(latency_ns: np.ndarray, threshold_ns: int, window: int = JUMP_WINDOW) -> tuple[LatencyStep, ...]:
    """Steps larger than ``threshold_ns`` in a (M,) latency series in arrival order.

    The one definition of a clock jump: alignment segments a topic's clock at these steps and
    QA reports them. One step is reported per run of indices above the threshold (the largest
    change in the run), at the first message after the step.
    """
    lat = np.asarray(latency_ns, dtype=np.int64)
    if lat.size < 2 * window:
        return ()
    windows = np.lib.stride_tricks.sliding_window_view(lat, window)
    medians = np.median(windows, axis=1)  # medians[k] = median of lat[k : k + window]
    steps = medians[window:] - medians[: medians.size - window]  # at index k + window
    out = []
    for run in _runs(np.abs(steps) > threshold_ns):
        # A clean step gives the same change at `window` indices either side of it: the middle
        # of the indices with the largest change is the first message after the step.
        size = np.abs(steps[run])
        top = run[size >= size.max()]
        best = int(top[top.size // 2])
        out.append(LatencyStep(best + window, round(float(steps[best]))))
    return tuple(out)


def _runs(mask: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive True values."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    return np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)


@dataclass(frozen=True)
class ClockSegment:
    """A stretch of a topic between clock jumps, with its own correction."""

    start_log_ns: int  # log time of its first message; it runs to the next segment's start
    count: int
    median_latency_ns: int
    offset_ns: int  # added to the header stamps of this segment (0 when not corrected)


@dataclass(frozen=True)
class ClockStep:
    """A clock jump of a topic: a persistent step of ``log_time - stamp``."""

    log_time_ns: int  # log time of the first message after the step
    stamp_ns: int  # its header stamp, as read
    step_ns: int  # change of the median latency
    frames_dropped: int = 0  # RGB frames dropped as clock_jump around it (set by alignment)


@dataclass(frozen=True)
class ClockReport:
    """Clock statistics of one topic of one log. Latency = log_time - header stamp.

    The topic's clock is split into ``segments`` at its jumps (``steps``), each corrected on
    its own; ``offset_ns`` is the correction of the segment holding most messages, and
    ``corrected`` says whether it is non-zero.
    """

    topic: str
    count: int
    median_latency_ns: int
    p5_latency_ns: int
    p95_latency_ns: int
    offset_ns: int  # added to the header stamps of the main segment (0 when not corrected)
    corrected: bool
    jumps: int  # persistent steps of the latency larger than qa.clock_jump_ms
    non_monotonic: int  # header stamps earlier than the previous one, in arrival order
    duplicates: int  # header stamps equal to an earlier one
    segments: tuple[ClockSegment, ...] = ()
    steps: tuple[ClockStep, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def clock_report(topic: str, stamps_ns: np.ndarray, log_times_ns: np.ndarray,
                 time_cfg: TimeConfig, jump_threshold_ns: int) -> ClockReport:
    """Statistics, jumps and the per-segment corrections of one topic.

    ``stamps_ns`` and ``log_times_ns`` are (M,) int64 in any order: they are put in arrival
    (log time) order here, which is what order problems and jumps are defined on.
    """
    arrival = np.argsort(np.asarray(log_times_ns, dtype=np.int64), kind="stable")
    stamps = np.asarray(stamps_ns, dtype=np.int64)[arrival]
    logs = np.asarray(log_times_ns, dtype=np.int64)[arrival]
    latency = logs - stamps
    if latency.size == 0:
        return ClockReport(topic, 0, 0, 0, 0, 0, False, 0, 0, 0)
    found = latency_steps(latency, jump_threshold_ns)
    bounds = [0, *(s.index for s in found), latency.size]
    segments = tuple(_segment(int(logs[a]), latency[a:b], time_cfg) for a, b in itertools.pairwise(bounds))
    main = max(segments, key=lambda seg: seg.count)  # the first of equals
    return ClockReport(
        topic=topic, count=int(latency.size), median_latency_ns=int(np.median(latency)),
        p5_latency_ns=int(np.percentile(latency, 5)), p95_latency_ns=int(np.percentile(latency, 95)),
        offset_ns=main.offset_ns, corrected=main.offset_ns != 0, jumps=len(found),
        non_monotonic=int(np.count_nonzero(np.diff(stamps) < 0)),
        duplicates=int(stamps.size - np.unique(stamps).size), segments=segments,
        steps=tuple(ClockStep(int(logs[s.index]), int(stamps[s.index]), s.step_ns) for s in found))


def _segment(start_log_ns: int, latency_ns: np.ndarray, time_cfg: TimeConfig) -> ClockSegment:
    median = int(np.median(latency_ns))
    return ClockSegment(start_log_ns, int(latency_ns.size), median, _offset_for(median, time_cfg))


def _offset_for(median_latency_ns: int, time_cfg: TimeConfig) -> int:
    """The shift that brings the median latency to the expected one, if beyond the threshold."""
    if time_cfg.stamp_source != "header":
        return 0
    if abs(median_latency_ns) <= time_cfg.clock_offset_threshold_ms * MS:
        return 0
    return median_latency_ns - time_cfg.expected_latency_ms * MS


def count_jumps(latency_ns: np.ndarray, threshold_ns: int) -> int:
    """Number of persistent steps of a (M,) latency series larger than ``threshold_ns``."""
    return len(latency_steps(latency_ns, threshold_ns))


def aligned_stamps(stamps_ns: np.ndarray, log_times_ns: np.ndarray, report: ClockReport,
                   time_cfg: TimeConfig) -> np.ndarray:
    """The (M,) int64 stamps alignment uses: header stamps corrected by their segment's
    offset (the segment is found by log time, which does not jump), or log times."""
    logs = np.asarray(log_times_ns, dtype=np.int64)
    if time_cfg.stamp_source == "log":
        return logs
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if not report.segments:
        return stamps + np.int64(report.offset_ns)
    starts = np.array([seg.start_log_ns for seg in report.segments], dtype=np.int64)
    offsets = np.array([seg.offset_ns for seg in report.segments], dtype=np.int64)
    which = np.clip(np.searchsorted(starts, logs, side="right") - 1, 0, starts.size - 1)
    return stamps + offsets[which]
