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


@njit(cache=True, nogil=True, inline="always")
def _mark_columns(free, a0, b0, a1, b1, n_major, n_minor, stride_major, stride_minor):
    """Mark the cells of a segment whose major axis is ``a`` (|b1 - b0| <= |a1 - a0|, a1 != a0).

    Column ``i`` (``a`` in [i, i+1)) holds the points with b between b_enter and b_exit; the
    exit at a = i+1 belongs to the next column, so it is excluded unless it is the endpoint.
    """
    if a1 < a0:  # the cell set does not depend on direction: walk with increasing a
        a0, b0, a1, b1 = a1, b1, a0, b0
    slope = (b1 - b0) / (a1 - a0)
    last = math.floor(a1)
    first = max(math.floor(a0), 0)
    stop = min(last, n_major - 1)
    b_enter = b0 if first <= a0 else b0 + (first - a0) * slope
    for i in range(first, stop + 1):
        if i < last:
            b_exit = b0 + (i + 1 - a0) * slope
        else:
            b_exit = b1
        if slope > 0.0:
            lo = math.floor(b_enter)
            hi = math.ceil(b_exit) - 1 if i < last else math.floor(b_exit)
            hi = max(hi, lo)  # rounding can make b_exit == b_enter on an integer
        else:  # b decreasing (or constant): the excluded exit is the low end, floor either way
            lo = math.floor(b_exit)
            hi = math.floor(b_enter)
        lo = max(lo, 0)
        hi = min(hi, n_minor - 1)
        base = i * stride_major
        for j in range(lo, hi + 1):
            free[base + j * stride_minor] = 1
        b_enter = b_exit


@njit(cache=True, nogil=True, inline="always")
def _cast_one(free, occupied, ou, ov, eu, ev, nx, ny):
    """One ray in cell units: endpoint cell occupied, the clipped segment's cells free."""
    if 0.0 <= eu < nx and 0.0 <= ev < ny:
        occupied[int(eu) * ny + int(ev)] = 1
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
    if abs(du) >= abs(dv):
        _mark_columns(free, au, av, bu, bv, nx, ny, ny, 1)
    else:
        _mark_columns(free, av, au, bv, bu, ny, nx, 1, ny)


@njit(cache=True, nogil=True, inline="always")
def _occupied_wins(occupied, free):
    for c in range(free.size):
        if occupied[c]:
            free[c] = 0


@njit(cache=True, nogil=True)
def _cast_indexed(endpoints, origins, scan_index, x_min, y_min, resolution, nx, ny):
    """(N, 2), (S, 2), (N,) -> occupied, free as (nx, ny) uint8 (0/1)."""
    occupied = np.zeros(nx * ny, dtype=np.uint8)
    free = np.zeros(nx * ny, dtype=np.uint8)
    origin_u = np.empty(origins.shape[0])
    origin_v = np.empty(origins.shape[0])
    for s in range(origins.shape[0]):
        origin_u[s] = _to_cells(origins[s, 0], x_min, resolution)
        origin_v[s] = _to_cells(origins[s, 1], y_min, resolution)
    for k in range(endpoints.shape[0]):
        s = scan_index[k]
        eu = _to_cells(endpoints[k, 0], x_min, resolution)
        ev = _to_cells(endpoints[k, 1], y_min, resolution)
        _cast_one(free, occupied, origin_u[s], origin_v[s], eu, ev, nx, ny)
    _occupied_wins(occupied, free)
    return occupied.reshape(nx, ny), free.reshape(nx, ny)


@njit(cache=True, nogil=True)
def _cast_paired(endpoints, origins, x_min, y_min, resolution, nx, ny):
    """(N, 2), (N, 2) -> occupied, free as (nx, ny) uint8 (0/1)."""
    occupied = np.zeros(nx * ny, dtype=np.uint8)
    free = np.zeros(nx * ny, dtype=np.uint8)
    for k in range(endpoints.shape[0]):
        ou = _to_cells(origins[k, 0], x_min, resolution)
        ov = _to_cells(origins[k, 1], y_min, resolution)
        eu = _to_cells(endpoints[k, 0], x_min, resolution)
        ev = _to_cells(endpoints[k, 1], y_min, resolution)
        _cast_one(free, occupied, ou, ov, eu, ev, nx, ny)
    _occupied_wins(occupied, free)
    return occupied.reshape(nx, ny), free.reshape(nx, ny)
