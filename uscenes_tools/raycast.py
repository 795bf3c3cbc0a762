"""First-return ray casting on the BEV grid: exact 2-D traversal, occupied wins over free.

Every return ``E`` of a scan with origin ``O`` (both projected on the horizontal plane of the
reference frame, REP-103: x forward, y left) marks

- **occupied** the cell that contains ``E``, and
- **free** every cell that contains a point of the segment ``O -> E``;

a cell that is both is occupied. All other cells are unknown.

Conventions (contract, see ``docs/raycasting.md``)
--------------------------------------------------
Cell units: ``u = (x - x_min) / res``, ``v = (y - y_min) / res`` (computed as ``(x - x_min) *
(1 / res)``); cell ``(i, j)`` is the half-open square ``[i, i+1) x [j, j+1)`` in cell units,
``i`` indexes x (forward), ``j`` indexes y (left). A point belongs to exactly one cell,
``(floor(u), floor(v))``, so

- a coordinate on a cell face belongs to the cell on the face's high side: ``x = x_min + 3 res``
  is in cell ``i = 3``; ``x = x_max`` is outside the grid;
- the traversed set is the set of cells that contain a point of the closed segment. It does not
  depend on the ray's direction. Through a cell corner ``(k, l)`` (cell units) the ray visits
  the corner's own cell ``(k, l)``, the cell whose lower corner it is. A ray going up-right
  through the corner (from cell ``(k-1, l-1)`` to ``(k, l)``) therefore visits neither side
  neighbour; a ray going down-right (from ``(k-1, l)`` to ``(k, l-1)``) visits ``(k, l)`` too.
- Decimal inputs: a cell coordinate within ``FACE_SNAP_CELLS`` (1e-4 cell, 10 um at 0.1 m) of an
  integer is snapped onto it, so that ``x = 0.3`` on a 0.1 m grid (2.9999999999999996 cells in
  binary) is on the face it names instead of 1e-16 before it. The snapped segment is then
  traversed exactly, in float64: cell boundaries are decided by comparing the line's
  coordinate at each face with integers, the only rounding being that of the line itself.
- Clipping is done in index space: only the columns of the grid are visited and cells outside
  it are cut, which is the segment clipped to the grid box without re-rounding entry points.
  Origins outside the grid and returns beyond it need nothing else; a return outside the grid
  marks no occupied cell. A zero-length ray marks only its cell, occupied.

How (see the kernel section): a ray is walked along its major axis, one column at a time, one
or two minor cells per column (|slope| <= 1): the same cell set as Amanatides-Woo. The many
rays of one scan origin are swept together, column by column, marking per column only the
cells between the extreme rays of each chain of rays that lie less than a cell apart there;
that is exactly the union of the single-ray walks (tested) at a fraction of the work. Coordinates
beyond ``MAX_ABS_METRES`` are refused.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import GridConfig
from .errors import StageError
from .targets_format import FREE, OCCUPIED, UNKNOWN

logger = logging.getLogger(__name__)


# Cell coordinates closer than this to an integer are snapped onto the face (see module doc).
FACE_SNAP_CELLS = 1e-4
# Coordinates beyond this are refused: a pose or range error upstream, and cell indices of such
# points would not fit the kernels' integers.
MAX_ABS_METRES = 1e6


@dataclass(frozen=True)
class BevGrid:
    """Result of ray casting on a ``GridConfig`` grid. Cell (i, j): i along x, j along y."""

    occupied: np.ndarray  # (X, Y) bool
    free: np.ndarray  # (X, Y) bool, disjoint from occupied (occupied wins)

    def __post_init__(self) -> None:
        if self.occupied.shape != self.free.shape or self.occupied.ndim != 2:
            raise StageError(
                f"BevGrid: occupied {self.occupied.shape} and free {self.free.shape} must be "
                "the same (X, Y) shape"
            )
        if self.occupied.dtype != np.bool_ or self.free.dtype != np.bool_:
            raise StageError(
                f"BevGrid: expected bool arrays, got {self.occupied.dtype} and {self.free.dtype}"
            )
        if np.any(self.occupied & self.free):
            raise StageError("BevGrid: free and occupied overlap; occupied must win over free")

    @classmethod
    def from_three_state(cls, state: np.ndarray) -> BevGrid:
        """(X, Y) uint8 of UNKNOWN / FREE / OCCUPIED -> BevGrid."""
        bad = ~np.isin(state, (UNKNOWN, FREE, OCCUPIED))
        if np.any(bad):
            raise StageError(f"three-state grid holds values other than 0, 1, 2: {np.unique(state[bad])}")
        return cls(occupied=state == OCCUPIED, free=state == FREE)

    def three_state(self) -> np.ndarray:
        """(X, Y) uint8: 0 unknown, 1 free, 2 occupied."""
        return self.free.view(np.uint8) + OCCUPIED * self.occupied.view(np.uint8)

    @property
    def observed(self) -> np.ndarray:
        """(X, Y) bool observation mask M: occupied or free."""
        return self.occupied | self.free


def raycast_bev(endpoints_xy: np.ndarray, origins_xy: np.ndarray, grid: GridConfig) -> BevGrid:
    """Cast one ray per return, each from its own origin.

    endpoints_xy: (N, 2) float32/float64 returns on the horizontal plane of the reference frame.
    origins_xy: (N, 2) float32/float64, the origin of each return's scan (rows may repeat).
    Prefer ``raycast_bev_indexed`` when many rays share an origin: it converts each origin once.
    """
    endpoints = _checked_xy(endpoints_xy, "endpoints_xy")
    origins = _checked_xy(origins_xy, "origins_xy")
    if origins.shape[0] != endpoints.shape[0]:
        raise StageError(
            f"raycast_bev: origins_xy has {origins.shape[0]} rows, endpoints_xy {endpoints.shape[0]}; "
            "expected one origin per return (or use raycast_bev_indexed)"
        )
    nx, ny = grid.shape
    occ, free = _cast_paired(endpoints, origins, float(grid.x_min), float(grid.y_min),
                             1.0 / grid.resolution, nx, ny)
    return BevGrid(occupied=occ.view(np.bool_), free=free.view(np.bool_))


def raycast_bev_indexed(
    endpoints_xy: np.ndarray, origins_xy: np.ndarray, scan_index: np.ndarray, grid: GridConfig
) -> BevGrid:
    """Cast one ray per return from the origin of its scan.

    endpoints_xy: (N, 2) float32/float64 returns on the horizontal plane of the reference frame.
    origins_xy: (S, 2) float32/float64 scan origins in the same frame.
    scan_index: (N,) integer, row of ``origins_xy`` for each return.
    """
    endpoints = _checked_xy(endpoints_xy, "endpoints_xy")
    origins = _checked_xy(origins_xy, "origins_xy")
    index = np.asarray(scan_index)
    if index.shape != (endpoints.shape[0],) or not np.issubdtype(index.dtype, np.integer):
        raise StageError(
            f"raycast_bev_indexed: scan_index must be ({endpoints.shape[0]},) integers, "
            f"got {index.shape} {index.dtype}"
        )
    if index.size and (index.min() < 0 or index.max() >= origins.shape[0]):
        raise StageError(
            f"raycast_bev_indexed: scan_index spans [{index.min()}, {index.max()}] but there are "
            f"{origins.shape[0]} origins"
        )
    nx, ny = grid.shape
    occ, free = _cast_indexed(endpoints, origins, np.ascontiguousarray(index, dtype=np.int64),
                              float(grid.x_min), float(grid.y_min), 1.0 / grid.resolution, nx, ny)
    return BevGrid(occupied=occ.view(np.bool_), free=free.view(np.bool_))


def cell_coordinates(xy: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(N, 2) metres -> (N, 2) float64 cell units ``(u, v)`` with face snapping (module doc).

    ``np.floor`` of the result gives the cell index; the ray caster uses the same numbers.
    """
    xy = np.asarray(xy, dtype=np.float64)
    cells = np.empty_like(xy)
    inverse_resolution = 1.0 / grid.resolution  # as the kernels compute it, bit for bit
    cells[:, 0] = (xy[:, 0] - grid.x_min) * inverse_resolution
    cells[:, 1] = (xy[:, 1] - grid.y_min) * inverse_resolution
    nearest = np.floor(cells + 0.5)
    return np.where(np.abs(cells - nearest) <= FACE_SNAP_CELLS, nearest, cells)


