"""Per-topic clock statistics and offset correction."""

from __future__ import annotations

import dataclasses

import numpy as np

from uscenes_tools.clocks import MS, aligned_stamps, clock_report, count_jumps
from uscenes_tools.config import TimeConfig

TIME = TimeConfig()  # threshold 300 ms, expected latency 50 ms
JUMP = 100 * MS


def _series(n: int = 200, latency_ms: float = 20.0, offset_ns: int = 0, seed: int = 0):
    """Header stamps of a 10 Hz topic whose clock runs ``offset_ns`` behind the recorder's."""
    rng = np.random.default_rng(seed)
    truth = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 100 * MS
    log = truth + (latency_ms * MS + rng.normal(0, 2 * MS, n)).astype(np.int64)
    return truth - offset_ns, log, truth


def test_synchronised_topic_is_not_corrected() -> None:
    stamps, log, _ = _series()
    report = clock_report("/camera", stamps, log, TIME, JUMP)
    assert not report.corrected and report.offset_ns == 0
    assert abs(report.median_latency_ns - 20 * MS) < 1 * MS
    assert report.p5_latency_ns < report.median_latency_ns < report.p95_latency_ns
    assert report.jumps == 0 and report.non_monotonic == 0 and report.duplicates == 0
    np.testing.assert_array_equal(aligned_stamps(stamps, log, report, TIME), stamps)


def test_offset_beyond_threshold_is_corrected_to_expected_latency() -> None:
    for offset in (2_000 * MS, -1_500 * MS):  # driver clock behind, and ahead
        stamps, log, truth = _series(offset_ns=offset)
        report = clock_report("/sonar", stamps, log, TIME, JUMP)
        assert report.corrected
        corrected = aligned_stamps(stamps, log, report, TIME)
        # The true latency was 20 ms, the policy assumes 50 ms: a residual of 30 ms remains.
        residual = np.median(corrected - truth)
        assert abs(residual - (-30 * MS)) < 1 * MS
        assert abs(np.median(log - corrected) - 50 * MS) < 1 * MS


def test_offset_within_threshold_is_left_alone() -> None:
    stamps, log, _ = _series(offset_ns=200 * MS)
    report = clock_report("/sonar", stamps, log, TIME, JUMP)
    assert not report.corrected and abs(report.median_latency_ns - 220 * MS) < 2 * MS


def test_log_time_policy_uses_receive_times() -> None:
    stamps, log, _ = _series(offset_ns=5_000 * MS)
    cfg = dataclasses.replace(TIME, stamp_source="log")
    report = clock_report("/sonar", stamps, log, cfg, JUMP)
    assert not report.corrected
    np.testing.assert_array_equal(aligned_stamps(stamps, log, report, cfg), log)


def test_jumps_count_steps_not_spikes() -> None:
    latency = np.full(100, 20 * MS, dtype=np.int64)
    latency[50:] += 400 * MS  # a clock step
    latency[20] += 900 * MS  # one late message
    assert count_jumps(latency, JUMP) == 1
    assert count_jumps(latency[:1], JUMP) == 0


def test_order_problems_are_counted() -> None:
    stamps, log, _ = _series(n=20)
    stamps = stamps.copy()
    stamps[[5, 6]] = stamps[[6, 5]]  # swapped arrival
    stamps[10] = stamps[9]  # duplicate message
    report = clock_report("/camera", stamps, log, TIME, JUMP)
    assert report.non_monotonic == 1 and report.duplicates == 1
    # Readers hand records over sorted by stamp: arrival order is recovered from log times.
    by_stamp = np.argsort(stamps, kind="stable")
    assert clock_report("/camera", stamps[by_stamp], log[by_stamp], TIME, JUMP) == report


def test_empty_topic() -> None:
    report = clock_report("/none", np.zeros(0, np.int64), np.zeros(0, np.int64), TIME, JUMP)
    assert report.count == 0 and not report.corrected
    assert report.to_dict()["topic"] == "/none"
