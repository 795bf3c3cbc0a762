"""The scene's geometry and materials: a seabed height field plus the laid-out structures.

``build_world`` turns a ``SceneLayout`` into one triangle mesh (``WorldMesh``) with a
structure id per triangle (0 = seabed) and a material row per structure: the visual pattern
and colours the camera renders and the acoustic reflectivity the sonar sees. The seabed is a
gentle slope with long swells, small bumps and the reef mounds of the layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from . import meshes
from .layout import SceneLayout, StructureSpec
from .noise import fbm, value_noise
from .water import SessionConditions

WORLD_MARGIN = 20.0  # m of seabed around the path: beyond the sonar's 15 m and the visibility
MAX_SEABED_VERTICES = 250_000

# Material patterns (column PATTERN of the material table), evaluated by ``render``.
SEDIMENT, BLOCKS, FOULED, RUST, ROCK, REEF = range(6)
# Columns of the (S, MATERIAL_COLUMNS) float32 material table.
PATTERN, COLOUR_A, COLOUR_B, COLOUR_C = 0, 1, 4, 7
SCALE, CONTRAST, AXIS, REFLECTIVITY = 10, 11, 12, 14
MATERIAL_COLUMNS = 16
RIPPLE_WAVELENGTH = 0.55  # m, sand ripples drawn by the sediment texture

_LOOKS: dict[str, tuple[int, tuple, tuple, tuple, float, float, float]] = {
    # kind: pattern, colour A (base), B (patches), C (detail), scale m, contrast, reflectivity
    "quay_wall": (BLOCKS, (0.58, 0.57, 0.53), (0.30, 0.36, 0.24), (0.12, 0.12, 0.11), 0.6, 0.8,
                  0.95),
    "piling": (FOULED, (0.46, 0.40, 0.32), (0.22, 0.42, 0.18), (0.88, 0.84, 0.74), 0.3, 0.9, 0.9),
    "hull": (RUST, (0.20, 0.25, 0.28), (0.58, 0.30, 0.12), (0.34, 0.42, 0.26), 0.8, 0.9, 1.2),
    "rock": (ROCK, (0.44, 0.41, 0.37), (0.20, 0.20, 0.21), (0.78, 0.56, 0.56), 0.4, 0.9, 1.0),
    "mound": (REEF, (0.72, 0.64, 0.42), (0.46, 0.60, 0.34), (0.80, 0.56, 0.50), 0.3, 1.0, 0.7),
}


@dataclass(frozen=True)
class WorldMesh:
    """All geometry of a scene in the world frame (metres, z up)."""

    vertices: np.ndarray  # (V, 3) float32
    triangles: np.ndarray  # (T, 3) int32
    triangle_structure: np.ndarray  # (T,) int32, 0 = seabed, else StructureSpec.id
    vertex_normals: np.ndarray  # (V, 3) float32
    materials: np.ndarray  # (S, MATERIAL_COLUMNS) float32, row = structure id
    structures: tuple[StructureSpec, ...]
    lattice: np.ndarray  # (P, P, P) float32 noise lattice for surface textures

    @property
    def reflectivity(self) -> np.ndarray:
        """(S,) float32 acoustic reflectivity per structure id."""
        return self.materials[:, REFLECTIVITY]


@dataclass(frozen=True)
class Seabed:
    """Height z(x, y) of the sediment: slope, long swells, bumps, reef mounds."""

    slope: tuple[float, float]
    swells: tuple[tuple[float, float, float, float], ...]  # amplitude, kx, ky, phase
    bump_amplitude: float
    mounds: tuple[StructureSpec, ...]
    lattice: np.ndarray

    def height(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) -> (N,) float64 metres."""
        return self.base_height(xy) + self.mound_heights(xy).sum(axis=1)

    def base_height(self, xy: np.ndarray) -> np.ndarray:
        z = xy @ np.asarray(self.slope)
        for amplitude, kx, ky, phase in self.swells:
            z = z + amplitude * np.sin(kx * xy[:, 0] + ky * xy[:, 1] + phase)
        bumps = fbm(self.lattice, np.column_stack([xy, np.zeros(len(xy))]), 2.5, octaves=2)
        return z + self.bump_amplitude * (bumps - 0.5)

    def mound_heights(self, xy: np.ndarray) -> np.ndarray:
        """(N, M) float64: each mound's contribution (a lumpy Gaussian)."""
        out = np.zeros((xy.shape[0], len(self.mounds)))
        for k, m in enumerate(self.mounds):
            d2 = ((xy - np.asarray(m.center)) ** 2).sum(axis=1)
            lump = value_noise(self.lattice, np.column_stack([xy, np.full(len(xy), 9.1 * m.id)]),
                               0.6)
            out[:, k] = m.size[0] * np.exp(-0.5 * d2 / m.size[1] ** 2) * (0.75 + 0.5 * lump)
        return out


