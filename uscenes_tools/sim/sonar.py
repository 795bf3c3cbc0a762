"""Water Linked Sonar 3D-15 model: 256 x 64 beams over 90 x 40 deg, strongest echo to 15 m.

Beam layout and axes follow the sonar's Range Image Protocol as ``wlsonar.range_image_to_xyz``
decodes it: pixel (row i, column j) looks along yaw = j/255 * 90 deg - 45 deg and
pitch = i/63 * 40 deg - 20 deg; the direction in the driver frame (x forward, y right,
z down) is (cos p cos y, cos p sin y, -sin p). Ranges are quantised to the protocol's pixel
scale of 25/32768 m.

The device reports per beam the strongest echo, not the first surface. Per ping:

1. the exact first surface of every beam (``MeshCaster``; the truth and the oracle use
   only this), and its echo level: reflectivity, incidence (``cos^1.5``), spreading,
   absorption, and a texture of the surface's backscatter fixed in the world;
2. competing echoes per beam, each with its own Rayleigh fading this scan: the first surfaces
   of the beams in its footprint (a Gaussian beam pattern), a multipath echo behind its
   surface and a side-lobe echo in front of it (ghosts; their extra path and strength vary
   smoothly over the beams, so they form ghost patches); the strongest wins;
3. detection: the winner fades again (Rayleigh, per beam and scan) under a speckle shared
   over a few beams, and returns only above the threshold: dropouts depend on incidence,
   range and strength and change every scan;
4. range noise growing as ``range ** 1.35``, three quarters of it shared by neighbouring
   beams; a few water-column outliers in front of the surface; quantisation.

The parameters (``SonarModel``) are calibrated on the real recording
(tests/data/real/ship_short.sonar) with ``sonar_scene.hull_scans``; the statistics and
their tolerance: ``uscenes_tools.sonar_stats`` and docs/sensor_models.md, "Sonar".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from ..sonar_stats import BeamGrid
from .caster import MeshCaster, rotate

# The 3D-15's beam layout has one definition, shared with the realism statistics that read it back.
DEVICE_BEAMS = BeamGrid()
BEAMS_H, BEAMS_V = DEVICE_BEAMS.width, DEVICE_BEAMS.height
FOV_H_DEG, FOV_V_DEG = DEVICE_BEAMS.fov_h_deg, DEVICE_BEAMS.fov_v_deg
RANGE_MIN = 0.3  # m, the transducer's blanking distance
PIXEL_SCALE = 25.0 / 32768.0  # m per range unit of the Range Image Protocol


# What a beam's reported range is (``Ping.echo``).
NO_ECHO, SURFACE, FOOTPRINT, BEHIND, IN_FRONT, OUTLIER = range(6)
ECHO_KINDS = ("none", "surface", "footprint", "behind", "in_front", "outlier")
BEAM_STEP_DEG = (FOV_V_DEG / (BEAMS_V - 1), FOV_H_DEG / (BEAMS_H - 1))  # rows, columns


@dataclass(frozen=True)
class SonarModel:
    """Echo, detection and noise parameters of the simulated sonar, calibrated on the real
    3D-15 recording (tests/data/real/ship_short.sonar; docs/sensor_models.md, "Sonar")."""

    range_max: float = 15.0  # the device's range setting
    range_noise: float = 0.0023  # m, 1 sigma at 1 m ...
    range_noise_exponent: float = 1.35  # ... growing as range ** exponent
    noise_shared: float = 0.75  # part of the range noise shared by neighbouring beams (0-1)
    noise_correlation: float = 1.0  # beams, Gaussian width of the shared part
    beam_width_deg: float = 0.6  # -3 dB two-way width of a beam's footprint
    footprint_beams: tuple[int, int] = (1, 1)  # footprint half-size in rows, columns
    behind_db: float = -7.7  # a multipath echo behind the surface, re the surface's echo
    in_front_db: float = -6.2  # a side-lobe / water-column echo in front of it
    echo_offset_m: tuple[float, float] = (0.35, 3.0)  # range offset of those echoes (log-uniform)
    ghost_db: float = 6.0  # 1 sigma of their strength, shared over patches of ...
    ghost_beams: float = 3.0  # ... this many beams
    ghost_db_per_m: float = 1.2  # their extra loss per metre of range (a longer bounce path)
    ghost_path_beams: float = 8.0  # beams over which their extra path changes
    outlier_fraction: float = 0.002  # of the detected beams: a spurious range in the water
    absorption_db_per_m: float = 0.12  # two-way at the 3D-15's 1.2 MHz is ~0.3 dB/m
    texture_db: float = 5.0  # 1 sigma of a surface's backscatter over it, fixed in the world
    texture_scale_m: float = 0.35  # its wavelength
    speckle_db: float = 4.0  # 1 sigma of the log-normal fading shared over a few beams
    speckle_correlation: float = 1.5  # beams, of that shared fading
    threshold_db: float = -39.0  # detection threshold, relative to a normal echo at 1 m
    intensity_per_db: float = 4.0  # device strength units per dB above the threshold

    def to_dict(self) -> dict[str, float | list[float]]:
        return {k: list(v) if isinstance(v, tuple) else float(v) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Ping:
    """One simulated scan as a range image (row i = pitch index, column j = yaw index)."""

    ranges: np.ndarray  # (64, 256) float32 metres, 0 where there is no return
    strength_db: np.ndarray  # (64, 256) float32 echo level, -inf where there is no return
    echo: np.ndarray  # (64, 256) uint8 what the range is: NO_ECHO, SURFACE, ... (ECHO_KINDS)

    @property
    def valid(self) -> np.ndarray:
        return self.ranges > 0

    @property
    def outlier(self) -> np.ndarray:
        """(64, 256) bool: the range is a speckle outlier in the water, not an echo."""
        return self.echo == OUTLIER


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
    structure = triangle_structure[np.maximum(triangle, 0)]
    level = _echo_level(t, cos_inc, reflectivity[structure], model)
    level = np.where(np.isfinite(t), level + _texture_db(T_world_sonar, t, model), -np.inf)
    ranges, strength, echo = _strongest_echo(t, level, model, rng)
    # The reported echo fades too, beam by beam and scan by scan: the dropouts.
    strength = strength + _fading(rng, t.shape) + _speckle(rng, model)
    detected = strength > model.threshold_db
    ranges = np.where(detected, ranges + _range_noise(ranges, model, rng), 0.0)
    echo = np.where(detected, echo, NO_ECHO).astype(np.uint8)
    outlier = detected & (rng.random(ranges.shape) < model.outlier_fraction)
    # An outlier is an echo from the water column (fish, debris) in front of the surface.
    ranges = np.where(outlier, rng.uniform(0.2, 0.95, ranges.shape) * np.where(
        np.isfinite(t), t, ranges), ranges)
    echo[outlier] = OUTLIER
    quantised = np.round(np.clip(ranges, 0.0, model.range_max) / PIXEL_SCALE) * PIXEL_SCALE
    quantised = np.where(detected, np.maximum(quantised, PIXEL_SCALE), 0.0)
    strength = np.where(detected, strength, -np.inf)
    return Ping(quantised.astype(np.float32), strength.astype(np.float32), echo)


def _strongest_echo(t: np.ndarray, level: np.ndarray, model: SonarModel,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per beam the strongest of its competing echoes: the surfaces in its footprint (its own
    and its neighbours' first surfaces, weighted by the beam pattern), a multipath echo behind
    its surface and a side-lobe echo in front of it, each with its own Rayleigh fading this
    scan. Returns (64, 256) range, the winner's level before its fading (dB, -inf for none)
    and echo kind."""
    half_r, half_c = model.footprint_beams
    t = t.astype(np.float32)
    level = level.astype(np.float32)
    t_pad = np.pad(np.where(np.isfinite(t), t, np.float32(0.0)), ((half_r,), (half_c,)))
    level_pad = np.pad(level, ((half_r,), (half_c,)), constant_values=-np.inf)
    best = _Best(np.zeros_like(t), np.full(t.shape, -np.inf, np.float32),
                 np.full(t.shape, -np.inf, np.float32), np.zeros(t.shape, dtype=np.uint8))
    footprint = _footprint(model)
    fading = iter(_fading(rng, (len(footprint) + 2, *t.shape)))  # one draw for all echoes
    for di, dj, pattern_db in footprint:
        window = (slice(half_r + di, half_r + di + t.shape[0]),
                  slice(half_c + dj, half_c + dj + t.shape[1]))
        base = level_pad[window] + np.float32(pattern_db)
        best.keep_stronger(base, base + next(fading), t_pad[window],
                           SURFACE if di == dj == 0 else FOOTPRINT)
    low, high = np.log(model.echo_offset_m)
    # A secondary echo's extra path and strength vary smoothly over the beams (it is a mirror
    # image of a surface, or a side lobe on one), so where it wins it wins in patches that
    # form a ghost surface, not scattered points. Fields: [behind, in front].
    extra = np.exp(low + (high - low) * _smooth_uniform(rng, (2, *t.shape),
                                                        model.ghost_path_beams))
    patches = _smooth_normal(rng, (2, *t.shape), model.ghost_beams) * np.float32(model.ghost_db)
    ghost_loss = np.float32(model.ghost_db_per_m) * t
    for k, (kind, gain_db, sign) in enumerate(((BEHIND, model.behind_db, 1.0),
                                               (IN_FRONT, model.in_front_db, -1.0))):
        ghost = np.where(np.isfinite(t), t + np.float32(sign) * extra[k], np.float32(0.0))
        base = np.where((ghost >= RANGE_MIN) & (ghost <= model.range_max),
                        level + np.float32(gain_db) - ghost_loss + patches[k],
                        np.float32(-np.inf))
        best.keep_stronger(base, base + next(fading), ghost, kind)
    return best.range, best.base, best.echo


