"""QA end to end on a simulated session: synth -> build-targets -> qa / render / export-mcap.

The simulator injects dropped and duplicated messages on every stream and a 1.5 s sonar clock
offset, and keeps the truth. QA must find them; qa.json must agree with numbers recomputed
here from the MCAP with the ``mcap`` reader alone; the report must render in headless
Chromium without a broken image; the exported MCAP must read back with the shard's grids.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from uscenes_tools.build import build_session
from uscenes_tools.cli import cli
from uscenes_tools.config import load_pipeline
from uscenes_tools.qa.browser import check_page
from uscenes_tools.qa.export import (
    TOPIC_GRID,
    TOPIC_IMAGE,
    TOPIC_POINTS,
    export_scene,
    grid_from_occupancy,
)
from uscenes_tools.qa.report import run_qa
from uscenes_tools.sim.params import SynthParams
from uscenes_tools.sim.synth import synthesize
from uscenes_tools.sim.truth import load_truth
from uscenes_tools.store import TargetsReader

SONAR_OFFSET_S = 1.5
QA_OVERRIDES = ["qa.gallery_frames=2", "qa.oracle_frames=3"]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    root = tmp_path_factory.mktemp("qa_sim")
    params = SynthParams(sessions=(4,), scenes_per_session=1, seconds=3.0, width=320, height=180,
                         sonar_clock_offset_s=SONAR_OFFSET_S)
    synthesize(root / "raw", params, progress=False)
    build_session(4, root / "raw", root / "targets", load_pipeline())
    session_dir = root / "targets" / "session_04"
    result = run_qa(session_dir, overrides=QA_OVERRIDES)
    return root, session_dir, result, json.loads(result.json_path.read_text())


def _read(path: Path, topics: list[str] | None = None):
    """(channel topic, message record, decoded message) of an MCAP, in log order."""
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        yield from ((c.topic, m, msg) for _s, c, m, msg in reader.iter_decoded_messages(topics=topics))


def _header_ns(msg) -> int:
    header = msg.header if hasattr(msg, "header") else msg.transforms[0].header
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_injected_faults_are_found(simulated):
    root, _session, _result, doc = simulated
    truth = load_truth(root / "raw" / "session_04" / "scene_000.truth.npz")
    faults = doc["simulation"]["faults"]
    assert faults and all(f["found_ok"] for f in faults), [f for f in faults if not f["found_ok"]]
    injected_dups = {f["topic"]: f["injected"] for f in faults if f["fault"] == "duplicate_messages"}
    assert injected_dups["/sonar_node/point_cloud"] == truth.stream("sonar").duplicated.size
    assert sum(injected_dups.values()) > 0  # the simulator did inject some
    clock = next(f for f in faults if f["fault"] == "clock_offset_ms")
    assert clock["injected"] == pytest.approx(1000 * SONAR_OFFSET_S)
    assert abs(clock["found"] - clock["injected"]) <= 60
    assert any(f["kind"] == "clock_offset" for f in doc["flags"])
    agreement = doc["simulation"]["agreement"][0]
    assert agreement["frames"] == 3 and agreement["occupied_precision"] > 0.8


def test_qa_json_matches_the_log_read_independently(simulated):
    root, _session, _result, doc = simulated
    log = root / "raw" / "session_04" / "scene_000.mcap"
    stamps: dict[str, list[int]] = {}
    log_times: dict[str, list[int]] = {}
    for topic, message, msg in _read(log):
        stamps.setdefault(topic, []).append(_header_ns(msg))
        log_times.setdefault(topic, []).append(message.log_time)
    (inputs,) = doc["inputs"]
    by_topic = {t["topic"]: t for t in inputs["topics"]}
    assert set(by_topic) == set(stamps)
    for topic, values in stamps.items():
        s = np.array(values)
        assert by_topic[topic]["count"] == s.size
        assert by_topic[topic]["duplicates"] == s.size - np.unique(s).size
        assert by_topic[topic]["start_ns"] == s.min()
    sonar = "/sonar_node/point_cloud"
    latency = np.array(log_times[sonar]) - np.array(stamps[sonar])
    clock = next(c for c in doc["clocks"] if c["topic"] == sonar)
    assert clock["latency"]["quantiles"]["q50"] == pytest.approx(np.median(latency))


def test_qa_json_matches_the_index(simulated):
    _root, session_dir, _result, doc = simulated
    reader = TargetsReader(session_dir)
    index = reader.index_all.to_pydict()
    written = [i for i, row in enumerate(index["row"]) if row >= 0]
    assert doc["drops"]["frames"] == len(index["row"]) and doc["drops"]["written"] == len(written)
    residual = np.array([index["sonar_residual_ns"][i] for i in written], dtype=np.float64)
    assert doc["alignment"]["sonar_residual_ns"]["quantiles"]["q50"] == pytest.approx(np.median(residual))
    grids = np.stack([reader.targets(i)[0] for i in range(len(reader))])
    inside = grids[:, reader.sector]
    assert doc["targets"]["recomputed"]["occupied"] == pytest.approx(np.mean(inside == 2))
    assert doc["invariants"]["ok"] and doc["verdict"] in ("pass", "warn")


def test_report_renders_in_chromium(simulated, chromium, tmp_path):
    _root, _session, result, doc = simulated
    seen = check_page(result.html_path, chromium=chromium)
    assert seen.title == "USCenes QA — session 04"
    assert seen.broken_images == ()
    assert seen.num_images == 6 + len(doc["gallery"])  # clocks, alignment, accumulation, drops, fractions, heatmaps
    assert seen.height_px > 3000
    shot = tmp_path / "report.png"
    shot.write_bytes(seen.screenshot_png)
    assert shot.read_bytes().startswith(b"\x89PNG") and shot.stat().st_size > 50_000


def test_exported_mcap_reads_back_with_the_shard_grids(simulated):
    root, session_dir, _result, _doc = simulated
    out = root / "scene_000.targets.mcap"
    summary = export_scene(session_dir, "scene_000", out)
    reader = TargetsReader(session_dir)
    assert summary.frames == len(reader)
    grids = [(m, msg) for _t, m, msg in _read(out, [TOPIC_GRID])]
    assert len(grids) == len(reader)
    log_times = reader.index.column("log_time_ns").to_numpy()
    for k, (message, msg) in enumerate(grids):
        assert _header_ns(msg) == reader.stamp_ns[k]
        assert message.log_time == log_times[k]  # on the original timeline
        values = np.asarray(msg.data, dtype=np.int8)
        assert np.array_equal(grid_from_occupancy(values, msg.info.width, msg.info.height), reader.targets(k)[0])
    images = [msg for _t, _m, msg in _read(out, [TOPIC_IMAGE])]
    assert bytes(images[0].data) == reader.rgb(0)[0]
    clouds = [msg for _t, _m, msg in _read(out, [TOPIC_POINTS])]
    assert clouds[0].width == reader.index.column("points_after")[0].as_py()
    frames = {tf.child_frame_id for _t, _m, msg in _read(out, ["/tf_static"]) for tf in msg.transforms}
    assert {"sonar_link", "uscenes_ref", "camera_optical_frame"} <= frames


def test_cli_qa_and_render(simulated, tmp_path):
    root, _session, _result, _doc = simulated
    runner = CliRunner()
    qa = runner.invoke(cli, ["qa", "--session", "4", "--out", str(root / "targets"),
                             "--set", "qa.gallery_frames=0", "--set", "qa.oracle_frames=1"])
    assert qa.exit_code == 0, qa.output
    assert "report: " in qa.output and "report.html" in qa.output
    png = tmp_path / "frame.png"
    render = runner.invoke(cli, ["render", "--session", "4", "--scene", "scene_000", "--frame", "5",
                                 "--targets-root", str(root / "targets"), "--out", str(png)])
    assert render.exit_code == 0, render.output
    assert png.read_bytes().startswith(b"\x89PNG")
    missing = runner.invoke(cli, ["render", "--session", "4", "--scene", "scene_000", "--frame", "9999",
                                  "--targets-root", str(root / "targets")])
    assert missing.exit_code != 0 and "not 9999" in str(missing.exception or missing.output)
