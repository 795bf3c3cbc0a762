"""Ground truth of a simulated scene: ``session_NN/<scene>.truth.npz``.

The file is a zip of ``.npy`` arrays (``numpy.load`` reads it) plus ``meta.json`` (JSON-able
facts: structures, conditions, faults summary, model parameters). It is written with fixed
zip timestamps so that the same simulation gives the same bytes.

Arrays (``truth.npz``)::

    mesh/vertices (V, 3) float32, mesh/triangles (T, 3) int32, mesh/triangle_structure (T,) int32
    mesh/materials (S, 16) float32                  (row = structure id; world.MATERIAL_COLUMNS)
    trajectory/stamps_ns (K,) int64, trajectory/T_world_base (K, 4, 4) float64   (true)
    published/stamps_ns (P,) int64, published/T_odom_base (P, 4, 4) float64    (drifting)
    extrinsics/T_base_sonar, T_base_camera_link, T_camera_link_optical (4, 4) float64
    camera/K (3, 3), camera/D (5,) float64
    streams/<name>/{true_ns, header_ns, log_ns, dropped, duplicated, duplicate_log_ns} int64
        for name in image, camera_info, sonar, pose, tf (faults.StreamTiming)

The true trajectory is sampled at 100 Hz and at every sensor's true acquisition time, so
``T_world_base_at`` is exact at those stamps (and linear/slerp in between).
``odom`` coincides with the world frame at the first pose stamp.
"""

from __future__ import annotations

import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import FormatError, format_stamp
from ..files import atomic_output
from .faults import StreamTiming

TRUTH_FORMAT = "uscenes-sim-truth"
TRUTH_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_TIMING_FIELDS = ("true_ns", "header_ns", "log_ns", "dropped", "duplicated", "duplicate_log_ns")


@dataclass(frozen=True)
class SceneTruth:
    """Everything known about one simulated scene (see the module docstring)."""

    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    # -- geometry ------------------------------------------------------------------------
    @property
    def vertices(self) -> np.ndarray:
        return self.arrays["mesh/vertices"]

    @property
    def triangles(self) -> np.ndarray:
        return self.arrays["mesh/triangles"]

    @property
    def triangle_structure(self) -> np.ndarray:
        return self.arrays["mesh/triangle_structure"]

    @property
    def T_base_sonar(self) -> np.ndarray:
        return self.arrays["extrinsics/T_base_sonar"]

    @property
    def T_base_optical(self) -> np.ndarray:
        a = self.arrays
        return a["extrinsics/T_base_camera_link"] @ a["extrinsics/T_camera_link_optical"]

    # -- time ----------------------------------------------------------------------------
    def stream(self, name: str) -> StreamTiming:
        """Injected timing of stream ``name`` (image, camera_info, sonar, pose, tf)."""
        try:
            return StreamTiming(*(self.arrays[f"streams/{name}/{f}"] for f in _TIMING_FIELDS))
        except KeyError:
            raise FormatError(f"truth of {self.meta.get('scene')}: no stream {name!r}") from None

    @property
    def camera_stamps_ns(self) -> np.ndarray:
        """(F,) int64 header stamps (= true capture times) of all generated camera frames."""
        return self.arrays["streams/image/header_ns"]

    @property
    def sonar_true_ns(self) -> np.ndarray:
        """(S,) int64 true acquisition times of all generated sonar scans."""
        return self.arrays["streams/sonar/true_ns"]

    def T_world_base_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N,) int64 -> (N, 4, 4) true pose; exact at sampled stamps, slerp in between."""
        stamps = np.atleast_1d(np.asarray(stamps_ns, dtype=np.int64))
        knots = self.arrays["trajectory/stamps_ns"]
        if stamps.min() < knots[0] or stamps.max() > knots[-1]:
            raise ValueError(
                f"{self.meta.get('scene')}: stamp outside the true trajectory "
                f"[{format_stamp(int(knots[0]))}, {format_stamp(int(knots[-1]))}]")
        poses = self.arrays["trajectory/T_world_base"]
        x = (knots - knots[0]).astype(np.float64)
        q = (stamps - knots[0]).astype(np.float64)
        out = np.tile(np.eye(4), (stamps.shape[0], 1, 1))
        out[:, :3, :3] = Slerp(x, Rotation.from_matrix(poses[:, :3, :3]))(q).as_matrix()
        for k in range(3):
            out[:, k, 3] = np.interp(q, x, poses[:, k, 3])
        exact = np.searchsorted(knots, stamps)
        hit = (exact < knots.size) & (knots[np.minimum(exact, knots.size - 1)] == stamps)
        out[hit] = poses[exact[hit]]
        return out

    def T_world_sonar_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        return self.T_world_base_at(stamps_ns) @ self.T_base_sonar


def save_truth(path: Path, truth: SceneTruth) -> None:
    """Write ``truth`` to ``path`` atomically, byte-stable (fixed zip timestamps)."""
    meta = {"format": TRUTH_FORMAT, "version": TRUTH_VERSION, **truth.meta}
    with atomic_output(path) as tmp, zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(truth.arrays):
            buffer = io.BytesIO()
            np.lib.format.write_array(buffer, np.ascontiguousarray(truth.arrays[name]),
                                      allow_pickle=False)
            zf.writestr(_entry(f"{name}.npy"), buffer.getvalue())
        zf.writestr(_entry("meta.json"), json.dumps(meta, sort_keys=True, indent=1))


def _entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    return info


def load_truth(path: Path) -> SceneTruth:
    """Read a truth file; ``FormatError`` if it is not one or of another version."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read("meta.json"))
            arrays = {name[:-4]: np.load(io.BytesIO(zf.read(name)), allow_pickle=False)
                      for name in zf.namelist() if name.endswith(".npy")}
    except (OSError, KeyError, zipfile.BadZipFile, ValueError) as exc:
        raise FormatError(f"{path}: not a simulator truth file ({exc})") from exc
    if meta.get("format") != TRUTH_FORMAT or meta.get("version") != TRUTH_VERSION:
        raise FormatError(
            f"{path}: truth format {meta.get('format')!r} version {meta.get('version')!r}; "
            f"this code reads {TRUTH_FORMAT!r} version {TRUTH_VERSION}: re-run "
            "`uscenes-tools synth` with this version")
    return SceneTruth(meta, arrays)


def timing_arrays(streams: dict[str, StreamTiming]) -> dict[str, np.ndarray]:
    """The ``streams/<name>/<field>`` arrays of a truth file."""
    return {f"streams/{name}/{f}": np.asarray(getattr(s, f), dtype=np.int64)
            for name, s in streams.items() for f in _TIMING_FIELDS}
