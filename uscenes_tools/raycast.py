"""First-return ray casting on the BEV grid: exact 2-D traversal, occupied wins over free.

Every return ``E`` of a scan with origin ``O`` (both projected on the horizontal plane of the
reference frame, REP-103: x forward, y left) marks

- **occupied** the cell that contains ``E``, and
- **free** every cell that contains a point of the segment ``O -> E``;

a cell that is both is occupied. All other cells are unknown.

Conventions (contract, see ``docs/raycasting.md``)
--------------------------------------------------
Cell units: ``u = (x - x_min) / res``, ``v = (y - y_min) / res``; cell ``(i, j)`` is the
half-open square ``[i, i+1) x [j, j+1)`` in cell units, ``i`` indexes x (forward), ``j``
indexes y (left). A point belongs to exactly one cell, ``(floor(u), floor(v))``, so

- a coordinate on a cell face belongs to the cell on the face's high side: ``x = x_min + 3 res``
  is in cell ``i = 3``; ``x = x_max`` is outside the grid;
- the traversed set is the set of cells that contain a point of the closed segment. It does not
  depend on the ray's direction. Through a cell corner ``(k, l)`` (cell units) the ray visits
  the corner's own cell ``(k, l)``, the cell whose lower corner it is. A ray going up-right
  through the corner (from cell ``(k-1, l-1)`` to ``(k, l)``) therefore visits neither side
  neighbour; a ray going down-right (from ``(k-1, l)`` to ``(k, l-1)``) visits ``(k, l)`` too.
- Decimal inputs: a cell coordinate within ``FACE_SNAP_CELLS`` (1e-4 cell, 10 um at 0.1 m) of an
  integer is snapped onto it, so that ``x = 0.3`` on a 0.1 m grid (0.29999999999999998 in
  binary, 2.9999999999999996 cells) is on the face it names instead of 1e-16 before it. The
  snapped segment is then traversed exactly (in float64).
- Clipping: the segment is clipped to the grid box first (Liang-Barsky), so origins outside the
  grid and returns beyond it are handled without walking outside; a return outside the grid
  marks no occupied cell. A zero-length ray marks only its cell, occupied.

The traversal walks the segment's major axis one column at a time and marks the one or two
cells of the minor axis the segment covers in that column (|slope| <= 1). That is an exact
grid traversal (the same cell set as Amanatides-Woo) with no data-dependent branch per step.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from .config import GridConfig
from .errors import StageError

logger = logging.getLogger(__name__)

UNKNOWN, FREE, OCCUPIED = 0, 1, 2

# Cell coordinates closer than this to an integer are snapped onto the face (see module doc).
FACE_SNAP_CELLS = 1e-4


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
    occ, free = _cast_paired(endpoints, origins, grid.x_min, grid.y_min, grid.resolution, nx, ny)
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
    index = np.ascontiguousarray(scan_index)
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
    occ, free = _cast_indexed(
        endpoints, origins, index, grid.x_min, grid.y_min, grid.resolution, nx, ny
    )
    return BevGrid(occupied=occ.view(np.bool_), free=free.view(np.bool_))


def cell_coordinates(xy: np.ndarray, grid: GridConfig) -> np.ndarray:
    """(N, 2) metres -> (N, 2) float64 cell units ``(u, v)`` with face snapping (module doc).

    ``np.floor`` of the result gives the cell index; the ray caster uses the same numbers.
    """
    xy = np.asarray(xy, dtype=np.float64)
    cells = np.empty_like(xy)
    cells[:, 0] = (xy[:, 0] - grid.x_min) / grid.resolution
    cells[:, 1] = (xy[:, 1] - grid.y_min) / grid.resolution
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
    """(N, 2) float32/float64, finite, C-contiguous (a copy only when needed)."""
    arr = np.asarray(xy)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise StageError(f"ray casting: {name} must be (N, 2), got shape {arr.shape}")
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise StageError(f"ray casting: {name} row {bad} is not finite: {arr[bad].tolist()}")
    return np.ascontiguousarray(arr)


# --- numba kernels -------------------------------------------------------------------------


@njit(cache=True, nogil=True, inline="always")
def _to_cells(value: float, low: float, resolution: float) -> float:
    """Metres -> cell units, snapped onto a face within FACE_SNAP_CELLS (same as numpy path)."""
    c = (value - low) / resolution
    nearest = math.floor(c + 0.5)
    if abs(c - nearest) <= FACE_SNAP_CELLS:
        return float(nearest)
    return c


@njit(cache=True, nogil=True, inline="always")
def _clip_edge(p: float, q: float, t0: float, t1: float) -> tuple[float, float]:
    """One Liang-Barsky half-plane ``p t <= q``; an empty interval comes back as t0 > t1."""
    if p == 0.0:
        if q < 0.0:
            return 2.0, -1.0
        return t0, t1
    r = q / p
    if p < 0.0:
        return max(t0, r), t1
    return t0, min(t1, r)


@njit(cache=True, nogil=True, inline="always")
def _clip_to_box(u0: float, v0: float, du: float, dv: float, nx: int, ny: int) -> tuple[float, float]:
    """Parameter interval [t0, t1] of ``(u0, v0) + t (du, dv)``, t in [0, 1], in [0, nx] x [0, ny]."""
    t0, t1 = _clip_edge(-du, u0, 0.0, 1.0)
    t0, t1 = _clip_edge(du, nx - u0, t0, t1)
    t0, t1 = _clip_edge(-dv, v0, t0, t1)
    return _clip_edge(dv, ny - v0, t0, t1)


# Grids inside the kernels are flat uint8 arrays of (nx + 1) x (ny + 1) cells, row stride
# ny + 1: the extra row and column catch writes at index nx / ny (a segment ending exactly on
# the grid's high face), so the inner loops need no bounds tests; they are cut off at the end.
# Blocks of BLOCK x BLOCK cells that are already entirely free are skipped by later rays: the
# union of free cells does not change, and most of the sector fills within the first rays.
BLOCK_SHIFT = 3  # 8 x 8 cell blocks
FIRST_REFRESH = 256  # rays cast before the first look at which blocks are full
REFRESH_EVERY = 2048  # then every (doubling up to) this many rays


@njit(cache=True, nogil=True, inline="always")
def _block_is_free(full, a, lo, hi, block_stride_major, block_stride_minor):
    """Are the blocks of major block ``a`` and minor cells ``lo..hi`` all entirely free?"""
    for b in range(lo >> BLOCK_SHIFT, (hi >> BLOCK_SHIFT) + 1):
        if not full[a * block_stride_major + b * block_stride_minor]:
            return False
    return True


@njit(cache=True, nogil=True, inline="always")
def _mark_run(free, first, stop, a0, b0, slope, rising, stride_major, stride_minor):
    """Columns ``first..stop`` (a in [i, i+1), exit at a = i+1 excluded) of a segment.

    A column holds the points with b from b_enter (included) to b_exit (excluded). With
    |slope| <= 1 that is at most two cells: floor(b_enter) and floor(b_exit), one less than the
    latter when b rises onto an integer at the excluded exit. Both are written (maybe the same
    cell): no data-dependent branch. b >= 0 inside the box, so int() is floor.
    """
    cell_enter = int(b0 + (first - a0) * slope) if first > a0 else int(b0)
    for i in range(first, stop + 1):
        b_exit = b0 + (i + 1 - a0) * slope
        cell_exit = int(b_exit)
        # (cell_exit > cell_enter guards a rising b that underflows onto the entry integer)
        cell_last = cell_exit - rising * ((cell_exit == b_exit) & (cell_exit > cell_enter))
        base = i * stride_major
        free[np.uint64(base + cell_enter * stride_minor)] = 1
        free[np.uint64(base + cell_last * stride_minor)] = 1
        cell_enter = cell_exit


@njit(cache=True, nogil=True, inline="always")
def _mark_columns(free, full, a0, b0, a1, b1, n_major, stride_major, stride_minor,
                  block_stride_major, block_stride_minor):
    """Mark the cells of a segment whose major axis is ``a`` (|b1 - b0| <= |a1 - a0|).

    Ends in cell units inside the closed box [0, n_major] x [0, n_minor]. Walks the columns a
    block (8 columns) at a time and skips a block whose cells around the segment are all free.
    """
    if a1 < a0:  # the cell set does not depend on direction: walk with increasing a
        a0, b0, a1, b1 = a1, b1, a0, b0
    if a1 == a0:  # a single point (b1 == b0 too, as a is the major axis)
        free[np.uint64(int(a0) * stride_major + int(b0) * stride_minor)] = 1
        return
    slope = (b1 - b0) / (a1 - a0)
    rising = 1 if slope > 0.0 else 0
    last = int(a1)
    stop = min(last - 1, n_major - 1)  # columns whose exit is excluded
    first = int(a0)
    while first <= stop:
        run_stop = min(stop, ((first >> BLOCK_SHIFT) + 1 << BLOCK_SHIFT) - 1)
        b_first = b0 + (first - a0) * slope if first > a0 else b0
        b_stop = b0 + (run_stop + 1 - a0) * slope
        lo, hi = int(min(b_first, b_stop)), int(max(b_first, b_stop))
        if not _block_is_free(full, first >> BLOCK_SHIFT, lo, hi,
                              block_stride_major, block_stride_minor):
            _mark_run(free, first, run_stop, a0, b0, slope, rising, stride_major, stride_minor)
        first = run_stop + 1
    if last < n_major:  # the column of the segment's end, whose exit is included
        cell_enter = int(b0 + (last - a0) * slope) if last > a0 else int(b0)
        base = last * stride_major
        free[np.uint64(base + cell_enter * stride_minor)] = 1
        free[np.uint64(base + int(b1) * stride_minor)] = 1


@njit(cache=True, nogil=True, inline="always")
def _cast_one(free, occupied, full, ou, ov, eu, ev, nx, ny):
    """One ray in cell units: endpoint cell occupied, the clipped segment's cells free."""
    stride = ny + 1
    if 0.0 <= eu < nx and 0.0 <= ev < ny:
        occupied[int(eu) * stride + int(ev)] = 1
    du = eu - ou
    dv = ev - ov
    if du == 0.0 and dv == 0.0:
        return  # zero-length: its only cell is the endpoint's, which is occupied
    t0, t1 = _clip_to_box(ou, ov, du, dv, nx, ny)
    if t0 > t1:
        return
    # Clipped ends; exact inputs where unclipped, pulled back into the closed box otherwise.
    au = ou if t0 == 0.0 else min(max(ou + t0 * du, 0.0), nx)
    av = ov if t0 == 0.0 else min(max(ov + t0 * dv, 0.0), ny)
    bu = eu if t1 == 1.0 else min(max(ou + t1 * du, 0.0), nx)
    bv = ev if t1 == 1.0 else min(max(ov + t1 * dv, 0.0), ny)
    block_stride = ((ny + 1) >> BLOCK_SHIFT) + 1
    if abs(du) >= abs(dv):
        _mark_columns(free, full, au, av, bu, bv, nx, stride, 1, block_stride, 1)
    else:
        _mark_columns(free, full, av, au, bv, bu, ny, 1, stride, 1, block_stride)


