"""Eq. 3-6 (Algorithm 1): a particle filter per robot, updated with relative poses.

Each robot carries S weighted particles of its planar pose in a common frame. The gauge: the
reference robot (default: the first) is not filtered; its pose is its odometry-propagated pose
(a single deterministic particle, starting at the origin), so every other robot's particles
live in a frame attached to the reference's dead reckoning. Relative poses are gauge-invariant,
so this choice only fixes the frame; the reference's odometry noise ends up in its peers'
motion noise.

- Prediction (Eq. 4): ``x^(s) ← x^(s) · (dx, dy, dθ)`` then additive noise N(0, σ_d²) on x
  and y and N(0, σ_θ²) on θ. For dy = 0 and dx ≥ 0 this is exactly Eq. 4
  (Δd = √(dx² + dy²) along θ^(t-1)); composing the full increment also handles lateral motion
  and reversing, which Eq. 4 would move forwards. Without odometry for an interval the particles
  diffuse with a speed bound (σ = max_speed · dt). With ``odometry_noise`` the noise also holds
  the increment's own covariance and the reference's increment error as it moves the frame
  (:meth:`RelativeParticleFilter._motion_cholesky`).
- Update (Eq. 5-6): for a measurement T_i_j (T̄ of Eq. 1 or T̂ of Eq. 2: the caller chooses what
  it passes), robot i's particles are weighted by the likelihood of T_i_j given
  ``x_i^(s)^-1 · x̂_j`` with x̂_j the peer's current mean, and robot j's by that of T_j_i. With
  ``lambda_is="variance"`` (Eq. 6 as written) d² = (Δx² + Δy²)/λ_d + Δθ²/λ_θ; with ``"std"``
  (the text of Eq. 5) the λ are squared. With ``use_covariance`` the Mahalanobis distance uses
  the measurement's covariance plus the peer's particle covariance instead.
- Resampling: systematic, when the effective sample size falls below ``ess_threshold · S``,
  then optional roughening (Gordon et al. 1993) against sample impoverishment.

Pure: randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from runtime.estimator.window import (
    Constraint,
    RelativeEstimate,
    _valid_covariance,
    _valid_pose,
    pair_indices,
    parse_constraint,
)
from runtime.geometry import compose, wrap_angle

FloatArray = NDArray[np.float64]
Matrix3 = list[list[float]]  # a 3x3 matrix as Python floats (numpy's per-call cost dominates)

# χ²(3) at 1 − 1e-4: a smallest d² above it means no particle explains the measurement.
REINIT_GATE_CHI2 = 21.108
_D2_MAX = 1e300  # cap of a particle's d² (finite: see RelativeParticleFilter._weigh)


def systematic_resample(weights: FloatArray, rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic resampling: indices drawn at (u + k)/S with one uniform u.

    Same algorithm as ``filterpy.monte_carlo.systematic_resample``, which draws u from numpy's
    global random state (forbidden here) and loops in Python; this one takes the Generator.
    """
    n = weights.shape[0]
    positions = (rng.random() + np.arange(n)) / n
    cumulative = np.cumsum(weights)
    cumulative[-1] = 1.0
    return np.searchsorted(cumulative, positions, side="right").astype(np.intp, copy=False)


def effective_sample_size(weights: FloatArray) -> FloatArray:
    """ESS = 1 / Σ w² of normalized weights along the last axis (a float for one vector)."""
    return 1.0 / (weights * weights).sum(axis=-1)


