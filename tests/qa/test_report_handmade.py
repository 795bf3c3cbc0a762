"""``run_qa`` on a hand-made session: every number in qa.json is known from how it was made,
and the raw-log numbers are recomputed here straight from the MCAP with the ``mcap`` reader."""

from __future__ import annotations

import json
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from uscenes_tools.qa.render import render_one
from uscenes_tools.qa.report import run_qa

from .handmade import MS, POSE_JUMP_AT_NS, POSE_JUMP_NS, SCENE, make_handmade


@pytest.fixture(scope="module")
def handmade(tmp_path_factory):
    made = make_handmade(tmp_path_factory.mktemp("handmade"))
    result = run_qa(made.session_dir, made.raw_dir, overrides=["qa.gallery_frames=0"])
    return made, result, json.loads(result.json_path.read_text())


def _mcap_stamps(path, topic):
    """Header stamps and log times of one topic, read independently of uscenes_tools."""
    stamps, logs = [], []
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, _c, message, msg in reader.iter_decoded_messages(topics=[topic], log_time_order=False):
            header = msg.header if hasattr(msg, "header") else msg.transforms[0].header
            stamps.append(header.stamp.sec * 10**9 + header.stamp.nanosec)
            logs.append(message.log_time)
    return np.array(stamps, np.int64), np.array(logs, np.int64)


def _topic(doc, topic):
    (f,) = doc["inputs"]
    return next(t for t in f["topics"] if t["topic"] == topic)


def test_inputs_match_the_log(handmade):
    made, _result, doc = handmade
    log = made.raw_dir / f"{SCENE}.mcap"
    for topic in (made.cfg.topics.image, made.cfg.topics.sonar, made.cfg.topics.pose):
        stamps, _ = _mcap_stamps(log, topic)
        t = _topic(doc, topic)
        assert t["count"] == stamps.size
        assert t["duplicates"] == stamps.size - np.unique(stamps).size
        assert t["start_ns"] == stamps.min() and t["stop_ns"] == stamps.max() + 1
    camera = _topic(doc, made.cfg.topics.image)
    assert camera["duplicates"] == made.camera_duplicates
    assert [g["missing"] for g in camera["gaps"]] == [made.camera_gap_missing]
    pose = _topic(doc, made.cfg.topics.pose)
    assert sum(g["missing"] for g in pose["gaps"]) == made.pose_gap_missing
    assert _topic(doc, made.cfg.topics.sonar)["gaps"] == []


def test_clock_offset_found_with_its_size(handmade):
    made, _result, doc = handmade
    stamps, logs = _mcap_stamps(made.raw_dir / f"{SCENE}.mcap", made.cfg.topics.sonar)
    sonar = next(c for c in doc["clocks"] if c["topic"] == made.cfg.topics.sonar)
    assert sonar["corrected"] and sonar["offset_ns"] == made.sonar_offset_ns
    assert sonar["latency"]["quantiles"]["q50"] == pytest.approx(np.median(logs - stamps))
    camera = next(c for c in doc["clocks"] if c["topic"] == made.cfg.topics.image)
    assert not camera["corrected"] and camera["jumps"] == []
    flags = [f for f in doc["flags"] if f["kind"] == "clock_offset"]
    assert [f["message"].split(":")[0] for f in flags] == [made.cfg.topics.sonar]
    assert not any(f["kind"] == "clock_correction_mismatch" for f in doc["flags"])


def test_a_build_that_did_not_correct_the_clock_fails(tmp_path):
    made = make_handmade(tmp_path)
    index = made.session_dir / "frames.parquet"
    table = pq.read_table(index)
    table = table.set_column(table.schema.get_field_index("flags"), "flags",
                             pa.array([[] for _ in range(table.num_rows)], pa.list_(pa.string())))
    pq.write_table(table, index)
    doc = json.loads(run_qa(made.session_dir, made.raw_dir, overrides=["qa.gallery_frames=0"]).json_path.read_text())
    (flag,) = [f for f in doc["flags"] if f["kind"] == "clock_correction_mismatch"]
    assert flag["severity"] == "fail" and made.cfg.topics.sonar in flag["message"]
    assert doc["verdict"] == "fail"


