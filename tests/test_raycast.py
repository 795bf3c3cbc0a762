"""Ray casting: hand-derived golden cases, agreement with the supersampled numpy reference,
BevGrid invariants, input errors, and the real Water Linked recording end to end."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from uscenes_tools.accumulate import accumulate, frame_seed
from uscenes_tools.config import AccumulateConfig, GridConfig, load_pipeline
from uscenes_tools.errors import StageError
from uscenes_tools.geometry import flu_reference_rotation, transform_of
from uscenes_tools.raycast import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    BevGrid,
    cell_coordinates,
    raycast_bev,
    raycast_bev_indexed,
    raycast_bev_sampled,
)

GOLDEN = json.loads((Path(__file__).parent / "data" / "raycast_golden.json").read_text())
GRIDS = {name: GridConfig(**spec) for name, spec in GOLDEN["grids"].items()}
SONAR_RECORDING = Path(__file__).resolve().parent / "data" / "real" / "ship_short.sonar"


def _cells(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in np.argwhere(mask)}


@pytest.mark.parametrize("case", GOLDEN["cases"], ids=[c["name"] for c in GOLDEN["cases"]])
@pytest.mark.parametrize("entry", ["paired", "indexed"])
def test_golden_case(case: dict, entry: str) -> None:
    grid = GRIDS[case["grid"]]
    endpoint = np.array([case["endpoint"]], dtype=np.float64)
    origin = np.array([case["origin"]], dtype=np.float64)
    if entry == "paired":
        bev = raycast_bev(endpoint, origin, grid)
    else:
        bev = raycast_bev_indexed(endpoint, origin, np.zeros(1, dtype=np.int16), grid)
    assert _cells(bev.occupied) == {tuple(c) for c in case["occupied"]}
    assert _cells(bev.free) == {tuple(c) for c in case["free"]}


def test_golden_cases_hold_in_float32() -> None:
    """The callers pass float32 points: the face snapping absorbs their rounding too."""
    for case in GOLDEN["cases"]:
        grid = GRIDS[case["grid"]]
        bev = raycast_bev(np.array([case["endpoint"]], np.float32),
                          np.array([case["origin"]], np.float32), grid)
        assert _cells(bev.occupied) == {tuple(c) for c in case["occupied"]}, case["name"]
        assert _cells(bev.free) == {tuple(c) for c in case["free"]}, case["name"]


def test_traversed_cells_do_not_depend_on_direction() -> None:
    rng = np.random.default_rng(7)
    grid = GridConfig()
    for _ in range(200):
        a, b = rng.uniform([-2, -9], [12, 9], size=(2, 1, 2))
        forward, backward = raycast_bev(b, a, grid), raycast_bev(a, b, grid)
        assert _cells(forward.observed) == _cells(backward.observed)


# --- agreement with the brute-force supersampled reference ---------------------------------


def _chords(start: np.ndarray, stop: np.ndarray, cell: tuple[int, int]):
    """(R,) length of each segment (cell units) inside the closed cell box, -1 if it misses."""
    i, j = cell
    delta = stop - start
    t0, t1 = np.zeros(len(start)), np.ones(len(start))
    for p, q in ((-delta[:, 0], start[:, 0] - i), (delta[:, 0], i + 1 - start[:, 0]),
                 (-delta[:, 1], start[:, 1] - j), (delta[:, 1], j + 1 - start[:, 1])):
        with np.errstate(divide="ignore", invalid="ignore"):
            r = q / p
        t0 = np.where(p < 0, np.maximum(t0, r), t0)
        t1 = np.where(p > 0, np.minimum(t1, r), t1)
        t1 = np.where((p == 0) & (q < 0), -1.0, t1)
    return np.where(t1 >= t0, (t1 - t0) * np.hypot(delta[:, 0], delta[:, 1]), -1.0)


def _check_against_sampler(endpoints, origins, grid, step: float) -> None:
    """Exact traversal vs. samples every ``step`` cells along each segment.

    Samples are points of the segments, so every sampled cell must be traversed (up to float
    rounding: a sample can land in a cell the segment only grazes). The sampler can miss a cell only
    where every segment crosses it over a chord shorter than ``step`` (a cut corner): that is
    the tolerance, checked cell by cell, not a count.
    """
    exact = raycast_bev(endpoints, origins, grid)
    sampled = raycast_bev_sampled(endpoints, origins, grid, step_cells=step)
    start, stop = cell_coordinates(origins, grid), cell_coordinates(endpoints, grid)
    np.testing.assert_array_equal(exact.occupied, sampled.occupied)
    for cell in _cells(sampled.free & ~exact.free):
        assert _chords(start, stop, cell).max() <= 1e-9, f"sampler-only cell {cell}"
    extra = _cells(exact.free & ~sampled.free)
    for cell in extra:
        chord = _chords(start, stop, cell).max()
        assert 0.0 <= chord < step + 1e-9, f"cell {cell} has a chord {chord} >= {step}"


def _chords_of_all_cells(start: np.ndarray, stop: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(X, Y) length of one segment (cell units) inside each closed cell box, -1 if it misses."""
    i, j = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    delta = stop - start
    t0, t1 = np.zeros(shape), np.ones(shape)
    for p, q in ((-delta[0], start[0] - i), (delta[0], i + 1 - start[0]),
                 (-delta[1], start[1] - j), (delta[1], j + 1 - start[1])):
        if p == 0:
            t1 = np.where(q < 0, -1.0, t1)
        elif p < 0:
            t0 = np.maximum(t0, q / p)
        else:
            t1 = np.minimum(t1, q / p)
    return np.where(t1 >= t0, (t1 - t0) * np.hypot(*delta), -1.0)


