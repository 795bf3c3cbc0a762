"""Triangle meshes of the scene's parts: height field, pilings, walls, rocks, a hull.

Every builder returns a ``MeshPart``: vertices (V, 3) float64 in the world frame (x east-ish,
y north-ish, z up, metres), triangles (T, 3) int64 wound counter-clockwise seen from outside
(so face normals point out of the solid / up out of the seabed), and per-vertex normals for
smooth shading. Parts that should look faceted (wall faces, the deck) have their own vertices
per face, which makes their vertex normals the face normals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class MeshPart:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64

    @property
    def normals(self) -> np.ndarray:
        """(V, 3) float64 area-weighted vertex normals."""
        return vertex_normals(self.vertices, self.triangles)


def face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(T, 3) float64 unnormalised face normals (length = 2 x area)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return np.cross(b - a, c - a)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(V, 3) float64 unit vertex normals, area weighted."""
    n = face_normals(vertices, triangles)
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, triangles[:, k], n)
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    return acc / np.maximum(length, 1e-12)


def merge(parts: list[MeshPart]) -> MeshPart:
    """One part from many (vertex indices shifted)."""
    offsets = np.cumsum([0] + [p.vertices.shape[0] for p in parts[:-1]])
    vertices = np.concatenate([p.vertices for p in parts])
    triangles = np.concatenate([p.triangles + o for p, o in zip(parts, offsets, strict=True)])
    return MeshPart(vertices, triangles)


def grid_triangles(rows: int, cols: int) -> np.ndarray:
    """(2 (rows-1)(cols-1), 3) triangles of a rows x cols vertex grid, row-major indices.

    Counter-clockwise when the row index grows along +u and the column index along +v of a
    right-handed (u, v, normal) frame.
    """
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int64)


def height_field(xs: np.ndarray, ys: np.ndarray, heights: np.ndarray) -> MeshPart:
    """Seabed mesh from heights (len(xs), len(ys)) sampled at the grid ``xs`` x ``ys``."""
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.stack([X, Y, heights], axis=-1).reshape(-1, 3)
    return MeshPart(vertices, grid_triangles(len(xs), len(ys)))


def cylinder(center_xy: np.ndarray, z_bottom: float, z_top: float, radius_of: callable,
             segments: int = 20, ring_step: float = 0.5,
             lean: np.ndarray | None = None) -> MeshPart:
    """A vertical (optionally leaning) cylinder with a closed top.

    ``radius_of(theta, z)`` -> radius arrays, so pilings can carry fouling bumps; ``lean`` (2,)
    is the horizontal offset per metre of height.
    """
    rings = max(2, int(np.ceil((z_top - z_bottom) / ring_step)) + 1)
    z = np.linspace(z_bottom, z_top, rings)
    theta = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    Z, T = np.meshgrid(z, theta, indexing="ij")
    R = radius_of(T, Z)
    lean = np.zeros(2) if lean is None else lean
    x = center_xy[0] + R * np.cos(T) + lean[0] * (Z - z_bottom)
    y = center_xy[1] + R * np.sin(T) + lean[1] * (Z - z_bottom)
    side = np.stack([x, y, Z], axis=-1).reshape(-1, 3)
    # Wrap the last column onto the first: close the side with one more column of quads.
    idx = np.arange(rings * segments).reshape(rings, segments)
    a, b = idx[:-1], idx[1:]
    a2, b2 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    tris = np.concatenate([np.stack([a, a2, b2], -1).reshape(-1, 3),
                           np.stack([a, b2, b], -1).reshape(-1, 3)])
    top_center = np.array([[center_xy[0] + lean[0] * (z_top - z_bottom),
                            center_xy[1] + lean[1] * (z_top - z_bottom), z_top]])
    top_ring = idx[-1]
    centre_index = side.shape[0]
    cap = np.stack([top_ring, np.roll(top_ring, -1), np.full(segments, centre_index)], 1)
    triangles = np.concatenate([tris, cap]).astype(np.int64)
    return MeshPart(np.concatenate([side, top_center]), triangles)


def box_face(origin: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, nu: int, nv: int,
             relief: np.ndarray | None = None) -> MeshPart:
    """A planar quad ``origin + s edge_u + t edge_v`` subdivided nu x nv, normal edge_u x edge_v.

    ``relief`` (nu + 1, nv + 1) moves vertices along the normal (block faces, fouling).
    """
    s = np.linspace(0.0, 1.0, nu + 1)
    t = np.linspace(0.0, 1.0, nv + 1)
    S, T = np.meshgrid(s, t, indexing="ij")
    vertices = origin + S[..., None] * edge_u + T[..., None] * edge_v
    if relief is not None:
        normal = np.cross(edge_u, edge_v)
        vertices = vertices + relief[..., None] * (normal / np.linalg.norm(normal))
    return MeshPart(vertices.reshape(-1, 3), grid_triangles(nu + 1, nv + 1))