def draw_seabed(rng: np.random.Generator, layout: SceneLayout, lattice: np.ndarray) -> Seabed:
    slope = tuple(float(v) for v in rng.normal(0.0, 0.02, 2))
    swells = []
    for _ in range(3):
        wavelength, angle = rng.uniform(12.0, 40.0), rng.uniform(-np.pi, np.pi)
        k = 2 * np.pi / wavelength
        swells.append((float(rng.uniform(0.05, 0.18)), float(k * np.cos(angle)),
                       float(k * np.sin(angle)), float(rng.uniform(0, 2 * np.pi))))
    mounds = tuple(s for s in layout.structures if s.kind == "mound")
    return Seabed(slope, tuple(swells), float(rng.uniform(0.08, 0.25)), mounds, lattice)


def world_extent(layout: SceneLayout) -> tuple[float, float, float, float]:
    """x_min, x_max, y_min, y_max of the seabed: the path's bounding box + WORLD_MARGIN."""
    xy = layout.plan.xy
    lo, hi = xy.min(axis=0) - WORLD_MARGIN, xy.max(axis=0) + WORLD_MARGIN
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def build_world(layout: SceneLayout, seabed: Seabed, conditions: SessionConditions,
                rng: np.random.Generator) -> WorldMesh:
    """Seabed mesh + one mesh per structure, merged; ``rng`` draws per-instance colours."""
    parts = [_seabed_mesh(seabed, world_extent(layout))]
    ids = [_mound_ids(seabed, parts[0])]
    for spec in layout.structures:
        if spec.kind == "mound":
            continue  # part of the height field
        part = _structure_mesh(spec, seabed)
        parts.append(part)
        ids.append(np.full(part.triangles.shape[0], spec.id, dtype=np.int32))
    normals = [p.normals for p in parts]
    merged = meshes.merge(parts)
    materials = material_table(layout.structures, conditions, rng)
    return WorldMesh(merged.vertices.astype(np.float32), merged.triangles.astype(np.int32),
                     np.concatenate(ids), np.concatenate(normals).astype(np.float32),
                     materials, layout.structures, seabed.lattice)