def test_clock_jump_found_where_it_happened_with_the_frames_around_it(handmade):
    made, _result, doc = handmade
    pose = next(c for c in doc["clocks"] if c["topic"] == made.cfg.topics.pose)
    assert not pose["corrected"]  # the median latency is still the normal one
    (jump,) = pose["jumps"]
    assert jump["stamp_ns"] == POSE_JUMP_AT_NS and jump["step_ns"] == POSE_JUMP_NS
    (flag,) = [f for f in doc["flags"] if f["kind"] == "clock_jump"]
    window = made.cfg.time.window_before_ms * MS, made.cfg.time.window_after_ms * MS
    expected = [i for i, t in enumerate(made.image_stamps)
                if t - window[0] <= POSE_JUMP_AT_NS < t + window[1]]
    assert [f["frame"] for f in flag["frames"]] == expected


def test_render_of_a_dropped_frame_shows_its_image_without_target(handmade):
    made, _result, _doc = handmade
    png = render_one(made.session_dir, SCENE, 5, made.raw_dir)  # row 5 was dropped in the index
    assert png.startswith(b"\x89PNG") and len(png) > 10_000


def test_drops_alignment_and_accumulation_match_the_index(handmade):
    made, _result, doc = handmade
    written = [r for r in made.rows if r.row >= 0]
    assert doc["drops"]["by_reason"] == {"no_sonar_in_tolerance": 3, "too_few_points": 2}
    assert doc["drops"]["written"] == len(written) == 52
    residual = np.array([r.sonar_residual_ns for r in written])
    assert doc["alignment"]["sonar_residual_ns"]["quantiles"]["q50"] == pytest.approx(np.median(residual))
    assert doc["alignment"]["pose_gap_ns"]["quantiles"]["q100"] == 200 * MS
    assert doc["accumulation"]["frames_below_warn"] == 4
    # 8 scans nearest to the frame, 5 Hz: 7 periods, fewer where the window runs off the log.
    assert doc["accumulation"]["used_span_ns"]["quantiles"]["q50"] == 1400 * MS
    assert doc["accumulation"]["used_span_ns"]["quantiles"]["q100"] == 1400 * MS
    few = next(f for f in doc["flags"] if f["kind"] == "too_few_points")
    assert [f["frame"] for f in few["frames"]] == [10, 11, 12, 13]
    gap = next(f for f in doc["flags"] if f["kind"] == "pose_gap")
    assert [f["frame"] for f in gap["frames"]] == [40, 41, 42]


def test_targets_fractions_recomputed_from_the_grids(handmade):
    made, _result, doc = handmade
    inside = made.grids[:, made.sector]
    assert doc["targets"]["recomputed"]["occupied"] == pytest.approx(np.mean(inside == 2))
    assert doc["targets"]["session"]["unknown"] == pytest.approx(np.mean(inside == 0), abs=1e-6)
    assert doc["targets"]["visible_fraction"] == pytest.approx(made.visible[:, made.sector].mean())


def test_verdicts_and_html_links(handmade):
    _made, result, doc = handmade
    verdicts = {c["name"]: c["verdict"] for c in doc["checks"]}
    assert verdicts["inputs"] == "warn"  # the camera gap and duplicate, the pose gap
    assert verdicts["clocks"] == "warn"  # the sonar offset
    assert verdicts["accumulation"] == "warn"
    assert verdicts["simulator truth"] == "info"
    assert doc["verdict"] == "warn" and doc["format"] == "uscenes-qa"
    html = result.html_path.read_text()
    ids = set(re.findall(r'id="([^"]+)"', html))
    links = set(re.findall(r'href="#([^"]+)"', html))
    assert links <= ids, f"dangling links: {sorted(links - ids)}"
    assert "frame-scene_000-10" in ids and "frame-scene_000-40" in ids
