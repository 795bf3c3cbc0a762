"""Quaternion <-> matrix and quaternion slerp in numpy, bit for bit what scipy's ``Rotation``
and ``Slerp`` compute (scipy 1.17; ``tests/test_rotations.py`` checks it on random input).

Why not scipy itself: importing ``scipy.spatial.transform`` imports all of ``scipy.spatial``
(k-d trees, qhull, ``scipy.sparse``), about 0.3 s of every build's start-up, for three
formulas. The operations below are scipy's, in scipy's order, and the transcendental functions
are the C library's (``math``, which scipy's compiled code also calls, rather than numpy's
SIMD versions, which may differ in the last bit), so the poses a build stored with scipy did not
change. A build's poses now also stay the same whichever scipy is installed. Quaternions are
``(x, y, z, w)``.
"""

from __future__ import annotations

import math

import numpy as np

# scipy's ``from_matrix`` orthogonalises (by SVD) a matrix whose Gram matrix is farther than
# this from the identity; such matrices are left to scipy itself.
_ORTHOGONAL_ATOL = 1e-12


def normalize_quat(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions scaled to unit norm."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return q / np.sqrt(x * x + y * y + z * z + w * w)[..., None]


def quat_to_matrix(q: np.ndarray, *, unit: bool = False) -> np.ndarray:
    """(..., 4) quaternions -> (..., 3, 3) rotation matrices (``Rotation.from_quat(q).as_matrix()``;
    ``unit``: ``q`` is already normalised, as a ``Rotation``'s stored quaternions are)."""
    q = np.asarray(q, dtype=np.float64) if unit else normalize_quat(q)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    m = np.empty((*q.shape[:-1], 3, 3))
    m[..., 0, 0] = x2 - y2 - z2 + w2
    m[..., 1, 0] = 2 * (xy + zw)
    m[..., 2, 0] = 2 * (xz - yw)
    m[..., 0, 1] = 2 * (xy - zw)
    m[..., 1, 1] = -x2 + y2 - z2 + w2
    m[..., 2, 1] = 2 * (yz + xw)
    m[..., 0, 2] = 2 * (xz + yw)
    m[..., 1, 2] = 2 * (yz - xw)
    m[..., 2, 2] = -x2 - y2 + z2 + w2
    return m


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions, sign as scipy leaves it
    (``Rotation.from_matrix(m).as_quat()``: Shepperd's method on the largest of the diagonal
    and the trace)."""
    m = np.asarray(m, dtype=np.float64)
    gram = m @ np.swapaxes(m, -1, -2)
    if not np.all(np.isclose(gram, np.eye(3), rtol=1e-5, atol=_ORTHOGONAL_ATOL)):
        from scipy.spatial.transform import Rotation  # rare: scipy orthogonalises by SVD

        return Rotation.from_matrix(m).as_quat()
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    choice = np.argmax(np.stack([m[..., 0, 0], m[..., 1, 1], m[..., 2, 2], trace], axis=-1), axis=-1)
    cases = (
        (1 - trace + 2 * m[..., 0, 0], m[..., 1, 0] + m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] - m[..., 1, 2]),
        (m[..., 1, 0] + m[..., 0, 1], 1 - trace + 2 * m[..., 1, 1], m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0]),
        (m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2], 1 - trace + 2 * m[..., 2, 2], m[..., 1, 0] - m[..., 0, 1]),
        (m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace),
    )
    q = np.empty((*m.shape[:-2], 4))
    for k, case in enumerate(cases):
        q = np.where((choice == k)[..., None], np.stack(case, axis=-1), q)
    return normalize_quat(q)


def _compose(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p * q`` of (..., 4) unit quaternions, renormalised (``Rotation.__mul__``)."""
    cx = p[..., 1] * q[..., 2] - p[..., 2] * q[..., 1]
    cy = p[..., 2] * q[..., 0] - p[..., 0] * q[..., 2]
    cz = p[..., 0] * q[..., 1] - p[..., 1] * q[..., 0]
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[..., 0] = p[..., 3] * q[..., 0] + q[..., 3] * p[..., 0] + cx
    out[..., 1] = p[..., 3] * q[..., 1] + q[..., 3] * p[..., 1] + cy
    out[..., 2] = p[..., 3] * q[..., 2] + q[..., 3] * p[..., 2] + cz
    out[..., 3] = p[..., 3] * q[..., 3] - p[..., 0] * q[..., 0] - p[..., 1] * q[..., 1] - p[..., 2] * q[..., 2]
    return normalize_quat(out)


def _libm(fn, *arrays: np.ndarray) -> np.ndarray:
    """``fn`` (a ``math`` function) elementwise: the C library's result, as scipy gets it."""
    flat = [a.ravel().tolist() for a in arrays]
    return np.array([fn(*args) for args in zip(*flat, strict=True)], dtype=np.float64).reshape(arrays[0].shape)


def _norm3(v: np.ndarray) -> np.ndarray:
    return np.sqrt(v[..., 0] * v[..., 0] + v[..., 1] * v[..., 1] + v[..., 2] * v[..., 2])


def _canonical(q: np.ndarray) -> np.ndarray:
    """w >= 0, ties broken on x, then y, then z (scipy's canonical sign)."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    flip = (w < 0) | ((w == 0) & ((x < 0) | ((x == 0) & ((y < 0) | ((y == 0) & (z < 0))))))
    return np.where(flip[..., None], -q, q)


def _as_rotvec(q: np.ndarray) -> np.ndarray:
    q = _canonical(q)
    angle = 2 * _libm(math.atan2, _norm3(q), q[..., 3])
    small = angle <= 1e-3
    a2 = angle * angle
    sin_half = _libm(math.sin, angle / 2.0)
    scale = np.where(small, 2 + a2 / 12 + 7 * a2 * a2 / 2880, angle / np.where(small, 1.0, sin_half))
    return scale[..., None] * q[..., :3]


def _from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    angle = _norm3(rotvec)
    small = angle <= 1e-3
    a2 = angle * angle
    sin_half = _libm(math.sin, angle / 2)
    scale = np.where(small, 0.5 - a2 / 48 + a2 * a2 / 3840, sin_half / np.where(small, 1.0, angle))
    q = np.empty((*rotvec.shape[:-1], 4))
    q[..., :3] = rotvec * scale[..., None]
    q[..., 3] = _libm(math.cos, angle / 2)
    return q


class QuaternionSlerp:
    """Rotation at constant angular velocity between consecutive samples
    (``scipy.spatial.transform.Slerp``): ``times`` (N,) strictly increasing, ``quats`` (N, 4)."""

    def __init__(self, times: np.ndarray, quats: np.ndarray) -> None:
        self.times = np.asarray(times, dtype=np.float64)
        if self.times.ndim != 1 or self.times.size < 2 or np.any(np.diff(self.times) <= 0):
            raise ValueError("slerp needs at least two strictly increasing times")
        unit = normalize_quat(quats)
        self._starts = unit[:-1]
        inverse = self._starts.copy()
        inverse[:, :3] *= -1
        self._rotvecs = _as_rotvec(_compose(inverse, unit[1:]))
        self._durations = np.diff(self.times)

    def matrices(self, times: np.ndarray) -> np.ndarray:
        """(K,) times within ``[times[0], times[-1]]`` -> (K, 3, 3) rotation matrices."""
        t = np.asarray(times, dtype=np.float64).reshape(-1)
        if t.size and (t.min() < self.times[0] or t.max() > self.times[-1]):
            raise ValueError(f"slerp times must lie in [{self.times[0]}, {self.times[-1]}]")
        k = np.searchsorted(self.times, t) - 1
        k[t == self.times[0]] = 0
        alpha = (t - self.times[k]) / self._durations[k]
        q = _compose(self._starts[k], _from_rotvec(self._rotvecs[k] * alpha[:, None]))
        return quat_to_matrix(q, unit=True)
