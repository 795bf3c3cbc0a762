"""The simulated sonar against the real Sonar 3D-15 (tests/data/real/ship_short.sonar).

Each statistic of ``uscenes_tools.sonar_stats`` is computed on the real recording and on a
short simulated scene whose surfaces lie at the real recording's ranges
(``sim.sonar_scene.hull_scans``: sensor properties, not scene content), and must land within
+-25 % of the real value or within the real scans' own spread, whichever is wider. Then unit
tests of the statistics on hand-made scans.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uscenes_tools import sonar_stats as ss
from uscenes_tools.records import SonarScan
from uscenes_tools.sim import faults, sonar
from uscenes_tools.sim.sonar_scene import hull_scans

REAL = Path(__file__).resolve().parents[1] / "data" / "real" / "ship_short.sonar"


@pytest.fixture(scope="module")
def real_stats() -> dict[str, ss.Statistic]:
    return {s.name: s for s in ss.sonar_stats(ss.read_range_images(REAL))}


@pytest.fixture(scope="module")
def sim_stats() -> dict[str, ss.Statistic]:
    return {s.name: s for s in ss.sonar_stats(ss.to_range_images(hull_scans(seed=0)))}


STATISTICS = [
    "beams with a return", "P(return | returned last scan)", "P(return | no return last scan)",
    "fully valid 7x7 beam windows", "range noise 1.5-3 m (robust sigma)",
    "range noise 3-5 m (robust sigma)", "range noise 5-8 m (robust sigma)",
    "noise correlation, neighbouring rows", "noise correlation, neighbouring columns",
    "beams whose range jumps > 0.3 m", "beams > 0.3 m in front of 7x7 median",
    "beams > 0.3 m behind 7x7 median", "isolated points at 9-15 m", "scan interval mean",
    "scan interval std", "intensity median", "intensity max (99.9th percentile)",
    "intensity min",
]


def test_the_table_has_every_statistic(real_stats: dict, sim_stats: dict) -> None:
    assert list(real_stats) == STATISTICS == list(sim_stats)


@pytest.mark.parametrize("name", STATISTICS)
def test_simulated_statistic_within_tolerance_of_the_real_one(
        name: str, real_stats: dict, sim_stats: dict) -> None:
    real, sim = real_stats[name], sim_stats[name]
    lo, hi = ss.tolerance(real)
    assert np.isfinite(real.value) and np.isfinite(sim.value)
    assert ss.within_tolerance(real, sim), f"{name}: simulated {sim.value:.4g}, real " \
                                           f"{real.value:.4g}, tolerance {lo:.4g}-{hi:.4g}"


def test_real_recording_values(real_stats: dict) -> None:
    """The real column as the issue measured it (guards the definitions against drift)."""
    assert 61 < real_stats["beams with a return"].value < 66
    assert abs(real_stats["P(return | returned last scan)"].value - 0.81) < 0.01
    assert abs(real_stats["P(return | no return last scan)"].value - 0.35) < 0.01
    assert abs(real_stats["scan interval mean"].value - 166.6) < 0.1
    assert abs(real_stats["intensity median"].value - 51) <= 2


def test_hull_scene_is_deterministic_per_seed() -> None:
    a, b, c = hull_scans(3, 0.5), hull_scans(3, 0.5), hull_scans(4, 0.5)
    assert len(a) == len(b) >= 2
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.intensity, y.intensity)
    assert not np.array_equal(a[0].points, c[0].points)


def test_intensity_is_on_the_device_scale() -> None:
    scans = hull_scans(0, 0.5)
    values = np.concatenate([s.intensity for s in scans])
    assert values.dtype == np.float32
    np.testing.assert_array_equal(values, np.round(values))  # whole 8-bit strengths
    assert values.min() >= 1 and values.max() <= 255


# -- the statistics on hand-made scans --------------------------------------------------------
def _images(ranges: np.ndarray, stamps_ms: list[float] | None = None,
            intensity: np.ndarray | None = None) -> ss.RangeImages:
    """Range images (S, 64, 256) -> scans of points on the 3D-15's beams -> RangeImages."""
    directions = sonar.beam_directions().reshape(-1, 3)
    stamps = stamps_ms or [166.6 * k for k in range(len(ranges))]
    scans = []
    for k, r in enumerate(ranges):
        flat = r.reshape(-1)
        index = np.flatnonzero(flat > 0)
        scans.append(SonarScan(
            stamp_ns=round(stamps[k] * 1e6), log_time_ns=0, frame_id="sonar",
            points=(directions[index] * flat[index, None]).astype(np.float32),
            intensity=None if intensity is None else intensity[k].reshape(-1)[index]))
    return ss.to_range_images(scans)


def test_beam_index_recovers_every_beam() -> None:
    directions = sonar.beam_directions().reshape(-1, 3) * 7.3
    row, col = ss.beam_index(directions, ss.BeamGrid())
    np.testing.assert_array_equal(row * 256 + col, np.arange(64 * 256))


