"""``uscenes-tools inspect <log>``: what is in a raw log, per topic, and its TF tree.

``inspect_log(path)`` reads every message once and summarises each topic: message type,
count, rate (Hz, from log times), time range, frame ids (as published) and the median of
header stamp minus log time ("latency": how late the recorder got the message; a large or
negative value is a clock offset). It also gives the TF tree as tf2 sees it: every
``parent -> child`` link with tf2 frame ids (leading ``/`` stripped), static (``*_static``
topics) or dynamic, and its rate. The command prints it as a table or, with ``--json``, as
JSON.

``check_pipeline(summary, cfg)`` (``inspect LOG --pipeline P``) lists every topic and frame the
definition names that the log lacks (or has with another message type), each with the
nearest names the log has; the command exits non-zero when there is any.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import click
import numpy as np

from ..config import PipelineConfig, load_pipeline
from ..names import listed, nearest_names, set_key, topic_suggestions
from ..records import tf2_frame_id
from .reader import POSE_TYPES, TFMESSAGE, open_log
from .source import DEFAULT_OPTIONS, RawMessage, ReaderOptions, reader_options, shortfalls
from .transforms import tf_cycle


@dataclass(frozen=True)
class TopicSummary:
    name: str
    msgtype: str
    count: int
    rate_hz: float | None  # None with fewer than 2 messages
    first_log_time_ns: int | None
    last_log_time_ns: int | None
    frame_ids: tuple[str, ...]  # header frame ids; "parent->child" for TF messages
    latency_median_ms: float | None  # median(log time - header stamp); None without stamps
    container_count: int | None = None  # what the container's index says (count: decoded)


@dataclass(frozen=True)
class TfLink:
    """One edge of the log's TF tree, in tf2 frame ids."""

    parent: str
    child: str
    static: bool  # published on a *_static topic (latched, valid for all time)
    topic: str
    count: int  # transforms of this link
    rate_hz: float | None  # from log times; None for static links and single samples
    published_as: str = ""  # "parent->child" as in the log, when tf2 reads it differently


@dataclass(frozen=True)
class LogSummary:
    path: str
    kind: str
    message_count: int
    start_ns: int | None
    end_ns: int | None
    topics: list[TopicSummary]
    problems: list[str] = field(default_factory=list)
    tf_tree: list[TfLink] = field(default_factory=list)
    frames: tuple[str, ...] = ()  # every frame named in TF and headers, tf2 ids, sorted
    tf_cycle: tuple[str, ...] = ()  # the frames of a cycle in the TF tree, closed; () if none

    def cycle_error(self) -> str:
        """The error a TF cycle is (build-targets refuses such a log), or "" without one."""
        if not self.tf_cycle:
            return ""
        return (f"{self.path}: the TF tree has a cycle {' -> '.join(self.tf_cycle)}; tf2 needs "
                "a tree: remove one of these transforms")

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["start_utc"] = format_utc(self.start_ns)
        data["end_utc"] = format_utc(self.end_ns)
        data["duration_s"] = (None if self.start_ns is None or self.end_ns is None
                              else (self.end_ns - self.start_ns) / 1e9)
        return data


class _TopicStats:
    """Accumulates log times, header stamps and frame ids of one topic."""

    def __init__(self) -> None:
        self.log_times: list[int] = []
        self.latencies: list[int] = []
        self.frame_ids: dict[str, None] = {}  # ordered set
        self.child_frames: set[str] = set()  # Odometry's child_frame_id

    def add(self, message: RawMessage) -> None:
        self.log_times.append(message.log_time_ns)
        for frame_id, stamp in _headers(message.msg):
            self.frame_ids.setdefault(frame_id)
            if stamp != 0:  # 0 = "not stamped" (static transforms), not a clock reading
                self.latencies.append(message.log_time_ns - stamp)
        child = getattr(message.msg, "child_frame_id", None)
        if isinstance(child, str) and not hasattr(message.msg, "transforms"):
            self.child_frames.add(child)

    def summary(self, name: str, msgtype: str, container_count: int | None,
                undecoded_log_times: list[int] | None = None) -> TopicSummary:
        """``count`` is the decoded messages; rate and time range count every message."""
        times = sorted([*self.log_times, *(undecoded_log_times or ())])
        span = (times[-1] - times[0]) if len(times) > 1 else 0
        rate = (len(times) - 1) / (span / 1e9) if span > 0 else None
        latency = float(np.median(self.latencies)) / 1e6 if self.latencies else None
        return TopicSummary(name, msgtype, len(self.log_times), rate, times[0] if times else None,
                            times[-1] if times else None, tuple(self.frame_ids), latency,
                            container_count)


