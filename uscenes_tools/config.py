"""Pipeline definitions: ``pipelines/<name>.toml`` parsed into frozen dataclasses.

Every section has a ``from_dict`` that rejects unknown keys and wrong types with a
``ConfigError`` naming the dotted key, so a typo never silently falls back to a default.
``to_dict`` gives the resolved definition that is written into every shard's attributes.
Command-line overrides use dotted keys: ``time.sonar_tolerance_ms=80``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

from ._package_data import data_dir
from .errors import ConfigError

PIPELINES_PACKAGE = "uscenes_tools.pipelines"  # pipelines/ of the repository, as package data


def _parse_section(cls: type, data: Any, where: str) -> Any:
    """Build dataclass ``cls`` from a TOML table, checking keys and scalar types."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {', '.join(repr(k) for k in unknown)}; "
            f"expected some of {', '.join(sorted(fields))}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        key = f"{where}.{name}" if where else name
        default = cls.__dataclass_fields__[name].default
        sub = _SECTIONS.get((cls, name))
        if sub is not None:
            kwargs[name] = _parse_section(sub, value, key)
            continue
        kwargs[name] = _coerce(value, default, key)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or 'pipeline'}: {exc}") from exc


def _coerce(value: Any, default: Any, key: str) -> Any:
    """Check ``value`` against the type of the field's default; lists become tuples."""
    if default is dataclasses.MISSING or default is None:
        return tuple(value) if isinstance(value, list) else value
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if isinstance(default, float) and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        return tuple(float(v) if isinstance(v, int) and not isinstance(v, bool) and
                     default and isinstance(default[0], float) else v for v in value)
    if not isinstance(value, type(default)):
        raise ConfigError(
            f"{key}: expected {type(default).__name__}, got {type(value).__name__} {value!r}"
        )
    return value


@dataclass(frozen=True)
class TopicsConfig:
    """Where each stream lives in the log, and which message type is expected there."""

    image: str = "/camera/image_raw/compressed"
    image_type: str = "sensor_msgs/msg/CompressedImage"  # or sensor_msgs/msg/Image
    camera_info: str = "/camera/camera_info"
    sonar: str = "/sonar_node/point_cloud"
    pose: str = "/odometry"
    pose_type: str = "nav_msgs/msg/Odometry"  # or geometry_msgs/msg/PoseStamped, or "tf"
    tf: str = "/tf"
    tf_static: str = "/tf_static"


@dataclass(frozen=True)
class FramesConfig:
    """Frame ids of the rig. The reference (BEV) frame is the sonar frame in REP-103 axes."""

    world: str = "odom"
    base: str = "base_link"
    sonar: str = "sonar_link"
    camera: str = "camera_optical_frame"