def weighted_pose_stats(samples: FloatArray, weights: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Weighted mean (circular mean for θ) and covariance of pose samples (..., S, 3).

    ``weights`` (..., S) are normalized along S. Returns (..., 3) and (..., 3, 3).
    """
    w_row = weights[..., None, :]
    mean = (w_row @ samples)[..., 0, :]
    theta = samples[..., 2:3]
    mean[..., 2] = np.arctan2(
        (w_row @ np.sin(theta))[..., 0, 0], (w_row @ np.cos(theta))[..., 0, 0]
    )
    dev = samples - mean[..., None, :]
    dev[..., 2] = wrap_angle(dev[..., 2])
    cov = np.swapaxes(dev * weights[..., None], -1, -2) @ dev
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def _stats_cm(
    samples: FloatArray, cos_t: FloatArray, sin_t: FloatArray, w: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`weighted_pose_stats` for samples (P, 3, S) with rows x, y, θ (a view of the
    component-major particles will do), cos θ and sin θ (P, S) given (the filter keeps them:
    trigonometry dominates its cost) and weights (P, S)."""
    mean = (samples @ w[..., None])[..., 0]
    mean[:, 2] = np.arctan2((w * sin_t).sum(axis=-1), (w * cos_t).sum(axis=-1))
    dev = samples - mean[..., None]
    dev[:, 2] = wrap_angle(dev[:, 2])
    cov = (dev * w[:, None, :]) @ dev.transpose(0, 2, 1)
    return mean, 0.5 * (cov + cov.transpose(0, 2, 1))


def _normalize(log_w: FloatArray) -> FloatArray:
    """Normalized weights from log-weights along the last axis."""
    w = np.exp(log_w - log_w.max(axis=-1, keepdims=True))
    w /= w.sum(axis=-1, keepdims=True)
    return w


def _as_measurements(measurements: Any) -> Iterable[Any]:
    """Accept a list of (i, j, T, cov) or a window output {(i, j): (T, cov)}."""
    if isinstance(measurements, Mapping):
        return [(i, j, v[0], v[1]) for (i, j), v in measurements.items()]
    return measurements or ()


class RelativeParticleFilter:
    """Particle filter of Eq. 3-6 over all robots; outputs T_i_j for every pair i < j.

    Parameters (defaults from the paper, Sect. IV-A): ``particles`` S = 500, ``sigma_d_m``
    σ_d = 0.1, ``sigma_theta_rad`` σ_θ = 0.05 (per prediction step), ``lambda_d`` = 1.0,
    ``lambda_theta`` = 0.1 read as ``lambda_is`` ("variance": Eq. 6, or "std": Eq. 5).
    ``use_covariance`` replaces λ by the measurement covariance (+ the peer's particle
    covariance). ``ess_threshold`` is a fraction of S. ``roughening`` is Gordon's K (0 = off).
    ``max_speed`` (m/s, rad/s) bounds the diffusion without odometry. ``odometry_noise`` adds
    the odometry's covariance to Eq. 4's noise (off here, on in the pipeline's default
    ``pf_odometry_noise``). ``init_spread`` scales the
    measurement covariance (or λ) of the Gaussian a new robot's particles are drawn from.
    ``covariance_scale`` multiplies the measurement covariance in the likelihood: T̂ from the
    window is correlated over epochs and already contains the odometry, so feeding it every
    epoch as an independent measurement is overconfident; a scale near the window length w
    compensates (measured in docs/method-window-pf.md).
    ``reinit_gate``/``reinit_after``: when for ``reinit_after`` epochs in a row not one of a
    robot's particles explains a measurement (smallest d² of Eq. 6 above the χ² value
    ``reinit_gate``), the belief is lost (e.g. after a data gap in which the robot moved) and
    the robot's particles are drawn afresh around that measurement, as at start-up
    (``reinitialized``; counted). Resampling alone cannot recover from it: every weight
    underflows to the one nearest particle and the cloud collapses onto it.

    All robots' particles are one component-major (3, N, S) array (x, y, θ planes; the
    reference's row holds its single pose S times, with uniform weights) so that prediction,
    the update of every measurement and the pair estimates are each one vectorized numpy
    expression on contiguous planes. cos θ and sin θ of every particle are kept alongside
    (2, N, S), computed once per change of θ (prediction, initialization, roughening) and
    gathered with the particles on resampling.
    """

    def __init__(
        self,
        robot_ids: Sequence[str],
        rng: np.random.Generator,
        *,
        particles: int = 500,
        sigma_d_m: float = 0.1,
        sigma_theta_rad: float = 0.05,
        lambda_d: float = 1.0,
        lambda_theta: float = 0.1,
        lambda_is: str = "variance",
        use_covariance: bool = False,
        ess_threshold: float = 0.5,
        roughening: float = 0.0,
        max_speed: tuple[float, float] = (0.5, 1.0),
        init_spread: float = 1.0,
        covariance_scale: float = 1.0,
        reinit_gate: float = REINIT_GATE_CHI2,
        reinit_after: int = 3,
        reference: str | None = None,
        odometry_noise: bool = False,
    ) -> None:
        self.robot_ids = tuple(robot_ids)
        if not self.robot_ids or len(set(self.robot_ids)) != len(self.robot_ids):
            raise ValueError(f"robot_ids must be distinct and non-empty: {robot_ids!r}")
        if lambda_is not in ("variance", "std"):
            raise ValueError(f"lambda_is must be 'variance' or 'std', got {lambda_is!r}")
        if particles < 1:
            raise ValueError(f"particles must be >= 1, got {particles}")
        self.reference = self.robot_ids[0] if reference is None else reference
        if self.reference not in self.robot_ids:
            raise ValueError(f"reference {self.reference!r} is not one of {self.robot_ids}")
        self.rng = rng
        self.n_particles = int(particles)
        self.sigma_d_m = float(sigma_d_m)
        self.sigma_theta_rad = float(sigma_theta_rad)
        var_d = lambda_d if lambda_is == "variance" else lambda_d**2
        var_t = lambda_theta if lambda_is == "variance" else lambda_theta**2
        self.lambda_cov = np.diag([var_d, var_d, var_t]).astype(float)
        self._lambda_info = np.linalg.inv(self.lambda_cov)
        self.use_covariance = bool(use_covariance)
        self.ess_threshold = float(ess_threshold)
        self.roughening = float(roughening)
        self.max_speed = (float(max_speed[0]), float(max_speed[1]))
        self.init_spread = float(init_spread)
        self.covariance_scale = float(covariance_scale)
        self.reinit_gate = float(reinit_gate)
        self.reinit_after = int(reinit_after)
        self.odometry_noise = bool(odometry_noise)
        self._counters: dict[str, int] = {}
        self._index = {r: n for n, r in enumerate(self.robot_ids)}
        self._ref = self._index[self.reference]
        n = len(self.robot_ids)
        self._X = np.zeros((3, n, self.n_particles))  # x, y, θ planes of every robot
        self._trig = np.zeros((2, n, self.n_particles))  # cos θ, sin θ of self._X[2]
        self._trig[0] = 1.0
        self._logw = np.zeros((n, self.n_particles))
        self._init = np.zeros(n, dtype=bool)
        self._init[self._ref] = True
        self._misses = np.zeros(n, dtype=int)  # consecutive epochs no particle explained
        self.reinitialized: set[str] = set()  # robots re-initialized in the last step
        self._last_t_s: float | None = None

    # --------------------------------------------------------------- plumbing
    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    def counters(self) -> dict[str, int]:
        """Diagnostics: epochs, resamplings, initializations, skipped inputs by reason."""
        return dict(self._counters)

    def reset_robot(self, robot: str) -> None:
        """Forget a robot's belief; it is re-initialized from its next measurement.

        Resetting the reference restarts everyone (the frame is the reference's odometry).
        """
        if robot not in self._index:
            return
        if robot == self.reference:
            self._X[:] = 0.0
            self._trig[0], self._trig[1] = 1.0, 0.0
            self._logw[:] = 0.0
            self._init[:] = False
            self._init[self._ref] = True
        else:
            self._init[self._index[robot]] = False
        self._count("robot_resets")

    def initialized(self, robot: str) -> bool:
        """Whether a robot has a pose belief (the reference always has)."""
        return bool(self._init[self._index[robot]])

    def weights(self, robot: str) -> FloatArray:
        """Normalized particle weights of a robot."""
        return _normalize(self._logw[self._index[robot]])

    def particles(self, robot: str) -> FloatArray:
        """Particle poses (S, 3) of a robot (the reference: its single pose, repeated)."""
        return self._X[:, self._index[robot], :].T.copy()

    def _set_particles(self, row: int, parts: FloatArray) -> None:
        """Replace one robot's particles (3, S) and their cos θ, sin θ."""
        self._X[:, row] = parts
        np.cos(parts[2], out=self._trig[0, row])
        np.sin(parts[2], out=self._trig[1, row])

    def _filtered(self) -> NDArray[np.bool_]:
        """Rows that are filtered: initialized and not the reference."""
        rows = self._init.copy()
        rows[self._ref] = False
        return rows

    # ------------------------------------------------------------- prediction
    def predict(self, odometry: Mapping[str, Any], dt_s: float) -> None:
        """Motion model of Eq. 4 for every robot over ``dt_s`` seconds.

        With ``odometry_noise`` the noise added to a robot's particles is Eq. 4's σ_d, σ_θ
        plus its increment's own noise and the reference's (:meth:`_motion_cholesky`), one
        Gaussian per robot drawn like Eq. 4's; an increment whose covariance is not positive
        definite then counts as ``odometry_invalid`` and is not applied, as in the window.
        """
        odometry = odometry or {}
        n = len(self.robot_ids)
        delta = np.zeros((n, 3))
        has = np.zeros(n, dtype=bool)
        chol: list[Matrix3 | None] = [None] * n  # of each increment's covariance
        for robot in odometry:
            if robot not in self._index:
                self._count("odometry_unknown_robot")
        for row, robot in enumerate(self.robot_ids):
            inc = odometry.get(robot)
            d = self._delta(inc)
            if d is None:
                continue
            if self.odometry_noise and getattr(inc, "covariance", None) is not None:
                lower = _increment_cholesky(inc.covariance)
                if lower is None:  # as the window: an increment with a broken covariance
                    self._count("odometry_invalid")  # is no increment
                    continue
                chol[row] = lower
            delta[row], has[row] = d, True
        # The reference's S copies of one pose move as one particle, the filtered robots'
        # particles as views of adjacent rows where they can be; rows without odometry have a
        # zero delta (unchanged) and the uninitialized are redrawn before they are used.
        X, trig, ref = self._X, self._trig, self._ref
        pose_ref = X[:, ref, :1].copy()
        c_ref, s_ref = trig[:, ref, :1]  # of θ before the motion, as c and s below
        d = delta[ref]
        pose_ref[0] += c_ref * d[0] - s_ref * d[1]
        pose_ref[1] += s_ref * d[0] + c_ref * d[1]
        pose_ref[2] += d[2]  # wrapped once, below
        X[:2, ref] = pose_ref[:2]
        rows = np.flatnonzero(self._filtered())
        if rows.size:
            sel = _adjacent(rows)
            c, s = trig[:, sel]
            x, y, t = X[:, sel]  # views for adjacent rows, else copies written back
            d = delta[rows]
            x += c * d[:, 0, None] - s * d[:, 1, None]
            y += s * d[:, 0, None] + c * d[:, 1, None]
            t += d[:, 2, None]
            if not isinstance(sel, slice):
                X[0, sel], X[1, sel] = x, y  # where _motion_cholesky reads them
            speed_xy, speed_th = self.max_speed[0] * dt_s, self.max_speed[1] * dt_s
            sig_xy = np.where(has[rows], self.sigma_d_m, max(self.sigma_d_m, speed_xy))
            sig_th = np.where(has[rows], self.sigma_theta_rad, max(self.sigma_theta_rad, speed_th))
            noise = self.rng.standard_normal((3, rows.size, self.n_particles))
            if chol[ref] is not None or any(chol[r] is not None for r in rows.tolist()):
                lower = self._motion_cholesky(rows, sig_xy, sig_th, chol)
                step = lower @ noise.transpose(1, 0, 2)  # (rows, 3, S)
                x += step[:, 0]
                y += step[:, 1]
                t += step[:, 2]
            else:
                x += sig_xy[:, None] * noise[0]
                y += sig_xy[:, None] * noise[1]
                t += sig_th[:, None] * noise[2]
            t[:] = wrap_angle(t)
            np.cos(t, out=c)
            np.sin(t, out=s)
            if not isinstance(sel, slice):
                X[:, sel] = x, y, t
                trig[:, sel] = c, s
        theta_ref = wrap_angle(pose_ref[2])
        X[2, ref] = theta_ref
        trig[0, ref], trig[1, ref] = np.cos(theta_ref), np.sin(theta_ref)

    def _motion_cholesky(
        self,
        rows: NDArray[np.intp],
        sig_xy: FloatArray,
        sig_th: FloatArray,
        chol: list[Matrix3 | None],
    ) -> FloatArray:
        """Cholesky factors (rows, 3, 3) of each filtered robot's motion noise in the frame:
        Eq. 4's diag(σ_d², σ_d², σ_θ²), plus its increment's covariance Σ_r rotated from
        the body frame at the step's start into the frame, plus the reference's increment
        error ε ~ N(0, Σ_ref) (in its body frame at the step's start) as it moves the peer:
        the reference's true pose is R₁·ε' (ε' the same error seen from its end frame), so the
        peer's pose in the frame becomes R₁·ε'·R₁⁻¹·x, to first order
        x + [[I, J·(x − x₁)], [0, 1]]·Rot(θ₀)·ε with θ₀ the reference's heading at the step's
        start, x₁ its position after it and J the 90° rotation. Both terms are linearized at
        the robot's unweighted particle mean (heading before the motion, and position after
        it); the draws of two robots are independent (a per-robot filter holds each marginal,
        not their correlation)."""
        c, s = self._trig  # headings at the step's start
        ref = self._ref
        lower_ref = chol[ref]
        mean_c, mean_s = self._trig[:, rows].mean(axis=2).tolist()
        if lower_ref is not None:
            means = self._X[:2, rows].mean(axis=2).tolist()  # x̄, ȳ per robot
            x1, y1 = float(self._X[0, ref, 0]), float(self._X[1, ref, 0])
            h0, h1, h2 = _rotated(lower_ref, float(c[ref, 0]), float(s[ref, 0]))
        out = []
        for k, row in enumerate(rows.tolist()):
            v_xy, v_th = float(sig_xy[k]) ** 2, float(sig_th[k]) ** 2
            cov = [[v_xy, 0.0, 0.0], [0.0, v_xy, 0.0], [0.0, 0.0, v_th]]
            if chol[row] is not None:  # Rot(θ̄)·chol: the increment's noise in the frame
                norm = math.hypot(mean_c[k], mean_s[k])
                ct, st = (mean_c[k] / norm, mean_s[k] / norm) if norm > 0 else (1.0, 0.0)
                _add_outer(cov, _rotated(chol[row], ct, st))
            if lower_ref is not None:  # the reference's heading error turns x̄ − x₁ by J
                dx, dy = means[0][k] - x1, means[1][k] - y1
                _add_outer(
                    cov,
                    [[u - dy * w for u, w in zip(h0, h2, strict=True)],
                     [u + dx * w for u, w in zip(h1, h2, strict=True)], h2],
                )  # fmt: skip
            out.append(_cholesky3(cov))
        return np.array(out)

    def _delta(self, inc: Any) -> FloatArray | None:
        if inc is None:
            return None
        if bool(getattr(inc, "discontinuity", False)):
            self._count("odometry_discontinuities")
            return None
        delta = _valid_pose(getattr(inc, "delta", inc))
        if delta is None:
            self._count("odometry_invalid")
        return delta

    # ----------------------------------------------------------------- update
    def _mean(self, robot: str) -> tuple[FloatArray, FloatArray]:
        row = self._index[robot]
        samples = self._X[:, row : row + 1].transpose(1, 0, 2)
        c, s = self._trig[:, row : row + 1]
        mean, cov = _stats_cm(samples, c, s, _normalize(self._logw[row : row + 1]))
        return mean[0], cov[0]

    def _valid(self, measurements: Any) -> list[Constraint]:
        good: list[Constraint] = []
        for item in _as_measurements(measurements):
            parsed = parse_constraint(item)
            if parsed is None:
                self._count("measurements_invalid")
                continue
            robot_i, robot_j, pose, cov, scale = parsed
            pose = _valid_pose(pose)
            cov = _valid_covariance(cov) if cov is not None else None
            if robot_i not in self._index or robot_j not in self._index:
                self._count("measurements_unknown_robot")
            elif robot_i == robot_j or pose is None or (cov is None and self.use_covariance):
                self._count("measurements_invalid")
            else:
                good.append(Constraint(robot_i, robot_j, pose, cov, scale))
        return good

    def _initialize(self, robot: str, origin: FloatArray, pose_o_r: FloatArray, cov: Any) -> None:
        """Draw a new robot's particles around origin · T_origin_robot."""
        base = self.lambda_cov if cov is None or not self.use_covariance else cov
        spread = base * self.init_spread**2 + 1e-12 * np.eye(3)
        try:
            chol = np.linalg.cholesky(spread)
        except np.linalg.LinAlgError:  # ill-conditioned, e.g. after the inversion: clipped
            w, v = np.linalg.eigh(0.5 * (spread + spread.T))
            chol = v * np.sqrt(np.maximum(w, 1e-12))
            self._count("init_covariance_clipped")
        local = pose_o_r + self.rng.standard_normal((self.n_particles, 3)) @ chol.T
        row = self._index[robot]
        self._set_particles(row, compose(origin, local).T)
        self._logw[row] = 0.0
        self._init[row] = True
        self._misses[row] = 0
        self._count("initializations")

    def _move_reference(self, constraints: Sequence[Constraint]) -> None:
        """With nothing initialized but the reference and no measurement reaching it, the
        frame moves to the first robot measured: relative poses do not depend on it, and
        robots back ranging only each other (the reference away) are filtered again instead
        of waiting for it (``reference_moves``)."""
        if not constraints or np.count_nonzero(self._init) > 1:
            return
        measured = {r for m in constraints for r in (m.robot_i, m.robot_j)}
        if self.reference in measured:
            return
        robot = min(measured, key=self._index.__getitem__)
        row = self._index[robot]
        self._X[:, row] = 0.0
        self._trig[0, row], self._trig[1, row] = 1.0, 0.0
        self._logw[row] = 0.0
        self._misses[row] = 0
        self._init[self._ref] = False
        self._init[row] = True
        self._ref, self.reference = row, robot
        self._count("reference_moves")

    def initialize_from(self, constraints: Iterable[Constraint]) -> None:
        """Initialize robots reachable through a constraint from an initialized peer."""
        for m in constraints:
            if self.initialized(m.robot_i) and not self.initialized(m.robot_j):
                self._initialize_via(m, m.robot_j, self._mean(m.robot_i)[0])
            elif self.initialized(m.robot_j) and not self.initialized(m.robot_i):
                self._initialize_via(m, m.robot_i, self._mean(m.robot_j)[0])

    def _initialize_via(self, m: Constraint, robot: str, origin: FloatArray) -> None:
        """Draw ``robot`` (m's robot_i or robot_j) through measurement ``m`` from its peer's
        mean ``origin``, with the fix's own covariance: a first measurement, without the
        decorrelation inflation."""
        first = None if m.covariance is None else m.own_covariance
        if robot == m.robot_j:
            self._initialize(robot, origin, m.pose_i_j, first)
        else:
            pose_j_i, cov = _inverse_with_cov(m.pose_i_j, first)
            self._initialize(robot, origin, pose_j_i, cov)

    def _all_stats(self) -> tuple[FloatArray, FloatArray]:
        """Mean and covariance of every robot's particles, (N, 3) and (N, 3, 3): the
        reference's are its one pose and zero."""
        ref = self._ref
        others = np.r_[:ref, ref + 1 : len(self.robot_ids)]
        c, s = self._trig[:, others]
        samples = self._X[:, others].transpose(1, 0, 2)
        mean_o, cov_o = _stats_cm(samples, c, s, _normalize(self._logw[others]))
        means = np.empty((len(self.robot_ids), 3))
        covs = np.zeros((len(self.robot_ids), 3, 3))
        means[others], covs[others] = mean_o, cov_o
        means[ref] = self._X[:, ref, 0]
        return means, covs

    def update(self, measurements: Any) -> None:
        """Weight update of Eq. 5-6 with relative poses, then resampling when ESS is low.

        ``measurements``: ``(robot_i, robot_j, T_i_j, covariance)`` items or a window output
        mapping. Robot i's particles are weighed with T_i_j against x_i^(s)^-1 · x̂_j and robot
        j's with T_j_i against x_j^(s)^-1 · x̂_i (Algorithm 1: each robot in its own frame); the
        peers' means x̂ are taken once, before any weight changes (order-independent).
        """
        good = self._first_fixes(measurements)
        usable = []
        for m in good:
            if self._init[self._index[m.robot_i]] and self._init[self._index[m.robot_j]]:
                usable.append(m)
            else:
                self._count("measurements_uninitialized")
        if usable:
            self._weigh_measurements(usable)
        self._resample_where_needed()

    def _first_fixes(self, measurements: Any) -> list[Constraint]:
        """The valid constraints of ``measurements``, after the frame moved to a robot they
        measure (when none reaches the reference) and the robots they reach were initialized."""
        good = self._valid(measurements)
        self._move_reference(good)
        self.initialize_from(good)
        return good

    def _weigh_measurements(self, measurements: Sequence[Constraint]) -> None:
        """Both directions of every measurement (T_i_j for i, T_j_i for j; not the
        reference), in that order, against the peers' means before any weight changes."""
        means, covs = self._all_stats()
        n = len(measurements)
        poses = np.empty((n, 2, 3))  # per measurement: T_i_j (for i), T_j_i (for j)
        poses[:, 0] = [m.pose_i_j for m in measurements]
        cov_i_j = np.array([m.covariance for m in measurements]) if self.use_covariance else None
        poses[:, 1], cov_j_i = _inverse_with_cov(poses[:, 0], cov_i_j)
        rows = np.array([(self._index[m.robot_i], self._index[m.robot_j]) for m in measurements])
        peers = rows[:, ::-1].ravel()
        rows = rows.ravel()
        keep = rows != self._ref
        rows, peers, poses = rows[keep], peers[keep], poses.reshape(-1, 3)[keep]
        self._count("directions", rows.size)
        infos = None  # λ for every direction
        if cov_i_j is not None and cov_j_i is not None:
            cov = np.empty((n, 2, 3, 3))
            cov[:, 0], cov[:, 1] = cov_i_j, cov_j_i
            cov = cov.reshape(-1, 3, 3)[keep]
            infos = np.linalg.inv(self._innovation_covariances(cov, means[rows], covs[peers]))
        worst = self._weigh(rows, means[peers], poses, infos) > self.reinit_gate
        self._reinitialize_lost(measurements, rows, peers, worst, means)

    def _reinitialize_lost(
        self,
        measurements: Sequence[Constraint],
        rows: NDArray[np.intp],
        peers: NDArray[np.intp],
        unexplained: NDArray[np.bool_],
        means: FloatArray,
    ) -> None:
        """Count, per robot, the epochs in a row in which a measurement was explained by
        none of its particles; re-initialize a robot after ``reinit_after`` of them from its
        first measurement whose peer is not lost itself (the reference never is).

        A direction r ← p does not count when p has an unexplained direction towards a robot
        other than r: p's mean may be what is wrong (one lost robot had made every robot that
        measures it look lost, and all were redrawn), while a p that only r disagrees with
        still counts against r (a lost robot ranged by one peer only is redrawn)."""
        bad = [
            (r, p)
            for r, p, u in zip(rows.tolist(), peers.tolist(), unexplained.tolist(), strict=True)
            if u
        ]
        lost_now = {r for r, p in bad if not any(q == p and o != r for q, o in bad)}
        for row in set(rows.tolist()):
            self._misses[row] = self._misses[row] + 1 if row in lost_now else 0
        lost = {int(r) for r in np.flatnonzero(self._misses >= self.reinit_after)}
        for m in measurements:
            i, j = self._index[m.robot_i], self._index[m.robot_j]
            if j in lost and i not in lost:
                self._initialize_via(m, m.robot_j, means[i])
            elif i in lost and j not in lost:
                self._initialize_via(m, m.robot_i, means[j])
            else:
                continue
            row = j if j in lost else i
            lost.discard(row)
            self._misses[row] = 0
            self.reinitialized.add(self.robot_ids[row])
            self._count("reinitializations")

    def _weigh(
        self,
        rows: NDArray[np.intp],
        peer_means: FloatArray,
        poses: FloatArray,
        infos: FloatArray | None,
    ) -> FloatArray:
        """log w_r^(s) −= ½ d²(T_r_p, x_r^(s)^-1 · x̂_p) of Eq. 5-6, all directions at once;
        returns each direction's smallest d² over the particles."""
        x, y, t = self._X
        cos, sin = self._trig[0][rows], self._trig[1][rows]  # (D, S)
        dx = peer_means[:, None, 0] - x[rows]
        dy = peer_means[:, None, 1] - y[rows]
        err = np.empty((rows.size, 3, self.n_particles))  # (D, 3, S): T_r_p − x_r^-1 · x̂_p
        err[:, 0] = poses[:, None, 0] - (cos * dx + sin * dy)
        err[:, 1] = poses[:, None, 1] - (cos * dy - sin * dx)
        err[:, 2] = wrap_angle(poses[:, None, 2] - (peer_means[:, None, 2] - t[rows]))
        if infos is None:
            ex, ey, et = err.transpose(1, 0, 2)
            info = self._lambda_info
            d2 = (ex * ex + ey * ey) * info[0, 0] + et * et * info[2, 2]
        else:
            d2 = np.einsum("dks,dks->ds", err, infos @ err)  # errᵀ I err per particle
        # an absurd measurement overflows d² to inf (or NaN): capped, so that the sums below
        # (0·inf is NaN) cannot poison the other robots' weights; the gate then reinitializes
        d2 = np.fmin(d2, _D2_MAX)
        scatter = np.zeros((self._logw.shape[0], rows.size))
        scatter[rows, np.arange(rows.size)] = -0.5  # sums each robot's directions (BLAS)
        self._logw += scatter @ d2
        return d2.min(axis=1)

    def _innovation_covariances(
        self, cov: FloatArray, mean_r: FloatArray, peer_cov: FloatArray
    ) -> FloatArray:
        """Covariances (D, 3, 3) of the d² of Eq. 6: Σ_meas + the peer's particle covariance
        rotated into the robot's frame (d(x_r^-1 x_p)/d x_p at the robot's mean)."""
        c, s = np.cos(mean_r[:, 2]), np.sin(mean_r[:, 2])
        rot = np.zeros((c.size, 3, 3))
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1] = c, s, -s, c
        rot[:, 2, 2] = 1.0
        return self.covariance_scale * cov + rot @ peer_cov @ rot.transpose(0, 2, 1)

    def _resample_where_needed(self) -> None:
        """Resample every filtered robot whose ESS fell below the threshold (in row order);
        the others keep their weights, renormalized."""
        rows = np.flatnonzero(self._filtered())
        if rows.size == 0:
            return
        w = _normalize(self._logw[rows])
        low = effective_sample_size(w) < self.ess_threshold * self.n_particles
        self._logw[rows[~low]] = np.log(np.maximum(w[~low], 1e-300))
        if self.roughening > 0.0:  # its draws interleave with the resampling's: one by one
            for row, weights in zip(rows[low], w[low], strict=True):
                self._resample(int(row), weights)
        elif low.any():
            self._resample_rows(rows[low], w[low])

    def _resample_rows(self, rows: NDArray[np.intp], w: FloatArray) -> None:
        """:meth:`_resample` (no roughening) of several robots at once: the same draws (one
        uniform per robot, in row order) and the same indices, gathered in one step."""
        idx = np.array([systematic_resample(weights, self.rng) for weights in w])
        gather = (rows[:, None], idx)  # particle idx[k, s] of robot rows[k]
        self._X[:, rows] = self._X[(slice(None), *gather)]
        self._trig[:, rows] = self._trig[(slice(None), *gather)]
        self._logw[rows] = 0.0
        self._count("resamples", rows.size)

    def _resample(self, row: int, w: FloatArray) -> None:
        """Systematic resampling of one robot's particles (then optional roughening)."""
        idx = systematic_resample(w, self.rng)
        parts = self._X[:, row][:, idx]  # (3, S)
        if self.roughening > 0.0:
            spread = np.ptp(parts, axis=1)
            theta = parts[2]  # the heading's spread about its circular mean (across ±π too)
            mean = math.atan2(float(np.sin(theta).mean()), float(np.cos(theta).mean()))
            spread[2] = min(float(np.ptp(wrap_angle(theta - mean))), math.pi)
            sigma = self.roughening * spread * self.n_particles ** (-1.0 / 3.0)
            parts = parts + self.rng.standard_normal(parts.shape) * sigma[:, None]
            parts[2] = wrap_angle(parts[2])
            self._set_particles(row, parts)
        else:
            self._X[:, row] = parts
            self._trig[:, row] = self._trig[:, row][:, idx]
        self._logw[row] = 0.0
        self._count("resamples")

    # ----------------------------------------------------------------- output
    def estimates(self) -> dict[tuple[str, str], RelativeEstimate]:
        """T_i_j for every pair i < j whose robots are initialized: particle mean, covariance.

        Pairs particle s of i with particle s of j (independent filters), weighted by the
        product of their weights; θ uses the circular mean.
        """
        rows = np.flatnonzero(self._init)
        a_idx, b_idx = pair_indices(rows.size)
        if a_idx.size == 0:
            return {}
        a, b = rows[a_idx], rows[b_idx]
        (xa, ya, ta), (xb, yb, tb) = self._X[:, a], self._X[:, b]
        (ca, sa), (cb, sb) = self._trig[:, a], self._trig[:, b]
        dx, dy = xb - xa, yb - ya
        rel = np.empty((a.size, 3, self.n_particles))  # T_a_b of each particle pair
        rel[:, 0] = ca * dx + sa * dy
        rel[:, 1] = ca * dy - sa * dx
        rel[:, 2] = wrap_angle(tb - ta)
        w = _normalize(self._logw)
        wp = w[a] * w[b]
        wp /= wp.sum(axis=1, keepdims=True)
        # cos and sin of θ_b − θ_a from those of θ_a and θ_b
        means, covs = _stats_cm(rel, ca * cb + sa * sb, ca * sb - sa * cb, wp)
        return {
            (self.robot_ids[i], self.robot_ids[j]): RelativeEstimate(means[m], covs[m])
            for m, (i, j) in enumerate(zip(a, b, strict=True))
        }

    def step(
        self, t_s: float, odometry: Mapping[str, Any], measurements: Any
    ) -> dict[tuple[str, str], RelativeEstimate]:
        """Algorithm 1 for one epoch: predict with odometry, update, resample, estimate.

        A time that does not advance is counted and skipped (the current estimates are
        returned). Never raises on bad input.
        """
        self.reinitialized = set()
        if self._advance(t_s, odometry):
            self.update(measurements)
            self._count("epochs")
        return self.estimates()

    def _advance(self, t_s: float, odometry: Mapping[str, Any]) -> bool:
        """Predict to ``t_s`` (Eq. 4); False (counted) when the time does not advance."""
        try:
            t_s = float(t_s)
        except (TypeError, ValueError):
            t_s = math.nan
        if not math.isfinite(t_s) or (self._last_t_s is not None and t_s <= self._last_t_s):
            self._count("time_not_advancing")
            return False
        dt_s = 0.0 if self._last_t_s is None else t_s - self._last_t_s
        self._last_t_s = t_s
        self.predict(odometry, dt_s)
        return True


