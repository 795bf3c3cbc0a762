"""Per-topic clock analysis: latency statistics, clock offsets, jumps, order problems.

Time policy (``time.stamp_source = "header"``, the default): header stamps are the acquisition
times and are what we align on. A driver whose clock is not synchronised with the recorder's
shows up as a median ``log_time - stamp`` far from the usual few tens of milliseconds of
transport latency. When that median is beyond ``time.clock_offset_threshold_ms`` (either
sign) we shift the topic's stamps so that its median latency becomes
``time.expected_latency_ms``, and report the shift. Stamps of topics within the threshold are
used unchanged. With ``stamp_source = "log"`` the recorder's receive times are used as stamps
(no correction: a common clock by construction, at the cost of transport jitter).

Everything works on ``int64`` nanosecond arrays; nothing here touches message payloads.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.ndimage import median_filter

from .config import TimeConfig

MS = 1_000_000
# Latency jumps are looked for in a median-filtered series so that a single late message (a
# spike) is not reported as a clock jump; a real jump is a step that persists.
_JUMP_FILTER = 5


@dataclass(frozen=True)
class ClockReport:
    """Clock statistics of one topic of one log. Latency = log_time - header stamp."""

    topic: str
    count: int
    median_latency_ns: int
    p5_latency_ns: int
    p95_latency_ns: int
    offset_ns: int  # added to every header stamp of this topic (0 when not corrected)
    corrected: bool
    jumps: int  # persistent steps of the latency larger than qa.clock_jump_ms
    non_monotonic: int  # header stamps earlier than the previous one, in arrival order
    duplicates: int  # header stamps equal to an earlier one

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def clock_report(topic: str, stamps_ns: np.ndarray, log_times_ns: np.ndarray,
                 time_cfg: TimeConfig, jump_threshold_ns: int) -> ClockReport:
    """Statistics and the correction for one topic.

    ``stamps_ns`` and ``log_times_ns`` are (M,) int64 in any order: they are put in arrival
    (log time) order here, which is what order problems and jumps are defined on.
    """
    arrival = np.argsort(np.asarray(log_times_ns, dtype=np.int64), kind="stable")
    stamps = np.asarray(stamps_ns, dtype=np.int64)[arrival]
    latency = np.asarray(log_times_ns, dtype=np.int64)[arrival] - stamps
    if latency.size == 0:
        return ClockReport(topic, 0, 0, 0, 0, 0, False, 0, 0, 0)
    median = int(np.median(latency))
    offset = _offset_for(median, time_cfg)
    return ClockReport(
        topic=topic, count=int(latency.size), median_latency_ns=median,
        p5_latency_ns=int(np.percentile(latency, 5)), p95_latency_ns=int(np.percentile(latency, 95)),
        offset_ns=offset, corrected=offset != 0, jumps=count_jumps(latency, jump_threshold_ns),
        non_monotonic=int(np.count_nonzero(np.diff(stamps) < 0)),
        duplicates=int(stamps.size - np.unique(stamps).size))


def _offset_for(median_latency_ns: int, time_cfg: TimeConfig) -> int:
    """The shift that brings the median latency to the expected one, if beyond the threshold."""
    if time_cfg.stamp_source != "header":
        return 0
    if abs(median_latency_ns) <= time_cfg.clock_offset_threshold_ms * MS:
        return 0
    return median_latency_ns - time_cfg.expected_latency_ms * MS


def count_jumps(latency_ns: np.ndarray, threshold_ns: int) -> int:
    """Number of persistent steps of a (M,) latency series larger than ``threshold_ns``."""
    if latency_ns.size < 2:
        return 0
    size = min(_JUMP_FILTER, latency_ns.size)
    smooth = median_filter(latency_ns, size=size, mode="nearest")
    return int(np.count_nonzero(np.abs(np.diff(smooth)) > threshold_ns))


def aligned_stamps(stamps_ns: np.ndarray, log_times_ns: np.ndarray, report: ClockReport,
                   time_cfg: TimeConfig) -> np.ndarray:
    """The (M,) int64 stamps alignment uses: corrected header stamps, or log times."""
    if time_cfg.stamp_source == "log":
        return np.asarray(log_times_ns, dtype=np.int64)
    return np.asarray(stamps_ns, dtype=np.int64) + np.int64(report.offset_ns)
