"""``uscenes-tools inspect``: per-topic counts, rates, frames and latency, text and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from uscenes_tools.cli import cli
from uscenes_tools.config import load_pipeline
from uscenes_tools.rosio.inspect import check_pipeline, format_table, format_utc, inspect_log

from .conftest import FORMATS, REAL_DATA, log_path, make_rig_log, write_rig_log


@pytest.mark.parametrize("fmt", FORMATS)
def test_inspect_log_summarises_each_topic(tmp_path: Path, fmt: str) -> None:
    path = write_rig_log(log_path(tmp_path, fmt), fmt, make_rig_log(6))
    summary = inspect_log(path)
    topics = {t.name: t for t in summary.topics}
    cloud = topics["/sonar_node/point_cloud"]
    assert (cloud.msgtype, cloud.count, cloud.frame_ids) == (
        "sensor_msgs/msg/PointCloud2", 6, ("sonar_link",))
    assert cloud.rate_hz == pytest.approx(10.0)
    assert cloud.latency_median_ms == pytest.approx(30.0)  # log 33 ms after a 3 ms offset stamp
    assert topics["/tf_static"].frame_ids == ("base_link->sonar_link",)
    assert topics["/tf_static"].latency_median_ms is None  # stamp 0: static
    assert topics["/camera/camera_info"].rate_hz is None
    assert summary.message_count == 2 + 3 * 6
    assert summary.kind == {"mcap": "mcap", "db3": "rosbag2", "bag": "rosbag1"}[fmt]


def test_cli_json_and_table(tmp_path: Path) -> None:
    path = write_rig_log(tmp_path / "x.mcap", "mcap", make_rig_log(3))
    runner = CliRunner()
    result = runner.invoke(cli, ["inspect", "--json", str(path)])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert data["start_utc"] == "2024-05-27T13:17:15.840639990Z"
    assert {t["name"] for t in data["topics"]} >= {"/odometry", "/sonar_node/point_cloud"}
    table = runner.invoke(cli, ["inspect", str(path)])
    assert table.exit_code == 0 and "/odometry" in table.output and "10.00" in table.output
    assert "--json" in runner.invoke(cli, ["inspect", "--help"]).output


def test_inspect_native_sonar_file() -> None:
    summary = inspect_log(REAL_DATA / "ship_short.sonar")
    bitmap, ranges = summary.topics
    assert bitmap.name == "BitmapImageGreyscale8"
    assert ranges.name == "RangeImage" and ranges.count == 6
    assert ranges.rate_hz == pytest.approx(6.0, rel=0.05)


def test_format_utc() -> None:
    assert format_utc(0) == "1970-01-01T00:00:00.000000000Z"
    assert format_utc(None) is None


def _tf_log(path: Path, fmt: str, **writer_options: bool) -> Path:
    """/tf at 20 Hz (odom -> base_link) and /tf_static (base_link -> sonar_link)."""
    from uscenes_tools.records import Transform
    from uscenes_tools.rosio import LogWriter

    from .conftest import T0

    identity = (np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    with LogWriter(path, fmt, **writer_options) as writer:  # type: ignore[arg-type]
        writer.write_tf("/tf_static", [Transform(0, "base_link", "sonar_link", *identity)], T0)
        for k in range(11):
            stamp = T0 + k * 50_000_000
            writer.write_tf("/tf", [Transform(stamp, "odom", "base_link", *identity)], stamp)
    return path


@pytest.mark.parametrize("fmt", ["bag", "mcap"])
def test_inspect_prints_the_tf_tree(tmp_path: Path, fmt: str) -> None:
    path = _tf_log(log_path(tmp_path, fmt), fmt, leading_slash=True)
    summary = inspect_log(path)
    links = {(link.parent, link.child): link for link in summary.tf_tree}
    assert set(links) == {("odom", "base_link"), ("base_link", "sonar_link")}  # tf2 ids
    dynamic, static = links["odom", "base_link"], links["base_link", "sonar_link"]
    assert not dynamic.static and dynamic.rate_hz == pytest.approx(20.0) and dynamic.count == 11
    assert static.static and static.rate_hz is None and static.topic == "/tf_static"
    assert dynamic.published_as == "/odom->/base_link"
    table = format_table(summary).splitlines()
    tree = table[table.index("TF tree (tf2 frame ids):"):]
    assert tree[1].startswith("  odom -> base_link  dynamic 20.00 Hz (/tf, 11")
    assert tree[2].startswith("    base_link -> sonar_link  static (/tf_static, 1")  # child indented
    assert summary.frames == ("base_link", "odom", "sonar_link")
    assert json.loads(json.dumps(summary.to_dict()))["tf_tree"][0]["parent"] == "base_link"


def test_inspect_pipeline_lists_what_the_log_lacks(tmp_path: Path) -> None:
    from uscenes_tools.records import Transform

    rig = make_rig_log(3)
    rig.static.append(Transform(0, "base_link", "camera_optical_frame", np.zeros(3),
                                np.array([0.0, 0.0, 0.0, 1.0])))
    path = write_rig_log(tmp_path / "x.mcap", "mcap", rig)
    definition = tmp_path / "rig.toml"
    definition.write_text('[topics]\npose = "/odom"\n[frames]\nsonar = "/sonar_frame"\n')
    runner = CliRunner()
    result = runner.invoke(cli, ["inspect", str(path), "--pipeline", str(definition)])
    assert result.exit_code == 1, result.output
    lines = result.output.splitlines()
    assert f"pipeline {definition}: 2 topic(s)/frame(s) the log lacks:" in lines
    assert ("  topics.pose = '/odom': not in the log; set topics.pose (nearest in the log: "
            "/odometry (nav_msgs/msg/Odometry))") in lines
    assert ("  frames.sonar = 'sonar_frame': not in the log (frames: base_link, camera_optical_frame, "
            "odom, sonar_link); set frames.sonar (nearest in the log: sonar_link)") in lines
    ok = runner.invoke(cli, ["inspect", str(path), "--pipeline", "uscenes"])
    assert ok.exit_code == 0 and "every topic and frame it names is in the log" in ok.output
    as_json = runner.invoke(cli, ["inspect", "--json", str(path), "--pipeline", "uscenes",
                                  "--set", "frames.camera=cam"])
    check = json.loads(as_json.output)["pipeline_check"]
    assert as_json.exit_code == 1 and not check["ok"]
    assert [m["key"] for m in check["mismatches"]] == ["frames.camera"]


def test_inspect_pipeline_unconnected_frames(tmp_path: Path) -> None:
    rig = make_rig_log(3)
    rig.static.clear()  # an empty /tf_static: the frames are named in headers, nothing joins them
    path = write_rig_log(tmp_path / "x.mcap", "mcap", rig)
    mismatches = check_pipeline(inspect_log(path), load_pipeline("uscenes"))
    assert [(m.key, m.problem) for m in mismatches] == [
        ("frames.sonar", "no static TF path base_link -> sonar_link"),
        ("frames.camera", "no static TF path base_link -> camera_optical_frame")]
