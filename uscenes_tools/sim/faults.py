"""Clocks and faults as in the field: sensor schedules, latencies, clock offset, drops, dups.

Each stream has a schedule of *true* acquisition times. Its header stamp is the true time,
except for the sonar, whose header carries its device clock (true time + an optional
offset). The recorder's log time is true time + a latency (3-150 ms; the camera's is the
longest: exposure, readout and JPEG encoding). With faults enabled, 1-3 % of the messages of
each stream are dropped and 0-3 are recorded twice (a re-sent message, a little later). All
of it is kept in ``StreamTiming`` so that QA can be checked against what was injected.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NS = 1_000_000_000
MS = 1_000_000
STREAMS = ("image", "camera_info", "sonar", "pose", "tf")
# The 3D-15 at its 15 m range setting: 166.6 ms between scans, 0.35 ms (1 sigma) of jitter,
# as measured on the real recording (tests/data/real/ship_short.sonar).
SONAR_PERIOD_MS = 166.6
SONAR_PERIOD_JITTER_MS = 0.35
# (base latency range in ms, jitter sigma in ms) per stream.
LATENCY_MS = {"image": ((45.0, 110.0), 8.0), "sonar": ((5.0, 30.0), 3.0),
              "pose": ((3.0, 12.0), 1.5)}
LATENCY_LIMITS_MS = (3.0, 150.0)
DROP_RATE = (0.01, 0.03)
MAX_DUPLICATES = 3


@dataclass(frozen=True)
class StreamTiming:
    """Timing of every *generated* message of one stream (dropped ones included)."""

    true_ns: np.ndarray  # (N,) int64 acquisition time
    header_ns: np.ndarray  # (N,) int64 header stamp
    log_ns: np.ndarray  # (N,) int64 recorder time of the first copy
    dropped: np.ndarray  # (D,) int64 indices never recorded
    duplicated: np.ndarray  # (U,) int64 indices recorded twice
    duplicate_log_ns: np.ndarray  # (U,) int64 log time of the second copy

    @property
    def latency_ns(self) -> np.ndarray:
        return self.log_ns - self.true_ns

    @property
    def kept(self) -> np.ndarray:
        """(N,) bool: recorded at least once."""
        mask = np.ones(self.true_ns.shape[0], dtype=bool)
        mask[self.dropped] = False
        return mask

    def summary(self) -> dict:
        lat = self.latency_ns / MS
        return {"generated": int(self.true_ns.shape[0]), "dropped": int(self.dropped.size),
                "duplicated": int(self.duplicated.size),
                "latency_ms": {"min": round(float(lat.min()), 3) if lat.size else None,
                               "median": round(float(np.median(lat)), 3) if lat.size else None,
                               "max": round(float(lat.max()), 3) if lat.size else None}}


@dataclass(frozen=True)
class SceneTiming:
    start_ns: int
    end_ns: int  # exclusive
    sonar_clock_offset_ns: int
    streams: dict[str, StreamTiming]

    def summary(self) -> dict:
        return {"sonar_clock_offset_ns": self.sonar_clock_offset_ns,
                "streams": {name: s.summary() for name, s in self.streams.items()}}


def camera_schedule(rng: np.random.Generator, start_ns: int, end_ns: int, hz: float) -> np.ndarray:
    """Free-running camera: fixed period, random phase, +-0.3 ms trigger jitter."""
    period = NS / hz
    count = int(np.floor((end_ns - start_ns - 2 * MS) / period))
    phase = rng.uniform(0.0, period) if count > 1 else 0.0
    times = start_ns + MS + phase + period * np.arange(max(count, 1))
    times = times + rng.normal(0.0, 0.3 * MS, times.shape)
    return _inside(np.round(times).astype(np.int64), start_ns, end_ns)


def sonar_schedule(rng: np.random.Generator, start_ns: int, end_ns: int) -> np.ndarray:
    """Pings every 166.6 ms with a small per-ping period jitter (the device's own clock)."""
    period = SONAR_PERIOD_MS * MS
    count = int((end_ns - start_ns) / period) + 2
    periods = period + rng.normal(0.0, SONAR_PERIOD_JITTER_MS * MS, count)
    offsets = np.concatenate([[0.0], np.cumsum(periods[:-1])])
    times = start_ns + MS + rng.uniform(0.0, period) + offsets
    return _inside(np.round(times).astype(np.int64), start_ns, end_ns)


def regular_schedule(rng: np.random.Generator, start_ns: int, end_ns: int, hz: float) -> np.ndarray:
    """A navigation filter's output: fixed rate, random phase."""
    period = NS / hz
    count = int((end_ns - start_ns) / period) + 1
    times = start_ns + MS + rng.uniform(0.0, period) + period * np.arange(count)
    return _inside(np.round(times).astype(np.int64), start_ns, end_ns)


def _inside(times: np.ndarray, start_ns: int, end_ns: int) -> np.ndarray:
    return times[(times >= start_ns) & (times < end_ns)]


def stream_timing(rng: np.random.Generator, true_ns: np.ndarray, latency: tuple, faults: bool,
                  header_offset_ns: int = 0, latency_ns: np.ndarray | None = None) -> StreamTiming:
    """Latency, drops and duplicates of one stream; ``latency_ns`` overrides the draw."""
    n = true_ns.shape[0]
    if latency_ns is None:
        (lo, hi), jitter = latency
        base = rng.uniform(lo, hi)
        latency_ns = np.round((base + np.abs(rng.normal(0.0, jitter, n))) * MS).astype(np.int64)
    lo_ns, hi_ns = (round(v * MS) for v in LATENCY_LIMITS_MS)
    latency_ns = np.clip(latency_ns, lo_ns, hi_ns)
    log_ns = true_ns + latency_ns
    dropped, duplicated = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if faults and n > 2:
        dropped = np.flatnonzero(rng.random(n) < rng.uniform(*DROP_RATE)).astype(np.int64)
        candidates = np.setdiff1d(np.arange(n), dropped)
        count = min(int(rng.integers(0, MAX_DUPLICATES + 1)), candidates.size)
        duplicated = np.sort(rng.choice(candidates, size=count, replace=False)).astype(np.int64)
    resend = np.round(rng.uniform(0.1, 2.0, duplicated.size) * MS).astype(np.int64)
    return StreamTiming(true_ns, true_ns + header_offset_ns, log_ns, dropped, duplicated,
                        log_ns[duplicated] + resend)


def scene_timing(rng: np.random.Generator, start_ns: int, seconds: float, camera_hz: float,
                 pose_hz: float, faults: bool, sonar_clock_offset_ns: int) -> SceneTiming:
    """Schedules and faults of all streams of one scene (camera_info follows the images)."""
    end_ns = start_ns + round(seconds * NS)
    camera = camera_schedule(rng, start_ns, end_ns, camera_hz)
    sonar = sonar_schedule(rng, start_ns, end_ns)
    pose = regular_schedule(rng, start_ns, end_ns, pose_hz)
    image = stream_timing(rng, camera, LATENCY_MS["image"], faults)
    # The driver publishes CameraInfo right after each image.
    after_image = np.round(rng.uniform(0.05, 0.5, camera.size) * MS).astype(np.int64)
    info_latency = image.latency_ns + after_image
    streams = {
        "image": image,
        "camera_info": stream_timing(rng, camera, (), faults, latency_ns=info_latency),
        "sonar": stream_timing(rng, sonar, LATENCY_MS["sonar"], faults, sonar_clock_offset_ns),
        "pose": stream_timing(rng, pose, LATENCY_MS["pose"], faults),
    }
    tf_latency = streams["pose"].latency_ns + round(0.1 * MS)
    streams["tf"] = stream_timing(rng, pose, (), faults, latency_ns=tf_latency)
    return SceneTiming(start_ns, end_ns, sonar_clock_offset_ns, streams)
