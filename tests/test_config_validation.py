"""Pipeline definitions are checked in full when loaded (issue 11, point 4 and the ``--set``
message of point 10): every violation of schemas/pipeline.schema.json and of the invariants
it cannot say is listed in one ConfigError, before any log is read, and a violation an
override introduced names the override, not the definition file."""

from __future__ import annotations

from pathlib import Path

import pytest

from uscenes_tools.cli import main
from uscenes_tools.config import PipelineConfig, load_pipeline
from uscenes_tools.errors import ConfigError

# Each bad value of the fault tour, and the words its violation must carry.
BAD = {
    "polar.num_azimuth=0": "polar.num_azimuth must be >= 1, got 0",
    "polar.range_min=12.0": "polar.range_min (12) must be < polar.range_max (10)",
    "store.frames_per_shard=0": "store.frames_per_shard must be >= 1, got 0",
    "store.compression_level=100": "store.compression_level must be <= 22, got 100",
    "grid.resolution=nan": "grid.resolution must be a finite number, got nan",
    "accumulate.num_points=0": "accumulate.num_points must be >= 1, got 0",
}


@pytest.mark.parametrize("override", list(BAD))
def test_each_bad_value_is_refused_naming_the_override(override: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_pipeline("uscenes", [override])
    message = str(info.value)
    assert f"--set {override}: {BAD[override]}" in message
    assert "uscenes.toml" not in message  # the file is not to blame


def test_every_violation_is_listed_in_one_error() -> None:
    with pytest.raises(ConfigError) as info:
        load_pipeline("uscenes", list(BAD))
    message = str(info.value)
    assert message.startswith("7 problems in the pipeline definition: ")  # num_points=0 < min_points too
    for override, words in BAD.items():
        assert f"--set {override}: " in message and words in message
    assert "\n" not in message


def test_invariants_the_schema_cannot_say() -> None:
    cases = {
        "grid.x_max=-1.0": "grid.x_min (0) must be < grid.x_max (-1)",
        "grid.resolution=inf": "grid.resolution must be a finite number, got inf",
        "grid.resolution=20.0": "no cell along x",
        "accumulate.min_points=5000": "accumulate.min_points (5000) must be <= accumulate.num_points",
        "accumulate.z_min=1e10": "accumulate.z_min (1e+10) must be < accumulate.z_max",
        "qa.bands_m=[3.0, 1.0]": "qa.bands_m must increase",
        "polar.num_azimuth=3.0": "polar.num_azimuth: expected an integer, got float 3.0",
    }
    for override, words in cases.items():
        with pytest.raises(ConfigError, match=words.replace("(", r"\(").replace(")", r"\)").replace("+", r"\+")):
            load_pipeline("uscenes", [override, "accumulate.num_points=4096"] if "min_points" in override
                          else [override])
    with pytest.raises(ConfigError, match=r"time.window_before_ms \+ time.window_after_ms must be > 0"):
        load_pipeline("uscenes", ["time.window_before_ms=0", "time.window_after_ms=0"])


def test_a_bad_file_names_the_file(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    rig.write_text("[polar]\nrange_min = 5.0\nrange_max = 1.0\nnum_range = 0\n[grid]\nresolution = nan\n")
    with pytest.raises(ConfigError) as info:
        load_pipeline(rig, ["store.frames_per_shard=0"])
    message = str(info.value)
    assert message.startswith("4 problems in the pipeline definition: ")
    assert f"{rig}: polar.range_min (5) must be < polar.range_max (1)" in message
    assert f"{rig}: polar.num_range must be >= 1, got 0" in message
    assert f"{rig}: grid.resolution must be a finite number, got nan" in message
    assert "--set store.frames_per_shard=0: store.frames_per_shard must be >= 1" in message


def test_definitions_read_back_from_attributes_are_checked_too() -> None:
    data = load_pipeline("uscenes").to_dict()
    data["polar"]["range_max"] = float("nan")
    with pytest.raises(ConfigError, match="pipeline definition: polar.range_max must be a finite number"):
        PipelineConfig.from_dict(data)


@pytest.mark.parametrize("override", [*BAD, "polar.num_azimut=3"])
def test_cli_refuses_before_reading_any_log(tmp_path: Path, override: str, capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    from uscenes_tools.build import console, session, workers

    def no_log_may_be_read(*args: object, **kwargs: object) -> None:
        raise AssertionError("a log was read before the definition was checked")

    monkeypatch.setattr(workers, "read_streams", no_log_may_be_read)  # where they are looked up
    monkeypatch.setattr(session, "discover_scenes", no_log_may_be_read)
    monkeypatch.setattr(console, "discover_scenes", no_log_may_be_read)
    with pytest.raises(SystemExit) as exit_info:
        main(["build-targets", "--session", "4", "--raw-root", str(tmp_path), "--out", str(tmp_path / "out"),
              "--workers", "1", "--set", override])
    assert exit_info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and f"--set {override}: " in lines[0]
    assert not (tmp_path / "out").exists()


def test_qa_overrides_of_a_stored_definition_name_the_override(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from uscenes_tools.qa.report import session_pipeline

    reader = SimpleNamespace(attrs={"pipeline": load_pipeline("uscenes").to_dict()}, path=tmp_path / "session_04")
    assert session_pipeline(reader, ["qa.min_points_warn=10"]).qa.min_points_warn == 10  # type: ignore[arg-type]
    with pytest.raises(ConfigError) as info:
        session_pipeline(reader, ["qa.max_drop_fraction_fail=2.0"])  # type: ignore[arg-type]
    assert str(info.value) == ("--set qa.max_drop_fraction_fail=2.0: qa.max_drop_fraction_fail must be <= 1, "
                               "got 2.0")