def _headers(msg: Any) -> Iterator[tuple[str, int]]:
    """(frame id, stamp ns) of a message's header(s): ROS headers, TF lists, .sonar packets."""
    transforms = getattr(msg, "transforms", None)
    if transforms is not None:
        for stamped in transforms:
            yield (f"{stamped.header.frame_id}->{stamped.child_frame_id}",
                   _stamp_ns(stamped.header.stamp))
        return
    header = getattr(msg, "header", None)
    if header is None:
        return
    if hasattr(header, "frame_id"):
        yield header.frame_id, _stamp_ns(header.stamp)
    elif hasattr(header, "timestamp"):  # Range Image Protocol header (no frame id)
        yield "", int(header.timestamp.seconds) * 1_000_000_000 + int(header.timestamp.nanos)


def _stamp_ns(stamp: Any) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class _TfStats:
    """Log times of every TF link, keyed by (tf2 parent, tf2 child, static, topic)."""

    def __init__(self) -> None:
        self.times: dict[tuple[str, str, bool, str], list[int]] = {}
        self.spelling: dict[tuple[str, str, bool, str], str] = {}

    def add(self, message: RawMessage) -> None:
        static = message.topic.endswith("_static")
        for stamped in message.msg.transforms:
            parent, child = str(stamped.header.frame_id), str(stamped.child_frame_id)
            key = (tf2_frame_id(parent), tf2_frame_id(child), static, message.topic)
            self.times.setdefault(key, []).append(message.log_time_ns)
            if (parent, child) != key[:2]:
                self.spelling.setdefault(key, f"{parent}->{child}")

    def links(self) -> list[TfLink]:
        out = []
        for key, times in self.times.items():
            parent, child, static, topic = key
            span = times[-1] - times[0] if len(times) > 1 else 0
            rate = None if static or span <= 0 else (len(times) - 1) / (span / 1e9)
            out.append(TfLink(parent, child, static, topic, len(times), rate,
                              self.spelling.get(key, "")))
        return sorted(out, key=lambda link: (link.parent, link.child, link.topic))


def inspect_log(path: Path, options: ReaderOptions = DEFAULT_OPTIONS) -> LogSummary:
    """Per-topic summary and TF tree of the log at ``path`` (any format ``open_log`` reads).

    ``count`` is what was decoded; ``container_count`` what the container's index says; a
    topic where they differ gets a problem line naming both and why.
    """
    tf = _TfStats()
    with open_log(path, options) as source:
        topics = source.topics()
        stats = {name: _TopicStats() for name in topics}
        for message in source.messages():
            stats.setdefault(message.topic, _TopicStats()).add(message)
            if message.msgtype == TFMESSAGE:
                tf.add(message)
        problems = [*source.problems, *(s.line() for s in shortfalls(source, topics, topics))]
        kind = source.kind
        undecoded = source.account.undecoded_log_times
    summaries = [stats[name].summary(name, topics[name].msgtype if name in topics else "",
                                     topics[name].count if name in topics else None,
                                     undecoded.get(name))
                 for name in sorted(stats)]
    firsts = [s.first_log_time_ns for s in summaries if s.first_log_time_ns is not None]
    lasts = [s.last_log_time_ns for s in summaries if s.last_log_time_ns is not None]
    links = tf.links()
    cycle = tf_cycle(sorted({(link.parent, link.child) for link in links})) or []
    frames = {f for link in links for f in (link.parent, link.child)}
    frames |= {tf2_frame_id(f) for name, s in stats.items() if topics.get(name) is None
               or topics[name].msgtype != TFMESSAGE for f in (*s.frame_ids, *s.child_frames)}
    return LogSummary(str(path), kind, sum(s.count for s in summaries),
                      min(firsts) if firsts else None, max(lasts) if lasts else None,
                      summaries, problems, links, tuple(sorted(frames - {""})), tuple(cycle))


