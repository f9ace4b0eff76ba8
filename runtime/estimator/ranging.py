"""Eq. 1 of Cao et al.: the relative pose of one robot pair in one epoch from UWB ranges.

T̄_i_j = argmin_x Σ_k,l ρ((r_ik,jl − d(x, C_i^k, C_j^l)) / σ), x = (x, y, θ) = T_i_j, the pose
of robot j in robot i's frame. Node positions are 3-D (z from the floor), poses planar. The
paper solves the plain squared loss with g2o; here a hand-rolled Levenberg-Marquardt with the
analytic Jacobian and iteratively reweighted least squares (IRLS) for a robust loss ρ, a cold
initialisation (multilateration + 2-D Procrustes, and a coarse grid), and quality flags. Pure:
no I/O, no clock, no randomness. See docs/method.md.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntFlag
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.geometry import inverse, wrap_angle

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


class RangingQuality(IntFlag):
    """Quality flags of one per-epoch solve (combinable)."""

    OK = 0
    TOO_FEW_RANGES = 1  # fewer than 3 valid ranges: no pose
    ILL_CONDITIONED = 2  # Jacobi-scaled condition number of JᵀWJ above the threshold
    NOT_CONVERGED = 4  # iteration limit reached before the step/cost tolerance
    OUTLIERS_REJECTED = 8  # some ranges have |standardized residual| > outlier_sigma
    NO_PRIOR_INIT = 16  # solved from the cold initialisation (no or rejected warm start)
    MIRROR_AMBIGUOUS = 32  # a distinct local minimum fits almost as well as the best
    INVALID_RANGES_DROPPED = 64  # NaN, non-positive, beyond max, bad sigma or bad node index
    WARM_START_REJECTED = 128  # the warm-started solve fit badly; the cold init won
    SINGULAR = 256  # information matrix not invertible: covariance is infinite


@dataclass(frozen=True, slots=True)
class RangingOptions:
    """Tuning of :func:`solve_relative_pose`; the defaults suit LinkTrack ranges."""

    loss: Literal["huber", "cauchy", "linear"] = "huber"
    loss_scale: float = 2.0  # k of the loss, in units of σ
    max_range_m: float = 100.0
    max_iterations: int = 50
    # On max |δ| (m, rad). IRLS converges linearly (each step about a tenth of the last), so
    # stopping at a 1 mm / 1 mrad step leaves about 0.1 mm: far below the ranging noise.
    step_tolerance: float = 1e-3
    # Also converged, before evaluating it, when the next (smallest-λ) step δ would lower χ² by
    # less than this (δᵀg: it moves the estimate by about √(δᵀg) standard deviations, 0.03σ).
    decrement_tolerance: float = 1e-3
    ill_conditioned_threshold: float = 1e6
    outlier_sigma: float = 4.0
    warm_restart_sigma: float = 3.0  # RMS standardized residual that triggers the cold init
    ambiguity_chi2: float = 4.0  # Δχ² below which a distinct minimum counts as ambiguous
    covariance_scaling: Literal["sigma", "residual"] = "sigma"
    # Range errors correlated across the node pairs of one epoch (multipath varies smoothly
    # with the nodes' positions): a fraction ρ of each range's variance σ² is shared with the
    # other ranges of the pair through K = exp(−(|ΔC_i|² + |ΔC_j|²)/(2L²)) over the
    # horizontal body-frame distances of the two ranges' nodes. The fit is unchanged; its
    # covariance becomes the sandwich of :func:`correlated_covariance`. ρ = 0: independent
    # ranges (the paper's model). Defaults: the simulator's "paper" preset (docs/sim.md).
    correlated_fraction: float = 0.8
    correlation_length_m: float = 0.7

    def __post_init__(self) -> None:
        if not 0.0 <= self.correlated_fraction < 1.0:
            raise ValueError(
                f"correlated_fraction must be in [0, 1), got {self.correlated_fraction}"
            )
        if not self.correlation_length_m > 0.0:
            raise ValueError(f"correlation_length_m must be > 0, got {self.correlation_length_m}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")

    grid_bearings: int = 32
    grid_headings: int = 32
    refine_candidates: int = 4


DEFAULT_OPTIONS = RangingOptions()


@dataclass(frozen=True, slots=True)
class RelativePoseResult:
    """Outcome of one per-epoch solve of Eq. 1.

    ``pose`` is T_i_j = (x_m, y_m, theta_rad), or ``None`` when no solve was possible
    (TOO_FEW_RANGES). ``covariance`` is 3×3 in (x, y, θ); all-infinite when ``pose`` is None
    or the information matrix is singular. ``cost`` is the robust cost Σρ(u) and ``chi2``
    Σu² with u = (measured − predicted)/σ at the solution; ``rms_residual_m`` is the plain
    RMS of measured − predicted over the ranges used.
    """

    pose: FloatArray | None
    covariance: FloatArray
    cost: float
    chi2: float
    rms_residual_m: float
    n_ranges: int
    n_dropped: int
    n_outliers: int
    iterations: int
    condition_number: float
    flags: RangingQuality

    @property
    def ok(self) -> bool:
        """True when a pose with a finite covariance was found."""
        return self.pose is not None and bool(np.isfinite(self.covariance).all())


GeometryKey = tuple[bytes, bytes, bytes, bytes]

# What the per-geometry caches below may hold, in entries and in bytes (arrays and keys):
# epochs of 20 ms repeat a few node-pair sets of 16 ranges (kB each), but epochs of a second
# or more (estimator.epoch_period_s: 1.0) hold thousands of ranges in an order that is new
# every epoch, and a 1000-entry cache of their n x n kernels grew the service by about
# 18 MB an epoch, to gigabytes within minutes.
GEOMETRY_CACHE_ENTRIES = 1024
GEOMETRY_CACHE_BYTES = 32 * 2**20


def _nbytes(value: object) -> int:
    """The bytes of ``value``: an array, bytes, or a tuple of them (other values: 0)."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    if isinstance(value, bytes):
        return len(value)
    if isinstance(value, tuple):
        return sum(_nbytes(v) for v in value)
    return 0


