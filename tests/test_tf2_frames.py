"""tf2 frame semantics and diagnoses that point at the fix (issue 10, items 1 and 2).

Logs are the wall scenes of ``helpers.wall_scene`` written by the project's ``LogWriter``; with
``leading_slash=True`` every frame id in TF and headers is written ``/base_link``, as many
ROS 1 drivers publish them.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from helpers.wall_scene import CFG, OVERRIDES, Faults, write_session, write_wall_scene

from uscenes_tools.build import build_session, targets_from_streams
from uscenes_tools.cli import cli
from uscenes_tools.config import load_pipeline
from uscenes_tools.qa.export import export_scene
from uscenes_tools.qa.report import run_qa
from uscenes_tools.rosio.inspect import inspect_log
from uscenes_tools.rosio.reader import read_streams

ARRAYS = ("grid", "observed", "visible", "stamp_ns", "T_world_ref", "frame_index")


def _arrays(session_dir: Path) -> dict[str, np.ndarray]:
    group = zarr.open_group(session_dir / "targets.zarr", mode="r")
    return {name: group[name][...] for name in ARRAYS}


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_leading_slash_frame_ids_build_the_same_targets(tmp_path: Path, fmt: str) -> None:
    write_session(tmp_path / "plain", scenes=1, fmt=fmt)
    slashed_dir = write_session(tmp_path / "slashed", scenes=1, fmt=fmt, leading_slash=True)
    log = next(slashed_dir.iterdir())
    frame_ids = {f for t in inspect_log(log).topics for f in t.frame_ids}
    assert {"/base_link->/sonar_link", "/sonar_link", "/camera_optical_frame", "/odom"} <= frame_ids
    plain = build_session(4, tmp_path / "plain", tmp_path / "out_plain", CFG, workers=1)
    slashed = build_session(4, tmp_path / "slashed", tmp_path / "out_slashed", CFG, workers=1)
    assert slashed.frames_total == plain.frames_total == 40
    assert slashed.frames_written >= 0.9 * slashed.frames_total
    assert slashed.dropped == plain.dropped and not slashed.diagnoses
    a, b = _arrays(plain.out_dir), _arrays(slashed.out_dir)
    for name in ARRAYS:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_definition_frame_ids_are_normalised() -> None:
    cfg = load_pipeline("uscenes", ["frames.base=/base_link", "frames.sonar=/sonar_link"])
    assert (cfg.frames.base, cfg.frames.sonar) == ("base_link", "sonar_link")
    assert cfg.digest() == load_pipeline("uscenes").digest()


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("diag") / "raw"
    write_session(root, scenes=1)
    return root


def _build(raw_root: Path, out: Path, *overrides: str) -> tuple[int, str]:
    options = [arg for o in (*OVERRIDES, *overrides) for arg in ("--set", o)]
    result = CliRunner().invoke(cli, ["build-targets", "--session", "4", "--raw-root", str(raw_root),
                                      "--out", str(out), "--workers", "1", *options])
    return result.exit_code, result.output + (str(result.exception) if result.exception else "")


def test_missing_frame_one_line_names_it_and_the_nearest(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "frames.sonar=sonar_frame")
    assert code != 0, output  # a session that writes no frame fails (no _SUCCESS); the line says why
    assert ("scene scene_000: 40/40 frames dropped (missing_extrinsics): no TF path base_link -> "
            "sonar_frame; frames in the log: base_link, camera_optical_frame, odom, sonar_link; "
            "set frames.sonar (nearest in the log: sonar_link)") in output
    lines = output.splitlines()
    summary = next(i for i, line in enumerate(lines) if line.endswith("session_04: no frame written"))
    assert "scene scene_000: 40/40" in lines[summary + 1]  # right under the session's line


def test_missing_camera_info_topic(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "topics.camera_info=/camera/info")
    assert code != 0, output  # a session that writes no frame fails (no _SUCCESS); the line says why
    assert ("40/40 frames dropped (missing_camera_info): no camera_info topic /camera/info in the log; "
            "topics in the log: /camera/camera_info, /camera/image_raw/compressed, /odometry, "
            "/sonar_node/point_cloud, /tf_static; set topics.camera_info (nearest in the log: "
            "/camera/camera_info (sensor_msgs/msg/CameraInfo))") in output


def test_missing_pose_topic(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "topics.pose=/odom")
    assert code != 0, output  # a session that writes no frame fails (no _SUCCESS); the line says why
    assert ("40/40 frames dropped (pose_out_of_range): no pose topic /odom in the log; ") in output
    assert "set topics.pose (nearest in the log: /odometry (nav_msgs/msg/Odometry))" in output


def test_pose_topic_without_messages(raw_root: Path) -> None:
    streams = read_streams(next((raw_root / "session_04").iterdir()), CFG)
    targets = targets_from_streams(dataclasses.replace(streams, poses=[]), CFG, 4, "scene_000", 0)
    (diagnosis,) = targets.diagnoses
    assert diagnosis.reason == "pose_out_of_range" and diagnosis.dropped == 40
    assert diagnosis.line().startswith("scene scene_000: 40/40 frames dropped (pose_out_of_range): "
                                       "pose topic /odometry has no messages;")


def test_wrong_message_type_says_which_key_to_set(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "topics.pose_type=geometry_msgs/msg/PoseStamped")
    assert code != 0
    assert ("topic /odometry (pose) has message type nav_msgs/msg/Odometry, expected "
            'geometry_msgs/msg/PoseStamped; set topics.pose_type = "nav_msgs/msg/Odometry"') in output


def test_missing_sonar_topic_names_the_nearest(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "topics.sonar=/sonar/points")
    assert code != 0
    assert "required sonar topic /sonar/points is not in the log" in output
    assert ("set topics.sonar (nearest in the log: /sonar_node/point_cloud "
            "(sensor_msgs/msg/PointCloud2))") in output


def test_qa_reports_the_build_diagnosis(tmp_path: Path) -> None:
    raw = tmp_path / "raw" / "session_04"
    raw.mkdir(parents=True)
    write_wall_scene(raw / "scene_000.mcap", seed=0)
    write_wall_scene(raw / "scene_001.mcap", seed=1, faults=Faults(drop_topics=(CFG.topics.camera_info,)))
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    (diagnosis,) = summary.diagnoses
    assert diagnosis.line().startswith("scene scene_001: 40/40 frames dropped (missing_camera_info): "
                                       "no camera_info topic /camera/camera_info in the log;")
    report = run_qa(summary.out_dir, overrides=["qa.gallery_frames=0"]).report
    assert report.diagnoses == (diagnosis,)
    (flag,) = [f for f in report.flags if f.kind == "drop_diagnosis"]
    assert (flag.scene, flag.severity, flag.message) == ("scene_001", "fail", diagnosis.line())
    assert len(flag.frames) == 40
    assert json.loads(summary.out_dir.joinpath("qa", "qa.json").read_text())["diagnoses"] == [
        diagnosis.to_dict()]


def test_export_writes_tf2_frame_ids(tmp_path: Path) -> None:
    write_session(tmp_path / "raw", scenes=1, fmt="bag", leading_slash=True)
    summary = build_session(4, tmp_path / "raw", tmp_path / "out", CFG, workers=1)
    out = export_scene(summary.out_dir, "scene_000", tmp_path / "scene_000.targets.mcap",
                       with_points=False)
    assert out.frames == summary.frames_written
    frame_ids = {t.name: set(t.frame_ids) for t in inspect_log(out.path).topics}
    assert frame_ids["/tf"] == {"odom->base_link"}
    assert frame_ids["/tf_static"] == {"base_link->sonar_link", "base_link->camera_optical_frame",
                                       "sonar_link->uscenes_ref"}
    assert frame_ids["/uscenes/camera/image"] == {"camera_optical_frame"}
    assert not [f for ids in frame_ids.values() for f in ids if f.startswith("/") or "->/" in f]


@pytest.mark.parametrize(("override", "expected"), [
    ("time.sonar_tolerance_ms=10", "40/40 frames dropped (no_sonar_in_tolerance): the nearest scan is a "
     "median +30 ms away (time.sonar_tolerance_ms = 10); check the sonar clock"),
    ("time.max_pose_gap_ms=5", "40/40 frames dropped (too_few_points): no scan in the accumulation "
     "window has a pose (pose gap > time.max_pose_gap_ms = 5 at the scan stamps)"),
    ("topics.pose_type=tf", "40/40 frames dropped (pose_out_of_range): pose_type is tf and /tf has "
     "no messages; topics in the log: "),
])
def test_other_dominant_reasons_are_diagnosed(raw_root: Path, tmp_path: Path, override: str,
                                              expected: str) -> None:
    code, output = _build(raw_root, tmp_path, override)
    assert code != 0 and expected in output, output  # nothing written: an error, diagnosed
