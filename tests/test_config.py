from pathlib import Path

import pytest

from uscenes_tools.config import PipelineConfig, load_pipeline
from uscenes_tools.errors import ConfigError


def test_bundled_uscenes_definition_matches_contract():
    cfg = load_pipeline("uscenes")
    assert cfg.grid.shape == (100, 150)
    assert (cfg.grid.x_min, cfg.grid.x_max, cfg.grid.y_min, cfg.grid.y_max) == (0.0, 10.0, -7.5, 7.5)
    assert cfg.accumulate.num_points == 16384
    assert (cfg.polar.range_min, cfg.polar.range_max, cfg.polar.azimuth_max_deg) == (0.4, 10.0, 48.0)
    assert cfg.topics.sonar == "/sonar_node/point_cloud"


def test_round_trip_and_digest_is_stable():
    cfg = load_pipeline("uscenes")
    again = PipelineConfig.from_dict(cfg.to_dict())
    assert again == cfg
    assert again.digest() == cfg.digest()
    assert load_pipeline("uscenes", ["grid.resolution=0.2"]).digest() != cfg.digest()


def test_override_changes_derived_shape():
    cfg = load_pipeline("uscenes", ["grid.resolution=0.2", "time.sonar_tolerance_ms=80"])
    assert cfg.grid.shape == (50, 75)
    assert cfg.time.sonar_tolerance_ms == 80


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("grid.cell_size=0.1", "grid: unknown key(s) 'cell_size'"),
        ("grid.resolution='fine'", "grid.resolution: expected a number"),
        ("time.stamp_source='gps'", "stamp_source must be 'header' or 'log'"),
        ("grid.resolution=-1.0", "grid.resolution must be > 0"),
        ("nonsense", "expected section.key=value"),
        ("toplevel_typo=1", "unknown key(s) 'toplevel_typo'"),
    ],
)
def test_bad_keys_and_values_are_named(override, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_pipeline("uscenes", [override])


def test_unknown_pipeline_name_lists_bundled():
    with pytest.raises(ConfigError, match="unknown pipeline 'nope'.*uscenes"):
        load_pipeline("nope")


def test_pipeline_from_path_and_invalid_toml(tmp_path: Path):
    good = tmp_path / "rig.toml"
    good.write_text('name = "rig"\n[grid]\nresolution = 0.05\n')
    assert load_pipeline(good).grid.shape == (200, 300)
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid\n")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_pipeline(bad)
    with pytest.raises(ConfigError, match="does not exist"):
        load_pipeline(tmp_path / "missing.toml")


def test_static_transforms_parsed():
    cfg = load_pipeline("wlsonar_native")
    (st,) = cfg.static_transforms
    assert (st.parent, st.child, st.rpy_deg) == ("base_link", "sonar_link", (180.0, 0.0, 0.0))
