"""Pipeline definitions: ``pipelines/<name>.toml`` parsed into frozen dataclasses.

A definition (a file, the ``--set`` overrides on it, one stored in a shard's attributes) is
checked in one place, ``check_definition``, against two sets of rules, each rule once:

- per key, ``schemas/pipeline.schema.json``: types, ranges, enums, required and unknown keys
  (and finite numbers, which JSON Schema cannot say);
- between keys, ``INVARIANTS``: one named relation each, such as ``grid.x_min < grid.x_max``.

Every problem is listed in one ``ConfigError``, each naming the file or the override, the
dotted key, the value and what was expected; a typo never silently falls back to a default.
The checked definition is then built without checking again (ints become floats, lists
tuples). A section built in Python (``GridConfig(x_max=-1.0)``) is refused by the same
INVARIANTS in its ``__post_init__``. ``parse_section`` is the checking parser of configs that
have no schema (aquabev's). ``to_dict`` gives the resolved definition that is written into
every shard's attributes. Command-line overrides use dotted keys: ``time.sonar_tolerance_ms=80``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cache, partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Self

from .errors import ConfigError
from .package_data import data_dir, load_schema
from .records import tf2_frame_id

if TYPE_CHECKING:
    import jsonschema

PIPELINES_PACKAGE = "uscenes_tools.pipelines"  # pipelines/ of the repository, as package data


def parse_section(cls: type, data: Any, where: str) -> Any:
    """Build dataclass ``cls`` from a TOML table, checking keys and scalar types.

    The checking parser of configs that have no schema (aquabev's experiment configs); a
    pipeline definition is checked by its schema and INVARIANTS instead (``check_definition``).
    """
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
            kwargs[name] = parse_section(sub, value, key)
            continue
        kwargs[name] = _coerce(value, default, key)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where or 'pipeline'}: {exc}") from exc


def _coerce(value: Any, default: Any, key: str) -> Any:
    """Check ``value`` against the type of the field's default, then ``_convert`` it."""
    problem = _type_problem(value, default)
    if problem:
        raise ConfigError(f"{key}: {problem}")
    return _convert(value, default)


def _type_problem(value: Any, default: Any) -> str:
    """What is wrong with ``value``'s type for a field whose default is ``default`` ("" if
    nothing). No default: nothing to compare with. An int where a float is declared is fine:
    ``_convert`` makes it one."""
    if default is dataclasses.MISSING or default is None:
        return ""
    if isinstance(default, bool):
        return "" if isinstance(value, bool) else f"expected true/false, got {value!r}"
    if isinstance(default, float) and _is_number(value):
        return ""
    if isinstance(default, tuple):
        return "" if isinstance(value, list | tuple) else f"expected a list, got {value!r}"
    if not isinstance(value, type(default)):
        return f"expected {type(default).__name__}, got {type(value).__name__} {value!r}"
    return ""


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _convert(value: Any, default: Any) -> Any:
    """``value`` (checked already) as the field whose default is ``default`` holds it: an int
    becomes a float where the default is a float (in a tuple too), a list a tuple."""
    if isinstance(value, list | tuple):
        floats = isinstance(default, tuple) and bool(default) and isinstance(default[0], float)
        return tuple(float(v) if floats and isinstance(v, int) and not isinstance(v, bool) else v
                     for v in value)
    if isinstance(default, float) and _is_number(value):
        return float(value)
    return value


def _from_checked(cls: type, data: dict[str, Any]) -> Any:
    """Build dataclass ``cls`` from a table that ``check_definition`` has passed: the values
    are converted (``_convert``) and not checked again."""
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        sub = _SECTIONS.get((cls, name))
        kwargs[name] = (_from_checked(sub, value) if sub is not None
                        else _convert(value, cls.__dataclass_fields__[name].default))
    return cls(**kwargs)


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

    def __post_init__(self) -> None:
        # tf2 semantics: "/base_link" in a definition is the frame "base_link" (records.tf2_frame_id)
        for name in ("world", "base", "sonar", "camera"):
            value = getattr(self, name)
            if isinstance(value, str):
                object.__setattr__(self, name, tf2_frame_id(value))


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
        _refuse_broken_invariants(self, "time")


@dataclass(frozen=True)
class AccumulateConfig:
    num_points: int = 16384
    max_scans: int = 8
    min_points: int = 2048  # fewer points in the window -> frame dropped (too_few_points)
    z_min: float = -1e9  # optional height band in the reference frame, metres
    z_max: float = 1e9
    outlier_radius: float = 0.0  # > 0 enables the radius outlier filter (metres)
    outlier_min_neighbours: int = 2

    def __post_init__(self) -> None:
        _refuse_broken_invariants(self, "accumulate")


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
        _refuse_broken_invariants(self, "grid")


@dataclass(frozen=True)
class PolarConfig:
    """The polar sector of the model and of the validity mask."""

    range_min: float = 0.4
    range_max: float = 10.0
    azimuth_max_deg: float = 48.0
    num_azimuth: int = 96
    num_range: int = 96

    def __post_init__(self) -> None:
        _refuse_broken_invariants(self, "polar")


@dataclass(frozen=True)
class StoreConfig:
    frames_per_shard: int = 64
    compression_level: int = 3  # zstd: -131072 (fastest) .. 22
    # A session writing fewer of its RGB frames than this is warned about in its summary
    # line (none at all is an error: no _SUCCESS is written).
    min_written_fraction: float = 0.5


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

    def __post_init__(self) -> None:
        _refuse_broken_invariants(self, "qa")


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
        """A definition (sections optional) checked in full, then built; ``ConfigError``
        lists every problem."""
        check_definition(data, "pipeline definition")
        return cls._build(data)

    @classmethod
    def _build(cls, data: dict[str, Any]) -> Self:
        """The objects of a definition that ``check_definition`` has passed."""
        data = dict(data)
        statics = tuple(_from_checked(StaticTransformConfig, s) for s in data.pop("static_transforms", []))
        return dataclasses.replace(_from_checked(cls, data), static_transforms=statics)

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
            raise ConfigError(f"--set {item}: expected section.key=value")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw  # bare strings need no quotes on the command line
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item}: {part!r} is not a table")
        node[leaf] = value
    return out


