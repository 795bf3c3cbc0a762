"""One check for pipeline definitions: every per-key rule (schemas/pipeline.schema.json, finite
numbers) and every entry of ``config.INVARIANTS`` gives its message once, whether the bad value
comes from a definition file or a ``--set`` override; a section built in Python is refused by
the same invariants with the same words."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path

import pytest

from uscenes_tools.config import (
    _SECTIONS,
    INVARIANTS,
    GridConfig,
    PipelineConfig,
    apply_overrides,
    definition_problems,
    load_pipeline,
    parse_section,
)
from uscenes_tools.errors import ConfigError

# One way to break each invariant alone, as overrides of the bundled definition, and its message.
BREAKS: dict[str, tuple[list[str], str]] = {
    "polar.range_min < polar.range_max": (
        ["polar.range_min=10.0"], "polar.range_min (10) must be < polar.range_max (10)"),
    "grid.x_min < grid.x_max": (["grid.x_max=0.0"], "grid.x_min (0) must be < grid.x_max (0)"),
    "grid.y_min < grid.y_max": (["grid.y_min=8.0"], "grid.y_min (8) must be < grid.y_max (7.5)"),
    "accumulate.z_min < accumulate.z_max": (
        ["accumulate.z_min=2.0", "accumulate.z_max=-2.0"], "accumulate.z_min (2) must be < accumulate.z_max (-2)"),
    "accumulate.min_points <= accumulate.num_points": (
        ["accumulate.num_points=1000"],
        "accumulate.min_points (2048) must be <= accumulate.num_points (1000): a frame keeps at most "
        "num_points points, so every frame would be dropped"),
    "qa.max_drop_fraction_warn <= qa.max_drop_fraction_fail": (
        ["qa.max_drop_fraction_warn=0.6"], "qa.max_drop_fraction_warn (0.6) must be <= qa.max_drop_fraction_fail (0.5)"),
    "round((grid.x_max - grid.x_min) / grid.resolution) >= 1": (
        ["grid.x_max=0.04"], "grid.resolution (0.1) is larger than the grid's x extent (0.04 m): no cell along x"),
    "round((grid.y_max - grid.y_min) / grid.resolution) >= 1": (
        ["grid.y_min=0.0", "grid.y_max=0.04"],
        "grid.resolution (0.1) is larger than the grid's y extent (0.04 m): no cell along y"),
    "time.window_before_ms + time.window_after_ms > 0": (
        ["time.window_before_ms=0", "time.window_after_ms=0"],
        "time.window_before_ms + time.window_after_ms must be > 0: the accumulation window "
        "[t - before, t + after) would be empty"),
    "qa.bands_m strictly increasing": (["qa.bands_m=[0.5, 3.0, 3.0]"], "qa.bands_m must increase, got [0.5, 3.0, 3.0]"),
}

# One bad value per kind of per-key rule, and its message. No invariant may add a second one.
KEY_RULES: dict[str, str] = {
    "grid.resolution='fine'": "grid.resolution: expected a number, got str 'fine'",  # type
    "grid.x_max='ten'": "grid.x_max: expected a number, got str 'ten'",  # type, on an invariant's key
    "polar.num_azimuth=3.0": "polar.num_azimuth: expected an integer, got float 3.0",  # strict integer
    "store.min_written_fraction=true": "store.min_written_fraction: expected a number, got bool True",
    "grid=3": "grid: expected a table, got int 3",
    "time.stamp_source='gps'": "time.stamp_source must be 'header' or 'log', got 'gps'",  # enum
    "time.sonar_tolerance_ms=-1": "time.sonar_tolerance_ms must be >= 0, got -1",  # minimum
    "grid.resolution=-1.0": "grid.resolution must be > 0, got -1.0",  # exclusiveMinimum
    "store.compression_level=100": "store.compression_level must be <= 22, got 100",  # maximum
    "qa.bands_m=[1.0]": "qa.bands_m: expected at least 2 values, got 1",  # minItems
    "static_transforms=[{parent='a', child='b', translation=[1.0, 2.0, 3.0, 4.0]}]":
        "static_transforms[0].translation: expected at most 3 values, got 4",  # maxItems
    "topics.image=''": "topics.image must not be empty",  # minLength
    "grid.cell_size=0.1": "grid: unknown key(s) 'cell_size'; expected some of resolution, x_max, x_min, y_max, y_min",
    "toplevel_typo=1": "unknown key(s) 'toplevel_typo'; expected some of accumulate, description, frames, grid, "
                       "name, polar, qa, static_transforms, store, time, topics",
    "grid.x_max=nan": "grid.x_max must be a finite number, got nan",  # finite, on an invariant's key
    "accumulate.z_min=-inf": "accumulate.z_min must be a finite number, got -inf",
}


def _as_toml(overrides: list[str]) -> str:
    """The definition file that sets what ``overrides`` set (values are TOML already)."""
    top = [item for item in overrides if "." not in item.partition("=")[0]]
    sections: dict[str, list[str]] = {}
    for item in overrides:
        key, _, value = item.partition("=")
        if "." in key:
            section, _, name = key.partition(".")
            sections.setdefault(section, []).append(f"{name} = {value}")
    return "".join(f"{line}\n" for line in top) + "".join(
        f"[{section}]\n" + "".join(f"{line}\n" for line in lines) for section, lines in sections.items())


def _problem_texts(overrides: list[str]) -> list[str]:
    return [p.text for p in definition_problems(apply_overrides({}, overrides))]


def test_every_invariant_has_a_case_and_relates_keys_of_one_section() -> None:
    names = [i.name for i in INVARIANTS]
    assert len(set(names)) == len(names) and set(names) == set(BREAKS)
    for invariant in INVARIANTS:  # a section built alone can then be checked (__post_init__)
        assert {key.partition(".")[0] for key in invariant.keys} == {invariant.section}, invariant.name


@pytest.mark.parametrize("name", list(BREAKS))
def test_an_override_breaking_one_invariant_gets_one_message_naming_it(name: str) -> None:
    overrides, text = BREAKS[name]
    assert _problem_texts(overrides) == [text]
    with pytest.raises(ConfigError) as info:
        load_pipeline("uscenes", overrides)
    assert str(info.value) == f"{', '.join(f'--set {item}' for item in overrides)}: {text}"


@pytest.mark.parametrize("name", list(BREAKS))
def test_a_file_breaking_one_invariant_gets_the_same_message_naming_the_file(name: str, tmp_path: Path) -> None:
    overrides, text = BREAKS[name]
    rig = tmp_path / "rig.toml"
    rig.write_text(_as_toml(overrides))
    with pytest.raises(ConfigError) as info:
        load_pipeline(rig)
    assert str(info.value) == f"{rig}: {text}"


@pytest.mark.parametrize("name", list(BREAKS))
def test_a_section_built_in_python_is_refused_by_the_same_invariant(name: str) -> None:
    overrides, text = BREAKS[name]
    section = overrides[0].partition(".")[0]
    cls = _SECTIONS[(PipelineConfig, section)]
    kwargs = {}
    for item in overrides:
        key, _, raw = item.partition("=")
        value = tomllib.loads(f"v = {raw}")["v"]
        kwargs[key.partition(".")[2]] = tuple(value) if isinstance(value, list) else value
    with pytest.raises(ConfigError) as info:
        cls(**kwargs)
    assert str(info.value) == f"{cls.__name__}: {text}"


@pytest.mark.parametrize("x_max", [0.0, -1.0])
def test_an_inverted_grid_is_one_error_naming_grid_x_max(x_max: float) -> None:
    (text,) = _problem_texts([f"grid.x_max={x_max}"])
    assert text.count("grid.x_max") == 1
    with pytest.raises(ConfigError) as info:
        GridConfig(x_max=x_max)
    assert str(info.value).count("grid.x_max") == 1 and "problems" not in str(info.value)


@pytest.mark.parametrize("override", list(KEY_RULES))
def test_each_per_key_rule_gives_one_message_through_set_and_file(override: str, tmp_path: Path) -> None:
    text = KEY_RULES[override]
    assert _problem_texts([override]) == [text]
    with pytest.raises(ConfigError) as info:
        load_pipeline("uscenes", [override])
    assert str(info.value) == f"--set {override}: {text}"
    rig = tmp_path / "rig.toml"
    rig.write_text(_as_toml([override]))
    with pytest.raises(ConfigError) as info:
        load_pipeline(rig)
    assert str(info.value) == f"{rig}: {text}"


def test_a_checked_definition_is_built_with_its_values_converted(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text('[grid]\nresolution = 1\nx_max = 10\n[qa]\nbands_m = [1, 2, 3]\n[frames]\nbase = "/base_link"\n'
                   '[[static_transforms]]\nparent = "base_link"\nchild = "sonar_link"\ntranslation = [1, 2, 3]\n')
    cfg = load_pipeline(rig)
    assert type(cfg.grid.resolution) is float and type(cfg.grid.x_max) is float and cfg.grid.shape == (10, 15)
    assert cfg.qa.bands_m == (1.0, 2.0, 3.0) and all(type(b) is float for b in cfg.qa.bands_m)
    assert cfg.static_transforms[0].translation == (1.0, 2.0, 3.0)
    assert cfg.static_transforms[0].rpy_deg == (0.0, 0.0, 0.0) and cfg.frames.base == "base_link"
    assert PipelineConfig.from_dict(cfg.to_dict()) == cfg


@dataclasses.dataclass(frozen=True)
class _Demo:
    count: int = 1
    ratio: float = 0.5
    flag: bool = False
    sizes: tuple[int, ...] = (1, 2)

    def __post_init__(self) -> None:
        if self.count < 1:
            raise ValueError("demo.count must be >= 1")


def test_parse_section_still_checks_configs_without_a_schema() -> None:
    """aquabev's experiment configs have no schema: parse_section checks their keys and types."""
    parsed = parse_section(_Demo, {"count": 2, "ratio": 1, "sizes": [3]}, "demo")
    assert parsed == _Demo(count=2, ratio=1.0, sizes=(3,)) and type(parsed.ratio) is float
    cases = {
        "demo: unknown key(s) 'nope'; expected some of count, flag, ratio, sizes": {"nope": 1},
        "demo.count: expected int, got str 'x'": {"count": "x"},
        "demo.ratio: expected float, got bool True": {"ratio": True},
        "demo.flag: expected true/false, got 1": {"flag": 1},
        "demo.sizes: expected a list, got 3": {"sizes": 3},
        "demo: demo.count must be >= 1": {"count": 0},
    }
    for message, data in cases.items():
        with pytest.raises(ConfigError) as info:
            parse_section(_Demo, data, "demo")
        assert str(info.value) == message
    with pytest.raises(ConfigError, match="demo: expected a table, got int"):
        parse_section(_Demo, 3, "demo")


def test_schemas_readme_lists_every_invariant() -> None:
    readme = (Path(__file__).resolve().parents[1] / "schemas" / "README.md").read_text()
    listed = [line[3:-1] for line in readme.splitlines() if line.startswith("- `")]
    assert listed == [i.name for i in INVARIANTS]