@njit(cache=True, nogil=True)
def _refresh_full_blocks(free, full, nx, ny):
    """full[block] = 1 where every in-grid cell of the block is free (padding is ignored)."""
    stride = ny + 1
    block_stride = ((ny + 1) >> BLOCK_SHIFT) + 1
    size = 1 << BLOCK_SHIFT
    for bi in range(full.size // block_stride):
        for bj in range(block_stride):
            all_free = 1
            for i in range(bi * size, min((bi + 1) * size, nx)):
                for j in range(bj * size, min((bj + 1) * size, ny)):
                    all_free &= free[i * stride + j]
            full[bi * block_stride + bj] = all_free


@njit(cache=True, nogil=True, inline="always")
def _new_canvas(nx, ny):
    """Padded flat free / occupied grids and the block flags (see BLOCK_SHIFT)."""
    free = np.zeros((nx + 1) * (ny + 1), dtype=np.uint8)
    occupied = np.zeros((nx + 1) * (ny + 1), dtype=np.uint8)
    blocks = (((nx + 1) >> BLOCK_SHIFT) + 1) * (((ny + 1) >> BLOCK_SHIFT) + 1)
    return free, occupied, np.zeros(blocks, dtype=np.uint8)


@njit(cache=True, nogil=True, inline="always")
def _next_refresh(k):
    return k + min(k, REFRESH_EVERY)


@njit(cache=True, nogil=True, inline="always")
def _finish(occupied, free, nx, ny):
    """Occupied wins over free; cut off the padding -> (nx, ny) uint8 pair."""
    for c in range(free.size):
        if occupied[c]:
            free[c] = 0
    occ = occupied.reshape(nx + 1, ny + 1)[:nx, :ny].copy()
    return occ, free.reshape(nx + 1, ny + 1)[:nx, :ny].copy()


@njit(cache=True, nogil=True)
def _cast_indexed(endpoints, origins, scan_index, x_min, y_min, resolution, nx, ny):
    """(N, 2), (S, 2), (N,) -> occupied, free as (nx, ny) uint8 (0/1)."""
    free, occupied, full = _new_canvas(nx, ny)
    origin_u = np.empty(origins.shape[0])
    origin_v = np.empty(origins.shape[0])
    for s in range(origins.shape[0]):
        origin_u[s] = _to_cells(origins[s, 0], x_min, resolution)
        origin_v[s] = _to_cells(origins[s, 1], y_min, resolution)
    refresh = FIRST_REFRESH
    for k in range(endpoints.shape[0]):
        if k == refresh:
            _refresh_full_blocks(free, full, nx, ny)
            refresh = _next_refresh(k)
        s = scan_index[k]
        eu = _to_cells(endpoints[k, 0], x_min, resolution)
        ev = _to_cells(endpoints[k, 1], y_min, resolution)
        _cast_one(free, occupied, full, origin_u[s], origin_v[s], eu, ev, nx, ny)
    return _finish(occupied, free, nx, ny)


@njit(cache=True, nogil=True)
def _cast_paired(endpoints, origins, x_min, y_min, resolution, nx, ny):
    """(N, 2), (N, 2) -> occupied, free as (nx, ny) uint8 (0/1)."""
    free, occupied, full = _new_canvas(nx, ny)
    refresh = FIRST_REFRESH
    for k in range(endpoints.shape[0]):
        if k == refresh:
            _refresh_full_blocks(free, full, nx, ny)
            refresh = _next_refresh(k)
        ou = _to_cells(origins[k, 0], x_min, resolution)
        ov = _to_cells(origins[k, 1], y_min, resolution)
        eu = _to_cells(endpoints[k, 0], x_min, resolution)
        ev = _to_cells(endpoints[k, 1], y_min, resolution)
        _cast_one(free, occupied, full, ou, ov, eu, ev, nx, ny)
    return _finish(occupied, free, nx, ny)