def _adjacent(rows: NDArray[np.intp]) -> slice | NDArray[np.intp]:
    """Sorted row indices as a slice when they are adjacent (numpy then returns views)."""
    first, last = int(rows[0]), int(rows[-1])
    return slice(first, last + 1) if last - first + 1 == rows.size else rows


def _increment_cholesky(covariance: Any) -> Matrix3 | None:
    """Lower Cholesky factor of an odometry increment's covariance; None if it is not a
    symmetric positive-definite 3x3 matrix."""
    cov = _valid_covariance(covariance)
    return None if cov is None else _cholesky3(cov.tolist())


def _rotated(m: Matrix3, c: float, s: float) -> Matrix3:
    """blockdiag(Rot, 1)·m for a 3x3 list, Rot the rotation with cosine c and sine s."""
    (a, b, e), (f, g, h) = m[0], m[1]
    return [
        [c * a - s * f, c * b - s * g, c * e - s * h],
        [s * a + c * f, s * b + c * g, s * e + c * h],
        m[2],
    ]


def _add_outer(cov: Matrix3, m: Matrix3) -> None:
    """cov += m·mᵀ for a symmetric 3x3 ``cov`` (unrolled on Python floats)."""
    (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = m
    r0, r1, r2 = cov
    r0[0] += a0 * a0 + a1 * a1 + a2 * a2
    r1[1] += b0 * b0 + b1 * b1 + b2 * b2
    r2[2] += c0 * c0 + c1 * c1 + c2 * c2
    r0[1] += a0 * b0 + a1 * b1 + a2 * b2
    r0[2] += a0 * c0 + a1 * c1 + a2 * c2
    r1[2] += b0 * c0 + b1 * c1 + b2 * c2
    r1[0], r2[0], r2[1] = r0[1], r0[2], r1[2]


def _cholesky3(m: Matrix3) -> Matrix3:
    """Lower Cholesky factor of a symmetric positive semi-definite 3x3 matrix, in closed form
    on Python floats (numpy's LAPACK call costs about ten times as much at this size); a zero
    pivot (e.g. σ_d = 0 and no covariance) gives a zero column."""
    (a, b, c), (_, d, e), (_, _, f) = m
    l00 = math.sqrt(max(a, 0.0))
    l10, l20 = (b / l00, c / l00) if l00 > 0 else (0.0, 0.0)
    l11 = math.sqrt(max(d - l10 * l10, 0.0))
    l21 = (e - l20 * l10) / l11 if l11 > 0 else 0.0
    l22 = math.sqrt(max(f - l20 * l20 - l21 * l21, 0.0))
    return [[l00, 0.0, 0.0], [l10, l11, 0.0], [l20, l21, l22]]


def _inverse_with_cov(
    pose_i_j: FloatArray, cov_i_j: FloatArray | None
) -> tuple[FloatArray, FloatArray | None]:
    """T_j_i = T_i_j^-1 (as :func:`runtime.geometry.inverse`) and, given that of T_i_j, its
    covariance in (x, y, θ) (first order; None without); poses (..., 3) and covariances
    (..., 3, 3) stack."""
    x, y, theta = pose_i_j[..., 0], pose_i_j[..., 1], pose_i_j[..., 2]
    c, s = np.cos(theta), np.sin(theta)
    pose_j_i = np.empty(np.shape(pose_i_j))
    pose_j_i[..., 0] = -c * x - s * y
    pose_j_i[..., 1] = s * x - c * y
    pose_j_i[..., 2] = wrap_angle(-theta)
    if cov_i_j is None:
        return pose_j_i, None
    # T_j_i = (−Rᵀ t, −θ): d/dt = −Rᵀ, d/dθ = (−dRᵀ/dθ t, −1)
    jac = np.zeros((*np.shape(theta), 3, 3))
    jac[..., 0, 0], jac[..., 0, 1], jac[..., 0, 2] = -c, -s, s * x - c * y
    jac[..., 1, 0], jac[..., 1, 1], jac[..., 1, 2] = s, -c, c * x + s * y
    jac[..., 2, 2] = -1.0
    with np.errstate(over="ignore", invalid="ignore"):  # an absurd covariance: inf, refused
        return pose_j_i, jac @ cov_i_j @ np.swapaxes(jac, -1, -2)  # by the callers' checks
