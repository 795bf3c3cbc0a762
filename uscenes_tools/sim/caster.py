"""Exact ray casting against a scene mesh with open3d's ``RaycastingScene`` (BVH, all cores).

Both sensors and the oracle go through ``MeshCaster.cast``: rays are (origin, unit direction)
so the hit distance ``t`` is the range in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np

from .._open3d import o3d

INVALID_ID = np.uint32(0xFFFFFFFF)  # open3d's primitive id of a ray that hit nothing
# open3d threads per cast (0: all cores). A process pool of one worker per core sets 1: the
# workers' casts would otherwise fight over the cores, and idle threads spin (CPU, no work).
_threads = 0


def set_cast_threads(threads: int) -> None:
    """Threads of every later ``MeshCaster.cast`` in this process (0 = open3d's choice)."""
    global _threads
    _threads = max(0, int(threads))


@dataclass(frozen=True)
class Hits:
    """First intersections of N rays; misses have ``t = inf`` and ``triangle = -1``."""

    t: np.ndarray  # (N,) float32 metres
    primitive_ids: np.ndarray  # (N,) uint32 as open3d returns them, INVALID_ID for a miss
    uv: np.ndarray  # (N, 2) float32 barycentric (u, v): p = (1-u-v) v0 + u v1 + v v2
    normal: np.ndarray  # (N, 3) float32 unit face normal (winding order)

    @property
    def hit(self) -> np.ndarray:
        return np.isfinite(self.t)

    @property
    def triangle(self) -> np.ndarray:
        """(N,) int64 triangle index, -1 for a miss."""
        return np.where(self.primitive_ids == INVALID_ID, -1, self.primitive_ids.astype(np.int64))


class MeshCaster:
    """A ``RaycastingScene`` holding one triangle mesh."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray) -> None:
        """``vertices`` (V, 3) float32, ``triangles`` (T, 3) int."""
        self._rays = np.empty((0, 6), dtype=np.float32)  # reused between casts, grown as needed
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """(N, 3) or (3,) origins, (N, 3) unit directions (world frame) -> ``Hits``.

        Not for concurrent calls on one caster: the ray buffer is shared between calls.
        """
        dirs = np.asarray(directions, dtype=np.float32)
        # A fresh 5.5 MB ray array per camera frame, and open3d's copy of it, cost more CPU
        # in page faults than the packing itself: fill one buffer in place and lend it to
        # open3d without a copy (cast_rays reads it before returning).
        # The camera alternates casts of two sizes (samples, edges): keep the largest buffer.
        if self._rays.shape[0] < dirs.shape[0]:
            self._rays = np.empty((dirs.shape[0], 6), dtype=np.float32)
        rays = self._rays[:dirs.shape[0]]
        rays[:, :3] = origins
        rays[:, 3:] = dirs
        out = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=_threads)
        return Hits(out["t_hit"].numpy(), out["primitive_ids"].numpy(),
                    out["primitive_uvs"].numpy(), out["primitive_normals"].numpy())

    def highest_surface(self, xy: np.ndarray, z_from: float = 1000.0) -> np.ndarray:
        """(N, 2) -> (N,) float64 height of the first surface hit looking straight down."""
        origins = np.column_stack([xy, np.full(xy.shape[0], z_from)]).astype(np.float32)
        down = np.tile(np.array([0.0, 0.0, -1.0], dtype=np.float32), (xy.shape[0], 1))
        hits = self.cast(origins, down)
        return np.where(hits.hit, z_from - hits.t.astype(np.float64), -np.inf)


def rotate(vectors: np.ndarray, R: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) vectors rotated by (3, 3) ``R`` -> (N, 3) float32 (``vectors @ R.T``).

    A plain loop instead of numpy's matmul: (N, 3) x (3, 3) goes to BLAS, whose thread pool
    then spins on the cores that open3d and the render kernels need. ``out``: a C-contiguous
    (N, 3) float32 array to write into (a renderer reuses one per frame).
    """
    if out is None:
        out = np.empty((vectors.shape[0], 3), dtype=np.float32)
    _rotate(np.ascontiguousarray(vectors, dtype=np.float32), np.asarray(R, dtype=np.float64), out)
    return out


@numba.njit(cache=True, fastmath=True)
def _rotate(v: np.ndarray, R: np.ndarray, out: np.ndarray) -> None:
    for i in range(v.shape[0]):
        x, y, z = v[i, 0], v[i, 1], v[i, 2]
        for k in range(3):
            out[i, k] = R[k, 0] * x + R[k, 1] * y + R[k, 2] * z