def load_pipeline(name_or_path: str | Path = "uscenes", overrides: list[str] | None = None) -> PipelineConfig:
    """Load, override and validate a pipeline definition.

    Every problem of the result is listed in one ``ConfigError`` (before any log is read);
    a problem a ``--set`` override introduced names the override, the others the file.
    """
    path = resolve_pipeline_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    return definition_from_dict(data, str(path), overrides)


def definition_from_dict(data: dict[str, Any], source: str, overrides: list[str] | None = None) -> PipelineConfig:
    """``data`` (a definition read from ``source``) with ``overrides`` applied, checked in
    full and built; problems an override introduced name the override."""
    data = apply_overrides(data, overrides or [])
    check_definition(data, source, _override_keys(overrides or []))
    return PipelineConfig._build(data)


# ---------------------------------------------------------------------------------------------
# Checking a definition: every problem at once, each naming its key


@dataclass(frozen=True)
class Problem:
    """One violation in a definition: the dotted keys it concerns and what is wrong."""

    keys: tuple[str, ...]
    text: str


def check_definition(data: dict[str, Any], source: str, overrides: dict[str, str] | None = None) -> None:
    """Raise one ``ConfigError`` listing every problem of raw definition ``data``.

    ``source`` names the definition (a file); ``overrides`` maps dotted keys to the
    ``--set`` items that set them, which are named instead of the file for their keys.
    """
    problems = definition_problems(data)
    if problems:
        raise ConfigError(_message(problems, source, overrides or {}))


def definition_problems(data: dict[str, Any]) -> list[Problem]:
    """Every violation of the per-key rules (``schemas/pipeline.schema.json``, finite numbers)
    and of ``INVARIANTS`` in a raw definition (sections optional: defaults fill the rest)."""
    resolved = _with_defaults(data)
    problems = _schema_problems(resolved)
    seen = {k for p in problems for k in p.keys}
    problems += [p for p in _non_finite(resolved, "") if p.keys[0] not in seen]
    problems += _invariant_problems(partial(_in_definition, resolved))
    return sorted(problems, key=lambda p: p.keys[0])


def _with_defaults(data: dict[str, Any]) -> dict[str, Any]:
    """``data`` over the defaults, section by section (unknown keys kept: the schema names them)."""
    out = PipelineConfig().to_dict()
    for key, value in data.items():
        out[key] = {**out[key], **value} if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    statics = out.get("static_transforms")
    if isinstance(statics, list):
        default = json.loads(json.dumps(dataclasses.asdict(StaticTransformConfig())))
        out["static_transforms"] = [{**default, **s} if isinstance(s, dict) else s for s in statics]
    return out


