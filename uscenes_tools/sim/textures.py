"""Procedural surface textures of the materials (numba, evaluated per camera pixel).

Every pattern mixes the material's three colours A (base), B (patches) and C (detail) with
weights from 3-D value noise in world coordinates, so texture stays put on the geometry as
the vehicle moves; ``albedo`` dispatches on the material's pattern. ``footprint`` is the size
of the pixel on the surface: detail finer than two pixels fades out instead of aliasing.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .noise import detail_weight, fbm3, noise3
from .world import BLOCKS, FOULED, REEF, RIPPLE_WAVELENGTH, ROCK, RUST, SEDIMENT

GRAIN_FREQUENCY = 19.0  # 1/m: the ~5 cm grain whose peaks are specks (shells, barnacles)
Weights = tuple[float, float, float, float]  # of colours A, B, C, and a brightness gain


@numba.njit(cache=True, fastmath=True, inline="always")
def smoothstep(a: float, b: float, x: float) -> float:
    s = min(max((x - a) / (b - a), 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


@numba.njit(cache=True, fastmath=True, inline="always")
def mix(a: float, b: float, w: float) -> float:
    return a * (1.0 - w) + b * w


@numba.njit(cache=True, fastmath=True, inline="always")
def _sediment(f: float, fine: float, grain: float, contrast: float, x: float, y: float,
              ax: float, ay: float) -> Weights:
    """Sand: patches of B, ripples across the current, shell specks of C."""
    ripple = 0.5 + 0.5 * math.sin(6.2831853 * (x * ax + y * ay) / RIPPLE_WAVELENGTH + 9.0 * f)
    gain = (0.80 + 0.40 * ripple * contrast) * grain
    return 1.0, smoothstep(0.38, 0.66, f), smoothstep(0.78, 0.84, fine), gain


@numba.njit(cache=True, fastmath=True, inline="always")
def _blocks(lattice: np.ndarray, f: float, grain: float, x: float, y: float, z: float,
            ax: float, ay: float) -> Weights:
    """Quay wall: 1.2 x 0.6 m blocks in staggered courses, mortar joints (C), fouling (B)."""
    along, course = (x * ax + y * ay) / 1.2, z / 0.6
    row = math.floor(course)
    if int(row) % 2 == 1:
        along += 0.5
    col = math.floor(along)
    mask = lattice.shape[0] - 1
    gain = grain * (0.75 + 0.5 * lattice[int(col) & mask, int(row) & mask, 7])  # per block
    fouling = smoothstep(0.45, 0.7, f) * min(max(1.0 - z / 3.5, 0.0), 1.0)
    joint = 1.0 if along - col < 0.035 or course - row < 0.06 else 0.0
    return 1.0, fouling, joint, gain


@numba.njit(cache=True, fastmath=True, inline="always")
def _fouled(lattice: np.ndarray, f: float, fine: float, grain: float, x: float, y: float,
            z: float) -> Weights:
    """Piling: vertical streaks, algae (B) thicker near the seabed, barnacles (C)."""
    gain = grain * (0.7 + 0.6 * noise3(lattice, x * 7.0, y * 7.0, z * 0.8))
    algae = smoothstep(0.42, 0.62, f) * min(max(1.3 - z / 4.0, 0.3), 1.0)
    return 1.0, algae, smoothstep(0.74, 0.80, fine), gain


@numba.njit(cache=True, fastmath=True, inline="always")
def _rust(lattice: np.ndarray, f: float, grain: float, x: float, y: float, z: float,
          nz: float) -> Weights:
    """Hull: paint (A), rust drips (B), growth on up-facing plates (C), dark plate seams."""
    drip = noise3(lattice, x * 5.0, y * 5.0, z * 0.6)
    rust = smoothstep(0.48, 0.7, 0.7 * f + 0.3 * drip)
    growth = smoothstep(0.5, 0.9, nz) * smoothstep(0.35, 0.6, f)
    seam = z / 0.9 - math.floor(z / 0.9) < 0.04
    return 1.0, rust, growth, grain * (0.55 if seam else 1.0)


@numba.njit(cache=True, fastmath=True, inline="always")
def _rock(lattice: np.ndarray, f: float, grain: float, contrast: float, x: float, y: float,
          z: float) -> Weights:
    """Rock: mottled A/B, encrusting patches of C."""
    crust = smoothstep(0.68, 0.78, noise3(lattice, x * 3.0 + 11.0, y * 3.0, z * 3.0))
    return 1.0, smoothstep(0.35, 0.65, f) * contrast, crust, grain


@numba.njit(cache=True, fastmath=True, inline="always")
def _reef(f: float) -> Weights:
    """Reef mound: bands of the three colours."""
    wa = 1.0 - smoothstep(0.35, 0.48, f)
    wc = smoothstep(0.55, 0.68, f)
    return wa, 1.0 - wa - wc, wc, 1.0


@numba.njit(cache=True, fastmath=True)
def albedo(m: np.ndarray, s: int, lattice: np.ndarray, x: float, y: float, z: float,
           nz: float, footprint: float) -> tuple[float, float, float]:
    """Surface colour (r, g, b) of material row ``m[s]`` (world.MATERIAL_COLUMNS) at (x, y, z)."""
    pattern = int(m[s, 0])
    scale, contrast, ax, ay = m[s, 10], m[s, 11], m[s, 12], m[s, 13]
    f = fbm3(lattice, x, y, z, scale, footprint)
    fine = 0.5
    weight = detail_weight(1.0 / GRAIN_FREQUENCY, footprint)
    if weight > 0.0:
        g = GRAIN_FREQUENCY
        fine = mix(0.5, noise3(lattice, x * g, y * g, z * g), weight)
    grain = 0.86 + 0.28 * fine
    if pattern == SEDIMENT:
        wa, wb, wc, gain = _sediment(f, fine, grain, contrast, x, y, ax, ay)
    elif pattern == BLOCKS:
        wa, wb, wc, gain = _blocks(lattice, f, grain, x, y, z, ax, ay)
    elif pattern == FOULED:
        wa, wb, wc, gain = _fouled(lattice, f, fine, grain, x, y, z)
    elif pattern == RUST:
        wa, wb, wc, gain = _rust(lattice, f, grain, x, y, z, nz)
    elif pattern == ROCK:
        wa, wb, wc, gain = _rock(lattice, f, grain, contrast, x, y, z)
    else:
        wa, wb, wc, gain = _reef(f)
    if pattern == REEF:  # three-way blend
        return (m[s, 1] * wa + m[s, 4] * wb + m[s, 7] * wc,
                m[s, 2] * wa + m[s, 5] * wb + m[s, 8] * wc,
                m[s, 3] * wa + m[s, 6] * wb + m[s, 9] * wc)
    return (mix(mix(m[s, 1], m[s, 4], wb), m[s, 7], wc) * gain,
            mix(mix(m[s, 2], m[s, 5], wb), m[s, 8], wc) * gain,
            mix(mix(m[s, 3], m[s, 6], wb), m[s, 9], wc) * gain)
