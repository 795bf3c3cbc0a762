"""The experiment config: each variant's hyper-parameters in its own table, ``--set`` spellings,
one report of every range problem naming the dotted key and the value, and the registry and the
tables naming the same variants."""

from __future__ import annotations

from pathlib import Path

import pytest

from aquabev.config import ExperimentConfig, ModelConfig, load_config
from aquabev.hparams import VARIANT_SECTIONS, AquaBEVParams, PriorParams, VoxFormerParams
from aquabev.model.registry import VARIANTS, build_model
from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError


def test_every_registered_variant_owns_a_table() -> None:
    assert sorted(VARIANTS) == sorted(VARIANT_SECTIONS)


def test_a_variant_reads_its_own_table_and_drops_the_inherited_ones() -> None:
    cfg = load_config("tiny_voxformer", ["model.voxformer.num_proposals=64"])
    assert isinstance(cfg.model.params, VoxFormerParams) and cfg.model.params.num_proposals == 64
    resolved = cfg.to_dict()["model"]
    assert "voxformer" in resolved and "aquabev" not in resolved  # tiny's [model.aquabev] is not read
    assert resolved["voxformer"]["height_bins"] == 2 and "num_proposals" not in resolved
    assert load_config("tiny").model.params.cartesian_cell_bias  # the tiny AquaBEV reads it


def test_a_typo_in_another_variants_table_is_still_an_error() -> None:
    with pytest.raises(ConfigError, match=r"model\.aquabev: unknown key\(s\) 'num_azimut'"):
        load_config("voxformer", ["model.aquabev.num_azimut=3"])
    with pytest.raises(ConfigError, match=r"model\.voxformer\.num_proposals: expected int"):
        load_config("paper", ['model.voxformer.num_proposals="many"'])


def test_a_key_of_the_old_flat_model_table_says_where_it_went() -> None:
    with pytest.raises(ConfigError, match=r"model\.num_proposals moved to model\.voxformer\.num_proposals"):
        load_config("voxformer", ["model.num_proposals=64"])
    with pytest.raises(ConfigError, match=r"model\.prior_threshold moved to model\.prior\.threshold"):
        load_config("prior", ["model.prior_threshold=0.3"])
    with pytest.raises(ConfigError, match=r"model\.bev_stride moved to model\.<variant>\.bev_stride \(surroundocc"):
        load_config("paper", ["model.bev_stride=4"])


def test_every_range_problem_is_reported_at_once_with_its_key_and_value(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_config("voxformer", ["model.voxformer.z_min_m=5.0", "model.embed_dim=190", "data.flip_prob=1.5",
                                  "train.lr=0.0"])
    message = str(info.value)
    assert "voxformer.toml: 4 problems" in message
    for part in ("model.embed_dim = 190: must be divisible by num_heads (model.num_heads = 6)",
                 "model.voxformer.z_min_m = 5.0: must be < z_max_m (model.voxformer.z_max_m = 3.0)",
                 "data.flip_prob = 1.5: must be in [0, 1]", "train.lr = 0.0: must be > 0"):
        assert part in message
    with pytest.raises(ConfigError, match=r"model\.prior\.threshold = 1\.0: must be in \(0, 1\)"):
        load_config("prior", ["model.prior.threshold=1.0"])
    with pytest.raises(ConfigError, match="model.input_norm = 'grey': must be one of dataset, per_image"):
        load_config("tiny", ['model.input_norm="grey"'])


def test_a_model_config_built_in_python_passes_the_same_checks() -> None:
    cfg = ModelConfig(variant="aquabev", embed_dim=17, num_heads=2, params=AquaBEVParams(num_range=0))
    with pytest.raises(ConfigError, match=r"model\.embed_dim = 17.*model\.aquabev\.num_range = 0"):
        build_model(cfg, GridConfig(), PolarConfig(), (32, 48))
    with pytest.raises(ConfigError, match=r"variant 'voxformer' reads \[model\.voxformer\] \(VoxFormerParams\)"):
        ModelConfig(variant="voxformer", params=PriorParams())
    assert ModelConfig(variant="occformer").params.window == 5  # the variant's defaults


def test_the_resolved_config_round_trips() -> None:
    for name in ("tiny", "prior", "tiny_voxformer", "gaussianformer"):
        cfg = load_config(name)
        assert ExperimentConfig.from_dict(cfg.to_dict()) == cfg