def test_random_single_rays_match_the_chord_oracle() -> None:
    """Brute force over every cell: the segment crosses it over a positive length or not.

    Random rays touch cell faces only on measure-zero sets, so the traversed set must be
    exactly the cells with a positive chord; chords within 1e-9 of zero may go either way.
    """
    rng = np.random.default_rng(10)
    grid = GridConfig()
    for _ in range(200):
        endpoints = rng.uniform([-3, -10], [13, 10], size=(1, 2))
        origins = rng.uniform([-3, -10], [13, 10], size=(1, 2))
        bev = raycast_bev(endpoints, origins, grid)
        chords = _chords_of_all_cells(cell_coordinates(origins, grid)[0],
                                      cell_coordinates(endpoints, grid)[0], grid.shape)
        assert bev.observed[chords > 1e-9].all()
        assert not bev.observed[chords < -0.5].any()


def test_random_single_rays_agree_with_the_sampler() -> None:
    rng = np.random.default_rng(11)
    grid = GridConfig()
    for _ in range(150):
        endpoints = rng.uniform([-3, -10], [13, 10], size=(1, 2))
        origins = rng.uniform([-3, -10], [13, 10], size=(1, 2))
        _check_against_sampler(endpoints, origins, grid, step=1 / 16)


def test_random_ray_bundles_agree_with_the_sampler() -> None:
    """Thousands of rays from a few origins: exercises the skipping of already-free blocks."""
    rng = np.random.default_rng(12)
    grid = GridConfig()
    for _ in range(3):
        origins = rng.normal(0.0, 0.3, size=(3, 2))[rng.integers(0, 3, size=4096)]
        azimuth = rng.uniform(-np.pi / 3, np.pi / 3, size=4096)
        reach = rng.uniform(0.2, 16.0, size=4096)
        endpoints = origins + reach[:, None] * np.stack([np.cos(azimuth), np.sin(azimuth)], axis=1)
        _check_against_sampler(endpoints, origins, grid, step=1 / 8)


def test_odd_grid_matches_sampler() -> None:
    """A grid that is not a multiple of the 8-cell blocks, with its origin off zero."""
    rng = np.random.default_rng(13)
    grid = GridConfig(resolution=0.25, x_min=-1.0, x_max=4.25, y_min=-2.0, y_max=3.25)
    origins = np.repeat(rng.uniform(-2, 5, size=(4, 2)), 300, axis=0)
    endpoints = rng.uniform(-3, 6, size=(1200, 2))
    _check_against_sampler(endpoints, origins, grid, step=1 / 16)


def _union_of_single_rays(endpoints, origins, grid) -> BevGrid:
    """Each ray cast alone (the per-ray walk), then united: what the bundle sweep must give."""
    traversed = np.zeros(grid.shape, dtype=bool)
    occupied = np.zeros(grid.shape, dtype=bool)
    for end, origin in zip(endpoints, origins, strict=True):
        single = raycast_bev(end[None], origin[None], grid)
        traversed |= single.observed
        occupied |= single.occupied
    return BevGrid(occupied=occupied, free=traversed & ~occupied)


@pytest.mark.parametrize(
    ("centre", "spread"),
    [((0.0, 0.0), np.pi / 4),  # the sonar at the grid's back face, 90 deg fan
     ((-1.5, 0.3), np.pi / 5),  # an earlier scan, behind the grid
     ((5.0, 1.0), np.pi),  # inside, rays in every direction (all octants, backward too)
     ((12.0, -9.0), np.pi),  # beyond a corner
     ((-60.0, 2.0), np.pi / 12)],  # far behind: fine slope bins
)
def test_bundle_sweep_equals_the_union_of_single_rays(centre, spread) -> None:
    rng = np.random.default_rng(16)
    grid = GridConfig()
    origins = np.tile(np.asarray(centre), (600, 1))
    azimuth = rng.uniform(-spread, spread, size=600) + (np.pi * 0.75 if centre[0] > 10 else 0.0)
    reach = rng.uniform(0.1, 18.0, size=600) + max(0.0, -centre[0])
    endpoints = origins + reach[:, None] * np.stack([np.cos(azimuth), np.sin(azimuth)], axis=1)
    bundled = raycast_bev_indexed(endpoints, origins[:1], np.zeros(600, np.int64), grid)
    single = _union_of_single_rays(endpoints, origins, grid)
    np.testing.assert_array_equal(bundled.occupied, single.occupied)
    np.testing.assert_array_equal(bundled.free, single.free)