def _bounded_cache(func: Callable[..., FloatArray | tuple[FloatArray, ...]]) -> Callable[..., Any]:
    """``functools.lru_cache`` bounded in bytes as well as in entries (the module's
    ``GEOMETRY_CACHE_*``, read at each call): least recently used entries go first, and a
    value bigger than the whole budget is returned uncached. Thread-safe; the same values."""
    cache: OrderedDict[tuple[Any, ...], tuple[Any, int]] = OrderedDict()
    lock = threading.Lock()
    held = [0]

    @functools.wraps(func)
    def cached(*args: Any) -> Any:
        with lock:
            hit = cache.get(args)
            if hit is not None:
                cache.move_to_end(args)
                return hit[0]
        value = func(*args)
        size = _nbytes(value) + _nbytes(args)
        with lock:
            if args in cache or size > GEOMETRY_CACHE_BYTES:
                return value
            cache[args] = (value, size)
            held[0] += size
            while len(cache) > GEOMETRY_CACHE_ENTRIES or held[0] > GEOMETRY_CACHE_BYTES:
                _, (_, dropped) = cache.popitem(last=False)
                held[0] -= dropped
        return value

    def cache_clear() -> None:
        with lock:
            cache.clear()
            held[0] = 0

    cached.cache_clear = cache_clear  # type: ignore[attr-defined]
    cached.cache_bytes = lambda: held[0]  # type: ignore[attr-defined]
    return cached


@_bounded_cache
def _pair_geometry(key: GeometryKey) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Node xy of both ends of each range (complex) and their squared height difference, for
    the node positions and index pairs in ``key`` (raw bytes of nodes_i, nodes_j, idx_i,
    idx_j): the same node pairs recur epoch after epoch, so they are gathered once (read-only).
    """
    nodes_i, nodes_j = (np.frombuffer(k).reshape(-1, 3) for k in key[:2])
    a = nodes_i[np.frombuffer(key[2], dtype=np.intp)]
    b = nodes_j[np.frombuffer(key[3], dtype=np.intp)]
    out = (a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1], (b[:, 2] - a[:, 2]) ** 2)
    for arr in out:
        arr.flags.writeable = False
    return out


class _Problem:
    """Pre-gathered node coordinates of the valid ranges of one solve (xy as complex)."""

    __slots__ = ("a", "b", "dz2", "key", "n", "r", "w_sigma")

    def __init__(self, key: GeometryKey, r: FloatArray, inv_sigma: FloatArray):
        self.key = key
        self.a, self.b, self.dz2 = _pair_geometry(key)
        self.r = r
        self.w_sigma = inv_sigma
        self.n = r.size

    def costs(self, poses: FloatArray, loss: str, k: float) -> FloatArray:
        """Robust cost of a stack of poses (P, 3), vectorized (for the cold-init grid)."""
        e = np.exp(1j * poses[:, 2])[:, None]
        t = (poses[:, 0] + 1j * poses[:, 1])[:, None]
        delta = e * self.b + t - self.a
        u = (self.r - np.sqrt((delta * delta.conj()).real + self.dz2)) * self.w_sigma
        return _rho(u, loss, k).sum(axis=-1)


class _Batch:
    """P problems of Eq. 1 stacked and zero-padded to a common length M (padding: σ⁻¹ = 0)."""

    __slots__ = ("a", "b", "dz2", "r", "w")

    def __init__(self, problems: Sequence[_Problem]) -> None:
        m = max(p.n for p in problems)
        size = (len(problems), m)
        self.a = np.zeros(size, dtype=complex)
        self.b = np.zeros(size, dtype=complex)
        self.dz2 = np.ones(size)
        self.r = np.zeros(size)
        self.w = np.zeros(size)
        for row, p in enumerate(problems):
            n = p.n
            self.a[row, :n], self.b[row, :n], self.dz2[row, :n] = p.a, p.b, p.dz2
            self.r[row, :n], self.w[row, :n] = p.r, p.w_sigma

    def residuals(self, poses: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Standardized residuals u = (r − d(x))/σ (P, M) and the Jacobian of d/σ (P, 3, M)."""
        rot = self.b * np.exp(1j * poses[:, 2])[:, None]
        delta = rot + ((poses[:, 0] + 1j * poses[:, 1])[:, None] - self.a)
        d = np.sqrt(delta.real**2 + delta.imag**2 + self.dz2)
        dg = delta * (self.w / np.maximum(d, 1e-12))
        jac = np.empty((poses.shape[0], 3, d.shape[1]))
        jac[:, 0] = dg.real
        jac[:, 1] = dg.imag
        jac[:, 2] = (dg * rot.conj()).imag
        return (self.r - d) * self.w, jac


