"""What build-targets and the demo print: one line per session; details counted or listed."""

from __future__ import annotations

from pathlib import Path

import pytest

from uscenes_tools.build import BuildSummary, print_summary
from uscenes_tools.diagnose import Diagnosis
from uscenes_tools.sim.manifest import Manifest, fault_summary

SUMMARY = BuildSummary(
    session=2, out_dir=Path("data/targets/session_02"), scenes=2, scenes_reused=0, frames_total=708,
    frames_written=695, dropped={"no_sonar_in_tolerance": 13}, seconds=27.0,
    clock_jumps=("scene_001: +2.000 s on /camera/image_raw/compressed",),
    problems=("scene_000: 2 duplicate images (same header stamp) on /camera; kept the first of each",
              "scene_001: 1 duplicate scans (same header stamp) on /sonar; kept the first of each"),
    diagnoses=(Diagnosis(scene="scene_001", reason="no_sonar_in_tolerance", dropped=300, frames=354,
                         cause="sonar clock 2.1 s late", evidence="", fix="set time.clock_offset_threshold_ms"),))


def test_brief_summary_is_one_line_with_counts_and_the_diagnosis_under_it(capsys: pytest.CaptureFixture[str]) -> None:
    print_summary(SUMMARY, brief=True)
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2, lines
    assert lines[0].startswith("session_02: 695 of 708 frames written")
    assert "dropped 13 (no_sonar_in_tolerance 13); 1 clock jump(s); 2 warning(s)" in lines[0]
    assert lines[1] == "  " + SUMMARY.diagnoses[0].line()


def test_full_summary_lists_every_drop_jump_and_warning(capsys: pytest.CaptureFixture[str]) -> None:
    print_summary(SUMMARY)
    out = capsys.readouterr().out
    assert "dropped     13  no_sonar_in_tolerance" in out
    assert out.count("  warning: scene_") == 2 and "  clock jump: scene_001" in out
    assert "warning(s)" not in out.splitlines()[0]  # counted only in the brief form


def test_fault_summary_sums_each_stream_over_the_chosen_sessions() -> None:
    def scene(session: int, dropped: int, duplicated: int, offset_ns: int = 0) -> dict:
        streams = {"image": {"dropped": dropped, "duplicated": duplicated},
                   "sonar": {"dropped": 1, "duplicated": 0}}
        return {"session": session, "name": "scene_000", "file": "x", "format": "mcap", "truth": "t",
                "digest": "d", "start_ns": 0, "end_ns": 1, "duration_s": 1.0, "trajectory_kind": "orbit",
                "focus": "wreck", "frames": 10, "messages": {},
                "faults": {"sonar_clock_offset_ns": offset_ns, "streams": streams}}

    manifest = Manifest(params={}, command="", code_version="0", model_version=1, pipeline={},
                        sessions={"2": {"scenes": [scene(2, 3, 1)]}, "4": {"scenes": [scene(4, 5, 2, 7)]}})
    assert fault_summary(manifest) == ("injected faults (dropped / recorded twice): image 8 / 3, sonar 2 / 0; "
                                       "sonar clock offset in 1 scene(s)")
    assert fault_summary(manifest, [2]).endswith("image 3 / 1, sonar 1 / 0")
