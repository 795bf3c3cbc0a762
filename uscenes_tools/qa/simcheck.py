"""Simulated sessions: targets against the simulator's oracle, injected faults against QA.

``uscenes-tools synth --out DIR`` writes ``DIR/session_NN/<scene>.mcap`` with
``<scene>.truth.npz`` beside it (and ``DIR/manifest.json``). When every scene of a session has
its truth file, QA compares:

- written targets with the oracle occupancy (``sim.oracle.Oracle``: the scene re-cast from
  the mesh at the true poses with perfect returns), over the polar sector: IoU of occupied
  cells, occupied precision, and the fraction of target-free cells that are truly occupied;
  on ``qa.oracle_frames`` frames per scene spread evenly (the oracle casts every beam of
  every scan of the window, ~0.1 s a frame);
- every fault the simulator injected (``truth.stream(name)``: dropped and duplicated
  messages per stream, the sonar clock offset) with what the report found from the logs on
  its own: the gaps' missing counts, the repeated stamps, the clock correction.

Drops of a stream's first or last messages leave no gap to find; they are not counted as
injected-and-findable. The clock offset is found up to the sonar's transport latency minus
``time.expected_latency_ms`` (tolerance ``CLOCK_TOLERANCE_MS``); an injected offset within
``time.clock_offset_threshold_ms`` is, by design, not corrected, so "found 0" is right for it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..config import PipelineConfig
from ..errors import FormatError
from .findings import (
    MS_PER_NS,
    FaultCheck,
    FileInputs,
    FrameColumns,
    OracleAgreement,
    SimulationFindings,
    TopicClock,
    fault_check,
    oracle_agreement,
)
from .inputs import SceneLog

if TYPE_CHECKING:
    from ..sim.faults import StreamTiming
    from ..sim.truth import SceneTruth
    from ..store import TargetsReader

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
TRUTH_SUFFIX = ".truth.npz"
CLOCK_TOLERANCE_MS = 60.0


def find_manifest(logs: Sequence[SceneLog]) -> Path | None:
    """``manifest.json`` of the synth tree holding these logs (two levels up), or None."""
    if not logs:
        return None
    candidate = logs[0].path.resolve().parent.parent / MANIFEST_NAME
    return candidate if candidate.is_file() else None


def read_manifest(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: not a readable simulator manifest ({exc})") from exc


def truth_path(scene_log: SceneLog) -> Path:
    return scene_log.path.parent / f"{scene_log.scene}{TRUTH_SUFFIX}"


def is_simulated(logs: Sequence[SceneLog]) -> bool:
    """Every scene has its truth file beside its log."""
    return bool(logs) and all(truth_path(s).is_file() for s in logs)


def stream_topics(cfg: PipelineConfig) -> dict[str, str]:
    """Simulator stream name -> topic of the pipeline definition."""
    t = cfg.topics
    return {"image": t.image, "camera_info": t.camera_info, "sonar": t.sonar, "pose": t.pose, "tf": t.tf}


def findable_drops(stream: StreamTiming) -> int:
    """Dropped messages with a recorded message before and after them (a gap shows them)."""
    kept = np.flatnonzero(stream.kept)
    if kept.size < 2:
        return 0
    dropped = stream.dropped
    return int(np.count_nonzero((dropped > kept[0]) & (dropped < kept[-1])))


def fault_checks(scene: str, truth: SceneTruth, inputs: FileInputs, clocks: Sequence[TopicClock],
                 cfg: PipelineConfig) -> list[FaultCheck]:
    """Injected drops, duplicates and sonar clock offset of one scene against QA's findings."""
    timing = {t.topic: t for t in inputs.topics}
    out = []
    for name, topic in stream_topics(cfg).items():
        found = timing.get(topic)
        if found is None:
            continue
        stream = truth.stream(name)
        injected = findable_drops(stream)
        out.append(fault_check(scene, "dropped_messages", topic, injected, found.missing, 1 + 0.1 * injected))
        out.append(fault_check(scene, "duplicate_messages", topic, stream.duplicated.size, found.duplicates, 0))
    out.append(_clock_check(scene, truth, clocks, cfg))
    return out


def _clock_check(scene: str, truth: SceneTruth, clocks: Sequence[TopicClock], cfg: PipelineConfig) -> FaultCheck:
    """Sonar device clock - true time, against minus the shift QA says alignment applies."""
    sonar_stream = truth.stream("sonar")
    injected_ms = float(np.median(sonar_stream.header_ns - sonar_stream.true_ns)) * MS_PER_NS
    sonar = [c for c in clocks if c.scene == scene and c.topic == cfg.topics.sonar]
    found_ms = -sonar[0].offset_ns * MS_PER_NS if sonar else 0.0
    threshold = float(cfg.time.clock_offset_threshold_ms)
    tolerance = CLOCK_TOLERANCE_MS if abs(injected_ms) > threshold + CLOCK_TOLERANCE_MS else threshold
    return fault_check(scene, "clock_offset_ms", cfg.topics.sonar, injected_ms, found_ms, tolerance)


def scene_agreement(scene: str, truth: SceneTruth, reader: TargetsReader, rows: np.ndarray,
                    cfg: PipelineConfig) -> OracleAgreement:
    """Targets of ``rows`` (store rows of one scene) against the oracle at their stamps."""
    from ..sim.oracle import Oracle

    oracle = Oracle(truth)
    grids = np.stack([reader.targets(int(r))[0] for r in rows])
    occupied = np.stack([oracle.bev(int(reader.stamp_ns[r]), cfg).occupied for r in rows])
    return oracle_agreement(scene, grids, occupied, reader.sector)


def sample_rows(reader: TargetsReader, scene: str, count: int) -> np.ndarray:
    """Up to ``count`` store rows of ``scene``, spread evenly."""
    rows = np.flatnonzero(reader.scene_index == reader.scenes.index(scene))
    if rows.size <= count:
        return rows
    return rows[np.linspace(0, rows.size - 1, num=count).round().astype(int)]


def simulation_check(reader: TargetsReader, cols: FrameColumns, inputs: Sequence[FileInputs],
                     clocks: Sequence[TopicClock], logs: Sequence[SceneLog],
                     cfg: PipelineConfig) -> SimulationFindings | None:
    """The simulator comparison of a session, or None when it is not simulated."""
    from ..sim.truth import load_truth

    if not is_simulated(logs):
        return None
    by_scene = {f.scene: f for f in inputs}
    agreement, faults = [], []
    for scene_log in logs:
        truth = load_truth(truth_path(scene_log))
        rows = sample_rows(reader, scene_log.scene, cfg.qa.oracle_frames)
        if rows.size:
            agreement.append(scene_agreement(scene_log.scene, truth, reader, rows, cfg))
        faults += fault_checks(scene_log.scene, truth, by_scene[scene_log.scene], clocks, cfg)
    manifest = find_manifest(logs)
    return SimulationFindings(str(manifest or truth_path(logs[0]).parent), tuple(agreement), tuple(faults))
