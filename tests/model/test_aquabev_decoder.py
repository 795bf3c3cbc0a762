"""Causality of the range decoder (Eq. causal): d H[r] / d F[r'] == 0 for every r' > r.

Checked by the full Jacobian and by perturbation, for AquaBEV's decoder (finite receptive
field 1 + sum((k - 1) d)) and the full-range-context ablation (sees every nearer bin), and
shown to fail for the non-causal polar decoder so the check itself can fail.
"""

from __future__ import annotations

import pytest
import torch

from aquabev.config import ModelConfig
from aquabev.hparams import AquaBEVParams
from aquabev.model.decoders import RangeDecoder, SpatialDecoder
from aquabev.model.registry import build_model
from uscenes_tools.config import GridConfig, PolarConfig

C, A, R = 4, 3, 40
DILATIONS, KERNEL = (1, 2, 4, 8), 3


def _jacobian_by_range(decoder: torch.nn.Module) -> torch.Tensor:
    """(R_out, R_in): max over channels and azimuths of |d (w . H[:, :, r]) / d F[:, :, r']|
    for random weights w, one backward pass per output range bin."""
    torch.manual_seed(0)
    decoder = decoder.double()
    field = torch.randn(1, C, A, R, dtype=torch.float64, requires_grad=True)
    out = decoder(field)
    weights = torch.randn_like(out)
    rows = []
    for r in range(R):
        (grad,) = torch.autograd.grad((out[..., r] * weights[..., r]).sum(), field, retain_graph=True)
        rows.append(grad.abs().amax(dim=(0, 1, 2)))
    return torch.stack(rows)


def _range_decoder(mode: str, angular: str = "local") -> RangeDecoder:
    ranges = torch.linspace(0.5, 9.9, R)
    return RangeDecoder(C, DILATIONS, KERNEL, mode, angular, ranges, 0.03, 0.3)


@pytest.mark.parametrize("mode", ["causal", "full_context"])
@pytest.mark.parametrize("angular", ["local", "metric"])
def test_gradient_is_exactly_zero_towards_farther_bins(mode: str, angular: str) -> None:
    jac = _jacobian_by_range(_range_decoder(mode, angular))
    upper = torch.triu(torch.ones(R, R, dtype=torch.bool), diagonal=1)  # r' > r
    assert torch.all(jac[upper] == 0)
    assert torch.all(jac.diagonal() > 0)  # the current bin is seen


def test_aquabev_receptive_field_is_finite_full_context_sees_all_nearer_bins() -> None:
    rf = 1 + sum((KERNEL - 1) * d for d in DILATIONS)
    assert _range_decoder("causal").receptive_field == rf == 31
    jac = _jacobian_by_range(_range_decoder("causal"))
    r = R - 1
    assert torch.all(jac[r, : r - rf + 1] == 0)  # bins farther back than the field: no influence
    assert torch.all(jac[r, r - rf + 1: r + 1] > 0)  # every bin inside the field: influence
    full = _jacobian_by_range(_range_decoder("full_context"))
    lower = torch.tril(torch.ones(R, R, dtype=torch.bool))
    assert torch.all(full[lower] > 0)  # every nearer bin, however far back


def test_non_causal_polar_decoder_fails_the_same_check() -> None:
    jac = _jacobian_by_range(SpatialDecoder(C, DILATIONS, KERNEL))
    upper = torch.triu(torch.ones(R, R, dtype=torch.bool), diagonal=1)
    assert jac[upper].max() > 0


@pytest.mark.parametrize("variant", ["aquabev", "polar_full_context"])
def test_perturbing_farther_bins_leaves_nearer_outputs_unchanged(variant: str) -> None:
    """The assembled decoder + head of the model: polar logits at r <= r0 ignore F[r > r0]."""
    cfg = ModelConfig(variant=variant, encoder="resnet10t", embed_dim=16, num_heads=2,
                      num_cross_layers=1, params=AquaBEVParams(num_azimuth=8, num_range=48))
    model = build_model(cfg, GridConfig(), PolarConfig(), (32, 32)).eval()
    torch.manual_seed(1)
    field = torch.randn(2, 16, 8, 48)
    r0 = 20
    perturbed = field.clone()
    perturbed[..., r0 + 1:] += 5 * torch.randn_like(perturbed[..., r0 + 1:])
    with torch.no_grad():
        before = model.head(model.decoder(field))
        after = model.head(model.decoder(perturbed))
    torch.testing.assert_close(after[..., : r0 + 1], before[..., : r0 + 1], rtol=0, atol=1e-6)
    assert (after[..., r0 + 1:] - before[..., r0 + 1:]).abs().max() > 1e-3
