"""Polar -> Cartesian warp: orientation (a hot polar bin lands at its angle and range; positive
azimuth = left = larger j), sector validity, gradients."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from aquabev.model.polar import polar_bin_centres
from aquabev.model.warp import PolarToCartesian, cell_centres
from uscenes_tools import masks
from uscenes_tools.config import GridConfig, PolarConfig

GRID = GridConfig()
POLAR = PolarConfig()


@pytest.mark.parametrize(("a", "k"), [(10, 30), (85, 60), (48, 40), (70, 90), (20, 80)])
def test_hot_polar_bin_lands_at_its_angle_and_range(a: int, k: int) -> None:
    # Beyond ~3 m a 1 deg bin is at least half a cell wide, so some cell centre samples it.
    warp = PolarToCartesian(GRID, POLAR)
    polar = torch.zeros(1, POLAR.num_azimuth, POLAR.num_range)
    polar[0, a, k] = 1.0
    cart = warp(polar)[0]
    i, j = divmod(int(cart.argmax()), cart.shape[1])
    assert float(cart[i, j]) > 0.25
    azimuth, ranges = polar_bin_centres(POLAR)
    x, y = cell_centres(GRID)
    theta, r = math.atan2(y[i, j], x[i, j]), math.hypot(x[i, j], y[i, j])
    dtheta = 2 * math.radians(POLAR.azimuth_max_deg) / POLAR.num_azimuth
    dr = (POLAR.range_max - POLAR.range_min) / POLAR.num_range
    assert abs(theta - float(azimuth[a])) <= dtheta and abs(r - float(ranges[k])) <= dr
    assert bool(warp.valid[i, j])
    expected_j = (float(ranges[k]) * math.sin(float(azimuth[a])) - GRID.y_min) / GRID.resolution
    assert abs(j + 0.5 - expected_j) <= 2.0


def test_left_is_left() -> None:
    """The highest azimuth bins (positive angles) land at large j (y > 0, left)."""
    warp = PolarToCartesian(GRID, POLAR)
    polar = torch.zeros(1, POLAR.num_azimuth, POLAR.num_range)
    polar[0, -10:, :] = 1.0  # the ten leftmost bins
    cart = warp(polar)[0]
    _, y = cell_centres(GRID)
    hot = cart > 0.5
    assert hot.any() and bool((y[hot] > 0).all())
    assert float(azimuth_of_index(POLAR, -1)) > 0


def azimuth_of_index(polar: PolarConfig, index: int) -> float:
    return float(polar_bin_centres(polar)[0][index])


def test_sector_validity_and_constant_maps() -> None:
    warp = PolarToCartesian(GRID, POLAR)
    x, y = cell_centres(GRID)
    r, theta = torch.hypot(x, y), torch.rad2deg(torch.atan2(y, x))
    assert not warp.valid[r < POLAR.range_min].any()
    assert not warp.valid[theta.abs() > POLAR.azimuth_max_deg + 1e-9].any()
    assert warp.valid[(r > 1) & (r < 9) & (theta.abs() < 45)].all()
    cart = warp(torch.full((2, POLAR.num_azimuth, POLAR.num_range), 3.0))
    torch.testing.assert_close(cart[:, warp.valid], torch.full_like(cart[:, warp.valid], 3.0))


def test_gradients_reach_the_polar_logits() -> None:
    warp = PolarToCartesian(GRID, PolarConfig(num_azimuth=24, num_range=24))
    polar = torch.zeros(1, 24, 24, requires_grad=True)
    (warp(polar)[0][warp.valid]).sum().backward()
    assert (polar.grad > 0).float().mean() > 0.9  # nearly every bin feeds some valid cell


def test_model_sector_is_the_targets_sector_on_the_outer_edge() -> None:
    # A grid with one cell centre exactly at range_max: the targets include it (r <= r_max), so
    # the model's valid mask must too (one definition, uscenes_tools.masks.sector_mask).
    grid, polar = GridConfig(resolution=0.5, y_min=-7.25, y_max=7.25), PolarConfig(range_max=9.75)
    expected = masks.sector_mask(grid, polar)
    x, y = masks.cell_centres(grid)
    assert expected[np.isclose(np.hypot(x, y), polar.range_max)].sum() == 1
    assert np.array_equal(PolarToCartesian(grid, polar).valid.numpy(), expected)