def raycast_bev_sampled(
    endpoints_xy: np.ndarray, origins_xy: np.ndarray, grid: GridConfig, step_cells: float = 0.25,
    chunk_rays: int = 2048,
) -> BevGrid:
    """Straightforward numpy reference: sample each segment every ``step_cells`` and mark cells.

    Same inputs and conventions as ``raycast_bev``. Samples are points of the segment, so every
    cell it marks is also traversed exactly; it misses cells the segment crosses over a chord
    shorter than ``step_cells``. Used as the brute-force reference in tests and as the
    baseline in ``benchmarks/bench_raycast.py``; far too slow for the pipeline.
    """
    start = cell_coordinates(_checked_xy(origins_xy, "origins_xy"), grid)
    stop = cell_coordinates(_checked_xy(endpoints_xy, "endpoints_xy"), grid)
    nx, ny = grid.shape
    free = np.zeros((nx, ny), dtype=bool)
    for first in range(0, stop.shape[0], chunk_rays):
        rows = slice(first, first + chunk_rays)
        _mark_samples(free, start[rows], stop[rows], step_cells)
    occupied = np.zeros((nx, ny), dtype=bool)
    inside = _inside(stop, nx, ny)
    cells = np.floor(stop[inside]).astype(np.int64)
    occupied[cells[:, 0], cells[:, 1]] = True
    return BevGrid(occupied=occupied, free=free & ~occupied)


