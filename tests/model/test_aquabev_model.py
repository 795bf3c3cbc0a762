"""Every registered variant honours the BevModel contract; the paper config trains a step on
CPU; checkpoints round-trip; encoder weights load from a local file; the prior fits."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import timm
import torch

from aquabev.checkpoint import load_model, save_checkpoint
from aquabev.config import ModelConfig, load_config
from aquabev.geometry import synthetic_geometry
from aquabev.hparams import VARIANT_SECTIONS, AquaBEVParams
from aquabev.model.encoder import ImageEncoder
from aquabev.model.prior import PriorCounts, PriorModel
from aquabev.model.registry import VARIANTS, build_model
from aquabev.train import make_optimizer
from uscenes_tools.config import GridConfig, PolarConfig
from uscenes_tools.errors import ConfigError

GRID, POLAR = GridConfig(), PolarConfig()
IMAGE = (32, 48)


def _tiny(variant: str, **params) -> ModelConfig:
    """A small network of ``variant``; ``params`` set AquaBEV's table (its family only)."""
    table = AquaBEVParams(num_azimuth=16, num_range=24, **params) if VARIANT_SECTIONS[variant] == "aquabev" else None
    return ModelConfig(variant=variant, encoder="resnet10t", embed_dim=16, num_heads=2, num_cross_layers=1,
                       params=table)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_contract(variant: str) -> None:
    torch.manual_seed(0)
    model = build_model(_tiny(variant), GRID, POLAR, IMAGE)
    images = torch.rand(2, 3, *IMAGE) * 255
    out = model(images, synthetic_geometry(2, IMAGE))  # every caller passes the batch geometry
    assert out.logits.shape == (2, *GRID.shape) and torch.isfinite(out.logits).all()
    assert model.valid.shape == GRID.shape and model.valid.dtype == torch.bool
    target = (torch.rand(2, *GRID.shape) > 0.9).float()
    parts = model.loss(out, target, torch.ones_like(target))
    assert parts["loss"].ndim == 0 and torch.isfinite(parts["loss"])
    if model.trainable:
        parts["loss"].backward()
        grads = [p.grad for p in model.parameters() if p.requires_grad]
        assert all(g is not None for g in grads) and any(float(g.abs().sum()) > 0 for g in grads)
    else:
        assert not list(model.parameters())


def test_loss_ignores_unknown_and_out_of_sector_cells() -> None:
    model = build_model(_tiny("aquabev"), GRID, POLAR, IMAGE)
    out = model(torch.rand(1, 3, *IMAGE) * 255)
    target = torch.zeros(1, *GRID.shape)
    weight = torch.zeros_like(target)
    weight[0, 50, 75] = 1.0
    base = model.loss(out, target, weight)["loss"]
    flipped = target.clone()
    flipped[0, 10, 10] = 1.0  # unobserved cell
    flipped[0, 0, 0] = 1.0
    weight_outside = weight.clone()
    weight_outside[0, 0, 0] = 1.0  # observed but outside the sector
    assert not bool(model.valid[0, 0])
    torch.testing.assert_close(model.loss(out, flipped, weight_outside)["loss"], base)


@pytest.mark.slow
def test_paper_config_builds_and_trains_one_step_on_cpu() -> None:
    """ConvNeXt-B, C = 192, 96 x 96 polar queries; batch 2 at a small input to stay fast."""
    cfg = load_config("paper", ["data.image_height=64", "data.image_width=96"])
    assert (cfg.model.encoder, cfg.model.embed_dim, cfg.model.params.num_azimuth, cfg.model.params.num_range) == \
        ("convnext_base", 192, 96, 96)
    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = build_model(cfg.model, GRID, POLAR, cfg.data.image_size)
    assert 85e6 < sum(p.numel() for p in model.encoder.backbone.parameters()) < 90e6
    optimizer = make_optimizer(model, cfg)
    images = torch.rand(2, 3, *cfg.data.image_size) * 255
    target = (torch.rand(2, *GRID.shape) > 0.95).float()
    before = model.head.logit.weight.detach().clone()
    out = model(images)
    assert out.polar_logits.shape == (2, 96, 96)
    loss = model.loss(out, target, torch.ones_like(target))["loss"]
    loss.backward()
    optimizer.step()
    assert not torch.equal(before, model.head.logit.weight)
    assert time.perf_counter() - t0 < 120  # generous: a shared CI machine


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    cfg = load_config("tiny", ['model.variant="polar_metric_angular"', 'model.encoder="resnet10t"',
                               "model.embed_dim=16", "model.num_heads=2", "model.aquabev.num_azimuth=16",
                               "model.aquabev.num_range=24", "data.image_height=32", "data.image_width=48"])
    model = build_model(cfg.model, GRID, POLAR, cfg.data.image_size).eval()
    save_checkpoint(tmp_path / "best.pt", model, cfg, epoch=3)
    loaded, loaded_cfg, payload = load_model(tmp_path / "best.pt")
    assert loaded_cfg == cfg and payload["epoch"] == 3
    images = torch.rand(1, 3, *cfg.data.image_size) * 255
    with torch.no_grad():
        torch.testing.assert_close(loaded(images).logits, model(images).logits)



