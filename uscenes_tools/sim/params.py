"""Parameters of a simulation run: the rig (extrinsics, intrinsics) and the run itself.

``SynthParams`` is what ``uscenes-tools synth`` parses; it is written verbatim into the
manifest (``to_dict``) and read back with ``from_dict``, so a manifest says exactly how its
data were made. Invalid values raise ``ConfigError`` naming the parameter.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np

from ..errors import ConfigError
from ..geometry import make_transform, rpy_to_quat
from ..sessions import ALL_SESSIONS

LOG_FORMATS = ("mcap", "db3", "bag")
MIN_SECONDS = 0.5
SIM_MODEL_VERSION = 2  # bump when a change of the models changes the output bytes

# Standard rotation camera_link (x forward, y left, z up) -> camera_optical_frame
# (x right, y down, z forward), as robot_state_publisher rigs declare it: rpy (-90, 0, -90) deg.
OPTICAL_RPY_DEG = (-90.0, 0.0, -90.0)


@dataclass(frozen=True)
class RigParams:
    """Where the sensors sit on the vehicle (``base_link``: x forward, y left, z up).

    The sonar is mounted looking forward under the camera; its driver frame is x forward,
    y right, z down, i.e. ``base_link -> sonar_link`` carries a 180 deg roll (and the pitch
    down). The camera looks forward, pitched down by ``camera_pitch_deg``.
    """

    sonar_xyz: tuple[float, float, float] = (0.45, 0.0, -0.12)
    sonar_pitch_deg: float = 15.0  # positive = looking down
    camera_xyz: tuple[float, float, float] = (0.42, 0.0, 0.08)
    camera_pitch_deg: float = 14.0
    camera_hfov_deg: float = 80.0  # in water, after the flat port
    distortion: tuple[float, float, float, float, float] = (-0.11, 0.035, 0.0006, -0.0004, 0.0)
    principal_offset_px: tuple[float, float] = (3.5, -2.25)  # at 640 x 360, scales with width

    def T_base_sonar(self) -> np.ndarray:
        """(4, 4) ``T_base_sonar``: roll 180 deg (driver axes) after the pitch down."""
        q = rpy_to_quat(np.pi, np.deg2rad(self.sonar_pitch_deg), 0.0)
        return make_transform(np.array(self.sonar_xyz), q)

    def T_base_camera_link(self) -> np.ndarray:
        q = rpy_to_quat(0.0, np.deg2rad(self.camera_pitch_deg), 0.0)
        return make_transform(np.array(self.camera_xyz), q)

    @staticmethod
    def T_camera_link_optical() -> np.ndarray:
        return make_transform(np.zeros(3), rpy_to_quat(*np.deg2rad(OPTICAL_RPY_DEG)))

    def T_base_optical(self) -> np.ndarray:
        return self.T_base_camera_link() @ self.T_camera_link_optical()


@dataclass(frozen=True)
class SynthParams:
    """One ``synth`` run. ``seconds`` per scene; ``camera_hz`` 10-15; ``seed`` any int >= 0."""

    sessions: tuple[int, ...] = ALL_SESSIONS
    scenes_per_session: int = 2
    seconds: float = 30.0
    fmt: str = "mcap"
    seed: int = 0
    width: int = 640
    height: int = 360
    camera_hz: float = 12.0
    organized: bool = False  # sonar as 64 x 256 organized cloud with NaN, is_dense false
    intensity: bool = False  # add the float32 ``intensity`` field to the sonar cloud
    faults: bool = True  # drops and duplicates (latencies are always there)
    sonar_clock_offset_s: float = 0.0  # device clock - true time of the sonar
    pose_hz: float = 20.0
    jpeg_quality: int = 90
    pipeline: str = "uscenes"  # topics and frame ids come from this pipeline definition
    rig: RigParams = field(default_factory=RigParams)

    def __post_init__(self) -> None:
        _check_sessions(self.sessions)
        _check_range("scenes_per_session", self.scenes_per_session, 1, 1000)
        if isinstance(self.seconds, int | float) and 0 < self.seconds < MIN_SECONDS:
            raise ConfigError(f"seconds: {self.seconds!r} is too short; a scene needs at least "
                              f"{MIN_SECONDS} s to hold a few sonar scans")
        _check_range("seconds", self.seconds, MIN_SECONDS, 3600.0, "must be > 0 (and at most 3600)")
        if self.fmt not in LOG_FORMATS:
            raise ConfigError(f"format: {self.fmt!r} is not one of {', '.join(LOG_FORMATS)}")
        _check_range("seed", self.seed, 0, 2**63 - 1)
        _check_range("width", self.width, 32, 4096)
        _check_range("height", self.height, 32, 4096)
        _check_range("camera_hz", self.camera_hz, 10.0, 15.0, "must be within 10-15 Hz")
        _check_range("pose_hz", self.pose_hz, 1.0, 200.0)
        _check_range("jpeg_quality", self.jpeg_quality, 1, 100)
        _check_range("sonar_clock_offset_s", abs(self.sonar_clock_offset_s), 0.0, 1e6)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"synth parameters: unknown key(s) {', '.join(unknown)}")
        values = dict(data)
        if "sessions" in values:
            values["sessions"] = tuple(int(s) for s in values["sessions"])
        if "rig" in values:
            values["rig"] = RigParams(**{k: tuple(v) if isinstance(v, list) else v
                                         for k, v in values["rig"].items()})
        return cls(**values)

    def scene_digest(self, session: int, scene: int) -> str:
        """What makes one scene's bytes: all parameters but the set of sessions and scenes."""
        values = self.to_dict()
        for key in ("sessions", "scenes_per_session"):
            values.pop(key)
        values.update(session=session, scene=scene, model_version=SIM_MODEL_VERSION)
        text = json.dumps(values, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check_sessions(sessions: tuple[int, ...]) -> None:
    if not sessions:
        raise ConfigError("sessions: at least one session is needed")
    for s in sessions:
        if s not in ALL_SESSIONS:
            raise ConfigError(f"sessions: unknown session {s}; sessions are "
                              f"{', '.join(map(str, ALL_SESSIONS))}")


def _check_range(name: str, value: float, lo: float, hi: float, why: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{name}: {value!r} {why or f'must be within [{lo}, {hi}]'}")