def oriented_box(center: np.ndarray, yaw: float, size: np.ndarray, cell: float,
                 relief_rng: np.random.Generator | None = None, relief: float = 0.0) -> MeshPart:
    """A box (length, thickness, height) = ``size`` centred at ``center``, yawed about z.

    The two long faces are subdivided into ``cell``-sized quads with random relief of up to
    ``relief`` metres (the joints of a block wall); every face has its own vertices.
    """
    R = Rotation.from_euler("z", yaw).as_matrix()
    ex, ey, ez = (R[:, k] * size[k] for k in range(3))
    lo = center - 0.5 * (ex + ey + ez)
    nu, nv = max(1, round(size[0] / cell)), max(1, round(size[2] / cell))
    def blocks() -> np.ndarray | None:
        if relief_rng is None or relief <= 0:
            return None
        return relief_rng.uniform(-relief, relief, (nu + 1, nv + 1))
    faces = [
        box_face(lo, ex, ez, nu, nv, blocks()),  # -y face (normal -y)
        box_face(lo + ey + ex, -ex, ez, nu, nv, blocks()),  # +y face
        box_face(lo, ez, ey, 1, 1),  # -x end
        box_face(lo + ex, ey, ez, 1, 1),  # +x end
        box_face(lo + ez, ex, ey, nu, 1),  # top
        box_face(lo, ey, ex, 1, nu),  # bottom
    ]
    return merge(faces)


def icosphere(level: int) -> MeshPart:
    """Unit icosphere subdivided ``level`` times (20 * 4**level triangles)."""
    phi = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0], [0, -1, phi],
                  [0, 1, phi], [0, -1, -phi], [0, 1, -phi], [phi, 0, -1], [phi, 0, 1],
                  [-phi, 0, -1], [-phi, 0, 1]], dtype=np.float64)
    f = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9],
                  [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2],
                  [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10],
                  [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    vertices = list(v / np.linalg.norm(v, axis=1, keepdims=True))
    for _ in range(level):
        f = _subdivide(vertices, f)
    return MeshPart(np.array(vertices), f)


def _subdivide(vertices: list[np.ndarray], faces: np.ndarray) -> np.ndarray:
    """Split each triangle into four, new vertices pushed onto the unit sphere (in place)."""
    midpoint: dict[tuple[int, int], int] = {}

    def mid(i: int, j: int) -> int:
        key = (min(i, j), max(i, j))
        if key not in midpoint:
            p = vertices[i] + vertices[j]
            vertices.append(p / np.linalg.norm(p))
            midpoint[key] = len(vertices) - 1
        return midpoint[key]

    out = []
    for a, b, c in faces.tolist():
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        out += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
    return np.array(out, dtype=np.int64)


def hull(length: float, beam: float, depth: float, stations: int = 48,
         around: int = 20) -> MeshPart:
    """A wreck-like hull in its own frame: x along the keel, z up, deck at z = 0.

    Cross-sections are half-ellipses (beam/2 wide, ``depth`` deep) scaled towards a pointed
    bow (+x) and a blunter stern (-x); the deck closes the top with its own vertices.
    """
    s = np.linspace(-0.5, 0.5, stations)
    taper = np.where(s > 0, 1 - np.abs(2 * s) ** 2.2, 1 - np.abs(2 * s) ** 6)
    half_width = 0.5 * beam * np.sqrt(np.clip(taper, 0.0, 1.0)) + 0.02
    keel = depth * np.clip(taper, 0.15, 1.0) ** 0.3
    phi = np.linspace(-np.pi / 2, np.pi / 2, around)
    S, P = np.meshgrid(s, phi, indexing="ij")
    x = S * length
    y = half_width[:, None] * np.sin(P)
    z = -keel[:, None] * np.cos(P)
    # Rows run along +x and columns from port over the keel to starboard (+y at the keel):
    # reversed winding makes the normals point out of the hull.
    shell = MeshPart(np.stack([x, y, z], -1).reshape(-1, 3),
                     grid_triangles(stations, around)[:, ::-1].copy())
    deck_v = np.concatenate([np.stack([s * length, -half_width, np.zeros_like(s)], 1),
                             np.stack([s * length, half_width, np.zeros_like(s)], 1)])
    deck = MeshPart(deck_v, _strip(stations))
    return merge([shell, deck])


def _strip(n: int) -> np.ndarray:
    """Triangles between two rows 0..n-1 and n..2n-1 of vertices, normal +z for the deck."""
    i = np.arange(n - 1)
    return np.concatenate([np.stack([i, i + 1, n + i + 1], 1),
                           np.stack([i, n + i + 1, n + i], 1)]).astype(np.int64)


def transformed(part: MeshPart, R: np.ndarray, t: np.ndarray) -> MeshPart:
    """``part`` moved by rotation (3, 3) and translation (3,)."""
    return MeshPart(part.vertices @ R.T + t, part.triangles)