def _strict_integer(_checker: Any, value: Any) -> bool:
    # JSON Schema calls 3.0 an integer; a definition that writes 3.0 for a count is a mistake.
    return isinstance(value, int) and not isinstance(value, bool)


@cache
def _validator() -> Any:
    # Imported here: the model package reads GridConfig / PolarConfig from this module on
    # machines without the data stack (the GPU check), where jsonschema is not installed.
    import jsonschema

    cls = jsonschema.validators.extend(
        jsonschema.Draft202012Validator,
        type_checker=jsonschema.Draft202012Validator.TYPE_CHECKER.redefine("integer", _strict_integer))
    return cls(load_schema("pipeline"))


def _schema_problems(resolved: dict[str, Any]) -> list[Problem]:
    errors = sorted(_validator().iter_errors(resolved), key=lambda e: _dotted(e.absolute_path))
    return [_schema_problem(e) for e in errors]


def _dotted(path: Any) -> str:
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


_TYPE_NAMES = {"number": "a number", "integer": "an integer", "string": "a string", "boolean": "true/false",
               "array": "a list", "object": "a table"}
_BOUNDS = {"minimum": ">=", "exclusiveMinimum": ">", "maximum": "<=", "exclusiveMaximum": "<"}


def _schema_problem(error: jsonschema.ValidationError) -> Problem:
    key, value, rule, bound = _dotted(error.absolute_path), error.instance, error.validator, error.validator_value
    if rule == "additionalProperties":
        unknown = sorted(set(value) - set(error.schema.get("properties", {})))
        where = f"{key}: unknown key(s)" if key else "unknown key(s)"
        return Problem(tuple(f"{key}.{k}" if key else k for k in unknown),
                       f"{where} {', '.join(map(repr, unknown))}; expected some of "
                       f"{', '.join(sorted(error.schema.get('properties', {})))}")
    if rule == "type":
        names = [bound] if isinstance(bound, str) else list(bound)
        return Problem((key,), f"{key}: expected {' or '.join(_TYPE_NAMES.get(n, n) for n in names)}, "
                               f"got {type(value).__name__} {value!r}")
    if rule == "enum":
        return Problem((key,), f"{key} must be {' or '.join(map(repr, bound))}, got {value!r}")
    if rule in _BOUNDS:
        return Problem((key,), f"{key} must be {_BOUNDS[rule]} {bound}, got {value!r}")
    if rule in ("minItems", "maxItems"):
        return Problem((key,), f"{key}: expected {'at least' if rule == 'minItems' else 'at most'} {bound} "
                               f"values, got {len(value)}")
    if rule == "minLength":
        return Problem((key,), f"{key} must not be empty")
    return Problem((key,), f"{key or 'pipeline'}: {error.message}")


def _non_finite(node: Any, key: str) -> list[Problem]:
    """NaN and infinity anywhere: the schema's bounds do not catch NaN (it compares False)."""
    if isinstance(node, dict):
        return [p for k, v in node.items() for p in _non_finite(v, f"{key}.{k}" if key else str(k))]
    if isinstance(node, list):
        return [p for i, v in enumerate(node) for p in _non_finite(v, f"{key}[{i}]")]
    if isinstance(node, float) and not math.isfinite(node):
        return [Problem((key,), f"{key} must be a finite number, got {node}")]
    return []


# ---------------------------------------------------------------------------------------------
# Relations between keys: the one list, checked on definitions and on objects built in Python


@dataclass(frozen=True)
class Invariant:
    """A relation between keys of one section that a JSON schema cannot express.

    ``check`` takes the values of ``keys`` in that order (floats, or lists of numbers) and says
    what is wrong, or returns None. It is not called when a value is missing, of the wrong type
    or not finite: the per-key rules report that, and once is enough.
    """

    name: str
    keys: tuple[str, ...]
    check: Callable[..., str | None]

    @property
    def section(self) -> str:
        return self.keys[0].partition(".")[0]


def _ordered(low: str, high: str, strict: bool = True, why: str = "") -> Invariant:
    op = "<" if strict else "<="

    def check(a: float, b: float) -> str | None:
        if (a < b) if strict else (a <= b):
            return None
        return f"{low} ({a:g}) must be {op} {high} ({b:g}){why}"

    return Invariant(f"{low} {op} {high}", (low, high), check)