@dataclass(frozen=True)
class StaticTransformConfig:
    """A static extrinsic given in the definition, used when the log has no /tf_static."""

    parent: str = ""
    child: str = ""
    translation: tuple[float, ...] = (0.0, 0.0, 0.0)
    rpy_deg: tuple[float, ...] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class TimeConfig:
    """Time policy. All values are integers in milliseconds in the file, nanoseconds in code.

    ``stamp_source``: "header" uses message header stamps (acquisition time) for alignment,
    corrected per topic when a clock offset is detected; "log" uses recorder receive times.
    """

    stamp_source: str = "header"
    sonar_tolerance_ms: int = 100  # |t_rgb - t_sonar| for the paired scan
    max_pose_gap_ms: int = 250  # largest pose gap we interpolate across
    window_before_ms: int = 1000  # accumulation window [t - before, t + after)
    window_after_ms: int = 1000
    clock_offset_threshold_ms: int = 300  # median (log - header) beyond this = clock offset
    expected_latency_ms: int = 50  # latency assumed for a topic whose clock is corrected

    def __post_init__(self) -> None:
        if self.stamp_source not in ("header", "log"):
            raise ValueError(f"time.stamp_source must be 'header' or 'log', got {self.stamp_source!r}")
        for name in ("sonar_tolerance_ms", "max_pose_gap_ms", "window_before_ms", "window_after_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"time.{name} must be >= 0")


@dataclass(frozen=True)
class AccumulateConfig:
    num_points: int = 16384
    max_scans: int = 8
    min_points: int = 2048  # fewer points in the window -> frame dropped (too_few_points)
    z_min: float = -1e9  # optional height band in the reference frame, metres
    z_max: float = 1e9
    outlier_radius: float = 0.0  # > 0 enables the radius outlier filter (metres)
    outlier_min_neighbours: int = 2


@dataclass(frozen=True)
class GridConfig:
    """BEV grid. Cell (i, j) covers x in [x_min + i*res, ...), y in [y_min + j*res, ...)."""

    resolution: float = 0.1
    x_min: float = 0.0
    x_max: float = 10.0
    y_min: float = -7.5
    y_max: float = 7.5

    @property
    def shape(self) -> tuple[int, int]:
        return (round((self.x_max - self.x_min) / self.resolution),
                round((self.y_max - self.y_min) / self.resolution))

    def __post_init__(self) -> None:
        if self.resolution <= 0:
            raise ValueError("grid.resolution must be > 0")
        if self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise ValueError("grid: x_max > x_min and y_max > y_min required")


@dataclass(frozen=True)
class PolarConfig:
    """The polar sector of the model and of the validity mask."""

    range_min: float = 0.4
    range_max: float = 10.0
    azimuth_max_deg: float = 48.0
    num_azimuth: int = 96
    num_range: int = 96


@dataclass(frozen=True)
class StoreConfig:
    frames_per_shard: int = 64
    compression_level: int = 3


@dataclass(frozen=True)
class QAConfig:
    """Thresholds for QA flags."""

    min_points_warn: int = 8192
    max_pose_gap_warn_ms: int = 150
    clock_jump_ms: int = 100
    unknown_fraction_z: float = 3.0  # scenes whose unknown fraction is this many sigmas out
    gap_factor: float = 1.5  # an interval over this many median periods is a message gap
    max_drop_fraction_warn: float = 0.05  # scenes dropping more RGB frames are flagged
    max_drop_fraction_fail: float = 0.5
    min_oracle_iou: float = 0.3  # simulated sessions: occupied-cell IoU with the oracle (a floor)
    oracle_frames: int = 12  # simulated sessions: frames per scene compared with the oracle
    bands_m: tuple[float, ...] = (0.5, 3.0, 6.0, 10.0)  # near / mid / far edges along x
    gallery_frames: int = 8  # sample frames in the report's gallery


@dataclass(frozen=True)
class PipelineConfig:
    name: str = "uscenes"
    description: str = ""
    topics: TopicsConfig = field(default_factory=TopicsConfig)
    frames: FramesConfig = field(default_factory=FramesConfig)
    static_transforms: tuple[StaticTransformConfig, ...] = ()
    time: TimeConfig = field(default_factory=TimeConfig)
    accumulate: AccumulateConfig = field(default_factory=AccumulateConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    polar: PolarConfig = field(default_factory=PolarConfig)
    store: StoreConfig = field(default_factory=StoreConfig)
    qa: QAConfig = field(default_factory=QAConfig)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        data = dict(data)
        statics = data.pop("static_transforms", [])
        if not isinstance(statics, list):
            raise ConfigError("static_transforms: expected an array of tables")
        cfg = _parse_section(cls, data, "")
        parsed = tuple(
            _parse_section(StaticTransformConfig, s, f"static_transforms[{i}]")
            for i, s in enumerate(statics)
        )
        return dataclasses.replace(cfg, static_transforms=parsed)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def digest(self) -> str:
        """sha256 of the canonical JSON of the resolved definition (provenance, caching)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


_SECTIONS: dict[tuple[type, str], type] = {
    (PipelineConfig, "topics"): TopicsConfig,
    (PipelineConfig, "frames"): FramesConfig,
    (PipelineConfig, "time"): TimeConfig,
    (PipelineConfig, "accumulate"): AccumulateConfig,
    (PipelineConfig, "grid"): GridConfig,
    (PipelineConfig, "polar"): PolarConfig,
    (PipelineConfig, "store"): StoreConfig,
    (PipelineConfig, "qa"): QAConfig,
}


def resolve_pipeline_path(name_or_path: str | Path) -> Path:
    """A bundled name (``uscenes``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError(f"pipeline definition {p} does not exist")
        return p
    bundled_dir = data_dir(PIPELINES_PACKAGE)
    bundled = bundled_dir / f"{name_or_path}.toml"
    if not bundled.is_file():
        known = sorted(q.stem for q in bundled_dir.glob("*.toml"))
        raise ConfigError(f"unknown pipeline {name_or_path!r}; bundled: {', '.join(known)}")
    return bundled


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` strings (values parsed as TOML) to a raw definition."""
    out = json.loads(json.dumps(data))
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # bare strings need no quotes on the command line
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {part!r} is not a table")
        node[leaf] = value
    return out


def load_pipeline(name_or_path: str | Path = "uscenes", overrides: list[str] | None = None) -> PipelineConfig:
    """Load, override and validate a pipeline definition."""
    path = resolve_pipeline_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    data = apply_overrides(data, overrides or [])
    try:
        return PipelineConfig.from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc
