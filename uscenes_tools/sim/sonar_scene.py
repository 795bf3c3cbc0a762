"""A short sonar-only scene whose surfaces lie at the real recording's ranges.

The real Sonar 3D-15 recording (tests/data/real/ship_short.sonar) looks at a ship hull from
2-8 m (median 3.3-3.5 m) while closing on it by ~4 cm a scan. ``hull_scans`` makes the same
situation in the simulator: a wreck hull (``meshes.hull``) lying on the seabed with its side
3 m ahead, a few rocks in front of it, the sonar closing slowly and turning a little, at the
device's scan times. The realism statistics (``uscenes_tools.sonar_stats``) of these scans
are compared with the real ones: sensor properties at matching ranges, not scene content.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..records import SonarScan
from . import faults, meshes, sonar
from .caster import MeshCaster
from .params import RigParams

# Reflectivities: the world's materials (world._LOOKS) scaled by 0.18 (-15 dB), so that the
# echo margin above the detection threshold, and with it the intensity scale and the
# dropouts, is the real recording's on its hull (intensity median ~50).
ECHO_SCALE = 0.18
HULL_REFLECTIVITY = 1.2 * ECHO_SCALE  # the wreck's
SEABED_REFLECTIVITY = 0.5 * ECHO_SCALE
ROCK_REFLECTIVITY = 1.0 * ECHO_SCALE
WALL_REFLECTIVITY = 1.2 * ECHO_SCALE  # steel sheet piling
SEABED_Z = -2.2  # m, the seabed below the sonar
SPEED_M_S = 0.1  # closing speed, towards the hull
TURN_DEG_S = 0.5
PITCH_DEG = 8.0  # sonar looking down


def hull_world(rng: np.random.Generator) -> tuple[MeshCaster, np.ndarray, np.ndarray]:
    """The mesh: caster, reflectivity per structure (S,), structure id per triangle (T,).

    Structure ids: 0 seabed, 1 hull, 2 the rocks, 3 a quay wall far behind (9-15 m).
    """
    hull = meshes.hull(14.0, 6.0, 3.0)
    R = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    parts = [_plane(SEABED_Z, 40.0), meshes.transformed(hull, R, np.array([5.3, 4.0, 0.3]))]
    ids = [0, 1]
    for _ in range(5):
        centre = np.array([rng.uniform(3.0, 6.0), rng.uniform(-4.0, 0.0), SEABED_Z])
        parts.append(meshes.transformed(meshes.icosphere(2), rng.uniform(0.3, 0.6) * np.eye(3),
                                        centre))
        ids.append(2)
    parts.append(meshes.oriented_box(np.array([10.0, -6.0, SEABED_Z + 2.0]), np.pi / 2,
                                     np.array([12.0, 1.0, 5.0]), 0.5))
    ids.append(3)
    structure = np.concatenate([np.full(p.triangles.shape[0], i, np.int32)
                                for i, p in zip(ids, parts, strict=True)])
    mesh = meshes.merge(parts)
    caster = MeshCaster(mesh.vertices.astype(np.float32), mesh.triangles)
    reflectivity = np.array([SEABED_REFLECTIVITY, HULL_REFLECTIVITY, ROCK_REFLECTIVITY,
                             WALL_REFLECTIVITY], np.float32)
    return caster, reflectivity, structure


def _plane(height: float, size: float) -> meshes.MeshPart:
    xs = np.linspace(-size, size, 41)
    return meshes.height_field(xs, xs, np.full((41, 41), height))


def sonar_pose(seconds: float) -> np.ndarray:
    """(4, 4) T_world_sonar ``seconds`` into the scene (driver axes)."""
    T_base = np.eye(4)
    T_base[:3, :3] = Rotation.from_euler("z", TURN_DEG_S * seconds - 5.0, degrees=True).as_matrix()
    T_base[:3, 3] = [SPEED_M_S * seconds, 0.0, 0.0]
    return T_base @ RigParams(sonar_xyz=(0.0, 0.0, 0.0), sonar_pitch_deg=PITCH_DEG).T_base_sonar()


def hull_scans(seed: int = 0, seconds: float = 4.0,
               model: sonar.SonarModel | None = None) -> list[SonarScan]:
    """The scans of ``seconds`` of the hull scene, with intensities (deterministic per seed)."""
    model = model or sonar.SonarModel()
    rng_world, rng_timing, rng_sonar = (np.random.default_rng(s) for s in
                                        np.random.SeedSequence(seed).spawn(3))
    caster, reflectivity, structure = hull_world(rng_world)
    stamps = faults.sonar_schedule(rng_timing, 0, round(seconds * faults.NS))
    scans = []
    for stamp in stamps.tolist():
        ping = sonar.simulate_ping(caster, sonar_pose(stamp / faults.NS), reflectivity,
                                   structure, model, rng_sonar)
        points, beams = sonar.ping_points(ping)
        intensity = sonar.intensity_of(ping.strength_db.reshape(-1)[beams], model)
        scans.append(SonarScan(stamp_ns=stamp, log_time_ns=stamp, frame_id="sonar_link",
                               points=points, intensity=intensity,
                               beams_total=sonar.BEAMS_H * sonar.BEAMS_V))
    return scans
