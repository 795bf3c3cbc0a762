"""The real Water Linked recording (ship_short.sonar) through open_log / read_streams."""

from __future__ import annotations

import numpy as np
from wlsonar import range_image_to_xyz

from uscenes_tools.config import load_pipeline
from uscenes_tools.rosio import open_log, read_streams
from uscenes_tools.rosio.sonar_source import RANGE_IMAGE, range_image_points

from .conftest import REAL_DATA

SONAR_FILE = REAL_DATA / "ship_short.sonar"


def test_read_streams_of_the_real_recording() -> None:
    streams = read_streams(SONAR_FILE, load_pipeline("wlsonar_native"))
    counts = [scan.num_points for scan in streams.scans]
    assert len(counts) == 6 and min(counts) == 10_037 and max(counts) == 10_976
    assert streams.images == [] and streams.poses == [] and streams.camera_info is None
    assert streams.topic_counts == {"BitmapImageGreyscale8": 6, "RangeImage": 6}
    assert streams.problems == []
    stamps = np.array([scan.stamp_ns for scan in streams.scans])
    assert stamps[0] == 1_716_815_835_840_639_990
    assert np.all(np.abs(np.diff(stamps) - 166_666_667) < 20_000_000)  # ~6 Hz
    for scan in streams.scans:
        assert scan.frame_id == "sonar_link" and scan.beams_total == 256 * 64
        assert scan.points.dtype == np.float32 and np.isfinite(scan.points).all()
        assert scan.intensity is not None and scan.intensity.shape == (scan.num_points,)
        ranges = np.linalg.norm(scan.points, axis=1)
        assert 0 < ranges.min() and ranges.max() < 15.5  # range setting 15 m
    (static,) = streams.static_transforms  # from the pipeline definition (roll 180 deg)
    np.testing.assert_allclose(np.abs(static.rotation), [1, 0, 0, 0], atol=1e-12)


def test_vectorised_points_equal_wlsonar() -> None:
    with open_log(SONAR_FILE) as source:
        images = [m.msg for m in source.messages([RANGE_IMAGE])]
    for image in images[:2]:
        points, index = range_image_points(image)
        reference = range_image_to_xyz(image)
        expected = np.array([reference[i] for i in index], dtype=np.float32)
        assert all(reference[i] is None for i in set(range(len(reference))) - set(index))
        np.testing.assert_allclose(points, expected, rtol=0, atol=1e-6)


def test_topics_of_the_native_file() -> None:
    with open_log(SONAR_FILE) as source:
        topics = source.topics()
    assert source.kind == "sonar"
    assert topics[RANGE_IMAGE].msgtype == "waterlinked.sonar.protocol.RangeImage"
    assert topics[RANGE_IMAGE].count == 6
