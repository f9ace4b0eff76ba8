"""Odometry sensor model: noisy body-frame increments integrated into an odometry-frame pose.

Per robot, odometry is sampled at ``rate_hz`` (random phase). The true increment between two
samples is u_k = T_{k-1}^-1 · T_k = (dx, dy, dθ) (the odometry input of Eq. 2 and Eq. 4); the
reported one is

    (dx', dy') = λ·(dx, dy) + σ_t·e_k,   dθ' = dθ + δ·|(dx, dy)| + σ_θ·f_k,

with a constant scale λ = 1 + scale_sigma·s, a constant heading drift δ ~ N(0,
heading_drift_rad_per_m²) per metre travelled, σ_t = noise_frac·|(dx, dy)| and
σ_θ = noise_rad_per_rad·|dθ| + noise_rad_per_m·|(dx, dy)| (a robot at rest reports no motion,
as wheel odometry does), each times √(rate_hz / 20 Hz): the noise fractions are those of a
sample at the reference rate of 20 Hz, and at another rate the per-sample σ scales so that the
error accumulated over a path does not depend on the output rate (a white velocity error whose
variance over a stretch is (σ-fraction)²/20 Hz · ∫v² dt; per-sample σ without the factor would
shrink the error of a path as 1/√rate). For wheel formats (``wheel_distance``, ``ticks``) the
error is applied to the arc length instead, and the increment is the chord of the perturbed arc
(wheels cannot report sideways motion). Reported increments are composed from the origin: the
odometry frame is the robot's start pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from runtime.geometry import between
from sim.paths import Trajectory
from sim.scenario import OdometryModel

FloatArray = NDArray[np.float64]

# the rate at which the noise fractions are per-sample values (the paper's odometry rate)
NOISE_REFERENCE_RATE_HZ = 20.0


@dataclass(frozen=True)
class OdometryTrack:
    """One robot's simulated odometry."""

    robot: str
    t_s: FloatArray  # (M,) true sampling times
    true_pose: FloatArray  # (M, 3) world poses at t_s
    increments: FloatArray  # (M-1, 3) reported increments (body frame of the previous sample)
    pose: FloatArray  # (M, 3) reported pose in the odometry frame (starts at 0)
    scale: float  # λ
    heading_drift_rad_per_m: float  # δ


WHEEL_FORMATS = ("wheel_distance", "ticks")


def _sinc_half(dtheta: FloatArray) -> FloatArray:
    """sin(dθ/2)/(dθ/2): chord length over arc length of a circular arc turning by dθ."""
    return np.sinc(np.asarray(dtheta) / (2.0 * np.pi))


def integrate_increments(increments: FloatArray) -> FloatArray:
    """Compose body-frame increments from the origin: T_k = T_{k-1} · u_k (vectorized)."""
    inc = np.asarray(increments, dtype=float).reshape(-1, 3)
    theta = np.concatenate([[0.0], np.cumsum(inc[:, 2])])
    c, s = np.cos(theta[:-1]), np.sin(theta[:-1])
    dx = c * inc[:, 0] - s * inc[:, 1]
    dy = s * inc[:, 0] + c * inc[:, 1]
    out = np.zeros((inc.shape[0] + 1, 3))
    out[1:, 0] = np.cumsum(dx)
    out[1:, 1] = np.cumsum(dy)
    out[:, 2] = (theta + np.pi) % (2 * np.pi) - np.pi
    return out


def simulate_odometry(
    robot: str,
    trajectory: Trajectory,
    model: OdometryModel,
    duration_s: float,
    rng: np.random.Generator,
) -> OdometryTrack:
    """Simulate one robot's odometry over ``duration_s``."""
    period = 1.0 / model.rate_hz
    phase = rng.uniform(0.0, period)
    n = int(np.floor((duration_s - phase) / period + 1e-9)) + 1
    t = phase + np.arange(max(n, 1)) * period
    truth = trajectory.at(t)
    true_inc = between(truth[:-1], truth[1:])
    scale = 1.0 + model.scale_sigma * rng.standard_normal()
    drift = model.heading_drift_rad_per_m * rng.standard_normal()
    # one (N, 3) draw, not (N, 2) then (N,): a longer simulation keeps the shorter's noise
    g = rng.standard_normal((true_inc.shape[0], 3))
    e, f = g[:, :2], g[:, 2]
    dist = np.hypot(true_inc[:, 0], true_inc[:, 1])
    # 1.0 exactly at the reference rate (the presets' 20 Hz): their outputs stay the same
    gain = math.sqrt(model.rate_hz / NOISE_REFERENCE_RATE_HZ)
    sigma_t = model.noise_frac * dist * gain
    sigma_th = (
        model.noise_rad_per_rad * np.abs(true_inc[:, 2]) + model.noise_rad_per_m * dist
    ) * gain
    inc = np.empty_like(true_inc)
    inc[:, 2] = true_inc[:, 2] + drift * dist + sigma_th * f
    if model.format in WHEEL_FORMATS:
        # wheels only measure arcs: perturb the arc length, rebuild the chord of the new arc
        ds = dist / _sinc_half(true_inc[:, 2]) * np.sign(true_inc[:, 0])
        ds = scale * ds + sigma_t * e[:, 0]
        chord = ds * _sinc_half(inc[:, 2])
        inc[:, 0] = chord * np.cos(0.5 * inc[:, 2])
        inc[:, 1] = chord * np.sin(0.5 * inc[:, 2])
    else:
        inc[:, :2] = scale * true_inc[:, :2] + sigma_t[:, None] * e
    return OdometryTrack(
        robot=robot,
        t_s=t,
        true_pose=truth,
        increments=inc,
        pose=integrate_increments(inc),
        scale=float(scale),
        heading_drift_rad_per_m=float(drift),
    )