def test_returns_and_their_transitions() -> None:
    r = np.zeros((2, 64, 256))
    r[0, :32] = 4.0  # the top half returns in scan 0
    r[1, :16] = 4.0  # half of it again, and a quarter of the rest
    r[1, 32:40] = 4.0
    im = _images(r)
    np.testing.assert_allclose(ss.return_fraction(im), [0.5, 0.375], atol=1e-4)
    np.testing.assert_allclose(ss.return_after_return(im), [0.5], atol=1e-4)
    np.testing.assert_allclose(ss.return_after_none(im), [0.25], atol=1e-4)


def test_full_windows() -> None:
    r = np.full((1, 64, 256), 3.0)
    assert ss.full_windows(_images(r))[0] == pytest.approx(1.0)
    r[0, ::7, ::7] = 0.0  # one hole in every 7 x 7 block: no window is full
    assert ss.full_windows(_images(r))[0] == pytest.approx(0.0)


def test_range_noise_and_its_correlation() -> None:
    rng = np.random.default_rng(0)
    base = np.full((64, 256), 4.0)
    white = rng.normal(0.0, 0.02, (2, 64, 256))
    im = _images(base + white)
    sigma = ss.range_noise(im, (3.0, 5.0))[0]
    assert sigma == pytest.approx(0.02 * np.sqrt(2), rel=0.05)  # of a difference of two
    assert np.isnan(ss.range_noise(im, (5.0, 8.0))[0])  # nothing at that range
    assert abs(ss.noise_correlation(im, 0)[0]) < 0.05
    shared = np.repeat(rng.normal(0.0, 0.02, (2, 32, 256)), 2, axis=1)  # row pairs equal
    im = _images(base + shared)
    assert ss.noise_correlation(im, 0)[0] == pytest.approx(0.5, abs=0.05)
    assert abs(ss.noise_correlation(im, 1)[0]) < 0.05


def test_jumps_and_offsets_from_the_local_median() -> None:
    r = np.full((2, 64, 256), 4.0)
    r[1, 10, 10] = 5.0  # a jump behind
    r[1, 20, 20] = 3.0  # a jump in front
    im = _images(r)
    assert ss.jump_fraction(im)[0] == pytest.approx(2 / (64 * 256))
    off = ss.off_median_fractions(im)
    np.testing.assert_allclose(off[0], [0.0, 0.0])
    np.testing.assert_allclose(off[1], [1 / (64 * 256), 1 / (64 * 256)])
    offsets = ss.local_median_offsets(r[1])
    assert offsets[10, 10] == pytest.approx(1.0, abs=1e-4)
    assert offsets[20, 20] == pytest.approx(-1.0, abs=1e-4)


def test_isolated_points_at_far_range() -> None:
    r = np.zeros((1, 64, 256))
    r[0, 30, 100:110] = 10.0  # ten neighbours 6 cm apart: none isolated
    r[0, 50, 200] = 12.0  # alone
    assert ss.isolated_fraction(_images(r))[0] == pytest.approx(1 / 11)
    r[0, 50, 200] = 5.0  # not in the 9-15 m band
    assert ss.isolated_fraction(_images(r))[0] == pytest.approx(0.0)


def test_scan_intervals_leave_out_lost_scans() -> None:
    stamps = [0.0, 166.0, 333.0, 666.0, 833.0]  # the fourth scan was lost by the recorder
    im = _images(np.full((5, 64, 256), 2.0), stamps)
    np.testing.assert_allclose(ss.scan_intervals_ms(im), [166.0, 167.0, 167.0], atol=1e-3)


def test_simulated_scan_timing_is_the_devices() -> None:
    times = faults.sonar_schedule(np.random.default_rng(0), 0, 60 * faults.NS)
    intervals = np.diff(times) / 1e6
    assert intervals.mean() == pytest.approx(166.6, abs=0.1)
    assert 0.25 < intervals.std() < 0.45


def test_intensity_statistics() -> None:
    r = np.full((1, 64, 256), 2.0)
    intensity = np.arange(64 * 256, dtype=np.float32).reshape(1, 64, 256) % 101 + 1
    stats = {s.name: s for s in ss.sonar_stats(_images(np.repeat(r, 2, 0),
                                                         intensity=np.repeat(intensity, 2, 0)))}
    assert stats["intensity min"].value == 1
    assert stats["intensity median"].value == pytest.approx(51, abs=1)


def test_tolerance_is_the_wider_of_25_percent_and_the_real_spread() -> None:
    assert ss.tolerance(ss.Statistic("x", 10.0, 9.0, 11.0)) == pytest.approx((7.5, 12.5))
    assert ss.tolerance(ss.Statistic("x", 10.0, 5.0, 20.0)) == pytest.approx((5.0, 20.0))
    assert ss.tolerance(ss.Statistic("x", -0.4, np.nan, np.nan)) == pytest.approx((-0.5, -0.3))