def test_checkpoint_whose_weights_do_not_fit_is_refused_naming_the_file(tmp_path: Path) -> None:
    from uscenes_tools.errors import FormatError

    cfg = load_config("tiny", ['model.encoder="resnet10t"', "model.embed_dim=16", "model.num_heads=2",
                               "model.aquabev.num_azimuth=16", "model.aquabev.num_range=24"])
    model = build_model(cfg.model, GRID, POLAR, cfg.data.image_size)
    save_checkpoint(tmp_path / "best.pt", model, cfg, epoch=1)
    payload = torch.load(tmp_path / "best.pt", weights_only=True)
    payload["model"] = {k.replace("proj.0.0.", "proj.0."): v for k, v in payload["model"].items()}  # v1 layout
    torch.save(payload, tmp_path / "old.pt")
    with pytest.raises(FormatError, match=r"old\.pt: weights do not match the 'aquabev' network"):
        load_model(tmp_path / "old.pt")

def test_encoder_weights_from_a_local_file(tmp_path: Path) -> None:
    reference = timm.create_model("resnet10t", pretrained=False)
    path = tmp_path / "resnet10t.pth"
    torch.save(reference.state_dict(), path)
    encoder = ImageEncoder("resnet10t", 16, (-1,), IMAGE, pretrained=str(path))
    torch.testing.assert_close(encoder.backbone.conv1[0].weight, reference.conv1[0].weight)
    with pytest.raises(ConfigError, match="not a file"):
        ImageEncoder("resnet10t", 16, (-1,), IMAGE, pretrained=str(tmp_path / "missing.pth"))
    with pytest.raises(ConfigError, match="no model"):
        ImageEncoder("no_such_net", 16, (-1,), IMAGE)


def test_prior_fits_frequency_and_maps_its_threshold_to_one_half() -> None:
    grid = GridConfig(resolution=1.0, x_min=0.0, x_max=4.0, y_min=-2.0, y_max=2.0)
    prior = PriorModel(grid, PolarConfig(range_min=0.1, range_max=10.0, azimuth_max_deg=89.0))
    occupied = np.zeros((4, 4), np.int64)
    observed = np.full((4, 4), 10, np.int64)
    occupied[1, 1], occupied[2, 2], occupied[3, 3] = 8, 3, 1  # frequencies 0.8, 0.3, 0.1
    counts = PriorCounts(occupied, observed, occupied, observed)
    prior.fit(counts, threshold=0.5, choose_threshold=False)
    prob = torch.sigmoid(prior(torch.zeros(1, 3, 8, 8)).logits[0])
    assert (prob > 0.5).nonzero().tolist() == [[1, 1]]
    prior.fit(counts, threshold=0.5, choose_threshold=True)
    predicted = (torch.sigmoid(prior(torch.zeros(1, 3, 8, 8)).logits[0]) > 0.5).nonzero().tolist()
    # Visible IoU of {0.8}: 8/(10+3+1)=0.57; of {0.8, 0.3}: 11/(20+1)=0.52; of all three: 12/30
    assert predicted == [[1, 1]]


@pytest.mark.parametrize("variant", ["aquabev", "cartesian"])
def test_init_from_prior_starts_the_cell_bias_at_the_training_frequency(variant: str) -> None:
    """The per-cell bias holds logit(frequency) (resampled to the model's grid); the image part
    keeps its random init, so the first step already trains the encoder."""
    model = build_model(_tiny(variant), GRID, POLAR, IMAGE)
    x = torch.arange(GRID.shape[0], dtype=torch.float32)[:, None].expand(GRID.shape) / GRID.shape[0]
    frequency = 0.1 + 0.8 * x  # grows with forward distance, from 0.1 to 0.9
    model.init_from_prior(frequency)
    bias = torch.sigmoid(model.head.cell_bias.detach())
    assert float(model.head.logit.bias.detach()) == 0.0
    assert float(bias.min()) > 0.05 and float(bias.max()) < 0.95 and float(bias.std()) > 0.1
    if variant == "aquabev":  # polar rows are azimuth, columns range: grows along range
        assert (bias[:, 1:] >= bias[:, :-1] - 1e-4).all()
    _assert_first_step_reaches_the_encoder(model)