def _seabed_mesh(seabed: Seabed, extent: tuple[float, float, float, float]) -> meshes.MeshPart:
    x0, x1, y0, y1 = extent
    cell = max(0.25, float(np.sqrt((x1 - x0) * (y1 - y0) / MAX_SEABED_VERTICES)))
    xs = np.arange(x0, x1 + cell, cell)
    ys = np.arange(y0, y1 + cell, cell)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    heights = seabed.height(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
    return meshes.height_field(xs, ys, heights)


def _mound_ids(seabed: Seabed, part: meshes.MeshPart) -> np.ndarray:
    """(T,) int32 structure id of each seabed triangle: the mound it belongs to, or 0."""
    ids = np.zeros(part.triangles.shape[0], dtype=np.int32)
    if not seabed.mounds:
        return ids
    centroids = part.vertices[part.triangles].mean(axis=1)[:, :2]
    heights = seabed.mound_heights(centroids)
    best = heights.argmax(axis=1)
    on_mound = heights[np.arange(len(best)), best] > 0.08
    ids[on_mound] = np.array([m.id for m in seabed.mounds], dtype=np.int32)[best[on_mound]]
    return ids


def _structure_mesh(spec: StructureSpec, seabed: Seabed) -> meshes.MeshPart:
    ground = float(seabed.height(np.asarray([spec.center]))[0])
    builders = {"piling": _piling, "quay_wall": _quay_wall, "rock": _rock, "hull": _hull}
    return builders[spec.kind](spec, ground, seabed)


def _piling(spec: StructureSpec, ground: float, seabed: Seabed) -> meshes.MeshPart:
    radius, height = spec.size

    def radius_of(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
        # Fouling: lumps of a few centimetres, thicker near the seabed.
        pts = np.column_stack([0.6 * np.cos(theta).ravel() + 3.7 * spec.id,
                               0.6 * np.sin(theta).ravel(), z.ravel()])
        lumps = value_noise(seabed.lattice, pts, 0.18).reshape(theta.shape)
        near_bed = np.exp(-(z - ground) / 2.0)
        return radius * (1.0 + (0.10 + 0.15 * near_bed) * (lumps - 0.5))

    lean = np.array([spec.extra.get("lean_x", 0.0), spec.extra.get("lean_y", 0.0)])
    return meshes.cylinder(np.asarray(spec.center), ground - 0.5, ground + height, radius_of,
                           segments=24, ring_step=0.4, lean=lean)


def _quay_wall(spec: StructureSpec, ground: float, seabed: Seabed) -> meshes.MeshPart:
    length, thickness, height = spec.size
    axis = np.array([np.cos(spec.yaw), np.sin(spec.yaw)])
    along = np.asarray(spec.center) + np.linspace(-0.5, 0.5, 32)[:, None] * length * axis
    bottom = float(seabed.height(along).min()) - 1.0
    top = ground + height
    center = np.array([spec.center[0], spec.center[1], 0.5 * (bottom + top)])
    rng = np.random.default_rng(spec.id)  # relief of the blocks: fixed by the structure
    return meshes.oriented_box(center, spec.yaw, np.array([length, thickness, top - bottom]),
                               cell=0.6, relief_rng=rng, relief=0.03)


def _rock(spec: StructureSpec, ground: float, seabed: Seabed) -> meshes.MeshPart:
    sphere = meshes.icosphere(3)
    lumps = fbm(seabed.lattice, 1.6 * sphere.vertices + 5.3 * spec.id, 1.0, octaves=3)
    lumpiness = spec.extra.get("lumpiness", 0.3)
    v = sphere.vertices * (1.0 + 2.0 * lumpiness * (lumps - 0.5))[:, None]
    v = v * np.asarray(spec.size)
    tilt_axis = np.array([np.cos(3.1 * spec.id), np.sin(3.1 * spec.id), 0.0])
    R = (Rotation.from_euler("z", spec.yaw) *
         Rotation.from_rotvec(spec.extra.get("tilt", 0.0) * tilt_axis)).as_matrix()
    sink = spec.extra.get("sink", 0.3)
    center = np.array([spec.center[0], spec.center[1], ground + (0.5 - sink) * spec.size[2]])
    return meshes.transformed(meshes.MeshPart(v, sphere.triangles), R, center)


def _hull(spec: StructureSpec, ground: float, seabed: Seabed) -> meshes.MeshPart:
    length, beam, depth = spec.size
    heel = spec.extra.get("heel", 0.2)
    shell = meshes.hull(length, beam, depth)
    house_len, house_h = spec.extra.get("house_length", 2.0), spec.extra.get("house_height", 1.0)
    house_center = np.array([spec.extra.get("house_at", 0.0) * length, 0.0, 0.5 * house_h - 0.05])
    house = meshes.oriented_box(house_center, 0.0, np.array([house_len, 0.55 * beam, house_h]),
                                cell=0.5)
    R = (Rotation.from_euler("z", spec.yaw) * Rotation.from_euler("x", heel)).as_matrix()
    lift = depth * (1.0 - spec.extra.get("burial", 0.35)) * np.cos(heel)
    t = np.array([spec.center[0], spec.center[1], ground + lift])
    return meshes.transformed(meshes.merge([shell, house]), R, t)


def material_table(structures: tuple[StructureSpec, ...], conditions: SessionConditions,
               rng: np.random.Generator) -> np.ndarray:
    """(1 + max id, MATERIAL_COLUMNS) float32; row 0 is the sediment of the session."""
    table = np.zeros((1 + max((s.id for s in structures), default=0), MATERIAL_COLUMNS),
                     dtype=np.float32)
    table[0] = _row(SEDIMENT, conditions.sediment_albedo, conditions.sediment_albedo_2,
                    (0.86, 0.83, 0.76), 1.6, 0.6, 0.0, conditions.seabed_reflectivity)
    for s in structures:
        pattern, a, b, c, scale, contrast, refl = _LOOKS[s.kind]
        tint = rng.uniform(0.85, 1.15, 3)  # no two rocks alike
        table[s.id] = _row(pattern, np.clip(np.asarray(a) * tint, 0, 1), b, c,
                           scale * rng.uniform(0.8, 1.25), contrast, s.yaw, refl)
    return table


def _row(pattern: int, a: tuple, b: tuple, c: tuple, scale: float, contrast: float,
         yaw: float, reflectivity: float) -> np.ndarray:
    row = np.zeros(MATERIAL_COLUMNS, dtype=np.float32)
    row[PATTERN] = pattern
    row[COLOUR_A:COLOUR_A + 3] = a
    row[COLOUR_B:COLOUR_B + 3] = b
    row[COLOUR_C:COLOUR_C + 3] = c
    row[SCALE], row[CONTRAST] = scale, contrast
    row[AXIS:AXIS + 2] = np.cos(yaw), np.sin(yaw)
    row[REFLECTIVITY] = reflectivity
    return row