def test_indexed_and_paired_agree() -> None:
    rng = np.random.default_rng(14)
    origins = rng.normal(0.0, 0.1, size=(3, 2)).astype(np.float32)
    scan_index = rng.integers(0, 3, size=5000).astype(np.int16)
    endpoints = rng.uniform([0, -8], [12, 8], size=(5000, 2)).astype(np.float32)
    grid = GridConfig()
    a = raycast_bev_indexed(endpoints, origins, scan_index, grid)
    b = raycast_bev(endpoints, origins[scan_index], grid)
    np.testing.assert_array_equal(a.occupied, b.occupied)
    np.testing.assert_array_equal(a.free, b.free)


BOUNDS_SCRIPT = """
import numpy as np
from uscenes_tools.config import GridConfig
from uscenes_tools.raycast import raycast_bev, raycast_bev_indexed
rng = np.random.default_rng(3)
for grid in (GridConfig(), GridConfig(resolution=0.25, x_min=-1.0, x_max=4.25, y_min=-2.0, y_max=3.25)):
    for centre in ((0.0, 0.0), (5.0, 1.0), (-3.0, 9.0), (20.0, -12.0), (-2000.0, 0.0), (0.3, 7.5)):
        origins = np.array([centre])
        azimuth = rng.uniform(-np.pi, np.pi, 3000)
        reach = rng.uniform(0.0, 30.0, 3000) * (1 + abs(centre[0]) / 10)
        ends = origins + reach[:, None] * np.stack([np.cos(azimuth), np.sin(azimuth)], axis=1)
        ends[::7] = np.round(ends[::7] * 4) / 4  # on faces and corners
        ends[::11] = origins  # zero length
        raycast_bev_indexed(ends, origins, np.zeros(3000, np.int64), grid)
        raycast_bev(ends[:200], np.repeat(origins, 200, axis=0), grid)
"""


@pytest.mark.slow
def test_kernels_stay_in_bounds(tmp_path: Path) -> None:
    """numba does not check indices: run adversarial inputs once with NUMBA_BOUNDSCHECK=1."""
    env = {**os.environ, "NUMBA_BOUNDSCHECK": "1", "NUMBA_CACHE_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-c", BOUNDS_SCRIPT], env=env, check=True, timeout=600,
                   cwd=Path(__file__).resolve().parents[1])


# --- BevGrid --------------------------------------------------------------------------------


def test_bev_grid_invariants() -> None:
    rng = np.random.default_rng(15)
    grid = GridConfig()
    bev = raycast_bev(rng.uniform([0, -8], [12, 8], size=(3000, 2)), np.zeros((3000, 2)), grid)
    assert bev.occupied.shape == bev.free.shape == grid.shape
    assert bev.occupied.dtype == bev.free.dtype == np.bool_
    assert not np.any(bev.occupied & bev.free)
    np.testing.assert_array_equal(bev.observed, bev.occupied | bev.free)
    state = bev.three_state()
    assert state.dtype == np.uint8 and set(np.unique(state)) == {UNKNOWN, FREE, OCCUPIED}
    np.testing.assert_array_equal(state == OCCUPIED, bev.occupied)
    np.testing.assert_array_equal(state == FREE, bev.free)
    back = BevGrid.from_three_state(state)
    np.testing.assert_array_equal(back.occupied, bev.occupied)
    np.testing.assert_array_equal(back.free, bev.free)


def test_bev_grid_rejects_overlap_and_bad_states() -> None:
    both = np.zeros((2, 2), dtype=bool)
    both[0, 0] = True
    with pytest.raises(StageError, match="overlap"):
        BevGrid(occupied=both, free=both.copy())
    with pytest.raises(StageError, match="other than 0, 1, 2"):
        BevGrid.from_three_state(np.array([[0, 3]], dtype=np.uint8))


