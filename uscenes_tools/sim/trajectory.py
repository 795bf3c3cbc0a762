"""Smooth 6-DoF vehicle trajectories: transects, orbits around a structure, approach and turn.

Planning happens in two steps. ``plan_path`` draws the horizontal path (x, y, yaw) of one kind
at 100 Hz from speed and heading profiles (0.1-0.5 m/s). Once the world is built,
``follow_terrain`` adds the vertical: a smoothed ground profile under the path (ray cast
straight down, so rocks and mounds count) plus an altitude of 1.2-2.1 m, and small roll and
pitch oscillations. The resulting ``Trajectory`` is a C2 cubic spline through those samples
and is the ground truth ``T_world_base(t)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d, maximum_filter1d
from scipy.spatial.transform import Rotation

TRAJECTORY_KINDS = ("transect", "orbit", "approach")
PLAN_HZ = 100.0
MARGIN_S = 2.0  # planned beyond both ends so that spline ends never matter
MIN_SPEED, MAX_SPEED = 0.1, 0.5


@dataclass(frozen=True)
class PathPlan:
    """Horizontal plan: (K,) times in s from the scene start, (K, 2) xy, (K,) unwrapped yaw.

    ``focus_xy``/``focus_axis`` describe where the plan expects its focus structure (the
    orbit centre and axis, the wall or hull to approach); ``focus_extent`` its half size.
    """

    kind: str
    times_s: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    focus_xy: np.ndarray  # (2,)
    focus_axis: float  # rad, direction of the focus structure's long axis
    focus_extent: tuple[float, float]  # half length, half width

    def shifted(self, offset_xy: np.ndarray) -> PathPlan:
        return PathPlan(self.kind, self.times_s, self.xy + offset_xy, self.yaw,
                        self.focus_xy + offset_xy, self.focus_axis, self.focus_extent)

    def in_scene(self, seconds: float) -> np.ndarray:
        """(K,) bool: samples inside [0, seconds]."""
        return (self.times_s >= 0) & (self.times_s <= seconds)


@dataclass(frozen=True)
class Trajectory:
    """True ``T_world_base`` as a cubic spline of position and roll/pitch/yaw over time."""

    start_ns: int
    times_s: np.ndarray  # (K,) float64, seconds after start_ns
    positions: np.ndarray  # (K, 3) float64
    rpy: np.ndarray  # (K, 3) float64, fixed-axis roll, pitch, yaw (yaw unwrapped)

    def poses_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N,) int64 stamps -> (N, 4, 4) float64 ``T_world_base``."""
        t = (np.asarray(stamps_ns, dtype=np.int64) - self.start_ns) * 1e-9
        p = CubicSpline(self.times_s, self.positions, axis=0)(t)
        e = CubicSpline(self.times_s, self.rpy, axis=0)(t)
        T = np.tile(np.eye(4), (t.shape[0], 1, 1))
        T[:, :3, :3] = Rotation.from_euler("xyz", e).as_matrix()
        T[:, :3, 3] = p
        return T

    def velocities_at(self, stamps_ns: np.ndarray) -> np.ndarray:
        """(N, 3) float64 world-frame velocity in m/s."""
        t = (np.asarray(stamps_ns, dtype=np.int64) - self.start_ns) * 1e-9
        return CubicSpline(self.times_s, self.positions, axis=0)(t, 1)


def plan_path(kind: str, rng: np.random.Generator, seconds: float) -> PathPlan:
    """A horizontal path of ``kind`` covering [-MARGIN_S, seconds + MARGIN_S]."""
    t = np.arange(-MARGIN_S, seconds + MARGIN_S + 0.5 / PLAN_HZ, 1.0 / PLAN_HZ)
    planners: dict[str, Callable[[np.random.Generator, np.ndarray, float], PathPlan]] = {
        "transect": _transect, "orbit": _orbit, "approach": _approach}
    if kind not in planners:
        raise ValueError(f"unknown trajectory kind {kind!r}; expected one of {TRAJECTORY_KINDS}")
    plan = planners[kind](rng, t, seconds)
    start = plan.xy[np.searchsorted(t, 0.0)]
    return plan.shifted(-start)  # the vehicle starts at the odom origin