def _assert_first_step_reaches_the_encoder(model) -> None:
    target = (torch.rand(2, *GRID.shape) > 0.5).float()
    loss = model.loss(model(torch.rand(2, 3, *IMAGE) * 255), target, torch.ones_like(target))["loss"]
    loss.backward()
    grads = [p.grad for p in model.encoder.parameters() if p.grad is not None]
    assert grads and sum(float(g.abs().sum()) for g in grads) > 0


def test_cartesian_cell_bias_starts_at_the_prior_at_full_resolution() -> None:
    """With ``cartesian_cell_bias`` the prior sits on the Cartesian grid exactly (its logits,
    so the 0.5-threshold decision is ``frequency > 0.5``) and the polar head adds only the
    image-dependent part."""
    cfg = _tiny("aquabev", cartesian_cell_bias=True)
    model = build_model(cfg, GRID, POLAR, IMAGE).eval()
    frequency = torch.rand(GRID.shape, generator=torch.Generator().manual_seed(0))
    model.init_from_prior(frequency)
    bias = model.cartesian_bias.detach()
    torch.testing.assert_close(bias, torch.logit(frequency.clamp(0.02, 0.98)))
    assert ((bias > 0) == (frequency > 0.5)).all()
    assert float(model.head.cell_bias.detach().abs().max()) == 0.0
    with torch.no_grad():
        out = model(torch.rand(1, 3, *IMAGE) * 255)
    torch.testing.assert_close(out.logits[0] - bias, model.warp(out.polar_logits)[0])
    model.train()
    _assert_first_step_reaches_the_encoder(model)
    assert model.cartesian_bias.grad is not None



def test_azimuth_attention_prior_points_each_azimuth_at_its_own_image_columns() -> None:
    """Left is left: the leftmost azimuth (the last bin, +azimuth_max) attends most to the
    leftmost tokens, the rightmost to the rightmost, the centre to the centre; every range bin
    of an azimuth shares its row; the free heads start without a bias."""
    from aquabev.model.polar import AzimuthAttentionPrior

    prior = AzimuthAttentionPrior(POLAR, num_heads=4)
    columns = torch.linspace(0.0, 1.0, 21)
    bias = prior.bias(columns).detach()[0].view(4, POLAR.num_azimuth, POLAR.num_range, 21)
    bias = bias - bias.amax(dim=-1, keepdim=True)  # the softmax-invariant per-query constant
    sharp, free = bias[0], bias[-1]
    assert float(columns[sharp[-1, 0].argmax()]) == 0.0  # +48 deg (left) -> left edge
    assert float(columns[sharp[0, 0].argmax()]) == 1.0  # -48 deg (right) -> right edge
    middle = POLAR.num_azimuth // 2
    assert abs(float(columns[sharp[middle, 0].argmax()]) - 0.5) <= 0.05
    assert torch.equal(sharp[:, :1].expand_as(sharp), sharp)  # the same for every range bin
    assert float(free.abs().max()) < 1e-4
    exact = -torch.nn.functional.softplus(prior.raw_sharpness.detach())[:, None, None] * (
        columns[None, None, :] - (0.5 - 0.5 * prior.azimuth)[None, :, None]) ** 2
    torch.testing.assert_close(bias[:, :, 0], exact - exact.amax(dim=-1, keepdim=True), atol=1e-4, rtol=0)


def test_attention_prior_channels_equal_an_additive_bias() -> None:
    """The extra query/key channels change the attention exactly as adding the bias to its
    logits would."""
    from aquabev.model.polar import AzimuthAttentionPrior, CrossAttentionLayer

    torch.manual_seed(0)
    polar = PolarConfig(num_azimuth=6, num_range=5)
    prior, layer = AzimuthAttentionPrior(polar, num_heads=2), CrossAttentionLayer(8, 2, 2.0)
    queries, tokens = torch.randn(3, 30, 8), torch.randn(3, 7, 8)
    columns = torch.rand(7)
    got = layer(queries, tokens, prior(columns))
    q = layer.to_q(layer.norm_q(queries)).view(3, 30, 2, 4).transpose(1, 2)
    k, v = layer.to_kv(layer.norm_kv(tokens)).view(3, 7, 2, 2, 4).permute(2, 0, 3, 1, 4)
    attn = torch.softmax(q @ k.transpose(-1, -2) / 2.0 + prior.bias(columns), dim=-1)
    attended = layer.out((attn @ v).transpose(1, 2).reshape(3, 30, 8))
    want = queries + attended
    want = want + layer.mlp(layer.norm_mlp(want))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)