def test_empty_input_gives_an_unknown_grid() -> None:
    bev = raycast_bev(np.empty((0, 2)), np.empty((0, 2)), GridConfig())
    assert not bev.observed.any()
    assert not raycast_bev_indexed(np.empty((0, 2)), np.zeros((1, 2)), np.empty(0, np.int16),
                                   GridConfig()).observed.any()


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda g: raycast_bev(np.zeros((3, 3)), np.zeros((3, 3)), g), r"endpoints_xy must be \(N, 2\)"),
        (lambda g: raycast_bev(np.array([[1.0, np.nan]]), np.zeros((1, 2)), g), "row 0 is not finite"),
        (lambda g: raycast_bev(np.zeros((2, 2)), np.array([[0.0, 0.0], [3e6, 0.0]]), g),
         "origins_xy row 1 is not finite or beyond"),
        (lambda g: raycast_bev(np.zeros((2, 2)), np.zeros((1, 2)), g), "one origin per return"),
        (lambda g: raycast_bev_indexed(np.zeros((2, 2)), np.zeros((1, 2)), np.array([0, 1]), g),
         r"scan_index spans \[0, 1\] but there are 1 origins"),
        (lambda g: raycast_bev_indexed(np.zeros((2, 2)), np.zeros((1, 2)), np.zeros(2), g),
         "integers"),
    ],
)
def test_bad_input_is_refused(call, message: str) -> None:
    with pytest.raises(StageError, match=message):
        call(GridConfig())


# --- the real recording ----------------------------------------------------------------------


def _recording_cloud():
    from uscenes_tools.rosio.reader import read_streams

    cfg = load_pipeline("wlsonar_native")
    streams = read_streams(SONAR_RECORDING, cfg)
    (mount,) = [t for t in streams.static_transforms if t.child == cfg.frames.sonar]
    # Static sensor: the reference frame is the sonar frame in REP-103 axes for every scan.
    T_ref_sonar = flu_reference_rotation(transform_of(mount))  # its own inverse (a 180 deg roll)
    ref = streams.scans[0].stamp_ns
    cloud = accumulate(streams.scans, [T_ref_sonar] * len(streams.scans), ref, AccumulateConfig(),
                       frame_seed(0, "ship_short", 0, ref))
    return streams, cloud


def test_real_recording_hull_is_occupied_with_free_water_in_front() -> None:
    streams, cloud = _recording_cloud()
    grid = GridConfig()
    assert cloud.points.shape == (16384, 3) and cloud.points_before > 16384
    # Nearest first: the reference scan and the one after it (10,037 + 10,204 returns).
    assert list(cloud.scan_stamps_ns) == [s.stamp_ns for s in streams.scans[:2]]
    # REP-103: the sonar looks forward (+x); its y-right driver axis became y-left.
    driver_y = np.concatenate([s.points[:, 1] for s in streams.scans[:2]])
    assert cloud.points[:, 0].min() > 1.0
    assert np.isclose(np.median(cloud.points[:, 1]), -np.median(driver_y), atol=0.05)

    bev = raycast_bev_indexed(cloud.points[:, :2], cloud.origins[:, :2], cloud.scan_index, grid)
    in_grid = (cloud.points[:, 0] < grid.x_max) & (np.abs(cloud.points[:, 1]) < grid.y_max)
    cells = np.floor(cell_coordinates(cloud.points[in_grid, :2], grid)).astype(int)
    assert _cells(bev.occupied) == {tuple(c) for c in cells}  # occupied = exactly the returns
    assert bev.occupied.sum() > 300

    # Free water in front of the hull: in every 3 deg azimuth bin with returns, the cells well
    # before the nearest return (and past the 0.4 m blind zone) are free, none occupied.
    xc, yc = np.meshgrid((np.arange(100) + 0.5) * 0.1, (np.arange(150) + 0.5) * 0.1 - 7.5, indexing="ij")
    r_cell, az_cell = np.hypot(xc, yc), np.degrees(np.arctan2(yc, xc))
    r_pts = np.hypot(cloud.points[:, 0], cloud.points[:, 1])
    az_pts = np.degrees(np.arctan2(cloud.points[:, 1], cloud.points[:, 0]))
    checked = 0
    for lo in np.arange(-45, 45, 3):
        in_bin = (az_pts >= lo) & (az_pts < lo + 3)
        if in_bin.sum() < 50:
            continue
        front = (az_cell >= lo + 0.5) & (az_cell < lo + 2.5) & (r_cell > 0.4)
        front &= r_cell < r_pts[in_bin].min() - 0.3
        checked += int(front.sum())
        assert bev.free[front].all() and not bev.occupied[front].any(), f"azimuth bin {lo} deg"
    assert checked > 150
    # The hull is 1.8 m away or more: the water up to 1.5 m is free across the whole fan.
    near = (r_cell > 0.5) & (r_cell < 1.5) & (np.abs(az_cell) < 44)
    assert near.sum() > 100 and bev.free[near].all()
    # Behind the farthest return nothing was observed.
    assert not bev.observed[r_cell > r_pts.max() + 0.3].any()