def _speed(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """Cruise speed 0.18-0.42 m/s with a slow +-15 % modulation, clipped to 0.1-0.5 m/s."""
    v0 = rng.uniform(0.18, 0.42)
    period, phase = rng.uniform(15.0, 40.0), rng.uniform(0, 2 * np.pi)
    return np.clip(v0 * (1 + 0.15 * np.sin(2 * np.pi * t / period + phase)), MIN_SPEED, MAX_SPEED)


def _wiggle(rng: np.random.Generator, t: np.ndarray, amplitude: float) -> np.ndarray:
    """Sum of two slow sinusoids with random periods (12-45 s) and phases, peak ~amplitude."""
    out = np.zeros_like(t)
    for _ in range(2):
        period, phase = rng.uniform(12.0, 45.0), rng.uniform(0, 2 * np.pi)
        out += 0.5 * amplitude * np.sin(2 * np.pi * t / period + phase)
    return out


def _integrate(t: np.ndarray, speed: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(K, 2) positions from speed and course over ground, trapezoidal rule."""
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    dt = np.diff(t)[:, None]
    steps = 0.5 * (vel[1:] + vel[:-1]) * dt
    return np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])


def _transect(rng: np.random.Generator, t: np.ndarray, seconds: float) -> PathPlan:
    """A survey leg: forward at cruise speed with a gently snaking course and a small crab."""
    psi0 = rng.uniform(-np.pi, np.pi)
    course = psi0 + _wiggle(rng, t, np.deg2rad(rng.uniform(4.0, 12.0)))
    xy = _integrate(t, _speed(rng, t), course)
    yaw = course + _wiggle(rng, t, np.deg2rad(3.0))
    side = rng.choice([-1.0, 1.0])
    mid = xy[min(np.searchsorted(t, seconds / 2), t.size - 1)]
    lateral = side * rng.uniform(3.5, 6.0)
    normal = np.array([-np.sin(psi0), np.cos(psi0)])
    return PathPlan("transect", t, xy, yaw, mid + lateral * normal, psi0, (0.0, 0.0))


def _orbit(rng: np.random.Generator, t: np.ndarray, seconds: float) -> PathPlan:
    """Sideways around an ellipse with the vehicle facing the structure at its centre."""
    half_len, half_wid = rng.uniform(0.8, 6.0), rng.uniform(0.8, 2.2)
    standoff = rng.uniform(2.8, 4.2)
    a, b = half_len + standoff, half_wid + standoff
    axis = rng.uniform(-np.pi, np.pi)
    direction = rng.choice([-1.0, 1.0])
    speed = _speed(rng, t)
    phi = _orbit_angle(t, speed, a, b, direction, rng.uniform(0, 2 * np.pi))
    R = np.array([[np.cos(axis), -np.sin(axis)], [np.sin(axis), np.cos(axis)]])
    xy = np.stack([a * np.cos(phi), b * np.sin(phi)], axis=1) @ R.T
    inward = -np.stack([np.cos(phi) / a, np.sin(phi) / b], axis=1) @ R.T
    yaw = np.unwrap(np.arctan2(inward[:, 1], inward[:, 0])) + _wiggle(rng, t, np.deg2rad(8.0))
    return PathPlan("orbit", t, xy, yaw, np.zeros(2), axis, (half_len, half_wid))


def _orbit_angle(t: np.ndarray, speed: np.ndarray, a: float, b: float, direction: float,
                 phi0: float) -> np.ndarray:
    """Ellipse parameter phi(t) whose arc speed is ``speed`` (explicit Euler at 100 Hz)."""
    phi = np.empty_like(t)
    phi[0] = phi0
    for k in range(1, t.shape[0]):
        arc = np.hypot(a * np.sin(phi[k - 1]), b * np.cos(phi[k - 1]))
        phi[k] = phi[k - 1] + direction * speed[k - 1] / arc * (t[k] - t[k - 1])
    return phi


def _approach(rng: np.random.Generator, t: np.ndarray, seconds: float) -> PathPlan:
    """Fly at a wall or hull, slow down 2.5-3.5 m short of it, turn 100-160 deg, leave."""
    psi0 = rng.uniform(-np.pi, np.pi)
    t_stop = max(min(3.0, seconds), rng.uniform(0.35, 0.5) * seconds)  # 3 s of approach
    turn_s = rng.uniform(6.0, 10.0)
    cruise = _speed(rng, t)
    slow = 1 - _smooth_pulse(t, t_stop - 3.0, t_stop, t_stop + turn_s, t_stop + turn_s + 3.0)
    speed = np.maximum(MIN_SPEED + 0.02, cruise * (0.25 + 0.75 * slow))
    turn = rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(100.0, 160.0))
    course = psi0 + turn * _smoothstep((t - t_stop) / turn_s)
    xy = _integrate(t, speed, course)
    yaw = course + _wiggle(rng, t, np.deg2rad(3.0))
    here = xy[min(np.searchsorted(t, t_stop), t.size - 1)]
    heading = np.array([np.cos(psi0), np.sin(psi0)])
    standoff = rng.uniform(2.5, 3.5)
    return PathPlan("approach", t, xy, yaw, here + standoff * heading, psi0 + np.pi / 2,
                    (0.0, 0.0))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _smooth_pulse(t: np.ndarray, a: float, b: float, c: float, d: float) -> np.ndarray:
    """0 before a, smooth rise to 1 at b, 1 until c, smooth fall to 0 at d."""
    return _smoothstep((t - a) / (b - a)) * (1 - _smoothstep((t - c) / (d - c)))


def follow_terrain(plan: PathPlan, ground_height: Callable[[np.ndarray], np.ndarray],
                   rng: np.random.Generator, start_ns: int) -> Trajectory:
    """The 3-D trajectory: ``plan`` at 1.2-2.1 m above the smoothed ground, roll/pitch added.

    ``ground_height((K, 2) xy) -> (K,)`` is the highest surface under the vehicle's footprint.
    """
    t = plan.times_s
    ground = ground_height(plan.xy)
    window = int(3.0 * PLAN_HZ)  # look 1.5 s ahead and behind: climb before an obstacle
    profile = gaussian_filter1d(maximum_filter1d(ground, size=window), sigma=1.2 * PLAN_HZ)
    altitude = rng.uniform(1.2, 1.8) + np.abs(_wiggle(rng, t, 0.25))
    z = profile + altitude
    roll = _wiggle(rng, t, np.deg2rad(2.5))
    pitch = np.deg2rad(rng.uniform(-2.0, 2.0)) + _wiggle(rng, t, np.deg2rad(2.5))
    rpy = np.stack([roll, pitch, plan.yaw], axis=1)
    positions = np.concatenate([plan.xy, z[:, None]], axis=1)
    step = 5  # 20 Hz knots: smooth enough, and a cheap spline
    return Trajectory(start_ns, t[::step].copy(), positions[::step].copy(), rpy[::step].copy())
