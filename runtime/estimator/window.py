"""Eq. 2: the sliding-window pose graph of all robots, a fixed-lag smoother on gtsam.

Every robot has one ``Pose2`` variable per epoch in a common, arbitrary world frame. Factors:

- odometry ``BetweenFactorPose2(x_i^(t-1), x_i^t, m_i^t)`` with the increment's covariance
  (the odometry term of Eq. 2);
- relative-pose constraints ``BetweenFactorPose2(x_i^t, x_j^t, T̄_i_j^t)`` from Eq. 1 with their
  covariance (the pose-constraint term of Eq. 2), optionally with a robust (Huber/Cauchy) loss;
- a weak random-walk between factor when a robot has no odometry for an interval (its
  standard deviation grows linearly with the elapsed time: a speed bound), so its poses stay
  connected;
- the gauge: one tight prior, on the reference robot's first pose in the graph.

A robot enters the graph (starts a chain) only when a constraint links it to a robot already
in it, with no prior: its initial value is composed through that constraint. Until then (its
first epochs, after an odometry discontinuity, after ``reset_robot``) it is dead-reckoned
outside the graph and its pairs are absent from the output. So every variable is connected to
the gauge and no weak "unknown" priors are needed (a 100 m prior against millimetre odometry is
an information ratio that iSAM2's Cholesky reports as an indeterminate system). When no robot
is in the graph at all, the gauge prior goes on the reference robot (or the first robot with a
constraint) at its dead-reckoned pose.

Poses leaving the window of ``w`` epochs are marginalized by gtsam's
``IncrementalFixedLagSmoother`` (iSAM2): their information stays in the window as a dense
prior on the oldest remaining poses, so the tight gauge prior is carried along too.

The output T̂_i_j = x_i^-1 · x_j of the latest epoch and its covariance come from the joint
marginal of (x_i^t, x_j^t) propagated through ``between``. All covariances at the interface
(inputs and outputs) are in the (x, y, θ) coordinates of the pose they belong to; inside,
gtsam works in the tangent space of the right perturbation ``T · Exp(ξ)``. The first-order
map between the two is ``J = blkdiag(R(θ), 1)``.

The estimator is pure: no I/O, no clock, no randomness. ``update`` never raises on bad input;
bad items are counted in :meth:`SlidingWindowEstimator.counters` and skipped.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import gtsam
import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.geometry import between, compose, inverse, wrap_angle

FloatArray = NDArray[np.float64]

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Increment:
    """Odometry of one robot between two epochs, in the body frame at the earlier one.

    Field names match ``runtime.batching.OdometryIncrement`` so either can be passed.
    ``covariance`` (3x3, order dx, dy, dθ) may be ``None``: the estimator's default is used.
    """

    delta: FloatArray  # (dx_m, dy_m, dtheta_rad)
    covariance: FloatArray | None = None
    discontinuity: bool = False


class Constraint(NamedTuple):
    """A relative-pose measurement T_i_j (pose of j in i's frame) with its 3x3 covariance.

    ``decorrelation``: the factor the covariance was inflated by for errors correlated over
    that many epochs (the pipeline's decorrelation scale). A fix that starts something (a
    dead-reckoning chain, a particle cloud) or is gated alone is one measurement and is taken
    with ``covariance / decorrelation``.
    """

    robot_i: str
    robot_j: str
    pose_i_j: FloatArray
    covariance: FloatArray
    decorrelation: float = 1.0

    @property
    def own_covariance(self) -> FloatArray:
        """Eq. 1's covariance of the fix, without the decorrelation inflation."""
        return self.covariance / self.decorrelation


class RelativeEstimate(NamedTuple):
    """Estimated T_i_j and its 3x3 covariance in the (x, y, θ) coordinates of T_i_j."""

    pose_i_j: FloatArray
    covariance: FloatArray


def coordinate_jacobian(theta_rad: float) -> FloatArray:
    """d(x, y, θ)/dξ of ``T · Exp(ξ)`` at ξ = 0: blkdiag(R(θ), 1)."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tangent_covariance(pose: ArrayLike, covariance_xyt: ArrayLike) -> FloatArray:
    """Covariance in (x, y, θ) coordinates of ``pose`` → covariance of its right perturbation."""
    jac = coordinate_jacobian(float(np.asarray(pose)[2]))
    cov = jac.T @ np.asarray(covariance_xyt, dtype=float) @ jac
    return 0.5 * (cov + cov.T)


def coordinate_covariance(pose: ArrayLike, covariance_tangent: ArrayLike) -> FloatArray:
    """Covariance of the right perturbation of ``pose`` → covariance in its (x, y, θ)."""
    jac = coordinate_jacobian(float(np.asarray(pose)[2]))
    cov = jac @ np.asarray(covariance_tangent, dtype=float) @ jac.T
    return 0.5 * (cov + cov.T)


def adjoint(pose: ArrayLike) -> FloatArray:
    """Adjoint of an SE(2) element (x, y, θ) acting on tangent vectors (vx, vy, ω)."""
    x, y, theta = (float(v) for v in np.asarray(pose, dtype=float))
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, y], [s, c, -x], [0.0, 0.0, 1.0]])


def relative_from_joint(
    pose_i: ArrayLike, pose_j: ArrayLike, joint_tangent_cov: ArrayLike
) -> RelativeEstimate:
    """T_i_j = x_i^-1 · x_j with covariance from the 6x6 joint marginal of (x_i, x_j).

    With right perturbations x_i·Exp(a), x_j·Exp(b): T_i_j·Exp(b − Ad(T_i_j^-1)·a), so the
    tangent covariance is J Σ Jᵀ with J = [−Ad(T_i_j^-1), I], then mapped to (x, y, θ).
    """
    t_ij = between(pose_i, pose_j)
    jac = np.hstack([-adjoint(between(pose_j, pose_i)), np.eye(3)])
    cov_t = jac @ np.asarray(joint_tangent_cov, dtype=float) @ jac.T
    return RelativeEstimate(t_ij, coordinate_covariance(t_ij, cov_t))


def relative_poses_batch(
    pose_i: FloatArray,
    pose_j: FloatArray,
    joint_tangent_cov: FloatArray,
    idx_i: NDArray[np.intp],
    idx_j: NDArray[np.intp],
) -> tuple[FloatArray, FloatArray]:
    """Vectorized :func:`relative_from_joint` for P pairs.

    ``pose_i``/``pose_j`` (P, 3); ``joint_tangent_cov`` (3N, 3N) over the N robots' tangent
    spaces; ``idx_i``/``idx_j`` (P,) the robots' block indices. Returns (P, 3) and (P, 3, 3).
    The tangent map [−Ad(T_i_j^-1), I] and the map to (x, y, θ), blkdiag(R(θ_i_j), 1), are
    multiplied out: M = [[−I + (t_y, −t_x, 0) e_θᵀ], [blkdiag(R(θ_i_j), 1)]] with t = T_i_j's
    translation, so that the covariance is M Σ_ij Mᵀ (one product per pair).
    """
    c_i, s_i = np.cos(pose_i[:, 2]), np.sin(pose_i[:, 2])
    d = pose_j - pose_i
    t_ij = np.empty_like(d)  # between(pose_i, pose_j), without its broadcasting machinery
    t_ij[:, 0] = c_i * d[:, 0] + s_i * d[:, 1]
    t_ij[:, 1] = c_i * d[:, 1] - s_i * d[:, 0]
    t_ij[:, 2] = wrap_angle(d[:, 2])
    c, s = np.cos(t_ij[:, 2]), np.sin(t_ij[:, 2])
    m = np.zeros((t_ij.shape[0], 3, 6))
    m[:, 0, 0] = m[:, 1, 1] = m[:, 2, 2] = -1.0
    m[:, 0, 2], m[:, 1, 2] = t_ij[:, 1], -t_ij[:, 0]
    m[:, 0, 3], m[:, 0, 4], m[:, 1, 3], m[:, 1, 4] = c, -s, s, c
    m[:, 2, 5] = 1.0
    rows = (3 * np.array([idx_i, idx_j]).T[:, :, None] + _XYT).reshape(-1, 6)
    sel = joint_tangent_cov[rows[:, :, None], rows[:, None, :]]  # (P, 6, 6)
    cov = m @ sel @ m.transpose(0, 2, 1)
    return t_ij, 0.5 * (cov + cov.transpose(0, 2, 1))


_XYT = np.arange(3)


@functools.lru_cache(maxsize=64)
def pair_indices(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """``np.triu_indices(n, k=1)``: every pair a < b of n items, cached (read-only)."""
    a, b = np.triu_indices(n, k=1)
    a.flags.writeable = b.flags.writeable = False
    return a, b


def invert_relative(estimate: RelativeEstimate) -> RelativeEstimate:
    """T_j_i = T_i_j^-1 with its covariance (first order), both in (x, y, θ) coordinates."""
    pose = np.asarray(estimate.pose_i_j, dtype=float)
    inv = between(pose, np.zeros(3))
    cov_t = tangent_covariance(pose, estimate.covariance)
    ad = adjoint(pose)  # Exp(ξ)^-1 · T^-1 = T^-1 · Exp(−Ad(T)·ξ)
    return RelativeEstimate(inv, coordinate_covariance(inv, ad @ cov_t @ ad.T))


def _compose(a: FloatArray, b: FloatArray) -> FloatArray:
    """a · b of two single poses (floats: :func:`runtime.geometry.compose` is for stacks)."""
    ax, ay, at = a.tolist()
    bx, by, bt = b.tolist()
    c, s = math.cos(at), math.sin(at)
    t = at + bt
    t -= 2.0 * math.pi * math.floor((t + math.pi) / (2.0 * math.pi))
    return np.array([ax + c * bx - s * by, ay + s * bx + c * by, t])


def _pose2(pose: ArrayLike) -> gtsam.Pose2:
    return gtsam.Pose2(*np.asarray(pose, dtype=float).tolist())


def _vec(pose: gtsam.Pose2) -> FloatArray:
    return np.array([pose.x(), pose.y(), pose.theta()])


def _valid_pose(value: Any) -> FloatArray | None:
    try:
        arr = np.asarray(value, dtype=float).reshape(3)
    except (TypeError, ValueError):
        return None
    x, y, theta = arr.tolist()
    return arr if math.isfinite(x) and math.isfinite(y) and math.isfinite(theta) else None


def _valid_covariance(value: Any, require_symmetric: bool = False) -> FloatArray | None:
    """A symmetric positive-definite 3x3 matrix (symmetrized), or None; with
    ``require_symmetric`` also None for one not symmetric to 1e-9 of its largest entry (a
    broken source, not one to symmetrize silently).

    Positive definiteness by Sylvester's criterion on the leading minors: exact for symmetric
    matrices and much cheaper than a Cholesky call on the hot path (as is symmetrizing
    (M + Mᵀ)/2 on floats, the same operations as on the array).
    """
    try:
        rows = np.asarray(value, dtype=float).reshape(3, 3).tolist()
    except (TypeError, ValueError):
        return None
    (a, b, c), (b2, d, e), (c2, e2, f) = rows
    if require_symmetric:
        tol = 1e-9 * max(abs(a), abs(d), abs(f), abs(b), abs(c), abs(e))
        if not (abs(b - b2) <= tol and abs(c - c2) <= tol and abs(e - e2) <= tol):
            return None
    a, d, f = 0.5 * (a + a), 0.5 * (d + d), 0.5 * (f + f)
    b, c, e = 0.5 * (b + b2), 0.5 * (c + c2), 0.5 * (e + e2)
    minor2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    if not (a > 0.0 and minor2 > 0.0 and det > 0.0 and math.isfinite(det)):
        return None  # also rejects NaN (comparisons are False) and infinities
    return np.array([[a, b, c], [b, d, e], [c, e, f]])


def parse_constraint(item: Any) -> tuple[Any, Any, Any, Any, float] | None:
    """``(robot_i, robot_j, T_i_j, covariance[, decorrelation])`` of a constraint-like item;
    None when it has another shape or a decorrelation that is not a finite number ≥ 1."""
    try:
        robot_i, robot_j, pose, cov, *rest = item
        scale = float(rest[0]) if rest else 1.0
    except (TypeError, ValueError):
        return None
    if len(rest) > 1 or not (math.isfinite(scale) and scale >= 1.0):
        return None
    return robot_i, robot_j, pose, cov, scale


class SlidingWindowEstimator:
    """Fixed-lag pose graph of Eq. 2 over the last ``window`` epochs of all robots.

    Parameters (SI units):
        robot_ids: the robots, in the order that defines the output pairs (i before j).
        window: number of epochs kept as variables; older ones are marginalized.
        reference: robot whose first pose carries the tight gauge prior (default: the first).
        robust: ``None``, ``"huber"`` or ``"cauchy"`` loss on the relative-pose constraints,
            with threshold ``robust_k`` in standard deviations.
        odometry_sigma: (σ_xy m, σ_xy m, σ_θ rad) per increment when it has no covariance.
        random_walk_speed: (m/s, rad/s): a speed bound for a robot without odometry: the
            between factors that link its poses then let it move v·T in T seconds (σ).
        gauge_sigma: (m, rad) of the tight prior on the reference robot's first pose.
        stale_reset_s: a robot whose last constraint is older than this is re-initialized
            (``reset_robot``) when a constraint arrives again; ``None`` disables it.
        relinearize_threshold: iSAM2 relinearization threshold (tangent units).
        extra_iterations: additional iSAM2 iterations per epoch (each relinearizes).
        factorization: iSAM2's "CHOLESKY" (default) or "QR"; after a solver failure with
            Cholesky the window restarts with QR, which copes with the ill-conditioning.
        marginalize_every: M, marginalize M epochs at a time (window between w and w + M
            epochs). M = 2 (default) lowers the median cost: iSAM2's joint-marginal query is
            cheap between marginalizations (measured in docs/method-window-pf.md).
    """

    def __init__(
        self,
        robot_ids: Sequence[str],
        window: int,
        *,
        reference: str | None = None,
        robust: str | None = "huber",
        robust_k: float = 3.0,
        odometry_sigma: tuple[float, float, float] = (0.01, 0.01, 0.005),
        random_walk_speed: tuple[float, float] = (0.5, 1.0),
        gauge_sigma: tuple[float, float] = (1e-3, 1e-3),
        stale_reset_s: float | None = 60.0,
        relinearize_threshold: float = 0.01,
        extra_iterations: int = 0,
        factorization: str = "CHOLESKY",
        marginalize_every: int = 2,
    ) -> None:
        self.robot_ids: tuple[str, ...] = tuple(robot_ids)
        if len(self.robot_ids) < 1 or len(set(self.robot_ids)) != len(self.robot_ids):
            raise ValueError(f"robot_ids must be distinct and non-empty: {robot_ids!r}")
        if window < 1:
            raise ValueError(f"window must be >= 1 epoch, got {window}")
        if robust not in (None, "huber", "cauchy"):
            raise ValueError(f"robust must be None, 'huber' or 'cauchy', got {robust!r}")
        self.reference = self.robot_ids[0] if reference is None else reference
        if self.reference not in self.robot_ids:
            raise ValueError(f"reference {self.reference!r} is not one of {self.robot_ids}")
        self.window = int(window)
        self.robust = robust
        self.robust_k = float(robust_k)
        self.odometry_sigma = tuple(float(v) for v in odometry_sigma)
        self.random_walk_speed = tuple(float(v) for v in random_walk_speed)
        self.gauge_sigma = tuple(float(v) for v in gauge_sigma)
        self.stale_reset_s = stale_reset_s
        self.stale_reset_robots: frozenset[str] = frozenset()  # by the last update
        self.relinearize_threshold = float(relinearize_threshold)
        self.extra_iterations = int(extra_iterations)
        if factorization not in ("QR", "CHOLESKY"):
            raise ValueError(f"factorization must be 'QR' or 'CHOLESKY', got {factorization!r}")
        self.factorization = factorization
        if marginalize_every < 1:
            raise ValueError(f"marginalize_every must be >= 1, got {marginalize_every}")
        self.marginalize_every = int(marginalize_every)
        self.use_constraint_factors = True  # the tightly-coupled variant may use them to init only
        m_est = gtsam.noiseModel.mEstimator
        m_estimators = {"huber": m_est.Huber, "cauchy": m_est.Cauchy}
        # one loss object shared by every constraint factor (gtsam holds it by shared_ptr)
        self._m_estimator = m_estimators[robust].Create(self.robust_k) if robust else None
        self._index = {r: n for n, r in enumerate(self.robot_ids)}
        self._counters: dict[str, int] = {}
        self._ever_anchored: set[str] = set()  # across restarts after a solver failure
        self.rejoined: frozenset[str] = frozenset()  # by the last update: chains restarted
        self._start()

    # ------------------------------------------------------------------ state
    def _start(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.relinearize_threshold)
        params.relinearizeSkip = 1
        params.setFactorization(self.factorization)
        # reuse the slots of marginalized factors: otherwise gtsam's factor list grows by
        # every factor ever added (110 000 slots for 158 live factors after 20 000 epochs)
        params.findUnusedFactorSlots = True
        # Timestamps are epoch blocks of M = marginalize_every (M·⌊k/M⌋), so M epochs leave
        # together; with this lag the window always holds at least w epochs (at most w + M).
        # M = 1 keeps exactly w.
        m = self.marginalize_every
        self._smoother = gtsam.IncrementalFixedLagSmoother(self.window + m - 1.5, params)
        self._epoch = -1
        self._last_t_s: float | None = None
        self._key: dict[str, int] = {}  # latest variable of each robot
        self._estimate: dict[str, FloatArray] = {}
        self._gauge: tuple[str, FloatArray] | None = None  # pending gauge prior
        self._gauge_used = False
        self._pending_reset: set[str] = set()
        self._last_constraint_t: dict[str, float] = {}
        self._output: dict[tuple[str, str], RelativeEstimate] = {}
        self._gap_s: dict[str, float] = {}  # time without odometry since the last fix

    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    def counters(self) -> dict[str, int]:
        """Diagnostics: epochs, skipped inputs by reason, resets, solver failures."""
        return dict(self._counters)

    def reset_robot(self, robot: str) -> None:
        """Take ``robot`` out of the graph from its next epoch: no odometry link, no prior.

        Its old poses stay in the window (and their constraints with them) until they leave it;
        a new chain starts at the first constraint that links it to a robot in the graph, with
        its initial value composed through that constraint.
        """
        if robot in self._index:
            self._pending_reset.add(robot)
            self._count("robot_resets")

    def _key_of(self, robot: str) -> int:
        return (self._epoch + 1) * len(self.robot_ids) + self._index[robot]

    # ---------------------------------------------------------------- factors
    def _noise(self, cov_tangent: FloatArray) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Gaussian.Covariance(cov_tangent)

    def _robust(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        if self._m_estimator is None:
            return base
        return gtsam.noiseModel.Robust.Create(self._m_estimator, base)

    def _prior_noise(self, sigma: tuple[float, ...]) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma[0], sigma[0], sigma[1]]))

    def _odometry(self, inc: Any) -> tuple[str, FloatArray | None, FloatArray | None]:
        """Classify an odometry item: ("chain"|"odometry"|"walk", delta, tangent covariance)."""
        if inc is None:
            return "walk", None, None
        if bool(getattr(inc, "discontinuity", False)):
            self._count("odometry_discontinuities")
            return "chain", None, None
        delta = _valid_pose(getattr(inc, "delta", None))
        if delta is None:
            self._count("odometry_invalid")
            return "walk", None, None
        raw_cov = getattr(inc, "covariance", None)
        if raw_cov is None:
            cov = np.diag(np.square(self.odometry_sigma))
        else:
            cov = _valid_covariance(raw_cov)
            if cov is None:
                self._count("odometry_invalid")
                return "walk", None, None
        return "odometry", delta, tangent_covariance(delta, cov)

    def _constraints(self, constraints: Iterable[Any]) -> list[Constraint]:
        good: list[Constraint] = []
        for item in constraints or ():
            parsed = parse_constraint(item)
            if parsed is None:
                self._count("constraints_invalid")
                continue
            robot_i, robot_j, pose, cov, scale = parsed
            pose = _valid_pose(pose)
            cov = _valid_covariance(cov)
            if robot_i not in self._index or robot_j not in self._index or robot_i == robot_j:
                self._count("constraints_unknown_robot")
            elif pose is None or cov is None:
                self._count("constraints_invalid")
            else:
                good.append(Constraint(robot_i, robot_j, pose, cov, scale))
        return good

    # ----------------------------------------------------------------- update
    def update(
        self,
        t_s: float,
        odometry: Mapping[str, Any],
        constraints: Iterable[Any],
    ) -> dict[tuple[str, str], RelativeEstimate]:
        """One epoch at time ``t_s``: add its factors, smooth, return T̂_i_j for all pairs i < j.

        ``odometry[robot]`` is the increment since the previous epoch (an :class:`Increment`
        or anything with ``delta``, ``covariance``, ``discontinuity``) or ``None``;
        ``constraints`` are ``(robot_i, robot_j, T_i_j, covariance)`` from Eq. 1. A time that
        does not advance is ignored (counted) and the previous output is returned.
        """
        self.rejoined = frozenset()
        try:
            t_s = float(t_s)
        except (TypeError, ValueError):
            t_s = math.nan
        if not math.isfinite(t_s) or (self._last_t_s is not None and t_s <= self._last_t_s):
            self._count("time_not_advancing")
            return dict(self._output)
        try:
            odometry = dict(odometry or {})
        except (TypeError, ValueError):
            self._count("odometry_invalid")
            odometry = {}
        unknown = [r for r in odometry if r not in self._index]
        if unknown:
            self._count("odometry_unknown_robot", len(unknown))
        good = self._constraints(constraints)
        self._stale_resets(t_s, good)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        try:
            self._add_epoch(graph, values, stamps, t_s, odometry, good)
            self._add_extra_factors(graph, t_s)
            self._solve(graph, values, stamps)
            output = self._relative_poses()  # marginals: gtsam may find them indeterminant too
        except RuntimeError as exc:  # gtsam: indeterminant system, ...: restart cleanly
            log.warning("window solver failed (%s); restarting the window", exc)
            self._count("solver_failures")
            if self.factorization == "CHOLESKY":
                # a robot joining through a constraint inflated by the decorrelation (σ of
                # metres, 15 m away) beside millimetres of odometry: Cholesky found the next
                # epoch indeterminate after every restart, so half the epochs had no window
                self.factorization = "QR"
                self._count("factorization_qr_fallbacks")
            counters = self._counters
            self._start()
            self._counters = counters
            return {}
        self._last_t_s = t_s
        self._count("epochs")
        for c in good:
            self._last_constraint_t[c.robot_i] = t_s
            self._last_constraint_t[c.robot_j] = t_s
        self._output = output
        return dict(self._output)

    def _stale_resets(self, t_s: float, good: list[Constraint]) -> None:
        """Re-initialize (without a prior) each robot constrained again after more than
        ``stale_reset_s`` without a constraint; they are in :attr:`stale_reset_robots` until
        the next update, for the caller to reset what else holds their past."""
        self.stale_reset_robots = frozenset()
        if self.stale_reset_s is None:
            return

        def stale(robot: str) -> bool:
            last = self._last_constraint_t.get(robot)
            return last is not None and t_s - last > self.stale_reset_s

        constrained = {r for c in good for r in (c.robot_i, c.robot_j)}
        resets = {r for r in constrained if r in self._key and stale(r)}
        if constrained and self._key and all(stale(r) for r in self._key):
            # nothing in the graph has been fixed for that long: robots that come back
            # ranging only each other would never link to it (a graph holds one gauge), so
            # the graph's robots restart too and the new constraints start it afresh
            resets |= set(self._key)
        for robot in sorted(resets, key=self._index.__getitem__):
            self.reset_robot(robot)
            self._count("stale_resets")
        self.stale_reset_robots = frozenset(resets)

    def _add_epoch(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: gtsam.FixedLagSmootherKeyTimestampMap,
        t_s: float,
        odometry: dict[str, Any],
        good: list[Constraint],
    ) -> None:
        dt_s = 0.0 if self._last_t_s is None else t_s - self._last_t_s
        new_key: dict[str, int] = {}
        initial: dict[str, FloatArray] = {}
        for robot in self.robot_ids:
            kind, delta, cov_t = self._odometry(odometry.get(robot))
            prev = self._key.get(robot)
            guess = self._estimate.get(robot, np.zeros(3))
            if delta is not None:
                guess = _compose(guess, delta)
            self._estimate[robot] = guess  # dead reckoning while a robot is unanchored
            if prev is None or robot in self._pending_reset or kind == "chain":
                self._gap_s.pop(robot, None)
                continue  # not in the graph until a constraint anchors a new chain
            key = self._key_of(robot)
            new_key[robot] = key
            initial[robot] = guess
            if kind == "odometry":
                graph.add(gtsam.BetweenFactorPose2(prev, key, _pose2(delta), self._noise(cov_t)))
                self._gap_s.pop(robot, None)
            else:
                # a speed bound: after T s without odometry the pose is within v·T of where
                # it was, so the factors' variances add up to (v·T)² (σ linear in T, not √T)
                gap = self._gap_s.get(robot, 0.0)
                self._gap_s[robot] = gap + dt_s
                grow = math.sqrt(max((gap + dt_s) ** 2 - gap**2, 0.0))
                sig_xy = max(self.random_walk_speed[0] * grow, 1e-4)
                sig_th = max(self.random_walk_speed[1] * grow, 1e-4)
                noise = self._prior_noise((sig_xy, sig_th))
                graph.add(gtsam.BetweenFactorPose2(prev, key, gtsam.Pose2(), noise))
                self._count("odometry_missing")
        self._pending_reset.clear()
        for c in good:  # a fix pins the robot: its speed bound grows from here again (a
            self._gap_s.pop(c.robot_i, None)  # robot with no odometry at all would
            self._gap_s.pop(c.robot_j, None)  # otherwise grow it for its whole uptime)
        linking: list[Constraint] = []
        for robot in self._anchor(new_key, initial, good, linking):
            new_key[robot] = self._key_of(robot)
        for robot, key in new_key.items():
            values.insert(key, _pose2(initial[robot]))
            block = (self._epoch + 1) // self.marginalize_every * self.marginalize_every
            stamps.insert((key, float(block)))
        # the constraints that link a new chain always enter; the others unless disabled
        for c in good if self.use_constraint_factors else linking:
            if c.robot_i in new_key and c.robot_j in new_key:
                cov_t = tangent_covariance(c.pose_i_j, c.covariance)
                graph.add(
                    gtsam.BetweenFactorPose2(
                        new_key[c.robot_i],
                        new_key[c.robot_j],
                        _pose2(c.pose_i_j),
                        self._robust(self._noise(cov_t)),
                    )
                )
        if self._gauge is not None:
            robot, pose = self._gauge
            noise = self._prior_noise(self.gauge_sigma)
            graph.add(gtsam.PriorFactorPose2(new_key[robot], _pose2(pose), noise))
            self._gauge = None
        unanchored = sum(1 for c in good if c.robot_i not in new_key or c.robot_j not in new_key)
        if unanchored:
            self._count("constraints_unanchored", unanchored)
        self._epoch += 1
        self._key = new_key
        for robot, pose in initial.items():
            self._estimate[robot] = pose

    def _anchor(
        self,
        anchored: dict[str, int],
        initial: dict[str, FloatArray],
        good: list[Constraint],
        linking: list[Constraint],
    ) -> list[str]:
        """New chains joining the graph this epoch, breadth-first through the constraints.

        A robot outside the graph joins when a constraint links it to a robot in the graph
        (initial value composed through that constraint, no prior). When no robot is in the
        graph (start, or every chain broken), the gauge prior is put on the reference robot if
        a constraint involves it, else on the first robot (in ``robot_ids`` order) that has one.
        The constraints through which robots joined are appended to ``linking``.
        """
        joined: list[str] = []
        if not anchored and good:
            involved = {r for c in good for r in (c.robot_i, c.robot_j)}
            root = next(r for r in (self.reference, *self.robot_ids) if r in involved)
            pose = np.zeros(3) if not self._gauge_used else self._estimate[root].copy()
            initial[root] = pose
            self._gauge = (root, pose)
            self._gauge_used = True
            joined.append(root)
            self._count("gauge_priors")
        inside = set(anchored) | set(joined)
        progress = True
        while progress:
            progress = False
            for c in good:
                if c.robot_i in inside and c.robot_j not in inside:
                    initial[c.robot_j] = compose(initial[c.robot_i], c.pose_i_j)
                    new = c.robot_j
                elif c.robot_j in inside and c.robot_i not in inside:
                    initial[c.robot_i] = compose(initial[c.robot_j], inverse(c.pose_i_j))
                    new = c.robot_i
                else:
                    continue
                linking.append(c)
                inside.add(new)
                joined.append(new)
                progress = True
        rejoined = {robot for robot in joined if robot in self._ever_anchored}
        if rejoined:
            self._count("chains_restarted", len(rejoined))
            self.rejoined = frozenset(rejoined)
        self._ever_anchored.update(joined)
        return joined

    def _add_extra_factors(self, graph: gtsam.NonlinearFactorGraph, t_s: float) -> None:
        """Hook for variants that add factors on the new poses (see tight_window.py)."""

    def _solve(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: gtsam.FixedLagSmootherKeyTimestampMap,
    ) -> None:
        self._smoother.update(graph, values, stamps)
        for _ in range(self.extra_iterations):
            self._smoother.update()
        latest = self._smoother.calculateEstimatePose2  # only the newest poses: no full copy
        self._estimate.update({r: _vec(latest(k)) for r, k in self._key.items()})

    def _joint_tangent_cov(self, robots: Sequence[str]) -> FloatArray:
        """Joint marginal covariance (3n, 3n) of the robots' latest poses, in their order."""
        keys = [self._key[r] for r in robots]
        return np.asarray(self._smoother.getISAM2().jointMarginalCovariance(keys).fullMatrix())

    def _relative_poses(self) -> dict[tuple[str, str], RelativeEstimate]:
        """T̂_i_j of every pair i < j with the covariance of :func:`relative_from_joint`."""
        robots = [r for r in self.robot_ids if r in self._key]
        a_idx, b_idx = pair_indices(len(robots))
        if a_idx.size == 0:
            return {}
        full = self._joint_tangent_cov(robots)
        est = np.array([self._estimate[r] for r in robots])
        poses, covs = relative_poses_batch(est[a_idx], est[b_idx], full, a_idx, b_idx)
        return {
            (robots[a], robots[b]): RelativeEstimate(poses[m], covs[m])
            for m, (a, b) in enumerate(zip(a_idx, b_idx, strict=True))
        }

    def epochs_in_window(self) -> int:
        """Number of epochs whose poses are variables of the smoother now."""
        n = len(self.robot_ids)
        return len({int(key) // n for key in self._smoother.timestamps()})

    def poses(self) -> dict[str, FloatArray]:
        """Latest pose of every robot in the graph, in the window's (gauge-dependent) frame."""
        return {r: self._estimate[r].copy() for r in self._key}
