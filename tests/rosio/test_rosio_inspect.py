"""``uscenes-tools inspect``: per-topic counts, rates, frames and latency, text and JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from uscenes_tools.cli import cli
from uscenes_tools.rosio.inspect import format_utc, inspect_log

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
