"""A clock jump in the middle of a log (issue 11, point 7): the sonar driver's header stamps
step +10 s from halfway. The topic's clock is corrected per segment, the frames whose window
reaches the jump are dropped as ``clock_jump`` and the jump is printed in the build summary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from helpers.wall_scene import (
    CAMERA,
    CFG,
    MS,
    OVERRIDES,
    STATICS,
    T0,
    _write_images,
    _write_poses,
    wall_points,
)

from uscenes_tools.build import build_session
from uscenes_tools.cli import main
from uscenes_tools.clocks import aligned_stamps, clock_report
from uscenes_tools.config import TimeConfig
from uscenes_tools.records import SonarScan
from uscenes_tools.rosio.writer import LogWriter

SECONDS = 6.8  # 68 RGB frames, as in the fault tour
JUMP_NS = 10_000 * MS
JUMP_AT = 34  # scans from this one on carry stamps 10 s late


def write_jump_scene(path: Path) -> Path:
    rng = np.random.default_rng(0)
    t = CFG.topics
    with LogWriter(path, "mcap") as writer:
        writer.write_tf(t.tf_static, STATICS, T0)
        writer.write_camera_info(t.camera_info, CAMERA, T0)
        _write_poses(writer, SECONDS)
        for k in range(int(SECONDS * 10)):
            truth = T0 + 30 * MS + k * 100 * MS
            scan = SonarScan(truth + (JUMP_NS if k >= JUMP_AT else 0), 0, "sonar_link", wall_points(truth, rng))
            writer.write_scan(t.sonar, scan, truth + 40 * MS)
        _write_images(writer, SECONDS, _NoFaults(), 0)
    return path


class _NoFaults:
    swap_image_stamps: tuple[int, ...] = ()
    image_as_raw = False
    bad_jpeg_frames: tuple[int, ...] = ()


def test_segments_are_corrected_each_on_its_own() -> None:
    truth = T0 + np.arange(68, dtype=np.int64) * 100 * MS
    logs = truth + 40 * MS
    stamps = truth + np.where(np.arange(68) >= JUMP_AT, JUMP_NS, 0)
    time = TimeConfig()
    report = clock_report("/sonar", stamps, logs, time, 100 * MS)
    assert report.jumps == 1 and len(report.segments) == 2
    (step,) = report.steps
    assert step.log_time_ns == logs[JUMP_AT] and step.step_ns == -JUMP_NS
    assert [s.offset_ns for s in report.segments] == [0, -JUMP_NS - 10 * MS]
    aligned = aligned_stamps(stamps, logs, report, time)
    assert np.all(np.abs(aligned - truth) <= 10 * MS)  # both halves on the true timeline


def test_mid_log_jump_keeps_the_first_half_and_is_printed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw = tmp_path / "raw" / "session_04"
    raw.mkdir(parents=True)
    write_jump_scene(raw / "scene_000.mcap")
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    index = pq.read_table(tmp_path / "out" / "session_04" / "frames.parquet").to_pydict()
    stamps = np.array(index["stamp_ns"])
    reasons = index["drop_reason"]
    jump_t = T0 + 30 * MS + JUMP_AT * 100 * MS  # true time of the first late scan
    window = CFG.time.window_before_ms * MS, CFG.time.window_after_ms * MS
    near = (stamps - window[0] <= jump_t) & (jump_t - 100 * MS < stamps + window[1])
    outside = ~near
    written = np.array([r is None for r in reasons])
    assert written[outside].mean() >= 0.9, [r for r, o in zip(reasons, outside, strict=True) if o]
    assert written[: JUMP_AT - 10].all()  # the first half is no longer broken
    assert set(np.array(reasons, dtype=object)[near]) == {"clock_jump"}
    assert summary.dropped == {"clock_jump": int(near.sum())}
    (line,) = summary.clock_jumps
    assert "scene_000 /sonar_node/point_cloud: header clock stepped +10000.0 ms at log time " in line
    assert "stamps after it shifted by -10010.0 ms" in line
    assert f"{int(near.sum())} frame(s) around it dropped (clock_jump)" in line

    main(["build-targets", "--session", "4", "--raw-root", str(tmp_path / "raw"), "--out", str(tmp_path / "cli"),
          "--workers", "1", *(a for o in OVERRIDES for a in ("--set", o))])
    out = capsys.readouterr().out
    assert "clock jump: scene_000 /sonar_node/point_cloud: header clock stepped +10000.0 ms" in out
    assert f"dropped {int(near.sum()):6d}  clock_jump" in out
