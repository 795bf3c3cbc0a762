"""Water Linked Sonar 3D-15 model: 256 x 64 beams over 90 x 40 deg, first return to 15 m.

Beam layout and axes follow the sonar's Range Image Protocol as ``wlsonar.range_image_to_xyz``
decodes it: pixel (row i, column j) looks along yaw = j/255 * 90 deg - 45 deg and
pitch = i/63 * 40 deg - 20 deg; the direction in the driver frame (x forward, y right,
z down) is (cos p cos y, cos p sin y, -sin p). Ranges are quantised to the protocol's pixel
scale of 25/32768 m.

Per beam: the exact first intersection with the scene mesh (``MeshCaster``) within
[RANGE_MIN, range_max]; an echo strength from the surface's acoustic reflectivity, the
incidence angle (Lambert-like ``cos^1.5``), spreading and absorption; spatially correlated
speckle fading; detection above a threshold. Grazing and far, weak echoes therefore drop out
the way they do on the device, which reports ~61-67 % of its 16,384 beams in typical scenes
(10,037-10,976 in the recording in ``shared/data``). Detected ranges get Gaussian noise, a
few beams become speckle outliers (a spurious range in the water column), then everything
is quantised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from .caster import MeshCaster, rotate

BEAMS_H, BEAMS_V = 256, 64
FOV_H_DEG, FOV_V_DEG = 90.0, 40.0
RANGE_MIN = 0.3  # m, the transducer's blanking distance
PIXEL_SCALE = 25.0 / 32768.0  # m per range unit of the Range Image Protocol


@dataclass(frozen=True)
class SonarModel:
    """Noise and detection parameters of the simulated sonar."""

    range_max: float = 15.0  # the device's range setting
    range_noise: float = 0.01  # m, 1 sigma
    range_noise_relative: float = 0.001  # of the range, 1 sigma
    outlier_fraction: float = 0.004  # of the detected beams
    absorption_db_per_m: float = 0.12  # two-way at the 3D-15's 1.2 MHz is ~0.3 dB/m
    speckle_db: float = 6.0  # 1 sigma of the log-normal fading
    speckle_correlation: float = 1.2  # beams, of the correlated part
    threshold_db: float = -35.0  # detection threshold, relative to a normal echo at 1 m

    def to_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Ping:
    """One simulated scan as a range image (row i = pitch index, column j = yaw index)."""

    ranges: np.ndarray  # (64, 256) float32 metres, 0 where there is no return
    strength_db: np.ndarray  # (64, 256) float32 echo level, -inf where there is no return
    outlier: np.ndarray  # (64, 256) bool: the range is a speckle outlier, not the surface

    @property
    def valid(self) -> np.ndarray:
        return self.ranges > 0


def beam_directions() -> np.ndarray:
    """(64, 256, 3) float64 unit beam directions in the driver frame (x fwd, y right, z down)."""
    yaw = np.deg2rad(np.arange(BEAMS_H) / (BEAMS_H - 1) * FOV_H_DEG - FOV_H_DEG / 2)
    pitch = np.deg2rad(np.arange(BEAMS_V) / (BEAMS_V - 1) * FOV_V_DEG - FOV_V_DEG / 2)
    P, Y = np.meshgrid(pitch, yaw, indexing="ij")
    return np.stack([np.cos(P) * np.cos(Y), np.cos(P) * np.sin(Y), -np.sin(P)], axis=-1)


_BEAMS = beam_directions()  # read-only: ping_points and organized_points index it per ping
_BEAMS.setflags(write=False)
_BEAMS_F32 = _BEAMS.reshape(-1, 3).astype(np.float32)


def first_returns(caster: MeshCaster, T_world_sonar: np.ndarray,
                  range_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact first hits of all beams from pose ``T_world_sonar`` (4, 4).

    Returns ranges (64, 256) float32 (inf beyond ``range_max`` or below RANGE_MIN), triangle
    ids (64, 256) int64 (-1 for none) and the cosine of the incidence angle (64, 256).
    """
    dirs = rotate(_BEAMS_F32, T_world_sonar[:3, :3])
    hits = caster.cast(T_world_sonar[:3, 3], dirs)
    t = hits.t.copy()
    usable = (t >= RANGE_MIN) & (t <= range_max)
    t[~usable] = np.inf
    triangle = np.where(usable, hits.triangle, -1)
    cos_incidence = np.abs(np.einsum("ij,ij->i", hits.normal, dirs))
    shape = (BEAMS_V, BEAMS_H)
    return t.reshape(shape), triangle.reshape(shape), cos_incidence.reshape(shape)


