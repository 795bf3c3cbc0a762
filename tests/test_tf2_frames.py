"""tf2 frame semantics and diagnoses that point at the fix (issue 10, items 1 and 2).

Logs are the wall scenes of ``test_build`` written by the project's ``LogWriter``; with
``leading_slash=True`` every frame id in TF and headers is written ``/base_link``, as many
ROS 1 drivers publish them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from test_build import CFG, OVERRIDES, write_session

from uscenes_tools.build import build_session, targets_from_streams
from uscenes_tools.cli import cli
from uscenes_tools.config import load_pipeline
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
    assert code == 0, output
    assert ("scene scene_000: 40/40 frames dropped (missing_extrinsics): no TF path base_link -> "
            "sonar_frame; frames in the log: base_link, camera_optical_frame, odom, sonar_link; "
            "set frames.sonar (nearest in the log: sonar_link)") in output
    lines = output.splitlines()
    summary = next(i for i, line in enumerate(lines) if "frames written to" in line)
    assert "scene scene_000: 40/40" in lines[summary + 1]  # right under the summary line


def test_missing_camera_info_topic(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "topics.camera_info=/camera/info")
    assert code == 0, output
    assert ("40/40 frames dropped (missing_camera_info): no camera_info topic /camera/info in the log; "
            "topics in the log: /camera/camera_info, /camera/image_raw/compressed, /odometry, "
            "/sonar_node/point_cloud, /tf_static; set topics.camera_info (nearest in the log: "
            "/camera/camera_info (sensor_msgs/msg/CameraInfo))") in output


def test_missing_pose_topic(raw_root: Path, tmp_path: Path) -> None:
    code, output = _build(raw_root, tmp_path, "topics.pose=/odom")
    assert code == 0, output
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
