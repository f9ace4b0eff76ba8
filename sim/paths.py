"""Ground-truth robot trajectories: a unicycle following waypoints with bounded motion.

The unicycle ``ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω`` is driven by a waypoint follower whose speed
is limited by ``max_speed_mps`` and slows before sharp corners, whose yaw rate is limited by
``max_yaw_rate_rad_s`` (so turns are curvature-limited: radius ≥ v / ω_max), and whose linear and
angular accelerations are bounded. Poses are sampled at the truth rate; :class:`Trajectory`
interpolates them at any time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from runtime.config import ConfigError
from sim.scenario import PathConfig, Scenario

FloatArray = NDArray[np.float64]

WAYPOINT_TOLERANCE_M = 0.05
HEADING_GAIN = 2.0


@dataclass(frozen=True)
class Trajectory:
    """Poses ``(x, y, θ)`` of one robot at times ``t_s`` (uniform), with interpolation."""

    t_s: FloatArray
    pose: FloatArray  # (N, 3), θ wrapped
    v_mps: FloatArray
    omega_rad_s: FloatArray

    def at(self, t_s: FloatArray) -> FloatArray:
        """Poses at arbitrary times (linear in x, y and unwrapped θ), shape (..., 3)."""
        t = np.asarray(t_s, dtype=float)
        theta_u = np.unwrap(self.pose[:, 2])
        out = np.empty((*t.shape, 3))
        out[..., 0] = np.interp(t, self.t_s, self.pose[:, 0])
        out[..., 1] = np.interp(t, self.t_s, self.pose[:, 1])
        out[..., 2] = (np.interp(t, self.t_s, theta_u) + np.pi) % (2 * np.pi) - np.pi
        return out


def _follow(
    path: PathConfig,
    waypoints: list[tuple[float, float]],
    start: tuple[float, float, float],
    loop: bool,
    n_steps: int,
    dt: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    pose = np.empty((n_steps, 3))
    vel = np.zeros((n_steps, 2))
    x, y, th = start
    v = w = 0.0
    i = 0
    v_max, a_max = path.max_speed_mps, path.max_accel_mps2
    w_max, aw_max = path.max_yaw_rate_rad_s, path.max_yaw_accel_rad_s2
    n_wp = len(waypoints)
    done = n_wp == 0
    for k in range(n_steps):
        pose[k] = (x, y, th)
        vel[k] = (v, w)
        v_d = w_d = 0.0
        if not done:
            tx, ty = waypoints[i]
            dist = math.hypot(tx - x, ty - y)
            if dist < WAYPOINT_TOLERANCE_M:
                i += 1
                if i >= n_wp:
                    if loop:
                        i = 0
                    else:
                        done = True
                if not done:
                    tx, ty = waypoints[i]
                    dist = math.hypot(tx - x, ty - y)
            if not done:
                err = math.remainder(math.atan2(ty - y, tx - x) - th, 2 * math.pi)
                # corner speed: slow down before a sharp turn at the next waypoint
                j = i + 1 if i + 1 < n_wp else (0 if loop else -1)
                if j >= 0 and n_wp > 1:
                    nx, ny = waypoints[j]
                    turn = abs(
                        math.remainder(
                            math.atan2(ny - ty, nx - tx) - math.atan2(ty - y, tx - x), 2 * math.pi
                        )
                    )
                    v_corner = v_max * max(0.0, math.cos(turn)) ** 2
                else:
                    v_corner = 0.0
                v_brake = math.sqrt(v_corner**2 + 2.0 * a_max * max(dist - WAYPOINT_TOLERANCE_M, 0))
                v_d = min(v_max * max(0.0, math.cos(err)) ** 2, v_brake)
                w_d = max(-w_max, min(w_max, HEADING_GAIN * err))
        v += max(-a_max * dt, min(a_max * dt, v_d - v))
        w += max(-aw_max * dt, min(aw_max * dt, w_d - w))
        # exact unicycle step over dt with constant (v, w): a chord of the arc
        chord = 2.0 * v * math.sin(0.5 * w * dt) / w if abs(w) > 1e-12 else v * dt
        x += chord * math.cos(th + 0.5 * w * dt)
        y += chord * math.sin(th + 0.5 * w * dt)
        th = math.remainder(th + w * dt, 2 * math.pi)
    return pose, vel[:, 0], vel[:, 1]


def random_waypoints(
    area_m: tuple[tuple[float, float], tuple[float, float]],
    count: int,
    margin_m: float,
    rng: np.random.Generator,
) -> list[tuple[float, float]]:
    """``count`` waypoints drawn uniformly in the area shrunk by ``margin_m``."""
    (x0, x1), (y0, y1) = area_m
    xs = rng.uniform(x0 + margin_m, x1 - margin_m, count)
    ys = rng.uniform(y0 + margin_m, y1 - margin_m, count)
    return [(float(a), float(b)) for a, b in zip(xs, ys, strict=True)]


def make_trajectory(
    path: PathConfig,
    duration_s: float,
    rate_hz: float,
    area_m: tuple[tuple[float, float], tuple[float, float]],
    rng: np.random.Generator,
) -> Trajectory:
    """Simulate one robot's path for ``duration_s`` (plus one sample) at ``rate_hz``."""
    dt = 1.0 / rate_hz
    n = math.floor(duration_s * rate_hz + 1e-9) + 2
    t = np.arange(n) * dt
    if path.kind == "static":
        pose = np.tile(np.asarray(path.start or (0.0, 0.0, 0.0), dtype=float), (n, 1))
        return Trajectory(t, pose, np.zeros(n), np.zeros(n))
    if path.kind == "waypoints":
        wps = list(path.waypoints)
        start = path.start or (0.0, 0.0, 0.0)
    else:
        wps = random_waypoints(area_m, path.count, path.margin_m, rng)
        start = path.start
        if start is None:
            (x0, x1), (y0, y1) = area_m
            m = path.margin_m
            start = (
                float(rng.uniform(x0 + m, x1 - m)),
                float(rng.uniform(y0 + m, y1 - m)),
                float(rng.uniform(-np.pi, np.pi)),
            )
    pose, v, w = _follow(path, wps, start, path.loop, n, dt)
    return Trajectory(t, pose, v, w)


def make_trajectories(
    scenario: Scenario, rngs: Mapping[str, np.random.Generator]
) -> dict[str, Trajectory]:
    """Every robot's trajectory, each from its own generator in ``rngs`` (a robot's random
    waypoints do not move when another's change); ConfigError naming the path if a robot
    leaves the area."""
    out = {}
    (x0, x1), (y0, y1) = scenario.area_m
    for rid in scenario.robots:
        traj = make_trajectory(
            scenario.paths[rid],
            scenario.duration_s,
            scenario.truth_rate_hz,
            scenario.area_m,
            rngs[rid],
        )
        xs, ys = traj.pose[:, 0], traj.pose[:, 1]
        bad = (xs < x0) | (xs > x1) | (ys < y0) | (ys > y1)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise ConfigError(
                scenario.source,
                scenario.paths[rid].line,
                f"paths.{rid}",
                f"the robot leaves the area at t = {traj.t_s[k]:.2f} s "
                f"({xs[k]:.2f}, {ys[k]:.2f}); move the waypoints inward",
            )
        out[rid] = traj
    return out