# -- a pipeline definition against the log ---------------------------------------------------
@dataclass(frozen=True)
class Mismatch:
    """A topic or frame the definition names and the log lacks (or has with another type)."""

    key: str  # the definition key, e.g. "frames.sonar"
    name: str  # its value
    problem: str  # "missing", "wrong type sensor_msgs/msg/Image" or "no TF path ..."
    nearest: tuple[str, ...]  # the log's nearest names
    fix: str  # e.g. "set frames.sonar (nearest in the log: sonar_link)"

    def line(self) -> str:
        return f"{self.key} = {self.name!r}: {self.problem}; {self.fix}"


def check_pipeline(summary: LogSummary, cfg: PipelineConfig) -> list[Mismatch]:
    """Every topic and frame of ``cfg`` that the log of ``summary`` lacks."""
    if summary.kind == "sonar":  # a native .sonar file: no topics or frames to match
        return []
    return [*_check_topics(summary, cfg), *_check_frames(summary, cfg)]


def _check_topics(summary: LogSummary, cfg: PipelineConfig) -> list[Mismatch]:
    t = cfg.topics
    types = {s.name: s.msgtype for s in summary.topics}
    wanted = [("topics.image", t.image, (t.image_type,)),
              ("topics.sonar", t.sonar, ("sensor_msgs/msg/PointCloud2",)),
              ("topics.camera_info", t.camera_info, ("sensor_msgs/msg/CameraInfo",)),
              ("topics.tf_static", t.tf_static, (TFMESSAGE,))]
    wanted.append(("topics.tf", t.tf, (TFMESSAGE,)) if t.pose_type == "tf"
                  else ("topics.pose", t.pose, (t.pose_type,)))
    out = []
    for key, topic, msgtypes in wanted:
        found = types.get(topic)
        if found in msgtypes:
            continue
        nearest = tuple(topic_suggestions(topic, msgtypes[0], types))
        if found is None:
            out.append(Mismatch(key, topic, "not in the log", nearest, set_key(key, nearest)))
            continue
        type_key = {"topics.image": "topics.image_type", "topics.pose": "topics.pose_type"}.get(key)
        fitting = found in (POSE_TYPES if key == "topics.pose" else
                            ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image"))
        fix = f'set {type_key} = "{found}"' if type_key and fitting else set_key(key, nearest)
        out.append(Mismatch(key, topic, f"has type {found}, the definition expects "
                                        f"{' or '.join(msgtypes)}", nearest, fix))
    return out


def _check_frames(summary: LogSummary, cfg: PipelineConfig) -> list[Mismatch]:
    f = cfg.frames
    frames = set(summary.frames)
    defined = {tf2_frame_id(n) for s in cfg.static_transforms for n in (s.parent, s.child)}
    out = []
    for key, frame in (("frames.world", f.world), ("frames.base", f.base),
                       ("frames.sonar", f.sonar), ("frames.camera", f.camera)):
        if frame not in frames | defined:
            nearest = tuple(nearest_names(frame, frames))
            out.append(Mismatch(key, frame, f"not in the log ({listed(summary.frames, 'frames')})",
                                nearest, set_key(key, nearest)))
    missing = {m.name for m in out}
    edges = {(link.parent, link.child) for link in summary.tf_tree if link.static}
    edges |= {(tf2_frame_id(s.parent), tf2_frame_id(s.child)) for s in cfg.static_transforms}
    for key, frame in (("frames.sonar", f.sonar), ("frames.camera", f.camera)):
        if frame not in missing and f.base not in missing and not _connected(edges, f.base, frame):
            out.append(Mismatch(key, frame, f"no static TF path {f.base} -> {frame}", (),
                                f"add {f.base} -> {frame} to {cfg.topics.tf_static} or the "
                                "definition's static_transforms"))
    return out


def _connected(edges: set[tuple[str, str]], start: str, goal: str) -> bool:
    """Whether ``goal`` is reachable from ``start`` over ``edges`` walked either way."""
    seen, todo = {start}, [start]
    while todo:
        frame = todo.pop()
        if frame == goal:
            return True
        for a, b in edges:
            nxt = b if a == frame else a if b == frame else None
            if nxt is not None and nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return False


def format_utc(stamp_ns: int | None) -> str | None:
    """``1716815835840639990`` -> ``'2024-05-27T13:17:15.840639990Z'`` (exact nanoseconds)."""
    if stamp_ns is None:
        return None
    seconds, nanos = divmod(int(stamp_ns), 1_000_000_000)
    moment = datetime.fromtimestamp(seconds, tz=UTC)
    return f"{moment:%Y-%m-%dT%H:%M:%S}.{nanos:09d}Z"


def format_table(summary: LogSummary) -> str:
    """Human-readable report of ``summary``."""
    lines = [f"{summary.path}  ({summary.kind}, {summary.message_count} messages)"]
    if summary.start_ns is not None and summary.end_ns is not None:
        lines.append(f"time  {format_utc(summary.start_ns)} .. {format_utc(summary.end_ns)}  "
                     f"({(summary.end_ns - summary.start_ns) / 1e9:.3f} s)")
    rows = [("topic", "type", "read/index", "Hz", "latency ms", "frame ids")]
    for t in summary.topics:
        counts = str(t.count) if t.container_count is None else f"{t.count}/{t.container_count}"
        rows.append((t.name, t.msgtype, counts,
                     "-" if t.rate_hz is None else f"{t.rate_hz:.2f}",
                     "-" if t.latency_median_ms is None else f"{t.latency_median_ms:.1f}",
                     ", ".join(f or "''" for f in t.frame_ids) or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    for row in rows:
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=False))
                     + "  " + row[5])
    lines.extend(format_tf_tree(summary.tf_tree))
    lines.extend(f"problem: {p}" for p in summary.problems)
    return "\n".join(lines)


