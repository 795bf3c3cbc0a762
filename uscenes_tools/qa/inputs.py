"""What QA reads from the raw logs: per-topic header stamps and log times, one scene at a time.

QA reads every message's header stamp itself (``open_log(...).messages()``) instead of using
the pipeline's ``LogStreams``, which are sorted and de-duplicated: QA must see the log as it
is (arrival order, repeated stamps) to count what the pipeline had to repair. The logs are
found through the build's provenance (``attrs.provenance.inputs``), so QA reads exactly the
files the targets were built from, and checks that they did not change since.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FormatError, LogReadError
from ..files import scene_name, sha256_of
from ..rosio import open_log
from ..rosio.source import shortfalls
from .findings import FileInputs, topic_timing

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class TopicSamples:
    """Header stamps and log times of one topic's messages, in log (arrival) order."""

    topic: str
    msgtype: str
    stamps_ns: np.ndarray  # (N,) int64 header stamps (log time for messages without one)
    log_times_ns: np.ndarray  # (N,) int64


@dataclass(frozen=True)
class SceneLog:
    """One raw log of the session, as the build's provenance records it."""

    scene: str
    path: Path
    size: int  # bytes at build time
    sha256: str  # of the file at build time ("" for a rosbag2 directory's combined digest)


def message_stamp_ns(msg: Any, log_time_ns: int) -> int:
    """Header stamp of a ROS message (the first transform's for TFMessage), else the log time."""
    header = getattr(msg, "header", None)
    if header is None:
        transforms = getattr(msg, "transforms", None)
        header = getattr(transforms[0], "header", None) if transforms else None
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return int(log_time_ns)
    if hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)  # protobuf (native .sonar)


def read_topic_samples(path: Path) -> tuple[dict[str, TopicSamples], list[str]]:
    """Every topic's stamps and log times, and the reader's problems: skipped messages, and
    every topic that read another number of messages than its container holds."""
    stamps: dict[str, list[int]] = {}
    log_times: dict[str, list[int]] = {}
    types: dict[str, str] = {}
    with open_log(path) as source:
        topics = source.topics()
        for name, info in topics.items():
            types[name] = info.msgtype
            stamps[name], log_times[name] = [], []
        for m in source.messages():
            stamps[m.topic].append(message_stamp_ns(m.msg, m.log_time_ns))
            log_times[m.topic].append(m.log_time_ns)
        problems = [*source.problems, *(s.line() for s in shortfalls(source, topics, topics))]
    samples = {name: TopicSamples(name, types[name], np.asarray(stamps[name], dtype=np.int64),
                                  np.asarray(log_times[name], dtype=np.int64)) for name in types}
    return samples, problems


def file_inputs(scene_log: SceneLog, samples: dict[str, TopicSamples], problems: list[str],
                gap_factor: float) -> FileInputs:
    """Timing of every topic of one log (``FileInputs``)."""
    topics = tuple(topic_timing(s.topic, s.msgtype, s.stamps_ns, gap_factor)
                   for s in sorted(samples.values(), key=lambda s: s.topic))
    return FileInputs(scene_log.scene, str(scene_log.path), _size(scene_log.path), topics,
                      tuple(problems))


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def scene_logs(attrs: dict[str, Any], raw_session_dir: Path | None) -> list[SceneLog]:
    """The logs of ``attrs["scenes"]``, from the provenance; ``raw_session_dir`` relocates them.

    Raises ``FormatError`` when a scene has no input in the provenance, and ``LogReadError``
    when its log is not where the provenance (or ``raw_session_dir``) says.
    """
    inputs = attrs["provenance"]["inputs"]
    located = [_located(Path(item["path"]), raw_session_dir) for item in inputs]
    by_scene = {scene_name(path): (path, item) for path, item in zip(located, inputs, strict=True)}
    logs = []
    for scene in attrs["scenes"]:
        if scene not in by_scene:
            raise FormatError(f"targets provenance lists no input for scene {scene!r} "
                              f"(inputs: {', '.join(sorted(by_scene)) or 'none'})")
        path, item = by_scene[scene]
        if not path.exists():
            raise LogReadError(f"raw log of scene {scene!r} not found at {path}; pass --raw-root "
                               "with the directory that holds session_NN/ of the raw logs")
        logs.append(SceneLog(scene, path, int(item["size"]), str(item["sha256"])))
    return logs


def _located(recorded: Path, raw_session_dir: Path | None) -> Path:
    """Where a recorded input is now: in ``raw_session_dir`` when given, else where it was."""
    return raw_session_dir / recorded.name if raw_session_dir is not None else recorded


def changed_since_build(scene_log: SceneLog) -> str:
    """A problem line when the log's size or sha256 differs from the build's, else ``""``."""
    path = scene_log.path
    size = _size(path)
    if size != scene_log.size:
        return f"{path}: {size} bytes now, {scene_log.size} when the targets were built"
    if scene_log.sha256 and log_sha256(path) != scene_log.sha256:
        return f"{path}: sha256 differs from the one recorded when the targets were built"
    return ""


def log_sha256(path: Path) -> str:
    """sha256 of a log, a rosbag2 directory's hashed the way the build does it."""
    return sha256_of(path)