def _rho(u: FloatArray, loss: str, k: float) -> FloatArray:
    """Robust loss ρ(u) with ρ(u) ≈ u²/2 near zero."""
    if loss == "huber":
        au = np.abs(u)
        m = np.minimum(au, k)
        return m * (au - 0.5 * m)
    if loss == "cauchy":
        return 0.5 * k * k * np.log1p((u / k) ** 2)
    return 0.5 * u * u


def _weights(u: FloatArray, loss: str, k: float) -> FloatArray:
    """IRLS weights ρ'(u)/u."""
    if loss == "huber":
        return k / np.maximum(np.abs(u), k)
    if loss == "cauchy":
        return 1.0 / (1.0 + (u / k) ** 2)
    return np.ones_like(u)


def _normal_equations(
    u: FloatArray, jac: FloatArray, loss: str, k: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """IRLS information JᵀWJ (P, 3, 3), gradient JᵀWu (P, 3) and the weighted Jacobian
    JᵀW (P, 3, M)."""
    jw = jac * _weights(u, loss, k)[:, None, :]
    return jw @ jac.transpose(0, 2, 1), (jw @ u[:, :, None])[:, :, 0], jw


def _solve3(h: FloatArray, g: FloatArray, lam: FloatArray) -> tuple[FloatArray, list[bool]]:
    """Solve (h + lam·diag(h))·x = g for P symmetric 3×3 h (LAPACK, batched).

    Returns the steps (P, 3) and which damped systems were solvable (others: a zero step).
    """
    damped = h.copy()
    diag = damped[:, _DIAG3, _DIAG3]
    damped[:, _DIAG3, _DIAG3] = diag + lam[:, None] * np.maximum(diag, 1e-12)
    try:
        step = np.linalg.solve(damped, g[:, :, None])[:, :, 0]
    except np.linalg.LinAlgError:  # a singular system somewhere in the batch: one by one
        step = np.zeros_like(g)
        for row in range(g.shape[0]):
            try:
                step[row] = np.linalg.solve(damped[row], g[row])
            except np.linalg.LinAlgError:
                step[row] = np.nan
    if np.isfinite(step).all():
        return step, [True] * g.shape[0]
    ok = np.isfinite(step).all(axis=1)
    step[~ok] = 0.0
    return step, ok.tolist()


_DIAG3 = np.arange(3)


@dataclass(frozen=True, slots=True)
class _Fit:
    pose: FloatArray
    cost: float
    iterations: int
    converged: bool
    u: FloatArray  # standardized residuals at pose
    jw: FloatArray  # (3, M) Jacobian of d/σ at pose times the IRLS weights
    info: FloatArray  # (3, 3) IRLS information JᵀWJ at pose


# Damping factors tried at once per iteration: the λ, 10λ, 100λ, 1000λ that Levenberg-
# Marquardt would try one after the other after rejected steps. One batched evaluation of the
# candidates costs about what one costs (numpy call overhead dominates at this size), and the
# first accepted candidate is the step the sequential method would take.
_RUNGS = 4
_MAX_LAMBDA = 1e12
# The decrement test of :func:`_levenberg_marquardt` needs a near Gauss-Newton step (the
# damped step is within 0.1 % of it for λ up to this).
_DECREMENT_MAX_LAMBDA = 1e-3


def _ladder(lam: float) -> list[float]:
    """λ and its successors by repeated ×10, the very floats sequential LM reaches (λ·100 is
    not always λ·10·10), up to the ``_MAX_LAMBDA`` at which it stops."""
    out = [lam]
    while len(out) < _RUNGS and out[-1] * 10.0 <= _MAX_LAMBDA:
        out.append(out[-1] * 10.0)
    return out


def _levenberg_marquardt(
    problems: Sequence[_Problem], poses0: FloatArray, opt: RangingOptions
) -> list[_Fit]:
    """Minimize Σρ(u) of Eq. 1 for P problems at once, from poses0 (P, 3), by IRLS-weighted
    Levenberg-Marquardt with a damping factor per problem.

    Each iteration solves the damped system for the ladder of damping factors (:func:`_ladder`)
    and evaluates every candidate in one batch; a problem takes its first candidate that lowers
    the cost (λ then drops tenfold), or raises λ past the whole ladder when none does, so it
    follows the sequential method's steps with fewer numpy calls. Residuals, Jacobians and
    steps are batched numpy; the per-problem accept/reject and stopping logic runs on Python
    scalars (P is a handful: numpy calls would cost more).
    """
    loss, k = opt.loss, opt.loss_scale
    batch = _Batch(problems)
    rungs = _RUNGS
    ladder_batch = _Batch([p for p in problems for _ in range(rungs)])
    pose = np.array(poses0, dtype=float).reshape(-1, 3)
    n = pose.shape[0]
    u, jac = batch.residuals(pose)
    cost = _rho(u, loss, k).sum(axis=1)
    h, g, jw = _normal_equations(u, jac, loss, k)
    lam = [1e-6] * n
    iterations = [0] * n
    converged = [False] * n
    active = [True] * n
    fresh = [True] * n  # at the start or after an accepted step: the decrement test applies
    while any(active):
        ladders = [_ladder(v) for v in lam]
        lams = [v for ladder in ladders for v in ladder + [ladder[-1]] * (rungs - len(ladder))]
        step, ok_rows = _solve3(
            np.repeat(h, rungs, axis=0), np.repeat(g, rungs, axis=0), np.array(lams)
        )
        decrement = (step[::rungs] * g).sum(axis=1).tolist()  # δᵀg of each row's first rung
        for row in range(n):  # a step small by damping alone says nothing: λ must be small
            if (
                active[row]
                and fresh[row]
                and lam[row] <= _DECREMENT_MAX_LAMBDA
                and ok_rows[row * rungs]
                and decrement[row] < opt.decrement_tolerance
            ):
                active[row], converged[row] = False, True
        if not any(active):
            break
        cand = np.repeat(pose, rungs, axis=0) + step
        u_new, jac_new = ladder_batch.residuals(cand)
        cost_new = _rho(u_new, loss, k).sum(axis=1)
        small = (np.abs(step).max(axis=1) < opt.step_tolerance).tolist()
        old, new = cost.tolist(), cost_new.tolist()
        chosen = [-1] * n
        for row in range(n):
            if not active[row]:
                continue
            base, ladder = row * rungs, ladders[row]
            for j in range(len(ladder)):
                c = base + j
                if ok_rows[c] and new[c] <= old[row]:
                    chosen[row] = c
                    break
            c = chosen[row]
            if c >= 0:
                iterations[row] += 1
                lam[row] = max(lams[c] * 0.1, 1e-9)
                stop = small[c] or old[row] - new[c] <= 1e-8 * new[c]
                converged[row] = converged[row] or stop
            else:  # every rung rejected: λ goes past the last one, as after as many rejections
                lam[row] = ladder[-1] * 10.0
                stop = lam[row] > _MAX_LAMBDA
                converged[row] = converged[row] or (stop and ok_rows[base + len(ladder) - 1])
            active[row] = not (stop or iterations[row] >= opt.max_iterations)
            fresh[row] = c >= 0
        sel = [row for row in range(n) if chosen[row] >= 0]
        if sel:
            src = [chosen[row] for row in sel]
            pose[sel], u[sel], jac[sel] = cand[src], u_new[src], jac_new[src]
            cost[sel] = cost_new[src]
            h[sel], g[sel], jw[sel] = _normal_equations(u[sel], jac[sel], loss, k)
    pose[:, 2] = wrap_angle(pose[:, 2])
    return [
        _Fit(pose[row], c, it, conv, u[row, : p.n], jw[row, :, : p.n], h[row])
        for row, (p, c, it, conv) in enumerate(
            zip(problems, cost.tolist(), iterations, converged, strict=True)
        )
    ]


def _multilaterate(
    anchors: FloatArray, targets: FloatArray, dist: FloatArray
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Linearized 2-D trilateration of each target node from the anchor nodes.

    ``dist`` (K, L) holds the mean range between anchor k and target l (NaN when missing);
    the known heights turn ranges into horizontal distances. Returns the targets' xy in the
    anchors' frame (L, 2) and which targets had ≥ 3 non-collinear anchors.
    """
    n_t = targets.shape[0]
    out = np.full((n_t, 2), np.nan)
    ok = np.zeros(n_t, dtype=bool)
    for l_idx in range(n_t):
        m = np.isfinite(dist[:, l_idx])
        if m.sum() < 3:
            continue
        a = anchors[m]
        h2 = np.maximum(dist[m, l_idx] ** 2 - (targets[l_idx, 2] - a[:, 2]) ** 2, 0.0)
        axy = a[:, :2]
        mean_a = axy.mean(axis=0)
        sq = (axy * axy).sum(axis=1)
        lhs = -2.0 * (axy - mean_a)
        rhs = h2 - h2.mean() - (sq - sq.mean())
        ata = lhs.T @ lhs
        if np.linalg.cond(ata) > 1e8:
            continue
        out[l_idx] = np.linalg.solve(ata, lhs.T @ rhs)
        ok[l_idx] = True
    return out, ok


def _procrustes_2d(body_xy: FloatArray, frame_xy: FloatArray) -> FloatArray:
    """Kabsch fit of the proper rotation and translation mapping body_xy onto frame_xy."""
    cb = body_xy.mean(axis=0)
    cf = frame_xy.mean(axis=0)
    p = body_xy - cb
    q = frame_xy - cf
    theta = math.atan2(float(np.sum(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0])), float(np.sum(p * q)))
    c, s = math.cos(theta), math.sin(theta)
    t = cf - np.array([c * cb[0] - s * cb[1], s * cb[0] + c * cb[1]])
    return np.array([t[0], t[1], theta])


def _mirror(points: FloatArray, origin: FloatArray, through: FloatArray) -> FloatArray:
    """Reflect points across the line from ``origin`` through ``through``."""
    d = through - origin
    n = math.hypot(float(d[0]), float(d[1]))
    if n < 1e-9:
        return points.copy()
    e = d / n
    rel = points - origin
    along = rel @ e
    return origin + 2.0 * along[:, None] * e[None, :] - rel


def _procrustes_candidates(
    nodes_i: FloatArray, nodes_j: FloatArray, idx_i: IntArray, idx_j: IntArray, r: FloatArray
) -> list[FloatArray]:
    """Cold-init candidates: multilaterate each robot's nodes in the other's frame, fit the
    layout by 2-D Procrustes, and add the mirror images across the line of sight."""
    k_n, l_n = nodes_i.shape[0], nodes_j.shape[0]
    sums = np.zeros((k_n, l_n))
    counts = np.zeros((k_n, l_n))
    np.add.at(sums, (idx_i, idx_j), r)
    np.add.at(counts, (idx_i, idx_j), 1.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        dist = np.where(counts > 0, sums / counts, np.nan)
    out: list[FloatArray] = []
    pj, ok_j = _multilaterate(nodes_i, nodes_j, dist)
    if ok_j.sum() >= 2:
        body, pts = nodes_j[ok_j, :2], pj[ok_j]
        centre_i = nodes_i[:, :2].mean(axis=0)
        out.append(_procrustes_2d(body, pts))
        out.append(_procrustes_2d(body, _mirror(pts, centre_i, pts.mean(axis=0))))
    pi, ok_i = _multilaterate(nodes_j, nodes_i, dist.T)
    if ok_i.sum() >= 2:
        body, pts = nodes_i[ok_i, :2], pi[ok_i]
        centre_j = nodes_j[:, :2].mean(axis=0)
        out.append(inverse(_procrustes_2d(body, pts)))
        out.append(inverse(_procrustes_2d(body, _mirror(pts, centre_j, pts.mean(axis=0)))))
    return out


def _grid_candidates(
    prob: _Problem, nodes_i: FloatArray, nodes_j: FloatArray, opt: RangingOptions
) -> FloatArray:
    """Coarse grid over bearing φ and heading θ at two centre distances (polar x, y)."""
    h = np.sqrt(np.maximum(prob.r**2 - prob.dz2, 0.0))
    rho0 = float(np.mean(h))
    spread = float(
        np.mean(np.hypot(*(nodes_i[:, :2] - nodes_i[:, :2].mean(0)).T))
        + np.mean(np.hypot(*(nodes_j[:, :2] - nodes_j[:, :2].mean(0)).T))
    )
    rhos = np.array([rho0, max(rho0 - 0.5 * spread, 0.05)])
    phi = np.linspace(-np.pi, np.pi, opt.grid_bearings, endpoint=False)
    th = np.linspace(-np.pi, np.pi, opt.grid_headings, endpoint=False)
    rr, pp, tt = np.meshgrid(rhos, phi, th, indexing="ij")
    # centre of robot j's nodes at distance rho from the centre of robot i's nodes
    ci = nodes_i[:, :2].mean(axis=0)
    cj = nodes_j[:, :2].mean(axis=0)
    c, s = np.cos(tt), np.sin(tt)
    x = ci[0] + rr * np.cos(pp) - (c * cj[0] - s * cj[1])
    y = ci[1] + rr * np.sin(pp) - (s * cj[0] + c * cj[1])
    return np.stack([x.ravel(), y.ravel(), tt.ravel()], axis=-1)


def _distinct(a: FloatArray, b: FloatArray) -> bool:
    return bool(math.hypot(a[0] - b[0], a[1] - b[1]) > 0.05 or abs(wrap_angle(a[2] - b[2])) > 0.05)


def _cold_start(
    prob: _Problem,
    nodes_i: FloatArray,
    nodes_j: FloatArray,
    idx_i: IntArray,
    idx_j: IntArray,
    opt: RangingOptions,
) -> tuple[_Fit, _Fit | None, int]:
    """Global search: candidates from Procrustes and the grid, refine the best few by LM.

    Returns the best fit, the best fit distinct from it (for the ambiguity flag) and the
    total number of LM iterations.
    """
    cands = _procrustes_candidates(nodes_i, nodes_j, idx_i, idx_j, prob.r)
    grid = _grid_candidates(prob, nodes_i, nodes_j, opt)
    if cands:
        grid = np.concatenate([np.asarray(cands), grid])
    cost = prob.costs(grid, opt.loss, opt.loss_scale)
    chosen: list[FloatArray] = []
    for g_idx in np.argsort(cost):
        cand = grid[g_idx]
        if all(_distinct(cand, c) for c in chosen):
            chosen.append(cand)
            if len(chosen) >= opt.refine_candidates:
                break
    fits = _levenberg_marquardt([prob] * len(chosen), np.asarray(chosen), opt)
    iterations = sum(f.iterations for f in fits)
    fits.sort(key=lambda f: f.cost)
    best = fits[0]
    runner = next((f for f in fits[1:] if _distinct(f.pose, best.pose)), None)
    return best, runner, iterations


def index_ranges(
    ids_i: ArrayLike,
    ids_j: ArrayLike,
    local_node_ids: ArrayLike,
    peer_node_ids: ArrayLike,
    ranges_m: ArrayLike,
) -> tuple[IntArray, IntArray, FloatArray, int]:
    """Map directed ranges (measuring node → peer node, ids) to node indices of robots i, j.

    A range measured by j's node l to i's node k is the same distance as one measured by k to
    l, so both directions map to (idx_i, idx_j). Returns ``(idx_i, idx_j, ranges_m,
    n_unmatched)`` with the ranges measured from i's side first, then those from j's side;
    ranges whose two nodes are not one on each robot are left out and counted.
    """
    ids_i = np.asarray(ids_i).ravel()
    ids_j = np.asarray(ids_j).ravel()
    loc = np.asarray(local_node_ids).ravel()
    peer = np.asarray(peer_node_ids).ravel()
    r = np.asarray(ranges_m, dtype=float).ravel()

    def lookup(ids: np.ndarray, query: np.ndarray) -> IntArray:
        if ids.size == 0:
            return np.full(query.shape, -1, dtype=np.intp)
        order = np.argsort(ids, kind="stable")
        pos = np.minimum(np.searchsorted(ids[order], query), ids.size - 1)
        return np.where(ids[order][pos] == query, order[pos], -1)

    li, pj = lookup(ids_i, loc), lookup(ids_j, peer)
    lj, pi = lookup(ids_j, loc), lookup(ids_i, peer)
    fwd = (li >= 0) & (pj >= 0)
    rev = ~fwd & (lj >= 0) & (pi >= 0)
    idx_i = np.concatenate([li[fwd], pi[rev]]).astype(np.intp)
    idx_j = np.concatenate([pj[fwd], lj[rev]]).astype(np.intp)
    out_r = np.concatenate([r[fwd], r[rev]])
    return idx_i, idx_j, out_r, int(r.size - fwd.sum() - rev.sum())


def _eigvals_sym3(m: list[list[float]]) -> tuple[float, float]:
    """Smallest and largest eigenvalue of a symmetric 3×3 matrix (trigonometric method)."""
    (a, b, c), (_, d, e), (_, _, f) = m
    p1 = b * b + c * c + e * e
    q = (a + d + f) / 3.0
    p2 = (a - q) ** 2 + (d - q) ** 2 + (f - q) ** 2 + 2.0 * p1
    if p2 <= 1e-300:
        return q, q
    p = math.sqrt(p2 / 6.0)
    ia, id_, if_ = (a - q) / p, (d - q) / p, (f - q) / p
    ib, ic, ie = b / p, c / p, e / p
    det = ia * (id_ * if_ - ie * ie) - ib * (ib * if_ - ie * ic) + ic * (ib * ie - id_ * ic)
    phi = math.acos(min(1.0, max(-1.0, 0.5 * det))) / 3.0
    hi = q + 2.0 * p * math.cos(phi)
    lo = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    return lo, hi


def _scaled_condition(h: list[list[float]]) -> float:
    """Condition number of the information after Jacobi (diagonal) scaling: unit-free."""
    d = (h[0][0], h[1][1], h[2][2])
    if not all(math.isfinite(x) for row in h for x in row) or min(d) <= 1e-300:
        return math.inf
    s = [1.0 / math.sqrt(x) for x in d]
    scaled = [[h[r][c] * s[r] * s[c] for c in range(3)] for r in range(3)]
    lo, hi = _eigvals_sym3(scaled)
    return math.inf if lo <= hi * 1e-15 else hi / lo


def _inverse3(m: list[list[float]]) -> FloatArray:
    """Inverse of a symmetric positive definite 3×3 matrix by the adjugate (exactly symmetric)."""
    (a, b, c), (_, d, e), (_, _, f) = m
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    return np.array([[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]) / det


@dataclass(frozen=True, slots=True)
class RangingProblem:
    """The input of one solve of Eq. 1 (see :func:`solve_relative_pose` for the fields)."""

    nodes_i: ArrayLike
    nodes_j: ArrayLike
    idx_i: ArrayLike
    idx_j: ArrayLike
    ranges_m: ArrayLike
    sigma_m: float | ArrayLike = 0.1
    initial_guess: ArrayLike | None = None


@dataclass(slots=True)
class _Prepared:
    """A validated problem: the valid ranges gathered, the drop count and flags so far."""

    prob: _Problem
    nodes_i: FloatArray
    nodes_j: FloatArray
    idx_i: IntArray
    idx_j: IntArray
    guess: FloatArray | None
    n_dropped: int
    flags: RangingQuality


def _finite_nodes(nodes: FloatArray) -> FloatArray:
    """Nodes with a non-finite coordinate moved to the centroid of the finite ones."""
    finite = np.isfinite(nodes).all(axis=1)
    if finite.all() or not finite.any():
        return nodes
    out = nodes.copy()
    out[~finite] = nodes[finite].mean(axis=0)
    return out


def _prepare(p: RangingProblem, opt: RangingOptions) -> _Prepared | RelativePoseResult:
    """Validate one problem; a result (TOO_FEW_RANGES) when no solve is possible."""
    ni = np.asarray(p.nodes_i, dtype=float).reshape(-1, 3)
    nj = np.asarray(p.nodes_j, dtype=float).reshape(-1, 3)
    ii = np.asarray(p.idx_i).ravel()
    jj = np.asarray(p.idx_j).ravel()
    r = np.asarray(p.ranges_m, dtype=float).ravel()
    m_all = r.size
    sig = np.asarray(p.sigma_m, dtype=float).ravel()
    if not (ii.size == jj.size == m_all) or sig.size not in (1, m_all):
        raise ValueError(
            f"solve_relative_pose: idx_i ({ii.size}), idx_j ({jj.size}), ranges_m ({m_all}) "
            f"and sigma_m ({sig.size}, or 1) must have the same length"
        )
    flags = RangingQuality.OK
    k_n, l_n = ni.shape[0], nj.shape[0]
    valid = np.isfinite(r) & (r > 0.0) & (r <= opt.max_range_m)  # NaN compares False, silently
    if sig.size == 1:
        s0 = float(sig[0])
        if not (math.isfinite(s0) and s0 > 0.0):
            valid[:] = False
    else:
        valid &= np.isfinite(sig) & (sig > 0.0)
    if m_all and (ii.min() < 0 or ii.max() >= k_n or jj.min() < 0 or jj.max() >= l_n):
        valid &= (ii >= 0) & (ii < k_n) & (jj >= 0) & (jj < l_n)
    if not (np.isfinite(ni).all() and np.isfinite(nj).all()) and valid.any():
        valid[valid] &= np.isfinite(ni[ii[valid]]).all(axis=1) & np.isfinite(nj[jj[valid]]).all(
            axis=1
        )
        # a node without a position has no range left; at the centroid of the others it
        # drops out of the cold start's centres too (a NaN there made every candidate NaN)
        ni, nj = _finite_nodes(ni), _finite_nodes(nj)
    n_dropped = m_all - int(np.count_nonzero(valid))
    if n_dropped:
        flags |= RangingQuality.INVALID_RANGES_DROPPED
        ii, jj, r = ii[valid], jj[valid], r[valid]
        if sig.size > 1:
            sig = sig[valid]
    ii, jj = ii.astype(np.intp, copy=False), jj.astype(np.intp, copy=False)
    if r.size < 3:
        nan = math.nan
        flags |= RangingQuality.TOO_FEW_RANGES
        return RelativePoseResult(
            None,
            np.full((3, 3), np.inf),
            nan,
            nan,
            nan,
            int(r.size),
            n_dropped,
            0,
            0,
            math.inf,
            flags,
        )
    guess = None if p.initial_guess is None else np.asarray(p.initial_guess, float).ravel()
    if guess is not None and not (guess.size == 3 and np.isfinite(guess).all()):
        guess = None
    inv_sigma = np.full(r.size, 1.0 / sig[0]) if sig.size == 1 else 1.0 / sig
    prob = _Problem((ni.tobytes(), nj.tobytes(), ii.tobytes(), jj.tobytes()), r, inv_sigma)
    return _Prepared(prob, ni, nj, ii, jj, guess, n_dropped, flags)


def solve_relative_pose(
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
    ranges_m: ArrayLike,
    sigma_m: float | ArrayLike = 0.1,
    *,
    initial_guess: ArrayLike | None = None,
    options: RangingOptions = DEFAULT_OPTIONS,
) -> RelativePoseResult:
    """Solve Eq. 1 for T_i_j from the ranges of one epoch; never raises on bad ranges.

    ``nodes_i`` (K, 3), ``nodes_j`` (L, 3): node positions in each body frame, z from the
    floor. Range m is between node ``idx_i[m]`` of robot i and ``idx_j[m]`` of robot j,
    whichever of them measured it (see :func:`index_ranges`); ``sigma_m`` is a scalar or
    per-range standard deviation. NaN, non-positive or beyond-``max_range_m`` ranges, bad
    sigmas and out-of-range indices are dropped and counted. ``initial_guess`` (x, y, θ) warm
    starts the solve; when the warm solve ends with an RMS standardized residual above
    ``warm_restart_sigma`` the cold initialisation is tried and the lower cost kept.
    Mismatched array lengths are a programming error and raise ``ValueError``.
    """
    problem = RangingProblem(nodes_i, nodes_j, idx_i, idx_j, ranges_m, sigma_m, initial_guess)
    return solve_relative_poses([problem], options)[0]


def solve_relative_poses(
    problems: Sequence[RangingProblem], options: RangingOptions = DEFAULT_OPTIONS
) -> list[RelativePoseResult]:
    """:func:`solve_relative_pose` for several problems (e.g. every robot pair of an epoch).

    The warm-started solves run as one vectorized Levenberg-Marquardt over all problems;
    a problem whose warm solve fits badly falls back to its own cold initialisation.
    """
    opt = options
    prepared = [_prepare(p, opt) for p in problems]
    warm = [k for k, p in enumerate(prepared) if isinstance(p, _Prepared) and p.guess is not None]
    fits: dict[int, _Fit] = {}
    if warm:
        guesses = np.array([prepared[k].guess for k in warm])
        solved = _levenberg_marquardt([prepared[k].prob for k in warm], guesses, opt)
        fits = dict(zip(warm, solved, strict=True))
    out: list[RelativePoseResult] = []
    for k, p in enumerate(prepared):
        out.append(p if isinstance(p, RelativePoseResult) else _finish(p, fits.get(k), opt))
    return out


@_bounded_cache
def _error_correlation(key: GeometryKey, rho: float, length_m: float) -> FloatArray:
    """R̃ = (1 − ρ)·I + ρ·K for the node pairs of ``key`` (see :func:`_pair_geometry`): the
    same node pairs recur epoch after epoch, so the kernel is cached (read-only)."""
    za, zb, _ = _pair_geometry(key)
    da, db = za[:, None] - za[None, :], zb[:, None] - zb[None, :]
    dist2 = da.real**2 + da.imag**2 + db.real**2 + db.imag**2
    r_std = rho * np.exp(-dist2 / (2.0 * length_m**2))
    r_std[np.diag_indices_from(r_std)] = 1.0
    r_std.flags.writeable = False
    return r_std


def correlated_covariance(
    prob: _Problem, fit: _Fit, info_inverse: FloatArray, opt: RangingOptions
) -> FloatArray:
    """Covariance of the Eq. 1 estimate under correlated range errors (sandwich form).

    With standardized residuals the error covariance is R̃ = (1 − ρ)·I + ρ·K (K of
    :class:`RangingOptions`) and the IRLS estimate has covariance H⁻¹ (J W R̃ W Jᵀ) H⁻¹, with
    H = J W Jᵀ; for ρ = 0 and no down-weighted range this is H⁻¹.
    """
    r_std = _error_correlation(prob.key, opt.correlated_fraction, opt.correlation_length_m)
    jw = fit.jw
    cov = info_inverse @ (jw @ r_std @ jw.T) @ info_inverse
    return 0.5 * (cov + cov.T)


def _finish(p: _Prepared, fit: _Fit | None, opt: RangingOptions) -> RelativePoseResult:
    """Cold start where needed, then covariance from the Jacobian, flags and statistics."""
    flags, prob = p.flags, p.prob
    n = prob.n
    runner: _Fit | None = None
    if fit is not None:
        iterations = fit.iterations
        if math.sqrt(float(fit.u @ fit.u) / n) > opt.warm_restart_sigma or not fit.converged:
            cold, runner, it_cold = _cold_start(prob, p.nodes_i, p.nodes_j, p.idx_i, p.idx_j, opt)
            iterations += it_cold
            if cold.cost < fit.cost - 1e-9 and _distinct(cold.pose, fit.pose):
                flags |= RangingQuality.WARM_START_REJECTED | RangingQuality.NO_PRIOR_INIT
                fit = cold
            else:
                runner = cold if _distinct(cold.pose, fit.pose) else runner
    else:
        flags |= RangingQuality.NO_PRIOR_INIT
        fit, runner, iterations = _cold_start(prob, p.nodes_i, p.nodes_j, p.idx_i, p.idx_j, opt)
    if not fit.converged:
        flags |= RangingQuality.NOT_CONVERGED

    u = fit.u
    chi2 = float(u @ u)
    info = fit.info.tolist()
    cond = _scaled_condition(info)
    if cond > opt.ill_conditioned_threshold:
        flags |= RangingQuality.ILL_CONDITIONED
    if cond < 1e14:
        cov = _inverse3(info)
        if opt.correlated_fraction > 0.0:
            cov = correlated_covariance(prob, fit, cov, opt)
        if opt.covariance_scaling == "residual" and n > 3:
            cov *= max(1.0, chi2 / (n - 3))
    else:
        flags |= RangingQuality.SINGULAR
        cov = np.full((3, 3), np.inf)
    n_out = int(np.count_nonzero(np.abs(u) > opt.outlier_sigma))
    if n_out:
        flags |= RangingQuality.OUTLIERS_REJECTED
    if runner is not None and runner.cost - fit.cost < 0.5 * opt.ambiguity_chi2:
        flags |= RangingQuality.MIRROR_AMBIGUOUS
    resid_m = u / prob.w_sigma
    return RelativePoseResult(
        fit.pose,
        cov,
        fit.cost,
        chi2,
        math.sqrt(float(resid_m @ resid_m) / n),
        n,
        p.n_dropped,
        n_out,
        iterations,
        cond,
        flags,
    )