@dataclass
class _Best:
    """The strongest echo so far, per beam: range, level before and after its fading, kind."""

    range: np.ndarray
    base: np.ndarray
    faded: np.ndarray
    echo: np.ndarray

    def keep_stronger(self, base: np.ndarray, faded: np.ndarray, ranges: np.ndarray,
                      kind: int) -> None:
        """Where ``faded`` (dB) beats the best so far, take this echo (in place)."""
        stronger = faded > self.faded
        np.copyto(self.range, ranges, where=stronger)
        np.copyto(self.base, base, where=stronger)
        np.copyto(self.faded, faded, where=stronger)
        np.copyto(self.echo, np.uint8(kind), where=stronger)


def _footprint(model: SonarModel) -> list[tuple[int, int, float]]:
    """(row offset, column offset, beam pattern loss in dB) of the beams whose surfaces
    compete in one beam's footprint: a Gaussian beam, diagonal neighbours left out (at the
    3D-15's beam spacing they are 17 dB down and never win)."""
    half_r, half_c = model.footprint_beams
    out = []
    for di in range(-half_r, half_r + 1):
        for dj in range(-half_c, half_c + 1):
            if di and dj:
                continue
            offset = np.hypot(di * BEAM_STEP_DEG[0], dj * BEAM_STEP_DEG[1])
            out.append((di, dj, -3.0 * (2 * offset / model.beam_width_deg) ** 2))
    return out


