"""Hostile and odd real-world inputs at the level of a whole scene: each one is refused or
dropped with a reason that names it, and a harmless difference changes nothing."""

from __future__ import annotations

import dataclasses
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from helpers import wall_scene
from helpers.wall_scene import (
    CAMERA,
    CFG,
    STATICS,
    T0,
    assert_same_arrays,
    write_session,
    write_wall_scene,
)

from uscenes_tools.build import build_session, targets_from_streams
from uscenes_tools.errors import LogReadError
from uscenes_tools.records import Transform
from uscenes_tools.rosio import read_streams
from uscenes_tools.rosio.inspect import inspect_log
from uscenes_tools.rosio.source import DEFAULT_OPTIONS, ReaderOptions

SENTINEL_QOS = ("- history: 1\n  depth: 10\n  reliability: 1\n  durability: 2\n  deadline:\n"
                "    sec: 2147483647\n    nsec: 4294967295\n  lifespan:\n    sec: 2147483647\n"
                "    nsec: 4294967295\n  liveliness: 1\n  liveliness_lease_duration:\n"
                "    sec: 2147483647\n    nsec: 4294967295\n  avoid_ros_namespace_conventions: false")


def test_sentinel_qos_in_the_topics_table_builds_the_same_store(tmp_path: Path) -> None:
    """rosbag2 writes infinite QoS durations as 2147483647 s in the db3 and as 0 in
    metadata.yaml; the session built from such logs equals the untouched one."""
    for name in ("plain", "sentinel"):
        write_session(tmp_path / name, scenes=1, fmt="db3", seconds=2.0)
    (db3,) = (tmp_path / "sentinel" / "session_04" / "scene_000").glob("*.db3")
    with sqlite3.connect(db3) as db:
        db.execute("UPDATE topics SET offered_qos_profiles = ?", (SENTINEL_QOS,))
    built = [build_session(4, tmp_path / name, tmp_path / f"out_{name}", CFG, workers=1)
             for name in ("plain", "sentinel")]
    assert built[0].frames_written > 0
    assert_same_arrays(built[0].out_dir, built[1].out_dir)


def _scene_targets(path: Path, options: ReaderOptions = DEFAULT_OPTIONS):
    streams = read_streams(path, CFG, options)
    return streams, targets_from_streams(streams, CFG, 4, "scene_000", 0)


def test_image_of_another_size_than_camera_info_is_dropped_with_its_reason(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The images are 64 x 36; camera_info says 640 x 360: K is not theirs, so they drop."""
    K = np.array([[300.0, 0, 320], [0, 300, 180], [0, 0, 1]])
    monkeypatch.setattr(wall_scene, "CAMERA", dataclasses.replace(CAMERA, width=640, height=360,
                                                                  K=K))
    path = write_wall_scene(tmp_path / "scene.mcap", seconds=1.0)
    _, targets = _scene_targets(path)
    assert {r.drop_reason for r in targets.rows} == {"image_size_mismatch"}
    (diagnosis,) = targets.diagnoses
    assert diagnosis.line().startswith(
        "scene scene_000: 10/10 frames dropped (image_size_mismatch): images on "
        f"{CFG.topics.image} are 64 x 36, camera_info on {CFG.topics.camera_info} calibrates "
        "640 x 360")


def test_tf_cycle_is_an_error_naming_its_frames(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    back = Transform(0, "sonar_link", "base_link", np.zeros(3), np.array([0.0, 0, 0, 1]))
    monkeypatch.setattr(wall_scene, "STATICS", [*STATICS, back])
    path = write_wall_scene(tmp_path / "scene.mcap", seconds=1.0)
    with pytest.raises(LogReadError, match=r"the TF tree has a cycle base_link -> sonar_link -> "
                                           r"base_link"):
        read_streams(path, CFG)
    assert inspect_log(path).tf_cycle == ("base_link", "sonar_link", "base_link")


def test_cloud_over_the_point_limit_is_skipped_before_decoding(tmp_path: Path) -> None:
    path = write_wall_scene(tmp_path / "scene.mcap", seconds=1.0)  # 512 points a scan
    streams = read_streams(path, CFG, ReaderOptions(max_cloud_points=500))
    assert streams.scans == []
    assert f"10 scans on {CFG.topics.sonar} over max_cloud_points = 500 (skipped)" in streams.problems
    assert len(read_streams(path, CFG, ReaderOptions(max_cloud_points=512)).scans) == 10


def test_absurd_intrinsics_never_reach_a_complete_store(tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(wall_scene, "CAMERA", dataclasses.replace(CAMERA, K=np.full((3, 3), 1e30)))
    path = write_wall_scene(tmp_path / "scene.mcap", seconds=1.0)
    streams, targets = _scene_targets(path)
    assert streams.camera_info is None and targets.num_written == 0
    (diagnosis,) = targets.diagnoses
    assert diagnosis.cause == f"every camera_info message on {CFG.topics.camera_info} was refused"
    assert f"skipped camera_info message on {CFG.topics.camera_info} at log time {T0 // 10**9}." \
        in diagnosis.evidence


@pytest.mark.parametrize("rotation", [[0.0, 0, 0, 0], [np.nan, 0, 0, 1], [0.0, 0, 0, 3.0]])
def test_non_rigid_static_transform_is_left_out_with_its_link_and_time(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, rotation: list[float]) -> None:
    """A transform validate would reject never reaches a store: left out, so the frames drop
    as missing_extrinsics, and the reader says which link, topic and time."""
    broken = dataclasses.replace(STATICS[0], rotation=np.array(rotation))
    monkeypatch.setattr(wall_scene, "STATICS", [broken, *STATICS[1:]])
    path = write_wall_scene(tmp_path / "scene.mcap", seconds=1.0)
    streams, targets = _scene_targets(path)
    assert targets.num_written == 0
    assert {r.drop_reason for r in targets.rows} == {"missing_extrinsics"}
    (line,) = [p for p in streams.problems if p.startswith("base_link -> sonar_link on ")]
    assert line.startswith(f"base_link -> sonar_link on {CFG.topics.tf_static} at log time "
                           f"{T0 // 10**9}.") and line.endswith("; left out")
