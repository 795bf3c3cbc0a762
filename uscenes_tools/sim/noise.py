"""Smooth value noise on a periodic lattice, in numpy (meshes) and numba (shading).

A lattice is a (P, P, P) float32 array of uniform [0, 1) values drawn once per scene; noise
at a point is the smoothstep-weighted trilinear interpolation of the eight lattice values
around it (period P cells). Octaves at non-integer scale ratios hide the period.
"""

from __future__ import annotations

import math

import numba
import numpy as np

LATTICE_SIZE = 64  # a power of two (the numba kernel wraps indices with a bit mask)


def make_lattice(rng: np.random.Generator, size: int = LATTICE_SIZE) -> np.ndarray:
    """(size, size, size) float32 uniform [0, 1); ``size`` must be a power of two."""
    if size & (size - 1):
        raise ValueError(f"lattice size {size} is not a power of two")
    return rng.random((size, size, size), dtype=np.float32)


def value_noise(lattice: np.ndarray, points: np.ndarray, scale: float) -> np.ndarray:
    """Noise in [0, 1) at (N, 3) ``points`` (metres) with lattice cells of ``scale`` metres."""
    p = np.asarray(points, dtype=np.float64) / scale
    base = np.floor(p)
    f = p - base
    w = f * f * (3.0 - 2.0 * f)
    size = lattice.shape[0]
    i = base.astype(np.int64) % size
    j = (i + 1) % size
    out = np.zeros(p.shape[0])
    for dx in (0, 1):
        ix = j[:, 0] if dx else i[:, 0]
        wx = w[:, 0] if dx else 1 - w[:, 0]
        for dy in (0, 1):
            iy = j[:, 1] if dy else i[:, 1]
            wy = w[:, 1] if dy else 1 - w[:, 1]
            for dz in (0, 1):
                iz = j[:, 2] if dz else i[:, 2]
                wz = w[:, 2] if dz else 1 - w[:, 2]
                out += wx * wy * wz * lattice[ix, iy, iz]
    return out


def fbm(lattice: np.ndarray, points: np.ndarray, scale: float, octaves: int = 3) -> np.ndarray:
    """Fractal sum of ``octaves`` noise layers, each 2.7x finer and half as strong, in [0, 1)."""
    total = np.zeros(np.asarray(points).shape[0])
    weight, norm = 1.0, 0.0
    for k in range(octaves):
        total += weight * value_noise(lattice, points, scale / 2.7**k)
        norm += weight
        weight *= 0.5
    return total / norm


@numba.njit(cache=True, fastmath=True, inline="always")
def noise3(lattice: np.ndarray, x: float, y: float, z: float) -> float:
    """Numba twin of ``value_noise`` for one point already divided by the scale."""
    mask = lattice.shape[0] - 1  # the size is a power of two: & wraps negatives too
    bx, by, bz = math.floor(x), math.floor(y), math.floor(z)
    fx, fy, fz = x - bx, y - by, z - bz
    wx = fx * fx * (3.0 - 2.0 * fx)
    wy = fy * fy * (3.0 - 2.0 * fy)
    wz = fz * fz * (3.0 - 2.0 * fz)
    i0, j0, k0 = int(bx) & mask, int(by) & mask, int(bz) & mask
    i1, j1, k1 = (i0 + 1) & mask, (j0 + 1) & mask, (k0 + 1) & mask
    c00 = lattice[i0, j0, k0] * (1 - wx) + lattice[i1, j0, k0] * wx
    c10 = lattice[i0, j1, k0] * (1 - wx) + lattice[i1, j1, k0] * wx
    c01 = lattice[i0, j0, k1] * (1 - wx) + lattice[i1, j0, k1] * wx
    c11 = lattice[i0, j1, k1] * (1 - wx) + lattice[i1, j1, k1] * wx
    return (c00 * (1 - wy) + c10 * wy) * (1 - wz) + (c01 * (1 - wy) + c11 * wy) * wz


@numba.njit(cache=True, fastmath=True, inline="always")
def fbm3(lattice: np.ndarray, x: float, y: float, z: float, scale: float,
         footprint: float = 0.0) -> float:
    """Three-octave fractal noise for shading (octaves offset against each other), [0, 1).

    ``footprint`` is the size of a pixel on the surface (m): octaves finer than two pixels
    fade out (they would only alias) and are not evaluated once gone.
    """
    inv = 1.0 / scale
    a = noise3(lattice, x * inv, y * inv, z * inv)
    b = noise3(lattice, x * inv * 2.7 + 17.3, y * inv * 2.7 + 5.1, z * inv * 2.7 + 11.7)
    weight = detail_weight(scale / 7.29, footprint)
    c = 0.5
    if weight > 0.0:
        c = _mix(0.5, noise3(lattice, x * inv * 7.29 + 3.9, y * inv * 7.29 + 29.2,
                             z * inv * 7.29 + 7.4), weight)
    return (a + 0.5 * b + 0.25 * c) / 1.75


@numba.njit(cache=True, fastmath=True, inline="always")
def detail_weight(period: float, footprint: float) -> float:
    """1 for detail of ``period`` m much larger than the pixel footprint, 0 below 2 pixels."""
    ratio = period / max(footprint, 1e-9)
    return min(max((ratio - 2.0) / 2.0, 0.0), 1.0)


@numba.njit(cache=True, fastmath=True, inline="always")
def _mix(a: float, b: float, w: float) -> float:
    return a * (1.0 - w) + b * w