def test_azimuth_attention_prior_is_learned_with_one_column_per_token() -> None:
    """The prior's gain and sharpness get a gradient, and the encoder reports one column in
    (0, 1) for every token it returns."""
    cfg = _tiny("aquabev", azimuth_attention_prior=True)
    model = build_model(cfg, GRID, POLAR, IMAGE)
    images = torch.rand(2, 3, *IMAGE) * 255
    out = model(images)
    out.logits[:, model.valid].sum().backward()
    assert model.attention_prior.gain.grad is not None and model.attention_prior.raw_sharpness.grad.abs().sum() > 0
    _, columns = model.encoder.tokens_and_columns(images)
    assert columns.shape[0] == model.encoder(images).shape[1] and 0 < columns.min() < columns.max() < 1


def test_image_tokens_carry_the_image_not_only_their_position() -> None:
    """At random init the tokens must differ between images by a fair share of their spread
    (the projection's GroupNorm puts features on the scale of the position encoding; without
    it the share was 3 % and every query read the same tokens whatever the image)."""
    torch.manual_seed(0)
    encoder = ImageEncoder("resnet10t", 32, (-2, -1), IMAGE, input_norm="per_image").eval()
    with torch.no_grad():
        tokens = encoder(torch.rand(8, 3, *IMAGE) * 255)
    between_images = tokens.std(dim=0).mean() / tokens.std()
    assert between_images > 0.15

def test_retinex_removes_smooth_illumination() -> None:
    """A lamp hotspot multiplies the scene by a smooth field; retinex + per-image
    normalisation sees (nearly) the same image with and without it."""
    encoder = ImageEncoder("resnet10t", 16, (-1,), (64, 112), input_norm="retinex")
    gen = torch.Generator().manual_seed(0)
    scene = 40 + 150 * torch.rand(1, 3, 64, 112, generator=gen)
    rows = torch.linspace(-1, 1, 64).view(1, 1, 64, 1)
    cols = torch.linspace(-1, 1, 112).view(1, 1, 1, 112)
    lamp = 0.3 + 0.7 * torch.exp(-(rows ** 2 + cols ** 2) / 0.8)
    lit, flat = encoder.normalise(scene * lamp), encoder.normalise(scene)
    inner = (slice(None), slice(None), slice(8, -8), slice(8, -8))  # blur edges reflect
    assert (lit - flat)[inner].abs().mean() < 0.15 * flat[inner].abs().mean()
    per_image = ImageEncoder("resnet10t", 16, (-1,), (64, 112), input_norm="per_image")
    naive = per_image.normalise(scene * lamp) - per_image.normalise(scene)
    assert naive[inner].abs().mean() > 3 * (lit - flat)[inner].abs().mean()


def test_per_image_normalisation_removes_colour_cast() -> None:
    encoder = ImageEncoder("resnet10t", 16, (-1,), IMAGE, input_norm="per_image")
    images = torch.rand(1, 3, *IMAGE) * 100
    tinted = images * torch.tensor([0.5, 1.2, 0.8]).view(1, 3, 1, 1) + torch.tensor([30.0, 5.0, 0.0]).view(1, 3, 1, 1)
    torch.testing.assert_close(encoder.normalise(tinted), encoder.normalise(images), rtol=1e-4, atol=1e-4)
    with pytest.raises(ConfigError, match="input_norm"):
        ImageEncoder("resnet10t", 16, (-1,), IMAGE, input_norm="whiten")


def test_luminance_normalisation_ignores_the_water_colour() -> None:
    """Grey input, the same in all three channels, unchanged by brightness and contrast."""
    encoder = ImageEncoder("resnet10t", 16, (-1,), IMAGE, input_norm="luminance")
    grey = torch.rand(1, 1, *IMAGE) * 100
    images = grey.expand(-1, 3, -1, -1).clone()
    out = encoder.normalise(images)
    assert torch.equal(out[:, 0], out[:, 1]) and torch.equal(out[:, 1], out[:, 2])
    torch.testing.assert_close(encoder.normalise(images * 1.7 + 20), out, rtol=1e-4, atol=1e-4)


def test_unknown_variant_and_bad_config_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="registered"):
        build_model(ModelConfig(variant="no_such_method"), GRID, POLAR, IMAGE)
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "tiny"\n[model]\nembed_dims = 3\n')
    with pytest.raises(ConfigError, match="embed_dims"):
        load_config(bad)
    bad.write_text('base = "tiny"\n[train]\nepochs = "many"\n')
    with pytest.raises(ConfigError, match="train.epochs"):
        load_config(bad)
    assert load_config("polar_survival").model.params.survival_weight == 0.1
    assert load_config("polar", ["train.epochs=2"]).train.epochs == 2
