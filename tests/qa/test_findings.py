"""The QA computations on hand-made arrays whose answers are known."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uscenes_tools.qa.findings import (
    Distribution,
    Flag,
    FrameRef,
    clock_jumps,
    fault_check,
    oracle_agreement,
    topic_clock,
    topic_timing,
    unknown_fraction_outliers,
    used_window,
    worst,
)
from uscenes_tools.targets_format import FREE, OCCUPIED

MS = 1_000_000
T0 = 1_716_815_835_000_000_000


def test_topic_timing_finds_gaps_and_duplicates():
    stamps = T0 + np.arange(100, dtype=np.int64) * 100 * MS  # 10 Hz
    kept = np.delete(stamps, [20, 21, 22, 60])  # 3 missing in one gap, 1 in another
    with_dups = np.insert(kept, 10, kept[10])  # one message written twice
    t = topic_timing("/camera", "sensor_msgs/msg/CompressedImage", with_dups, gap_factor=1.5)
    assert t.count == 97
    assert t.duplicates == 1
    assert [g.missing for g in t.gaps] == [3, 1]
    assert t.gaps[0].start_ns == stamps[19] and t.gaps[0].stop_ns == stamps[23]
    assert t.missing == 4
    assert t.median_period_ns == 100 * MS
    assert t.start_ns == stamps[0] and t.stop_ns == stamps[-1] + 1
    assert t.rate_hz == pytest.approx(95 / 9.9)


def test_topic_timing_of_empty_and_single_topics():
    empty = topic_timing("/x", "t", np.array([], dtype=np.int64), 1.5)
    assert (empty.count, empty.rate_hz, empty.gaps) == (0, 0.0, ())
    one = topic_timing("/x", "t", np.array([T0]), 1.5)
    assert (one.count, one.start_ns, one.stop_ns) == (1, T0, T0 + 1)


def test_clock_jump_found_once_at_the_step_and_spikes_ignored():
    stamps = T0 + np.arange(200, dtype=np.int64) * 50 * MS
    latency = np.full(200, 40 * MS, dtype=np.int64)
    latency[120:] += 500 * MS  # the sensor clock stepped back by half a second
    latency[50] += 900 * MS  # one late message: not a clock change
    jumps = clock_jumps(stamps, latency, jump_ns=100 * MS)
    assert len(jumps) == 1
    assert jumps[0].step_ns == 500 * MS
    assert jumps[0].stamp_ns == stamps[120]


def test_topic_clock_statistics():
    stamps = T0 + np.arange(100, dtype=np.int64) * 100 * MS
    arrival = stamps.copy()
    arrival[[10, 11]] = arrival[[11, 10]]  # two messages arrived swapped
    logs = T0 + np.arange(100, dtype=np.int64) * 100 * MS + 1550 * MS
    clock = topic_clock("scene_000", "/sonar", arrival, logs, offset_ns=1500 * MS, jump_ns=100 * MS)
    assert clock.corrected and clock.offset_ns == 1500 * MS
    assert clock.latency.median == pytest.approx(1550 * MS)
    assert clock.non_monotonic == 1 and clock.duplicates == 0 and clock.jumps == ()


def test_oracle_agreement():
    grids = np.zeros((2, 4, 5), dtype=np.uint8)
    grids[:, 0, :] = FREE
    grids[0, 1, 1] = OCCUPIED
    grids[1, 1, 1:3] = OCCUPIED

    truth = np.zeros((2, 4, 5), dtype=bool)
    truth[:, 1, 1] = True  # frame 1's second occupied cell is wrong
    truth[:, 0, 4] = True  # a truly occupied cell the targets call free
    agreement = oracle_agreement("s", grids, truth, np.ones((4, 5), dtype=bool))
    assert agreement.iou_occupied == pytest.approx(2 / 5)  # both = 2; union = 3 occ + 2 more truth
    assert agreement.occupied_precision == pytest.approx(2 / 3)
    assert agreement.free_truly_occupied == pytest.approx(2 / 10)


def test_unknown_fraction_outlier_is_the_odd_scene_only():
    fractions = {f"scene_{i:03d}": 0.30 + 0.01 * (i % 3) for i in range(8)}
    fractions["scene_005"] = 0.90
    assert set(unknown_fraction_outliers(fractions, z_max=3.0)) == {"scene_005"}
    assert unknown_fraction_outliers({"a": 0.1, "b": 0.9}, 3.0) == {}


def test_records_serialise_to_plain_json():
    d = Distribution.of(np.array([1.0, np.nan, 3.0]))
    assert d.count == 2 and d.median == 2.0
    assert Distribution.of(np.array([])).to_dict()["mean"] is None  # NaN -> null
    flag = Flag("pose_gap", "warn", "scene_000", "m", "t", (FrameRef("scene_000", 3, T0),))
    text = json.dumps(flag.to_dict())
    assert json.loads(text)["frames"][0] == {"scene": "scene_000", "frame": 3, "stamp_ns": T0}
    assert worst(["pass", "info", "warn"]) == "warn" and worst(["pass", "info"]) == "pass"
    assert worst([]) == "pass"
    assert fault_check("s", "dropped_messages", "/c", 5, 6, 1).found_ok
    assert not fault_check("s", "dropped_messages", "/c", 5, 7, 1).found_ok


def test_used_window_takes_the_nearest_scans():
    scans = T0 + np.array([0, 200, 400, 600, 800], dtype=np.int64) * MS
    frames = T0 + np.array([450, 450, 50], dtype=np.int64) * MS
    used = np.array([2, 3, 1])
    start, stop = frames - 1000 * MS, frames + 1000 * MS
    span, reach = used_window(frames, used, start, stop, scans)
    assert span.tolist() == [200 * MS, 400 * MS, 0.0]  # {400, 600}; {200, 400, 600}; {0}
    assert reach.tolist() == [150 * MS, 250 * MS, 50 * MS]
    span, _ = used_window(frames[:1], np.array([0]), start[:1], stop[:1], scans)
    assert np.isnan(span[0])