def _has_cells(axis: str) -> Invariant:
    """At least one cell along ``axis`` (``GridConfig.shape`` rounds the extent / resolution)."""

    def check(resolution: float, low: float, high: float) -> str | None:
        # A resolution <= 0 or an empty extent is already another rule's problem.
        if resolution <= 0 or high <= low or round((high - low) / resolution) >= 1:
            return None
        return (f"grid.resolution ({resolution:g}) is larger than the grid's {axis} extent "
                f"({high - low:g} m): no cell along {axis}")

    return Invariant(f"round((grid.{axis}_max - grid.{axis}_min) / grid.resolution) >= 1",
                     ("grid.resolution", f"grid.{axis}_min", f"grid.{axis}_max"), check)


def _window_not_empty(before: float, after: float) -> str | None:
    if before + after > 0:
        return None
    return ("time.window_before_ms + time.window_after_ms must be > 0: the accumulation "
            "window [t - before, t + after) would be empty")


def _increasing(bands: list[float]) -> str | None:
    if all(b < c for b, c in itertools.pairwise(bands)):
        return None
    return f"qa.bands_m must increase, got {bands}"


# Each relates keys of one section, so that a section built alone can check itself.
INVARIANTS: tuple[Invariant, ...] = (
    _ordered("polar.range_min", "polar.range_max"),
    _ordered("grid.x_min", "grid.x_max"),
    _ordered("grid.y_min", "grid.y_max"),
    _ordered("accumulate.z_min", "accumulate.z_max"),
    _ordered("accumulate.min_points", "accumulate.num_points", strict=False,
             why=": a frame keeps at most num_points points, so every frame would be dropped"),
    _ordered("qa.max_drop_fraction_warn", "qa.max_drop_fraction_fail", strict=False),
    _has_cells("x"),
    _has_cells("y"),
    Invariant("time.window_before_ms + time.window_after_ms > 0",
              ("time.window_before_ms", "time.window_after_ms"), _window_not_empty),
    Invariant("qa.bands_m strictly increasing", ("qa.bands_m",), _increasing),
)


def _usable(value: Any) -> Any:
    """``value`` as an invariant reads it: a finite number as a float, a list of finite numbers
    as a list; None for anything else (the per-key rules report it)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int | float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, list | tuple) and all(isinstance(_usable(v), float) for v in value):
        return list(value)
    return None


def _invariant_problems(lookup: Callable[[str], Any],
                        invariants: Iterable[Invariant] = INVARIANTS) -> list[Problem]:
    """The ``invariants`` that the values ``lookup`` gives for dotted keys break."""
    out = []
    for invariant in invariants:
        values = [_usable(lookup(key)) for key in invariant.keys]
        text = None if any(v is None for v in values) else invariant.check(*values)
        if text is not None:
            out.append(Problem(invariant.keys, text))
    return out


def _refuse_broken_invariants(obj: Any, section: str) -> None:
    """Refuse section object ``obj`` built in Python (``GridConfig(x_max=-1.0)``) if it breaks
    one of the INVARIANTS, the same check a definition read from a file gets.

    Types and ranges are the schema's alone, checked where a definition comes in (a file,
    ``--set``, stored attributes), not here: this runs where neither jsonschema nor the schema
    file is installed (``benchmarks/gpu_check.py`` builds a ``GridConfig`` on a bare checkout).
    """
    problems = _invariant_problems(lambda key: getattr(obj, key.partition(".")[2]),
                                   (i for i in INVARIANTS if i.section == section))
    if problems:
        raise ConfigError(_message(problems, type(obj).__name__, {}))


def _in_definition(resolved: dict[str, Any], key: str) -> Any:
    """The value at dotted ``section.name`` of a raw definition, or None."""
    section, _, name = key.partition(".")
    node = resolved.get(section)
    return node.get(name) if isinstance(node, dict) else None


def _override_keys(overrides: list[str]) -> dict[str, str]:
    """Dotted key -> the ``--set`` item that set it (the last one wins, as when applied)."""
    return {item.partition("=")[0].strip(): item for item in overrides}


def _touches(set_key: str, key: str) -> bool:
    return any(a == b or a.startswith(b + ".") or a.startswith(b + "[")
               for a, b in ((set_key, key), (key, set_key)))


def _message(problems: list[Problem], source: str, overrides: dict[str, str]) -> str:
    parts = []
    for p in problems:
        blamed = dict.fromkeys(item for key, item in overrides.items() if any(_touches(key, k) for k in p.keys))
        parts.append(f"{', '.join(f'--set {item}' for item in blamed) or source}: {p.text}")
    head = "" if len(parts) == 1 else f"{len(parts)} problems in the pipeline definition: "
    return head + "; ".join(parts)