def _fading(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """float32 Rayleigh fading of one echo in dB (its intensity is exponentially distributed)."""
    power = rng.standard_exponential(shape, dtype=np.float32)
    return np.float32(10.0) * np.log10(np.maximum(power, np.float32(1e-12)))


_FIELD_TILE = (4 * BEAMS_V, 4 * BEAMS_H)  # a periodic smooth field, 16 scans in size
_FIELDS: dict[float, np.ndarray] = {}


def _smooth_normal(rng: np.random.Generator, shape: tuple[int, ...], width: float) -> np.ndarray:
    """float32 unit-variance normal fields of ``shape`` (..., 64, 256) that vary smoothly over
    ``width`` beams: windows at random places (and signs) of one periodic field per width.

    Filtering a fresh field per ping would cost more than the rest of the ping; the field is
    drawn once per process from a fixed seed, so a scan's fields depend on ``rng`` only."""
    field = _FIELDS.get(width)
    if field is None:
        white = np.random.default_rng(int(width * 1000)).standard_normal(_FIELD_TILE)
        field = gaussian_filter(white, width, mode="wrap")
        field = ((field - field.mean()) / field.std()).astype(np.float32)
        field = np.tile(field, (2, 2))  # any window of the tile's size is a slice
        field.setflags(write=False)
        _FIELDS[width] = field
    count = int(np.prod(shape[:-2], dtype=np.int64))
    rows = rng.integers(0, _FIELD_TILE[0], count)
    cols = rng.integers(0, _FIELD_TILE[1], count)
    signs = rng.choice(np.array([-1.0, 1.0], np.float32), count)
    out = np.stack([sign * field[i:i + shape[-2], j:j + shape[-1]]
                    for i, j, sign in zip(rows.tolist(), cols.tolist(), signs, strict=True)])
    return out.reshape(shape)


def _smooth_uniform(rng: np.random.Generator, shape: tuple[int, ...], width: float) -> np.ndarray:
    """float32 values in (0, 1) of ``shape`` (..., 64, 256), smooth over ``width`` beams."""
    return np.float32(0.5) * (np.float32(1.0) + np.tanh(_smooth_normal(rng, shape, width)))


def _range_noise(ranges: np.ndarray, model: SonarModel, rng: np.random.Generator) -> np.ndarray:
    """(64, 256) m: Gaussian range noise growing with range, partly shared by neighbours."""
    shared = _smooth_normal(rng, ranges.shape, model.noise_correlation)
    unit = (np.sqrt(model.noise_shared) * shared
            + np.sqrt(1 - model.noise_shared) * rng.standard_normal(ranges.shape))
    return unit * model.range_noise * np.maximum(ranges, 0.0) ** model.range_noise_exponent


def _echo_level(t: np.ndarray, cos_inc: np.ndarray, reflectivity: np.ndarray,
                model: SonarModel) -> np.ndarray:
    """Echo level in dB re a normal-incidence echo from a unit reflector at 1 m."""
    r = np.where(np.isfinite(t), t, 1.0)
    with np.errstate(divide="ignore"):
        return (20 * np.log10(np.maximum(reflectivity, 1e-6))
                + 15 * np.log10(np.maximum(cos_inc, 1e-6))  # cos^1.5 in intensity
                - 20 * np.log10(np.maximum(r, 0.1))  # spherical spreading, one way
                - model.absorption_db_per_m * r)


# Directions (unit, world frame) and phases of the plane waves of the surface texture: few
# enough to be cheap, at angles that do not line up, so the pattern does not look periodic.
_TEXTURE_WAVES = np.array([[0.80, 0.36, 0.48], [-0.28, 0.91, 0.30], [0.45, -0.55, 0.70],
                           [-0.66, -0.20, 0.72], [0.10, 0.68, -0.73]])
_TEXTURE_RATIOS = np.array([1.0, 1.37, 0.71, 1.83, 0.53])[:, None]  # wavelength multipliers
_TEXTURE_PHASES = np.array([0.3, 2.1, 4.0, 5.2, 1.1])[:, None]


def _texture_db(T_world_sonar: np.ndarray, t: np.ndarray, model: SonarModel) -> np.ndarray:
    """(64, 256) dB: a surface's backscatter varies over it (growth, rust, roughness) but not
    from scan to scan: a sum of plane waves of the hit point's world position."""
    # k . (origin + t d) = k . origin + t (k R) . d_sonar. Written out instead of matmul:
    # BLAS's thread pool would spin on the cores open3d needs next (see caster.rotate).
    k = 2 * np.pi / (model.texture_scale_m * _TEXTURE_RATIOS) * _TEXTURE_WAVES
    phase = (k * T_world_sonar[:3, 3]).sum(axis=1) + _TEXTURE_PHASES[:, 0]
    kR = (k[:, :, None] * T_world_sonar[:3, :3][None]).sum(axis=1).astype(np.float32)
    along = (kR[:, 0:1] * _BEAMS_F32[:, 0] + kR[:, 1:2] * _BEAMS_F32[:, 1]
             + kR[:, 2:3] * _BEAMS_F32[:, 2])
    r = np.where(np.isfinite(t), t, 0.0).astype(np.float32).reshape(1, -1)
    waves = np.sin(along * r + phase.astype(np.float32)[:, None])
    gain = np.float32(model.texture_db * np.sqrt(2.0 / len(waves)))
    return (gain * waves.sum(axis=0)).reshape(t.shape)


def _speckle(rng: np.random.Generator, model: SonarModel) -> np.ndarray:
    """(64, 256) dB: log-normal fading correlated over a few beams (the rest of the fading is
    each echo's own, in ``_strongest_echo``)."""
    return model.speckle_db * _smooth_normal(rng, (BEAMS_V, BEAMS_H), model.speckle_correlation)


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


def intensity_of(strength_db: np.ndarray, model: SonarModel | None = None) -> np.ndarray:
    """Echo level in dB -> the device's 8-bit signal strength (1 at the detection threshold,
    whole numbers up to 255), as float32 for the PointCloud2 ``intensity`` field."""
    model = model or SonarModel()
    units = 1.0 + model.intensity_per_db * (np.asarray(strength_db) - model.threshold_db)
    return np.clip(np.round(units), 1.0, 255.0).astype(np.float32)
