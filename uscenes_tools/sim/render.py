"""Underwater image formation for the simulated camera.

Per pixel, with ``t`` the distance along the camera ray to the first surface and ``c`` the
per-channel attenuation of the session (a simplified Jaffe-McGlamery / Akkaynak-Treibitz
model):

    L = albedo(x) * (E_sun(n) + sum_lamps E_lamp(x, n)) * exp(-c t)     direct signal
      + B_inf * (1 - exp(-c t)) * up(d)                                 veiling light
      + sum_lamps  integral_0^t  beta * E_lamp(s) exp(-c s) ds          lamp backscatter

``E_lamp`` falls off with the inverse square, the lamp's cosine-power cone, the incidence
cosine and ``exp(-c d)`` over the lamp-to-surface path; ``E_sun`` is downwelling light
weighted by the upward-facing part of the normal. Surfaces carry procedural textures
(sediment patches and ripples, quay blocks, fouled pilings, rusty plating, rock, reef) from a
3-D noise lattice in world coordinates, so texture stays put on the geometry as the vehicle
moves. Marine snow is a world-fixed particle field lit by the lamps; sensor noise (read +
shot) is added after a soft-shoulder exposure curve and sRGB-like gamma. Everything heavy is
in numba kernels; open3d does the ray casting.

Sampling: ray casting and shading were ~85 % of a frame's CPU, so they run on every
``RENDER_STEP``-th pixel of each axis (the *samples*: a subset of the image's own pixels, the
last row and column included) and on the pixels around depth discontinuities, silhouettes
and creases; every other pixel's radiance is bilinear between the samples around it. The
texture is band-limited to the sample spacing (detail finer than two samples fades out), so
the interpolated pixels lose nothing that the samples carry, and outlines stay exact to the
pixel. Marine snow, exposure, noise, gamma and JPEG then run on every pixel of the full grid.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import numba
import numpy as np

from ..geometry import invert_transform, transform_points
from .camera import PinholeCamera
from .caster import INVALID_ID, Hits, MeshCaster, rotate
from .textures import albedo
from .water import SessionConditions
from .world import WorldMesh

# numba tries TBB first: the TBB of this environment is too old (it warns and falls back), and
# both TBB and a spinning OpenMP pool fight open3d's ray casting threads for the cores. Use
# OpenMP with passive waiting unless the user chose otherwise.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

# Lamps on the vehicle (base_link, metres), aimed forward and down like the camera.
LAMP_POSITIONS = ((0.38, 0.32, 0.14), (0.38, -0.32, 0.14))
# The lamps' cone falls off as cos^3 off axis (half power at ~37 deg; hard-coded in numba).
# They are tilted further down than the camera so that their hot spot lies on the seabed a
# few metres ahead, as on work-class ROVs.
LAMP_TILT_DEG = 15.0
SNOW_TILE = 8.0  # m, side of the periodic marine snow tile
SNOW_DRIFT = (0.03, -0.02, -0.01)  # m/s, the current carrying the particles
SNOW_DIAMETER = 0.003  # m, a typical marine snow flake
SNOW_ALBEDO = 0.5
# Distances (m) and widths (m) of the samples of the lamp backscatter integral.
SCATTER_SAMPLES = np.array([[0.2, 0.25], [0.45, 0.3], [0.8, 0.4], [1.25, 0.55], [1.9, 0.75],
                            [2.8, 1.05], [4.0, 1.6], [6.0, 2.4]], dtype=np.float32)
SCATTER_GAIN = 0.0015  # scattering coefficient x phase function towards the camera, 1/m/sr
NOISE_TABLE_BITS = 22  # 4 M normal draws per scene, read at a per-frame offset
RENDER_STEP = 2  # pixels between the cast and shaded samples along each axis
# A cell of samples is cast in full where its corners disagree: a hit beside a miss, two
# structures, depths more than DEPTH_JUMP apart (relative) or face normals at a crease.
DEPTH_JUMP = 0.08
CREASE_COS = 0.9  # cos 26 deg


@dataclass(frozen=True)
class Lamps:
    positions: np.ndarray  # (L, 3) float32
    axes: np.ndarray  # (L, 3) float32, unit
    radiance: np.ndarray  # (3,) float32 lamp power x colour


FULL_CELL, TOP_EDGE, LEFT_EDGE = 1, 2, 4  # bits of a cell's agreement (see _cell_agreement)


@dataclass(frozen=True)
class SampleGrid:
    """The pixels cast and shaded on every frame, and how the others are interpolated.

    Samples sit on columns ``columns`` x rows ``rows`` of the image (every ``step``-th, the
    last one included), (Cy, Cx) of them. Pixel (y, x) lies in the cell of samples whose
    top-left sample is (cell_y[y], cell_x[x]); between samples it needs the whole cell
    (FULL_CELL), on a sample row only the cell's top side (TOP_EDGE), on a sample column its
    left side (LEFT_EDGE); a sample needs nothing (0).
    """

    columns: np.ndarray  # (Cx,) int64
    rows: np.ndarray  # (Cy,) int64
    pixels: np.ndarray  # (Cy * Cx,) int64 flat image index of each sample, row-major
    map_x: np.ndarray  # (H, W) float32 sample-grid column of each pixel (for cv2.remap)
    map_y: np.ndarray  # (H, W) float32 sample-grid row of each pixel
    cell: np.ndarray  # (H * W,) int32 flat index (into Cy x Cx) of each pixel's cell
    need: np.ndarray  # (H * W,) uint8 the agreement bit each pixel needs, 0 for a sample

    @property
    def shape(self) -> tuple[int, int]:
        return self.rows.size, self.columns.size

    @classmethod
    def of(cls, width: int, height: int, step: int) -> SampleGrid:
        columns, rows = _sample_lines(width, step), _sample_lines(height, step)
        pixels = (rows[:, None] * width + columns[None, :]).ravel()
        kx, wx = _cells(columns, width)
        ky, wy = _cells(rows, height)
        map_x, map_y = np.meshgrid((kx + wx).astype(np.float32), (ky + wy).astype(np.float32))
        cell = (ky[:, None] * columns.size + kx[None, :]).astype(np.int32).ravel()
        between_x, between_y = np.meshgrid(wx > 0, wy > 0)
        need = np.select([between_x & between_y, between_x, between_y],
                         [FULL_CELL, TOP_EDGE, LEFT_EDGE], 0).astype(np.uint8).ravel()
        return cls(columns, rows, pixels, map_x, map_y, cell, need)


def _sample_lines(size: int, step: int) -> np.ndarray:
    """Every ``step``-th index of ``size`` and the last one (so no pixel is extrapolated)."""
    return np.unique(np.append(np.arange(0, size, step), size - 1)).astype(np.int64)


def _cells(lines: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(size,) index k of the cell [lines[k], lines[k + 1]] of each pixel, and its weight
    towards lines[k + 1] (0 on a sample line)."""
    pixel = np.arange(size)
    k = np.searchsorted(lines, pixel, side="right") - 1
    upper = np.minimum(k + 1, lines.size - 1)
    span = np.maximum(lines[upper] - lines[k], 1)
    return k, (pixel - lines[k]) / span


