"""The published pose: DVL + AHRS dead reckoning that drifts away from the truth.

A DVL measures the velocity over ground in the body frame; the navigation filter rotates it
with its heading estimate and integrates it. Errors (drawn per scene): a heading bias that
grows linearly (gyro bias, 0.5-2 deg/min) plus a random walk, a velocity scale factor
(+-1 %), a small velocity bias and white velocity noise. Depth comes from a pressure sensor
and roll/pitch from the AHRS, both with small white noise, so the drift is horizontal and in
yaw, as on real vehicles. The estimate starts at the true pose: ``odom`` and the truth's
world frame coincide at the first pose stamp.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .trajectory import Trajectory


@dataclass(frozen=True)
class DvlErrors:
    heading_bias_rate: float  # rad/s
    heading_walk: float  # rad/sqrt(s)
    velocity_scale: float  # fractional error of the measured speed
    velocity_bias: tuple[float, float]  # m/s, body x/y
    velocity_noise: float  # m/s, 1 sigma per measurement
    depth_noise: float  # m, 1 sigma
    attitude_noise: float  # rad, 1 sigma of roll/pitch

    def to_dict(self) -> dict:
        return asdict(self)


def draw_errors(rng: np.random.Generator) -> DvlErrors:
    sign = rng.choice([-1.0, 1.0])
    return DvlErrors(
        heading_bias_rate=float(sign * np.deg2rad(rng.uniform(0.5, 2.0)) / 60.0),
        heading_walk=float(np.deg2rad(0.02)),
        velocity_scale=float(rng.uniform(-0.01, 0.01)),
        velocity_bias=(float(rng.normal(0, 0.003)), float(rng.normal(0, 0.003))),
        velocity_noise=0.005, depth_noise=0.005, attitude_noise=float(np.deg2rad(0.1)))


def dead_reckoning(trajectory: Trajectory, stamps_ns: np.ndarray, errors: DvlErrors,
                   rng: np.random.Generator) -> np.ndarray:
    """(N,) int64 pose stamps -> (N, 4, 4) float64 published ``T_odom_base``."""
    true = trajectory.poses_at(stamps_ns)
    velocity = trajectory.velocities_at(stamps_ns)
    t = (np.asarray(stamps_ns) - stamps_ns[0]) * 1e-9
    dt = np.diff(t, prepend=t[0])
    n = t.shape[0]
    heading_error = errors.heading_bias_rate * t + np.cumsum(
        errors.heading_walk * np.sqrt(dt) * rng.standard_normal(n))
    R_true = Rotation.from_matrix(true[:, :3, :3])
    body = R_true.inv().apply(velocity)
    measured = body * (1 + errors.velocity_scale)
    measured[:, :2] += np.asarray(errors.velocity_bias)
    measured += errors.velocity_noise * rng.standard_normal((n, 3))
    R_est = Rotation.from_rotvec(np.outer(heading_error, [0.0, 0.0, 1.0])) * R_true
    world = R_est.apply(measured)
    steps = 0.5 * (world[1:, :2] + world[:-1, :2]) * dt[1:, None]
    xy = true[0, :2, 3] + np.concatenate([np.zeros((1, 2)), np.cumsum(steps, axis=0)])
    z = true[:, 2, 3] + errors.depth_noise * rng.standard_normal(n)
    jitter = np.column_stack([errors.attitude_noise * rng.standard_normal((n, 2)), np.zeros(n)])
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = (R_est * Rotation.from_rotvec(jitter)).as_matrix()
    out[:, :2, 3], out[:, 2, 3] = xy, z
    return out
