"""The levers of issue 24 (robustness to an unseen site), each off by default: the water
augmentation (``data.water``), the prior gate (``model.aquabev.prior_gate``) and the smoothed
selection rule (``train.selection``). Fast: no training beyond one short CLI run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from aquabev.cli import main
from aquabev.config import load_config
from aquabev.geometry import CameraGeometry, synthetic_geometry
from aquabev.model.registry import build_model
from aquabev.train import apply_selection, select_epoch, smoothed_scores
from aquabev.water import seabed_distance, water_augment
from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

SIZE = (32, 56)


def _geometry(batch: int) -> CameraGeometry:
    return synthetic_geometry(batch, SIZE)


# --- water augmentation ---------------------------------------------------------------------


def test_seabed_distance_grows_towards_the_horizon_and_stops_at_the_far_end() -> None:
    t = seabed_distance(_geometry(1), SIZE, torch.tensor([1.5]), max_distance=10.0, reference_pitch_deg=15.0)
    column = t[0, 0, :, SIZE[1] // 2]
    assert t.shape == (1, 1, *SIZE)
    assert torch.all(column[1:] <= column[:-1] + 1e-5), "nearer towards the bottom of the image"
    assert float(column.max()) <= 10.0 + 1e-5 and float(column.min()) > 1.5 - 1e-5
    higher = seabed_distance(_geometry(1), SIZE, torch.tensor([3.0]), max_distance=10.0)
    assert float(higher[0, 0, -1].mean()) > float(t[0, 0, -1].mean()), "a higher camera sees the seabed farther"


def test_water_augmentation_is_off_at_zero_and_keeps_shape_range_and_clean_frames() -> None:
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(16, 3, *SIZE, generator=gen) * 255
    assert water_augment(images, _geometry(16), 0.0, gen) is images
    out = water_augment(images, _geometry(16), 1.0, torch.Generator().manual_seed(1))
    assert out.shape == images.shape and float(out.min()) >= 0 and float(out.max()) <= 255
    changed = (out - images).abs().flatten(1).amax(1) > 0
    assert 0 < int(changed.sum()) < 16, "some frames murkier, about a quarter left as they are"
    again = water_augment(images, _geometry(16), 1.0, torch.Generator().manual_seed(1))
    assert torch.equal(out, again), "seeded: the same water for the same generator"


def test_water_takes_the_far_image_more_than_the_near() -> None:
    """Extra attenuation over the distance: the far rows (near the horizon) lose more of their
    contrast than the near ones (the bottom of the image)."""
    gen = torch.Generator().manual_seed(0)
    base = torch.rand(1, 3, *SIZE, generator=gen) * 200 + 20
    images = base.repeat(64, 1, 1, 1)
    out = water_augment(images, _geometry(64), 1.0, torch.Generator().manual_seed(3))
    murky = (out - images).abs().flatten(1).amax(1) > 0

    def contrast(x: torch.Tensor, rows: slice) -> torch.Tensor:
        part = x[:, :, rows].mean(1)
        return part.flatten(1).std(1) / part.flatten(1).mean(1).clamp(min=1e-3)

    h = SIZE[0]
    far, near = slice(h // 2 - 4, h // 2 + 2), slice(h - 6, h)
    ratio_far = (contrast(out, far) / contrast(images, far))[murky]
    ratio_near = (contrast(out, near) / contrast(images, near))[murky]
    assert float(ratio_far.median()) < float(ratio_near.median())


# --- the prior gate -------------------------------------------------------------------------


def _gated(gate: bool = True):
    cfg = load_config("tiny", ['model.encoder="resnet10t"', "model.embed_dim=16", "model.num_heads=2",
                               "model.num_cross_layers=1", "model.aquabev.num_azimuth=12",
                               "model.aquabev.num_range=12", f"model.aquabev.prior_gate={str(gate).lower()}"])
    torch.manual_seed(0)
    return build_model(cfg.model, GridConfig(resolution=0.2), PolarConfig(), SIZE)


def test_the_gate_is_returned_and_mixes_image_and_prior_logits() -> None:
    model = _gated()
    frequency = torch.rand(model.grid_spec.shape)
    model.init_from_prior(frequency)
    out = model(torch.rand(2, 3, *SIZE) * 255)
    gate, image = out.aux["gate"], out.aux["image_logits"]
    assert gate.shape == out.logits.shape and float(gate.detach().min()) > 0 and float(gate.detach().max()) < 1
    assert torch.allclose(out.logits, model.prior_logits + gate * (image - model.prior_logits), atol=1e-5)
    with torch.no_grad():  # a closed gate answers the prior exactly
        model.gate.logit.bias.fill_(-60.0)
    closed = model(torch.rand(2, 3, *SIZE) * 255)
    assert torch.allclose(closed.logits, model.prior_logits.expand_as(closed.logits), atol=1e-5)


def test_the_gate_learns_and_is_an_option_of_the_family_only() -> None:
    model = _gated()
    model.init_from_prior(torch.rand(model.grid_spec.shape))
    out = model(torch.rand(2, 3, *SIZE) * 255)
    loss = model.loss(out, torch.rand_like(out.logits).round(), torch.ones_like(out.logits))["loss"]
    loss.backward()
    assert model.gate.logit.weight.grad is not None and float(model.gate.logit.weight.grad.abs().sum()) > 0
    assert "prior_logits" in model.state_dict()
    plain = _gated(False)
    assert plain.gate is None and "prior_logits" not in plain.state_dict()
    assert plain(torch.rand(1, 3, *SIZE) * 255).aux is None
    assert load_config("paper").model.params.prior_gate is False


def test_the_gate_needs_the_prior_it_falls_back_to(shard_root: Path, tmp_path: Path) -> None:
    cfg = load_config("tiny", ["model.aquabev.prior_gate=true", "train.init_from_prior=false"])
    from aquabev.train import train

    with pytest.raises(ConfigError, match="init_from_prior"):
        train(cfg, shard_root, tmp_path / "run", device="cpu", progress=False)


# --- selection ------------------------------------------------------------------------------


def test_smoothed_selection_prefers_a_stable_plateau_to_a_lucky_peak() -> None:
    scores = [0.50, 0.56, 0.49, 0.54, 0.55, 0.52]
    assert select_epoch(scores, "best") == 2
    assert select_epoch(scores, "smoothed", 3) == 5
    assert smoothed_scores(scores, 3)[0] == pytest.approx((0.50 + 0.56) / 2)
    assert select_epoch(scores, "smoothed", 1) == 2, "a window of one is the plain best"
    assert select_epoch([0.5, math.nan, 0.4], "smoothed", 3) in (1, 2)
    with pytest.raises(ValueError):
        select_epoch([], "best")


def test_selection_rule_is_checked() -> None:
    with pytest.raises(ConfigError, match="train.selection"):
        load_config("tiny", ['train.selection="luckiest"'])
    with pytest.raises(ConfigError, match="data.water"):
        load_config("tiny", ["data.water=2.0"])


@pytest.mark.slow
def test_cli_smoothed_selection_keeps_every_epoch_and_picks_one(shard_root: Path, tmp_path: Path) -> None:
    from test_aquabev_train import TINY

    run = tmp_path / "run"
    main(["train", "--shards", str(shard_root), "--config", "tiny", "--out", str(run), "--set", "train.epochs=2",
          "--set", "train.max_steps_per_epoch=2", "--set", 'train.selection="smoothed"', "--set", "data.water=1.0",
          "--set", "model.aquabev.prior_gate=true", *TINY])
    assert sorted(p.name for p in (run / "epochs").iterdir()) == ["epoch_001.pt", "epoch_002.pt"]
    chosen = json.loads((run / "selection.json").read_text())
    assert chosen["rule"] == "smoothed" and chosen["epoch"] in (1, 2)
    best = torch.load(run / "best.pt", weights_only=True)
    assert best["epoch"] == chosen["epoch"]
    assert apply_selection(run, "best", 1) == select_epoch(chosen["scores"], "best")


# --- the gate's gain and its contrast input ---------------------------------------------------


def test_band_contrast_sees_a_flattened_far_image() -> None:
    from aquabev.model.gate import band_contrast

    images = torch.rand(1, 3, *SIZE, generator=torch.Generator().manual_seed(0)) * 200 + 20
    flat_top = images.clone()
    flat_top[:, :, : SIZE[0] // 2] = 0.1 * flat_top[:, :, : SIZE[0] // 2] + 100
    before, after = band_contrast(images, 4)[0], band_contrast(flat_top, 4)[0]
    assert after.shape == (5,) and torch.isfinite(after).all()
    assert torch.all(after[:2] < before[:2] - 1.0), "the flattened top bands lose their contrast"
    assert torch.allclose(after[2:4], before[2:4]), "the bottom bands are untouched"
    assert after[4] < before[4], "and the whole image some"


def test_gain_and_visibility_leave_the_untrained_gate_alone_and_learn() -> None:
    extra = ["model.aquabev.prior_gate_gain=10.0", "model.aquabev.prior_gate_visibility_bands=4"]
    cfg = load_config("tiny", ['model.encoder="resnet10t"', "model.embed_dim=16", "model.num_heads=2",
                               "model.num_cross_layers=1", "model.aquabev.num_azimuth=12",
                               "model.aquabev.num_range=12", "model.aquabev.prior_gate=true", *extra])
    torch.manual_seed(0)
    strong = build_model(cfg.model, GridConfig(resolution=0.2), PolarConfig(), SIZE)
    plain = _gated()
    frequency = torch.rand(plain.grid_spec.shape)
    plain.init_from_prior(frequency)
    strong.init_from_prior(frequency)
    images = torch.rand(2, 3, *SIZE) * 255
    assert torch.allclose(strong(images).aux["gate"], plain(images).aux["gate"], atol=1e-5), \
        "the same start at every gain, and the contrast weights start at zero"
    out = strong(images)
    strong.loss(out, torch.rand_like(out.logits).round(), torch.ones_like(out.logits))["loss"].backward()
    assert float(strong.gate.visibility_weight.grad.abs().sum()) > 0
    with pytest.raises(ConfigError, match="prior_gate_gain"):
        load_config("tiny", ["model.aquabev.prior_gate_gain=0.0"])