def format_tf_tree(links: list[TfLink]) -> list[str]:
    """``TF tree`` lines: each root, then its children indented, with kind and rate."""
    if not links:
        return ["TF tree: none (no TF messages)"]
    children: dict[str, list[TfLink]] = {}
    for link in links:
        children.setdefault(link.parent, []).append(link)
    child_frames = {link.child for link in links}
    roots = sorted({link.parent for link in links} - child_frames) or sorted(children)[:1]
    lines = ["TF tree (tf2 frame ids):"]
    seen: set[str] = set()

    def walk(frame: str, depth: int) -> None:
        for link in children.get(frame, []):
            kind = "static" if link.static else (
                "dynamic" if link.rate_hz is None else f"dynamic {link.rate_hz:.2f} Hz")
            spelled = f", published as {link.published_as}" if link.published_as else ""
            lines.append(f"{'  ' * depth}  {link.parent} -> {link.child}  "
                         f"{kind} ({link.topic}, {link.count}{spelled})")
            if link.child not in seen:  # a cycle or a frame with two parents: list it once
                seen.add(link.child)
                walk(link.child, depth + 1)

    for root in roots:
        walk(root, 0)
    return lines


def format_check(mismatches: list[Mismatch], pipeline: str) -> str:
    if not mismatches:
        return f"pipeline {pipeline}: every topic and frame it names is in the log"
    lines = [f"pipeline {pipeline}: {len(mismatches)} topic(s)/frame(s) the log lacks:"]
    lines.extend(f"  {m.line()}" for m in mismatches)
    return "\n".join(lines)


@click.command("inspect")
@click.argument("log", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@click.option("--pipeline", default=None, metavar="NAME|PATH",
              help="Check this pipeline definition against LOG: list every topic and frame it "
                   "names that LOG lacks, with the nearest names LOG has; exit 1 if any.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a value of --pipeline's definition, e.g. --set frames.sonar=sonar.")
@reader_options
def inspect_command(log: Path, as_json: bool, pipeline: str | None,
                    overrides: tuple[str, ...], reader: ReaderOptions) -> None:
    """Topics, message types, counts, rates, time range (UTC), frame ids, header latency and
    the TF tree of LOG (.mcap, rosbag2 directory, ROS 1 .bag or native .sonar)."""
    if overrides and not pipeline:
        raise click.UsageError("--set overrides a value of --pipeline's definition; give --pipeline")
    cfg = load_pipeline(pipeline, list(overrides)) if pipeline else None
    summary = inspect_log(log, reader)
    mismatches = check_pipeline(summary, cfg) if cfg is not None else []
    if as_json:
        data = summary.to_dict()
        if cfg is not None:
            data["pipeline_check"] = {"pipeline": pipeline, "ok": not mismatches,
                                      "mismatches": [asdict(m) for m in mismatches]}
        click.echo(json.dumps(data, indent=2))
    else:
        click.echo(format_table(summary))
        if pipeline is not None:
            click.echo(format_check(mismatches, pipeline))
    if summary.cycle_error():
        raise click.ClickException(summary.cycle_error())
    if mismatches:
        raise SystemExit(1)