def _mark_samples(free: np.ndarray, start: np.ndarray, stop: np.ndarray, step: float) -> None:
    """Mark the cells of samples ``start + t (stop - start)``, t = k / (n - 1), in ``free``."""
    delta = stop - start
    counts = np.ceil(np.hypot(delta[:, 0], delta[:, 1]) / step).astype(np.int64) + 1
    ray = np.repeat(np.arange(counts.size), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    t = k / np.repeat(np.maximum(counts - 1, 1), counts)
    samples = start[ray] + t[:, None] * delta[ray]
    cells = np.floor(samples[_inside(samples, *free.shape)]).astype(np.int64)
    free[cells[:, 0], cells[:, 1]] = True


def _inside(cells: np.ndarray, nx: int, ny: int) -> np.ndarray:
    u, v = cells[:, 0], cells[:, 1]
    return (u >= 0) & (u < nx) & (v >= 0) & (v < ny)


def _checked_xy(xy: np.ndarray, name: str) -> np.ndarray:
    """(N, 2) -> (N, 2) float64 C-contiguous, finite and within MAX_ABS_METRES.

    One dtype for the kernels: a single compiled specialisation (the float32 -> float64 copy of
    16,384 points costs ~10 us, a second JIT compilation seconds).
    """
    arr = np.asarray(xy)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise StageError(f"ray casting: {name} must be (N, 2), got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    # max and min rather than abs: no temporary array. NaN fails the comparisons.
    if arr.size and not (arr.max() <= MAX_ABS_METRES and arr.min() >= -MAX_ABS_METRES):
        bad = int(np.flatnonzero(~(np.abs(arr) <= MAX_ABS_METRES).all(axis=1))[0])
        raise StageError(f"ray casting: {name} row {bad} is not finite or beyond "
                         f"{MAX_ABS_METRES:g} m: {arr[bad].tolist()}")
    return arr


# --- numba kernels -------------------------------------------------------------------------
# Kernels work in cell units on flat uint8 grids of (nx + 1) x (ny + 1) cells (row stride
# ny + 1; the extra row and column are cut off at the end). A ray is handled along its major
# axis ``a`` (x when |du| >= |dv|, else y), minor axis ``b``, on the line
# ``b(a) = b_O + (a - a_O) * slope`` through its origin O, |slope| <= 1, so that in column i
# (a in [i, i+1)) it covers one or two minor cells. Per column of a ray:
#   - the origin's column: every ray of the origin covers the origin's cell, so the union over
#     the rays of one group (origin, axis, direction, slope sign) is the interval between the
#     cells of its extreme slopes (``_mark_origin_column``);
#   - interior columns, crossed face to face: ``_sweep_bundle`` for many rays at once (exactly
#     the union of the per-ray ``_walk_interior``);
#   - the endpoint's column: the endpoint's own cell is occupied (or outside the grid), so only
#     the cell where the ray enters that column is marked, ray by ray.
MIN_BUNDLE = 48  # rays of one group worth a sweep; fewer are walked one by one
MAX_BINS = 1 << 14  # a sweep needs ~2.2 slope bins per column of distance to the origin
# Rays closer than CHAIN_GAP / |i - a_O| in slope cover adjacent cells in column i; below 1 by
# far more than the float rounding of the line's coordinates.
CHAIN_GAP = 0.9
NUM_GROUPS = 8  # per origin: axis (x, y) x direction (-, +) x slope (<= 0, > 0)


@njit(cache=True, nogil=True, inline="always")
def _to_cells(value, low, inverse_resolution):
    """Metres -> cell units, snapped onto a face within FACE_SNAP_CELLS (as ``cell_coordinates``)."""
    c = (value - low) * inverse_resolution
    nearest = math.floor(c + 0.5)
    if abs(c - nearest) <= FACE_SNAP_CELLS:
        return float(nearest)
    return c


@njit(cache=True, nogil=True, inline="always")
def _line(b_origin, a_origin, slope, a):
    """Minor coordinate of the ray's line at major coordinate ``a`` (one expression everywhere)."""
    return b_origin + (a - a_origin) * slope


@njit(cache=True, nogil=True, inline="always")
def _span(b_closed, b_other, other_open):
    """Minor cells (lo, hi) of a column's piece of a segment, from b at the piece's two ends.

    ``b_closed`` is at an end that belongs to the column; ``b_other`` at the other end, which
    is excluded when ``other_open`` (the exit face a = i + 1 belongs to the next column). An
    excluded end at a larger b does not reach that integer's cell: ceil(b) - 1.
    """
    lo = math.floor(b_closed)
    if other_open and b_other > b_closed:
        return lo, max(math.ceil(b_other) - 1, lo)
    other = math.floor(b_other)
    return min(lo, other), max(lo, other)


@njit(cache=True, nogil=True, inline="always")
def _mark_span(free, i, lo, hi, n_major, n_minor, stride_major, stride_minor):
    """free[column i, minor cells lo..hi], both clipped to the grid, = 1."""
    if 0 <= i < n_major:
        base = i * stride_major
        for j in range(max(lo, 0), min(hi, n_minor - 1) + 1):
            free[base + j * stride_minor] = 1


@njit(cache=True, nogil=True, inline="always")
def _group_of(axis, step, slope):
    return (axis * 2 + (1 if step > 0 else 0)) * 2 + (1 if slope > 0.0 else 0)


@njit(cache=True, nogil=True, inline="always")
def _group_axes(group, origin_u, origin_v, nx, ny):
    """-> a_o, b_o, n_major, n_minor, stride_major, stride_minor, step, sign of a group."""
    step = 1 if (group // 2) % 2 else -1
    sign = 1.0 if group % 2 else -1.0
    if group // 4 == 0:
        return origin_u, origin_v, nx, ny, ny + 1, 1, step, sign
    return origin_v, origin_u, ny, nx, 1, ny + 1, step, sign


@njit(cache=True, nogil=True, inline="always")
def _interior_range(c_o, step, c_e, n_major):
    """Interior columns (strictly between the origin's and the end's), clipped to the grid.

    -> (first column, last step d): column ``first + step * d`` for d in 0..last; last < 0: none.
    """
    if step > 0:
        first = max(c_o + 1, 0)
        return first, min(c_e - 1, n_major - 1) - first
    first = min(c_o - 1, n_major - 1)
    return first, first - max(c_e + 1, 0)


@njit(cache=True, nogil=True, inline="always")
def _end_face_cell(b_o, a_o, slope, b_e, c_e, step):
    """Minor cell where a ray enters its endpoint's column (the endpoint's own cell aside).

    Forward it enters through the face a = c_e, which belongs to the column; backward through
    a = c_e + 1, which does not (the open end of ``_span``).
    """
    if step > 0:
        return math.floor(_line(b_o, a_o, slope, c_e))
    lo, hi = _span(b_e, _line(b_o, a_o, slope, c_e + 1), True)
    return hi if lo == math.floor(b_e) else lo


@njit(cache=True, nogil=True, inline="always")
def _mark_interior_column(free, i, b_o, a_o, slope, n_major, n_minor, stride_major, stride_minor):
    lo, hi = _span(_line(b_o, a_o, slope, i), _line(b_o, a_o, slope, i + 1), True)
    _mark_span(free, i, lo, hi, n_major, n_minor, stride_major, stride_minor)


@njit(cache=True, nogil=True)
def _walk_interior(free, b_o, a_o, slope, first, step, last_step, n_major, n_minor,
                   stride_major, stride_minor):
    """The interior columns of one ray, one by one (the reference for ``_sweep_bundle``)."""
    for d in range(last_step + 1):
        _mark_interior_column(free, first + step * d, b_o, a_o, slope, n_major, n_minor,
                              stride_major, stride_minor)


# --- the bundle sweep ------------------------------------------------------------------------
# Rays of one origin that share the major axis, the direction along it and the sign of their
# slope are swept column by column together. In column i, ray p covers minor cells [lo, hi]
# that are monotone in the slope, and two rays whose lines are less than one cell apart there,
# |i - a_O| * |slope_q - slope_p| < 1, cover overlapping or adjacent cells. So the union over a
# chain of such rays is the single interval from the first ray's cells to the last one's: only
# the two end rays of each chain need computing. Slopes are binned (bins half the chain
# tolerance CHAIN_GAP / |i - a_O| at the group's farthest column), rays leave when the sweep
# passes their last interior column, and the list of non-empty bins gives the chains: runs of
# consecutive non-empty bins, joined across empty bins when the exact slope gap is still small
# enough. Within a bin, the rays still active are a prefix (rays reaching farthest come first),
# so a bin's extreme active slopes are running extremes: O(1) per bin and column.


@njit(cache=True, nogil=True, inline="always")
def _bins_of(rays, keys, last_steps, nbins):
    """Rays by slope bin (CSR: members, starts, keeping the order of ``rays`` within a bin), each
    bin's reach (its rays' last step), and the bin of each ray of ``rays`` (by position)."""
    starts = np.zeros(nbins + 1, dtype=np.int64)
    reach = np.full(nbins, -1, dtype=np.int64)
    bin_of = np.empty(rays.size, dtype=np.int64)
    for p in range(rays.size):
        k = rays[p]
        b = min(int(keys[k] * nbins), nbins - 1)
        bin_of[p] = b
        starts[b + 1] += 1
        reach[b] = max(reach[b], last_steps[k])
    for b in range(nbins):
        starts[b + 1] += starts[b]
    fill = starts[:-1].copy()
    members = np.empty(rays.size, dtype=np.int64)
    for p in range(rays.size):
        members[fill[bin_of[p]]] = rays[p]
        fill[bin_of[p]] += 1
    return members, starts, reach, bin_of


@njit(cache=True, nogil=True)
def _sweep_bundle(free, rays, keys, last_steps, sign, b_o, a_o, first, step, n_major, n_minor,
                  stride_major, stride_minor):
    """Mark the interior columns of a bundle of rays; False if it would need too many bins.

    rays: (m,) indices into keys (|slope|; slope = sign * key) and last_steps (the ray's last
    interior column is first + step * last_step). Equivalent to ``_walk_interior`` per ray.
    """
    max_step = 0
    for k in rays:
        max_step = max(max_step, last_steps[k])
    farthest = max(abs(first - a_o), abs(first + step * max_step - a_o)) + 2.0
    # Rays in the same or adjacent bins are less than 2 / nbins apart in slope: a chain.
    nbins = math.ceil(2.0 * farthest / CHAIN_GAP)
    if nbins > MAX_BINS:
        return False
    order = _farthest_first(rays, last_steps, max_step)
    members, starts, reach, bin_of = _bins_of(order, keys, last_steps, nbins)
    low, high = _prefix_extremes(members, starts, keys)
    active_end = starts[1:].copy()  # bin b's active rays: members[starts[b]:active_end[b]]
    alive = np.flatnonzero(reach >= 0)  # non-empty bins, in slope order
    num_alive = alive.size
    run_last = np.empty(nbins, dtype=np.int64)  # per run of consecutive bins: its last's position
    _mark_runs(alive, num_alive, run_last)
    _, drop_starts = _group_members(reach, max_step + 1)  # bins by reach: when the sweep drops them
    active = order.size  # rays order[:active] reach the current step (order: farthest first)
    for d in range(max_step + 1):
        while active > 0 and last_steps[order[active - 1]] < d:  # stopped at the previous column
            active -= 1
            active_end[bin_of[active]] -= 1
        if d > 0 and drop_starts[d] > drop_starts[d - 1]:  # bins left without an active ray go
            num_alive = _keep_reaching(alive, num_alive, reach, d)
            _mark_runs(alive, num_alive, run_last)
        i = first + step * d
        tolerance = CHAIN_GAP / (abs(i - a_o) + 1.0)
        _mark_chains(free, alive, run_last, num_alive, low, high, active_end, tolerance, sign, b_o,
                     a_o, i, n_major, n_minor, stride_major, stride_minor)
    return True


@njit(cache=True, nogil=True, inline="always")
def _keep_reaching(alive, num_alive, reach, d):
    """Compact ``alive[:num_alive]`` in place to the bins with a ray reaching step d."""
    kept = 0
    for q in range(num_alive):
        if reach[alive[q]] >= d:
            alive[kept] = alive[q]
            kept += 1
    return kept


@njit(cache=True, nogil=True, inline="always")
def _mark_runs(alive, num_alive, run_last):
    """``run_last[q]`` = position in ``alive`` of the last bin of the run of consecutive bins
    that starts at position q (set for run starts only)."""
    q = 0
    while q < num_alive:
        last = q
        while last + 1 < num_alive and alive[last + 1] == alive[last] + 1:
            last += 1
        run_last[q] = last
        q = last + 1


@njit(cache=True, nogil=True, inline="always")
def _farthest_first(rays, last_steps, max_step):
    """``rays`` by last step, largest first (a counting sort: steps are at most a grid's size)."""
    positions, _ = _group_members(last_steps[rays], max_step + 1)
    return rays[positions[::-1]]


@njit(cache=True, nogil=True, inline="always")
def _prefix_extremes(members, starts, keys):
    """Per bin, the lowest and highest key of its first 1, 2, ... members (running min / max)."""
    low = np.empty(members.size)
    high = np.empty(members.size)
    for b in range(starts.size - 1):
        lo, hi = 2.0, -1.0
        for p in range(starts[b], starts[b + 1]):
            lo = min(lo, keys[members[p]])
            hi = max(hi, keys[members[p]])
            low[p], high[p] = lo, hi
    return low, high


@njit(cache=True, nogil=True, inline="always")
def _mark_chains(free, alive, run_last, num_alive, low, high, active_end, tolerance, sign, b_o, a_o,
                 i, n_major, n_minor, stride_major, stride_minor):
    """Column i: find the chains of close rays among the runs of non-empty bins and mark each
    one's interval. A run is one chain; it joins the previous chain when its lowest active slope
    is within ``tolerance`` of the chain's highest."""
    chain_low, chain_high = -1.0, -1.0
    q = 0
    while q < num_alive:
        last = run_last[q]
        run_low = low[active_end[alive[q]] - 1]  # the lowest active slope of the run's first bin
        if chain_low >= 0.0 and run_low - chain_high >= tolerance:
            _mark_chain(free, chain_low, chain_high, sign, b_o, a_o, i, n_major, n_minor,
                        stride_major, stride_minor)
            chain_low = -1.0
        if chain_low < 0.0:
            chain_low = run_low
        chain_high = high[active_end[alive[last]] - 1]  # the highest of its last bin
        q = last + 1
    if chain_low >= 0.0:
        _mark_chain(free, chain_low, chain_high, sign, b_o, a_o, i, n_major, n_minor,
                    stride_major, stride_minor)


@njit(cache=True, nogil=True, inline="always")
def _mark_chain(free, key_low, key_high, sign, b_o, a_o, i, n_major, n_minor, stride_major,
                stride_minor):
    """Column i cells of a chain: from those of its lowest-slope ray to its highest's."""
    s1, s2 = sign * key_low, sign * key_high
    lo1, hi1 = _span(_line(b_o, a_o, s1, i), _line(b_o, a_o, s1, i + 1), True)
    lo2, hi2 = _span(_line(b_o, a_o, s2, i), _line(b_o, a_o, s2, i + 1), True)
    _mark_span(free, i, min(lo1, lo2), max(hi1, hi2), n_major, n_minor, stride_major,
               stride_minor)


# --- driver ----------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def _cast_indexed(endpoints, origins, scan_index, x_min, y_min, inverse_resolution, nx, ny):
    """(N, 2), (S, 2), (N,) -> occupied, free as (nx, ny) uint8 (0/1)."""
    stride = ny + 1
    free = np.zeros((nx + 1) * stride, dtype=np.uint8)
    occupied = np.zeros((nx + 1) * stride, dtype=np.uint8)
    origin_cells = np.empty((origins.shape[0], 2))
    for s in range(origins.shape[0]):
        origin_cells[s, 0] = _to_cells(origins[s, 0], x_min, inverse_resolution)
        origin_cells[s, 1] = _to_cells(origins[s, 1], y_min, inverse_resolution)
    n = endpoints.shape[0]
    groups = np.full(n, -1, dtype=np.int64)
    keys = np.empty(n)
    last_steps = np.full(n, -1, dtype=np.int64)
    used = np.zeros(origins.shape[0], dtype=np.bool_)
    for k in range(n):
        s = scan_index[k]
        ou, ov = origin_cells[s, 0], origin_cells[s, 1]
        eu = _to_cells(endpoints[k, 0], x_min, inverse_resolution)
        ev = _to_cells(endpoints[k, 1], y_min, inverse_resolution)
        if 0.0 <= eu < nx and 0.0 <= ev < ny:
            occupied[int(eu) * stride + int(ev)] = 1
        used[s] = True
        if eu != ou or ev != ov:  # a zero-length ray covers only its (occupied) cell
            g, keys[k], last_steps[k] = _prepare_ray(free, ou, ov, eu, ev, nx, ny)
            groups[k] = NUM_GROUPS * s + g if g >= 0 else -1
    for s in range(origins.shape[0]):
        u, v = origin_cells[s, 0], origin_cells[s, 1]
        if used[s] and 0.0 <= u < nx and 0.0 <= v < ny:  # every ray covers its origin's cell
            free[int(u) * stride + int(v)] = 1
    _cast_groups(free, groups, keys, last_steps, origin_cells, nx, ny)
    for c in range(free.size):
        if occupied[c]:
            free[c] = 0
    occ = occupied.reshape(nx + 1, stride)[:nx, :ny].copy()
    return occ, free.reshape(nx + 1, stride)[:nx, :ny].copy()


@njit(cache=True, nogil=True, inline="always")
def _prepare_ray(free, ou, ov, eu, ev, nx, ny):
    """Mark where a ray enters its endpoint's column -> (group or -1, |slope|, last step).

    Group -1: the ray stays in its origin's column (covers only the origin's and its own cell).
    """
    axis = 0 if abs(eu - ou) >= abs(ev - ov) else 1
    a_o, b_o, n_major, n_minor, s_major, s_minor, _, _ = _group_axes(4 * axis, ou, ov, nx, ny)
    a_e, b_e = (eu, ev) if axis == 0 else (ev, eu)
    c_o, c_e = math.floor(a_o), math.floor(a_e)
    if c_o == c_e:
        return -1, 0.0, -1
    slope = (b_e - b_o) / (a_e - a_o)
    step = 1 if a_e > a_o else -1
    cell = _end_face_cell(b_o, a_o, slope, b_e, c_e, step)
    _mark_span(free, c_e, cell, cell, n_major, n_minor, s_major, s_minor)
    _, last_step = _interior_range(c_o, step, c_e, n_major)
    return _group_of(axis, step, slope), abs(slope), last_step


@njit(cache=True, nogil=True)
def _cast_groups(free, groups, keys, last_steps, origin_cells, nx, ny):
    """Origin columns and interior columns of every group: swept, or walked when few."""
    members, offsets = _group_members(groups, NUM_GROUPS * origin_cells.shape[0])
    for g in range(offsets.size - 1):
        rays = members[offsets[g]:offsets[g + 1]]
        if rays.size == 0:
            continue
        a_o, b_o, n_major, n_minor, s_major, s_minor, step, sign = _group_axes(
            g % NUM_GROUPS, origin_cells[g // NUM_GROUPS, 0], origin_cells[g // NUM_GROUPS, 1],
            nx, ny)
        key_low, key_high = 2.0, -1.0
        for k in rays:
            key_low, key_high = min(key_low, keys[k]), max(key_high, keys[k])
        _mark_origin_column(free, key_low, key_high, sign, b_o, a_o, step, n_major, n_minor,
                            s_major, s_minor)
        inner = rays[last_steps[rays] >= 0]  # rays with interior columns
        first, _ = _interior_range(math.floor(a_o), step, math.floor(a_o), n_major)
        swept = inner.size >= MIN_BUNDLE and _sweep_bundle(
            free, inner, keys, last_steps, sign, b_o, a_o, first, step, n_major, n_minor,
            s_major, s_minor)
        if not swept:
            for k in inner:
                _walk_interior(free, b_o, a_o, sign * keys[k], first, step, last_steps[k],
                               n_major, n_minor, s_major, s_minor)


@njit(cache=True, nogil=True, inline="always")
def _mark_origin_column(free, key_low, key_high, sign, b_o, a_o, step, n_major, n_minor,
                        stride_major, stride_minor):
    """The origin's column for all rays of a group that leave it, from its extreme slopes.

    All of them cover the origin's cell, so their cells there form one interval; each ray's
    cells are monotone in its slope. Forward the piece ends at the open exit face c_o + 1,
    backward at the face c_o, which belongs to the column.
    """
    c_o = math.floor(a_o)
    face = c_o + 1 if step > 0 else c_o
    lo1, hi1 = _span(b_o, _line(b_o, a_o, sign * key_low, face), step > 0)
    lo2, hi2 = _span(b_o, _line(b_o, a_o, sign * key_high, face), step > 0)
    _mark_span(free, c_o, min(lo1, lo2), max(hi1, hi2), n_major, n_minor, stride_major,
               stride_minor)


@njit(cache=True, nogil=True, inline="always")
def _group_members(groups, num_groups):
    """Counting sort of ray indices by group (-1: none) -> members, offsets (num_groups + 1)."""
    offsets = np.zeros(num_groups + 1, dtype=np.int64)
    for g in groups:
        if g >= 0:
            offsets[g + 1] += 1
    offsets = np.cumsum(offsets)
    fill = offsets[:-1].copy()
    members = np.empty(offsets[-1], dtype=np.int64)
    for k in range(groups.size):
        if groups[k] >= 0:
            members[fill[groups[k]]] = k
            fill[groups[k]] += 1
    return members, offsets


@njit(cache=True, nogil=True)
def _cast_paired(endpoints, origins, x_min, y_min, inverse_resolution, nx, ny):
    """(N, 2), (N, 2): runs of equal consecutive origins become one scan -> ``_cast_indexed``."""
    n = origins.shape[0]
    scan_index = np.zeros(n, dtype=np.int64)
    distinct = np.zeros(n, dtype=np.bool_)
    for k in range(n):
        same = k > 0 and origins[k, 0] == origins[k - 1, 0] and origins[k, 1] == origins[k - 1, 1]
        distinct[k] = not same
        scan_index[k] = scan_index[k - 1] + (0 if same else 1) if k > 0 else 0
    return _cast_indexed(endpoints, origins[distinct], scan_index, x_min, y_min,
                         inverse_resolution, nx, ny)