def simulate_ping(caster: MeshCaster, T_world_sonar: np.ndarray, reflectivity: np.ndarray,
                  triangle_structure: np.ndarray, model: SonarModel,
                  rng: np.random.Generator) -> Ping:
    """One noisy, quantised scan (see the module docstring)."""
    t, triangle, cos_inc = first_returns(caster, T_world_sonar, model.range_max)
    hit = np.isfinite(t)
    structure = triangle_structure[np.maximum(triangle, 0)]
    level = _echo_level(t, cos_inc, reflectivity[structure], model)
    level = level + _speckle(rng, model)
    detected = hit & (level > model.threshold_db)
    ranges = np.where(detected, t, 0.0)
    noise_sigma = model.range_noise + model.range_noise_relative * ranges
    ranges = np.where(detected, ranges + rng.standard_normal(ranges.shape) * noise_sigma, 0.0)
    outlier = detected & (rng.random(ranges.shape) < model.outlier_fraction)
    # An outlier is an echo from the water column (fish, debris) in front of the surface.
    ranges = np.where(outlier, rng.uniform(0.2, 0.95, ranges.shape) * ranges, ranges)
    quantised = np.round(np.clip(ranges, 0.0, model.range_max) / PIXEL_SCALE) * PIXEL_SCALE
    quantised = np.where(detected, np.maximum(quantised, PIXEL_SCALE), 0.0)
    strength = np.where(detected, level, -np.inf)
    return Ping(quantised.astype(np.float32), strength.astype(np.float32), outlier)


def _echo_level(t: np.ndarray, cos_inc: np.ndarray, reflectivity: np.ndarray,
                model: SonarModel) -> np.ndarray:
    """Echo level in dB re a normal-incidence echo from a unit reflector at 1 m."""
    r = np.where(np.isfinite(t), t, 1.0)
    with np.errstate(divide="ignore"):
        return (20 * np.log10(np.maximum(reflectivity, 1e-6))
                + 15 * np.log10(np.maximum(cos_inc, 1e-6))  # cos^1.5 in intensity
                - 20 * np.log10(np.maximum(r, 0.1))  # spherical spreading, one way
                - model.absorption_db_per_m * r)


def _speckle(rng: np.random.Generator, model: SonarModel) -> np.ndarray:
    """(64, 256) dB: log-normal fading, half correlated over a few beams, half per beam."""
    white = rng.standard_normal((BEAMS_V, BEAMS_H))
    smooth = gaussian_filter(rng.standard_normal((BEAMS_V, BEAMS_H)), model.speckle_correlation,
                             mode="wrap")
    smooth /= max(float(smooth.std()), 1e-9)
    return model.speckle_db * (0.7 * smooth + 0.7 * white)


def ping_points(ping: Ping) -> tuple[np.ndarray, np.ndarray]:
    """Valid returns in row-major beam order: (N, 3) float32 points (driver frame), (N,) beams."""
    flat = ping.ranges.reshape(-1)
    index = np.flatnonzero(flat > 0)
    dirs = _BEAMS.reshape(-1, 3)[index]
    return (dirs * flat[index, None]).astype(np.float32), index


def organized_points(ping: Ping) -> np.ndarray:
    """(64, 256, 3) float32 points with NaN where there is no return."""
    points = (_BEAMS * ping.ranges[..., None]).astype(np.float32)
    points[~ping.valid] = np.nan
    return points


def intensity_of(strength_db: np.ndarray) -> np.ndarray:
    """Echo level in dB -> the 0-255 log scale of the sonar's signal strength image."""
    return np.clip(2.5 * (strength_db + 60.0), 0.0, 255.0).astype(np.float32)
