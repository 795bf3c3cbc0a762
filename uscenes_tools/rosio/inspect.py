"""``uscenes-tools inspect <log>``: what is in a raw log, per topic.

``inspect_log(path)`` reads every message once and summarises each topic: message type,
count, rate (Hz, from log times), time range, frame ids and the median of header stamp minus
log time ("latency": how late the recorder got the message; a large or negative value is a
clock offset). The command prints it as a table or, with ``--json``, as JSON.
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

from .reader import open_log
from .source import RawMessage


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


@dataclass(frozen=True)
class LogSummary:
    path: str
    kind: str
    message_count: int
    start_ns: int | None
    end_ns: int | None
    topics: list[TopicSummary]
    problems: list[str] = field(default_factory=list)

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

    def add(self, message: RawMessage) -> None:
        self.log_times.append(message.log_time_ns)
        for frame_id, stamp in _headers(message.msg):
            self.frame_ids.setdefault(frame_id)
            if stamp != 0:  # 0 = "not stamped" (static transforms), not a clock reading
                self.latencies.append(message.log_time_ns - stamp)

    def summary(self, name: str, msgtype: str) -> TopicSummary:
        times = self.log_times
        span = (times[-1] - times[0]) if len(times) > 1 else 0
        rate = (len(times) - 1) / (span / 1e9) if span > 0 else None
        latency = float(np.median(self.latencies)) / 1e6 if self.latencies else None
        return TopicSummary(name, msgtype, len(times), rate, times[0] if times else None,
                            times[-1] if times else None, tuple(self.frame_ids), latency)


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


def inspect_log(path: Path) -> LogSummary:
    """Per-topic summary of the log at ``path`` (any format ``open_log`` reads)."""
    with open_log(path) as source:
        topics = source.topics()
        stats = {name: _TopicStats() for name in topics}
        for message in source.messages():
            stats.setdefault(message.topic, _TopicStats()).add(message)
        problems = list(source.problems)
        kind = source.kind
    summaries = [stats[name].summary(name, topics[name].msgtype if name in topics else "")
                 for name in sorted(stats)]
    firsts = [s.first_log_time_ns for s in summaries if s.first_log_time_ns is not None]
    lasts = [s.last_log_time_ns for s in summaries if s.last_log_time_ns is not None]
    return LogSummary(str(path), kind, sum(s.count for s in summaries),
                      min(firsts) if firsts else None, max(lasts) if lasts else None,
                      summaries, problems)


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
    rows = [("topic", "type", "count", "Hz", "latency ms", "frame ids")]
    for t in summary.topics:
        rows.append((t.name, t.msgtype, str(t.count),
                     "-" if t.rate_hz is None else f"{t.rate_hz:.2f}",
                     "-" if t.latency_median_ms is None else f"{t.latency_median_ms:.1f}",
                     ", ".join(f or "''" for f in t.frame_ids) or "-"))
    widths = [max(len(row[i]) for row in rows) for i in range(5)]
    for row in rows:
        lines.append("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=False))
                     + "  " + row[5])
    lines.extend(f"problem: {p}" for p in summary.problems)
    return "\n".join(lines)


@click.command("inspect")
@click.argument("log", type=click.Path(exists=True, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
def inspect_command(log: Path, as_json: bool) -> None:
    """Topics, message types, counts, rates, time range (UTC), frame ids and header latency
    of LOG (.mcap, rosbag2 directory, ROS 1 .bag or native .sonar)."""
    summary = inspect_log(log)
    if as_json:
        click.echo(json.dumps(summary.to_dict(), indent=2))
    else:
        click.echo(format_table(summary))
