"""Checkpoints that older code wrote still load and compute what they computed then
(``tests/model/data/checkpoint_v2/README.md`` says how each file was made)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from aquabev.checkpoint import load_model
from aquabev.geometry import synthetic_geometry

DATA = Path(__file__).parent / "data" / "checkpoint_v2"
EXPECTED = json.loads((DATA / "expected.json").read_text())
IMAGE_SEED, TARGET_SEED = 2, 3  # the seeds the writing script used
# What the script set in each (the flat [model] keys of version 2), where this code keeps it.
MAPPED = {
    "prior": {"threshold": 0.3, "fit_threshold": True},
    "polar_survival": {"num_azimuth": 12, "num_range": 16, "dilations": (1, 2), "decoder_kernel": 5,
                       "survival_weight": 0.25, "metric_length_scale_m": 0.45, "cartesian_stride": 3,
                       "cartesian_cell_bias": True, "azimuth_attention_prior": True},
    "voxformer": {"bev_stride": 4, "height_bins": 2, "num_proposals": 24, "depth_bins": 12, "depth_min_m": 0.7,
                  "depth_max_m": 9.5, "z_min_m": -2.5, "z_max_m": 2.0, "num_points": 3, "aux_weight": 0.7},
}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_version_2_checkpoint_loads_and_gives_the_recorded_logits(name: str) -> None:
    model, cfg, payload = load_model(DATA / f"{name}.pt")
    assert payload["version"] == 2 and payload["epoch"] == 7
    size = tuple(payload["model_args"]["image_size"])
    assert size == cfg.data.image_size
    images = torch.rand(1, 3, *size, generator=torch.Generator().manual_seed(IMAGE_SEED)) * 255
    shape = model.grid_spec.shape
    target = (torch.rand(1, *shape, generator=torch.Generator().manual_seed(TARGET_SEED)) > 0.8).float()
    with torch.no_grad():
        out = model(images, synthetic_geometry(1, size))
        loss = model.loss(out, target, torch.ones_like(target))
    expected = EXPECTED[name]
    torch.testing.assert_close(out.logits[0].double(), torch.tensor(expected["logits"], dtype=torch.float64),
                               rtol=1e-4, atol=1e-4)
    assert sorted(loss) == sorted(expected["loss"])
    for part, value in expected["loss"].items():
        assert float(loss[part]) == pytest.approx(value, rel=1e-4, abs=1e-4), part


@pytest.mark.parametrize("name", sorted(MAPPED))
def test_version_2_model_keys_move_into_the_variants_table(name: str) -> None:
    """Both copies of the flat table (``model_args`` and ``config``) are mapped; the keys of
    other variants (``window``, ``num_gaussians`` in the VoxFormer file) are dropped."""
    model, cfg, _ = load_model(DATA / f"{name}.pt")
    params = cfg.model.params
    assert {k: getattr(params, k) for k in MAPPED[name]} == MAPPED[name]
    if name == "polar_survival":  # the network is built from the mapped model_args
        assert (model.survival_weight, model.polar_spec.num_azimuth) == (0.25, 12)
    if name == "voxformer":
        assert (model.num_proposals, model.aux_weight, model.z_range) == (24, 0.7, (-2.5, 2.0))
    assert sorted(cfg.to_dict()["model"]) == sorted(["variant", "encoder", "pretrained", "input_norm", "feature_levels",
                                                       "embed_dim", "num_heads", "num_cross_layers", "mlp_ratio",
                                                       cfg.model.section])