class Renderer:
    """Renders one scene's camera frames: ray cast, shade, marine snow, noise, JPEG."""

    def __init__(self, world: WorldMesh, caster: MeshCaster, camera: PinholeCamera,
                 conditions: SessionConditions, T_base_optical: np.ndarray,
                 rng: np.random.Generator, jpeg_quality: int, step: int = RENDER_STEP) -> None:
        """``step``: pixels between cast samples (1 casts every pixel: the camera before the
        speed work, kept for ``benchmarks/camera_interpolation.py``)."""
        self.world, self.caster, self.camera = world, caster, camera
        self.conditions = conditions
        self.T_base_optical = T_base_optical
        self.jpeg_quality = jpeg_quality
        self.rays_optical = camera.pixel_rays()
        self.grid = SampleGrid.of(camera.width, camera.height, step)
        self.sample_rays = np.ascontiguousarray(self.rays_optical[self.grid.pixels])
        # Texture is band-limited to the sample spacing: detail the samples cannot carry
        # would alias between them.
        self.footprint_angle = np.float32(step / camera.K[0, 0])
        # Per-frame work arrays, reused: fresh multi-megabyte arrays every frame cost CPU in
        # page faults and cache misses. Every element is written before it is read.
        self._dirs = np.empty(self.sample_rays.shape, dtype=np.float32)
        self._sample_radiance = np.empty(self.sample_rays.shape, dtype=np.float32)
        self._radiance = np.empty((camera.height, camera.width, 3), dtype=np.float32)
        self._t = np.empty((camera.height, camera.width), dtype=np.float32)
        self.water = np.array([*conditions.attenuation, *conditions.backscatter,
                               *conditions.ambient, conditions.turbidity], dtype=np.float32)
        self.lamp_radiance = (conditions.lamp_power *
                              np.asarray(conditions.lamp_colour)).astype(np.float32)
        count = round(conditions.marine_snow * SNOW_TILE**3)
        self.snow = rng.uniform(0.0, SNOW_TILE, (count, 3))
        self.snow_size = rng.uniform(0.5, 1.5, count)  # relative particle size
        self.gauss = rng.standard_normal(1 << NOISE_TABLE_BITS, dtype=np.float32)
        self.gamma_lut = np.round(255.0 * np.linspace(0, 1, 4096) ** (1 / 2.2)).astype(np.uint8)
        self.scatter = self._scatter_table()

    def render(self, T_world_base: np.ndarray, time_s: float, frame_index: int) -> np.ndarray:
        """(H, W, 3) uint8 BGR image seen from ``T_world_base`` (4, 4) at ``time_s``."""
        T_world_optical = T_world_base @ self.T_base_optical
        lamps = self._lamps(T_world_optical)
        image, t_hit = self.radiance(T_world_optical, lamps)
        self._marine_snow(image, t_hit, T_world_optical, lamps, time_s)
        out = np.empty(image.shape, dtype=np.uint8)
        offset = (frame_index * 7_919_117) % self.gauss.shape[0]
        _expose(image, np.float32(self.conditions.exposure), np.float32(self.conditions.noise),
                self.gauss, offset, self.gamma_lut, out)
        return out

    def radiance(self, T_world_optical: np.ndarray,
                 lamps: Lamps) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) float32 linear radiance and (H, W) hit distances (buffers reused).

        The samples are cast and shaded, every other pixel is interpolated between them,
        and the pixels of cells whose samples disagree are cast and shaded themselves.
        """
        grid, R = self.grid, T_world_optical[:3, :3]
        hits = self.trace(T_world_optical, lamps, grid.pixels,
                          rotate(self.sample_rays, R, self._dirs), self._sample_radiance)
        edges = self.edges(hits)
        image, t = self._radiance, self._t
        cv2.remap(self._sample_radiance.reshape(*grid.shape, 3), grid.map_x, grid.map_y,
                  cv2.INTER_LINEAR, dst=image, borderMode=cv2.BORDER_REPLICATE)
        cv2.remap(hits.t.reshape(grid.shape), grid.map_x, grid.map_y, cv2.INTER_NEAREST, dst=t,
                  borderMode=cv2.BORDER_REPLICATE)
        if edges.size:
            exact = np.empty((edges.size, 3), dtype=np.float32)
            edge_hits = self.trace(T_world_optical, lamps, edges,
                                   rotate(self.rays_optical[edges], R), exact)
            image.reshape(-1, 3)[edges] = exact
            t.reshape(-1)[edges] = edge_hits.t
        return image, t

    def edges(self, sample_hits: Hits) -> np.ndarray:
        """(E,) int64 image pixels whose samples disagree (silhouette, depth jump, crease)."""
        grid = self.grid
        structure = _structure_of(sample_hits.primitive_ids, self.world.triangle_structure)
        agree = _cell_agreement(sample_hits.t.reshape(grid.shape),
                                structure.reshape(grid.shape),
                                sample_hits.normal.reshape(*grid.shape, 3),
                                np.float32(DEPTH_JUMP), np.float32(CREASE_COS))
        return _disagreeing(agree.ravel(), grid.cell, grid.need)

    def trace(self, T_world_optical: np.ndarray, lamps: Lamps, pixels: np.ndarray,
              dirs: np.ndarray, out: np.ndarray) -> Hits:
        """Cast the rays ``dirs`` (world frame) of image pixels ``pixels``, shade into ``out``."""
        origin = T_world_optical[:3, 3].astype(np.float32)
        hits = self.caster.cast(origin, dirs)
        w = self.world
        _shade(origin, dirs, hits.t, hits.primitive_ids, hits.uv, pixels, w.triangles,
               w.vertex_normals, w.triangle_structure, w.materials, w.lattice, lamps.positions,
               lamps.axes, lamps.radiance, self.water, self.scatter, SCATTER_SAMPLES,
               self.footprint_angle, out)
        return hits

    def encode(self, image_bgr: np.ndarray) -> bytes:
        """JPEG bytes of a BGR image (OpenCV's libjpeg: same input, same bytes)."""
        ok, buffer = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:  # pragma: no cover - OpenCV fails only on invalid arrays
            raise RuntimeError("JPEG encoding failed")
        return buffer.tobytes()

    def _lamps(self, T_world_optical: np.ndarray) -> Lamps:
        """The lamps in the world, aimed along the optical axis tilted down by LAMP_TILT_DEG."""
        T_world_base = T_world_optical @ invert_transform(self.T_base_optical)
        positions = transform_points(T_world_base, np.asarray(LAMP_POSITIONS))
        tilt = np.deg2rad(LAMP_TILT_DEG)
        axis_optical = np.array([0.0, np.sin(tilt), np.cos(tilt)])  # optical y points down
        axes = np.tile(T_world_optical[:3, :3] @ axis_optical, (len(LAMP_POSITIONS), 1))
        return Lamps(positions.astype(np.float32), axes.astype(np.float32), self.lamp_radiance)

    def _scatter_table(self) -> np.ndarray:
        """(H * W, S, 3) float32 cumulative lamp backscatter per pixel (camera frame)."""
        lamps = self._lamps(np.eye(4))
        table = np.empty((self.rays_optical.shape[0], SCATTER_SAMPLES.shape[0], 3),
                         dtype=np.float32)
        _scatter_table(self.rays_optical, lamps.positions, lamps.axes, self.water,
                       SCATTER_SAMPLES, table)
        return table * self.lamp_radiance

    def _marine_snow(self, image: np.ndarray, t_hit: np.ndarray, T_world_optical: np.ndarray,
                     lamps: Lamps, time_s: float) -> None:
        """Splat the lamp-lit particles within 4 m in front of the camera into ``image``."""
        origin = T_world_optical[:3, 3]
        drifted = self.snow + np.asarray(SNOW_DRIFT) * time_s
        # The nearest copy of each particle of the periodic tile, around the camera.
        rel = np.mod(drifted - origin + 0.5 * SNOW_TILE, SNOW_TILE) - 0.5 * SNOW_TILE
        local = rel @ T_world_optical[:3, :3]
        front = (local[:, 2] > 0.25) & (local[:, 2] < 0.5 * SNOW_TILE)
        local, size, world = local[front], self.snow_size[front], rel[front] + origin
        pixels = self.camera.project(local)
        inside = ((pixels[:, 0] > -4) & (pixels[:, 0] < self.camera.width + 4) &
                  (pixels[:, 1] > -4) & (pixels[:, 1] < self.camera.height + 4))
        if not inside.any():
            return
        _splat_snow(image, t_hit.reshape(image.shape[:2]), pixels[inside].astype(np.float32),
                    local[inside].astype(np.float32), world[inside].astype(np.float32),
                    size[inside].astype(np.float32), np.float32(self.camera.K[0, 0]),
                    lamps.positions, lamps.axes, lamps.radiance, self.water)


@numba.njit(cache=True, fastmath=True, inline="always")
def _lamp_geometry(px: float, py: float, pz: float, lamp_pos: np.ndarray, axis: np.ndarray,
                   k: int, nx: float, ny: float, nz: float) -> tuple[float, float]:
    """(geometric irradiance factor, distance) of lamp ``k`` at a point with normal n.

    The factor is incidence cosine x cos^3 cone / d^2; pass n = 0 for a particle in the
    water (no incidence term). Attenuation over the distance is applied per channel.
    """
    lx, ly, lz = lamp_pos[k, 0] - px, lamp_pos[k, 1] - py, lamp_pos[k, 2] - pz
    d2 = lx * lx + ly * ly + lz * lz + 1e-6
    d = math.sqrt(d2)
    on_axis = -(lx * axis[k, 0] + ly * axis[k, 1] + lz * axis[k, 2]) / d
    if on_axis <= 0.0:
        return 0.0, d
    incidence = 1.0
    if nx != 0.0 or ny != 0.0 or nz != 0.0:
        incidence = (nx * lx + ny * ly + nz * lz) / d
        if incidence <= 0.0:
            return 0.0, d
    return incidence * on_axis * on_axis * on_axis / max(d2, 0.05), d


@numba.njit(parallel=True, cache=True, fastmath=True)
def _scatter_table(rays, lamp_pos, lamp_axis, water, samples, out):
    """Cumulative lamp backscatter (N, S, 3) along each camera ray up to each sample distance.

    In the optical frame the lamps are fixed to the camera, so this integral depends on the
    pixel and the distance to the first surface only: it is tabulated once per scene.
    """
    for i in numba.prange(rays.shape[0]):
        acc = np.zeros(3)
        for s in range(samples.shape[0]):
            dist, width = samples[s, 0], samples[s, 1]
            qx, qy, qz = dist * rays[i, 0], dist * rays[i, 1], dist * rays[i, 2]
            for k in range(lamp_pos.shape[0]):
                geo, d = _lamp_geometry(qx, qy, qz, lamp_pos, lamp_axis, k, 0.0, 0.0, 0.0)
                for c in range(3):
                    acc[c] += width * geo * math.exp(-water[c] * (d + dist))
            for c in range(3):
                out[i, s, c] = acc[c] * SCATTER_GAIN * water[9]


@numba.njit(cache=True, fastmath=True, inline="always")
def _scatter_position(samples: np.ndarray, t: float) -> tuple[int, float]:
    """Sample interval (s: between samples s-1 and s) and weight of a surface at ``t``.

    s = 0 means before the first sample (interpolate from zero); a surface beyond the last
    sample returns (last, 1.0), i.e. the whole tabulated integral.
    """
    last = samples.shape[0] - 1
    if t >= samples[last, 0]:
        return last, 1.0
    s = 0
    while samples[s, 0] <= t:
        s += 1
    start = samples[s - 1, 0] if s > 0 else 0.0
    return s, (t - start) / (samples[s, 0] - start)


@numba.njit(cache=True, fastmath=True, inline="always")
def _scatter_at(table: np.ndarray, i: int, s: int, w: float, c: int) -> float:
    """Lamp backscatter of ray ``i``, channel ``c``, at position (s, w) of the table."""
    before = table[i, s - 1, c] if s > 0 else 0.0
    return before + w * (table[i, s, c] - before)


@numba.njit(parallel=True, cache=True, fastmath=True)
def _shade(origin, dirs, t_hit, triangle, uv, pixels, triangles, vnormals, tri_struct, materials,
           lattice, lamp_pos, lamp_axis, lamp_rgb, water, scatter, samples, pixel_angle, out):
    """Linear radiance (N, 3) of each camera ray into ``out``; ``pixels``: its image pixel.

    See the module docstring for the model. ``pixel_angle``: the angle (rad) over which the
    texture is band-limited, the sample spacing over the focal length in pixels.
    """
    for j in numba.prange(dirs.shape[0]):
        i = pixels[j]
        dx, dy, dz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        up = 0.75 + 0.5 * max(dz, 0.0)  # the veiling light is brighter towards the surface
        tri = triangle[j]
        if tri == INVALID_ID:
            for c in range(3):
                out[j, c] = water[3 + c] * up + scatter[i, samples.shape[0] - 1, c]
            continue
        t = t_hit[j]
        u, v = uv[j, 0], uv[j, 1]
        a, b, e = triangles[tri, 0], triangles[tri, 1], triangles[tri, 2]
        nx = (1 - u - v) * vnormals[a, 0] + u * vnormals[b, 0] + v * vnormals[e, 0]
        ny = (1 - u - v) * vnormals[a, 1] + u * vnormals[b, 1] + v * vnormals[e, 1]
        nz = (1 - u - v) * vnormals[a, 2] + u * vnormals[b, 2] + v * vnormals[e, 2]
        norm = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-9
        if nx * dx + ny * dy + nz * dz > 0.0:
            norm = -norm  # seen from behind: shade the visible side
        nx, ny, nz = nx / norm, ny / norm, nz / norm
        px, py, pz = origin[0] + t * dx, origin[1] + t * dy, origin[2] + t * dz
        # A pixel's footprint on the surface grows with distance and obliquity.
        facing = max(-(nx * dx + ny * dy + nz * dz), 0.15)
        colour = albedo(materials, tri_struct[tri], lattice, px, py, pz, nz,
                        t * pixel_angle / facing)
        g0, d0 = _lamp_geometry(px, py, pz, lamp_pos, lamp_axis, 0, nx, ny, nz)
        g1, d1 = _lamp_geometry(px, py, pz, lamp_pos, lamp_axis, 1, nx, ny, nz)
        # The lamps are 0.64 m apart: attenuate both over their mean distance (3 exps saved).
        lamp_path = 0.5 * (d0 + d1)
        sky = 0.45 + 0.55 * nz if nz > 0.0 else 0.45 + 0.25 * nz  # diffuse light field
        s, w = _scatter_position(samples, t)
        for c in range(3):
            atten = water[c]
            lamp = (g0 + g1) * math.exp(-atten * lamp_path) * lamp_rgb[c]
            transmission = math.exp(-atten * t)
            value = colour[c] * (water[6 + c] * sky + lamp) * transmission
            value += water[3 + c] * up * (1.0 - transmission)
            out[j, c] = value + _scatter_at(scatter, i, s, w, c)


@numba.njit(cache=True)
def _structure_of(triangle, tri_struct):
    """(N,) int32 structure id of each hit triangle, -1 for a miss."""
    out = np.empty(triangle.shape[0], dtype=np.int32)
    for j in range(triangle.shape[0]):
        out[j] = -1 if triangle[j] == INVALID_ID else tri_struct[triangle[j]]
    return out


@numba.njit(cache=True)
def _disagreeing(agree, cell, need):
    """Image pixels that need an agreement bit their cell lacks (ascending)."""
    out = np.empty(cell.shape[0], dtype=np.int64)
    n = 0
    for i in range(cell.shape[0]):
        if need[i] != 0 and agree[cell[i]] & need[i] == 0:
            out[n] = i
            n += 1
    return out[:n]


@numba.njit(parallel=True, cache=True)
def _cell_agreement(t, structure, normal, depth_jump, crease_cos):
    """(Cy, Cx) uint8 bits: FULL_CELL if the cell's 4 samples agree, TOP_EDGE / LEFT_EDGE
    if its top / left side's 2 samples do (one smooth surface, or all water)."""
    rows, cols = t.shape
    out = np.zeros((rows, cols), dtype=np.uint8)
    for ky in numba.prange(rows):
        for kx in range(cols):
            down, right = ky + 1 < rows, kx + 1 < cols
            top = right and _pair(t, structure, normal, ky, kx, ky, kx + 1, depth_jump,
                                  crease_cos)
            left = down and _pair(t, structure, normal, ky, kx, ky + 1, kx, depth_jump,
                                  crease_cos)
            full = (top and left
                    and _pair(t, structure, normal, ky, kx, ky + 1, kx + 1, depth_jump, crease_cos)
                    and _pair(t, structure, normal, ky, kx + 1, ky + 1, kx, depth_jump,
                              crease_cos)
                    and _pair(t, structure, normal, ky + 1, kx, ky + 1, kx + 1, depth_jump,
                              crease_cos)
                    and _pair(t, structure, normal, ky, kx + 1, ky + 1, kx + 1, depth_jump,
                              crease_cos))
            out[ky, kx] = (FULL_CELL if full else 0) | (TOP_EDGE if top else 0) | (
                LEFT_EDGE if left else 0)
    return out


@numba.njit(cache=True, inline="always")
def _pair(t, structure, normal, ya, xa, yb, xb, depth_jump, crease_cos):
    """Whether two samples see the same structure (or both water) without a jump or crease."""
    s = structure[ya, xa]
    if structure[yb, xb] != s:
        return False
    if s < 0:
        return True
    near, far = min(t[ya, xa], t[yb, xb]), max(t[ya, xa], t[yb, xb])
    cos = (normal[ya, xa, 0] * normal[yb, xb, 0] + normal[ya, xa, 1] * normal[yb, xb, 1]
           + normal[ya, xa, 2] * normal[yb, xb, 2])
    return far <= near * (1.0 + depth_jump) and cos >= crease_cos


@numba.njit(cache=True, fastmath=True)
def _splat_snow(image, t_hit, pixels, local, world, size, focal, lamp_pos, lamp_axis, lamp_rgb,
                water):
    """Add Gaussian blobs of lamp-lit particles not hidden behind a surface."""
    height, width = image.shape[0], image.shape[1]
    for p in range(pixels.shape[0]):
        depth = local[p, 2]
        dist = math.sqrt(local[p, 0] ** 2 + local[p, 1] ** 2 + depth**2)
        u, v = pixels[p, 0], pixels[p, 1]
        iu, iv = round(u), round(v)
        if 0 <= iu < width and 0 <= iv < height and t_hit[iv, iu] < dist:
            continue  # behind the seabed or a structure
        sigma = max(0.5, focal * SNOW_DIAMETER * size[p] / depth)
        radius = math.ceil(2.5 * sigma)
        g0, d0 = _lamp_geometry(world[p, 0], world[p, 1], world[p, 2], lamp_pos, lamp_axis, 0,
                                0.0, 0.0, 0.0)
        g1, d1 = _lamp_geometry(world[p, 0], world[p, 1], world[p, 2], lamp_pos, lamp_axis, 1,
                                0.0, 0.0, 0.0)
        # A particle smaller than a pixel spreads its light over the blob.
        spread = SNOW_ALBEDO * min(1.0, 0.7 / (sigma * sigma))
        for c in range(3):
            light = g0 * math.exp(-water[c] * d0) + g1 * math.exp(-water[c] * d1)
            peak = spread * light * lamp_rgb[c] * math.exp(-water[c] * dist)
            for yy in range(max(0, iv - radius), min(height, iv + radius + 1)):
                for xx in range(max(0, iu - radius), min(width, iu + radius + 1)):
                    r2 = (xx - u) ** 2 + (yy - v) ** 2
                    image[yy, xx, c] += peak * math.exp(-0.5 * r2 / (sigma * sigma))


@numba.njit(parallel=True, cache=True, fastmath=True)
def _expose(image, exposure, noise, gauss, offset, gamma_lut, out):
    """Exposure, shoulder, read + shot noise and gamma -> uint8 BGR ``out`` (H, W, 3).

    ``gauss`` is a table of standard normal draws (power-of-two length) read from ``offset``:
    the noise of a frame is fixed by the frame, whatever the number of threads. All float32
    (a float64 literal would promote the exp and sqrt to double: 2.7x the CPU).
    """
    height, width = image.shape[0], image.shape[1]
    mask = gauss.shape[0] - 1
    top = np.float32(gamma_lut.shape[0] - 1)
    zero, one, half, shot = np.float32(0.0), np.float32(1.0), np.float32(0.5), np.float32(0.6)
    for y in numba.prange(height):
        row = image[y].ravel()
        level = np.empty(row.shape[0], dtype=np.float32)
        start = offset + y * width * 3
        for k in range(row.shape[0]):
            v = one - math.exp(-exposure * max(row[k], zero))
            v += gauss[(start + k) & mask] * noise * (one + shot * math.sqrt(v))
            level[k] = min(max(v, zero), one)
        for x in range(width):
            for ch in range(3):
                out[y, x, 2 - ch] = gamma_lut[int(level[3 * x + ch] * top + half)]
