"""Cramér-Rao bound of the per-epoch relative pose (Eq. 1) and its Monte-Carlo check.

With i.i.d. Gaussian range noise σ the Fisher information of x = T_i_j = (x, y, θ) is
F = JᵀJ / σ², J the Jacobian of the ranges d(x, C_i^k, C_j^l) of Eq. 1; any unbiased estimator
has covariance ⪰ F⁻¹. For four nodes in a square of side s on both robots, at distance d ≫ s,
the rotation bound is ≈ σ/(√2·s) and the lateral (across the line of sight) bound ≈ d·σ/(2s).
Pure: randomness only via the Generator passed in.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.estimator.ranging import DEFAULT_OPTIONS, RangingOptions, solve_relative_pose
from runtime.geometry import node_ranges, node_ranges_jacobian, wrap_angle

FloatArray = NDArray[np.float64]


def square_layout(side_m: float, height_m: float = 0.0) -> FloatArray:
    """Four nodes at the corners of a square of side ``side_m`` centred on the body origin."""
    h = 0.5 * side_m
    return np.array([[h, h, height_m], [-h, h, height_m], [-h, -h, height_m], [h, -h, height_m]])


def all_pairs(n_i: int, n_j: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Index arrays (idx_i, idx_j) of every node pair k×l (the K×L ranges of Eq. 1)."""
    ii, jj = np.meshgrid(np.arange(n_i), np.arange(n_j), indexing="ij")
    return ii.ravel(), jj.ravel()


def fisher_information(
    pose_i_j: ArrayLike,
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
    sigma_m: float | ArrayLike,
) -> FloatArray:
    """Fisher information F = Jᵀ Σ⁻¹ J (3×3, order x, y, θ) of the ranges of Eq. 1."""
    _, jac = node_ranges_jacobian(pose_i_j, nodes_i, nodes_j, idx_i, idx_j)
    w = np.broadcast_to(1.0 / np.asarray(sigma_m, dtype=float) ** 2, (jac.shape[0],))
    return (jac * w[:, None]).T @ jac


def crlb_covariance(
    pose_i_j: ArrayLike,
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
    sigma_m: float | ArrayLike,
) -> FloatArray:
    """CRLB covariance F⁻¹ (3×3); all-infinite when F is singular (unobservable geometry)."""
    info = fisher_information(pose_i_j, nodes_i, nodes_j, idx_i, idx_j, sigma_m)
    if np.linalg.matrix_rank(info, tol=1e-12 * max(float(np.max(np.abs(info))), 1e-300)) < 3:
        return np.full((3, 3), np.inf)
    return np.linalg.inv(info)


@dataclass(frozen=True, slots=True)
class PoseErrorSummary:
    """Standard deviations (bound) or RMS errors (Monte Carlo) of a relative pose.

    Radial is along the line of sight from i's origin to j's true position, lateral across it.
    """

    translation_m: float
    radial_m: float
    lateral_m: float
    rotation_rad: float

    def to_dict(self) -> dict[str, float]:
        """Plain dict, for JSON output."""
        return asdict(self)


def _los_axes(pose_i_j: FloatArray) -> tuple[FloatArray, FloatArray]:
    bearing = math.atan2(float(pose_i_j[1]), float(pose_i_j[0]))
    radial = np.array([math.cos(bearing), math.sin(bearing)])
    return radial, np.array([-radial[1], radial[0]])


def summarize_covariance(covariance: ArrayLike, pose_i_j: ArrayLike) -> PoseErrorSummary:
    """Standard deviations of a 3×3 (x, y, θ) covariance: total, radial, lateral, rotation."""
    cov = np.asarray(covariance, dtype=float)
    radial, lateral = _los_axes(np.asarray(pose_i_j, dtype=float))
    return PoseErrorSummary(
        translation_m=math.sqrt(cov[0, 0] + cov[1, 1]),
        radial_m=math.sqrt(float(radial @ cov[:2, :2] @ radial)),
        lateral_m=math.sqrt(float(lateral @ cov[:2, :2] @ lateral)),
        rotation_rad=math.sqrt(cov[2, 2]),
    )


def square_bound_approximation(
    side_m: float, sigma_m: float, distance_m: float
) -> tuple[float, float]:
    """Closed-form far-field bounds for 4+4 nodes in squares of side s, all 16 ranges.

    Returns ``(rotation_rad, lateral_m)`` = (σ/(√2·s), d·σ/(2s)).
    """
    return sigma_m / (math.sqrt(2.0) * side_m), distance_m * sigma_m / (2.0 * side_m)


@dataclass(frozen=True, slots=True)
class EfficiencyResult:
    """Monte-Carlo RMS errors of per-epoch solves against the CRLB at the true pose."""

    bound: PoseErrorSummary
    rms: PoseErrorSummary
    n_trials: int
    n_failed: int  # solves that returned no pose (excluded from the RMS)

    def ratios(self) -> dict[str, float]:
        """RMS error divided by the bound, per component (1.0 = efficient)."""
        b, r = self.bound.to_dict(), self.rms.to_dict()
        return {k: r[k] / b[k] for k in b}


def monte_carlo_efficiency(
    pose_i_j: ArrayLike,
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    sigma_m: float,
    trials: int,
    rng: np.random.Generator,
    *,
    both_directions: bool = False,
    options: RangingOptions = DEFAULT_OPTIONS,
) -> EfficiencyResult:
    """Solve Eq. 1 cold (no prior) on ``trials`` noisy range sets, compare RMS with the CRLB.

    Every node pair k×l is ranged once (twice with independent noise when ``both_directions``)
    with i.i.d. Gaussian noise σ.
    """
    pose = np.asarray(pose_i_j, dtype=float)
    ni = np.asarray(nodes_i, dtype=float)
    nj = np.asarray(nodes_j, dtype=float)
    ii, jj = all_pairs(ni.shape[0], nj.shape[0])
    if both_directions:
        ii, jj = np.concatenate([ii, ii]), np.concatenate([jj, jj])
    truth = node_ranges(pose, ni, nj, ii, jj)
    bound = summarize_covariance(crlb_covariance(pose, ni, nj, ii, jj, sigma_m), pose)
    radial, lateral = _los_axes(pose)
    errs = []
    failed = 0
    for _ in range(trials):
        r = truth + rng.normal(0.0, sigma_m, truth.size)
        res = solve_relative_pose(ni, nj, ii, jj, r, sigma_m, options=options)
        if res.pose is None:
            failed += 1
            continue
        e = res.pose - pose
        errs.append((e[0], e[1], e[:2] @ radial, e[:2] @ lateral, wrap_angle(e[2])))
    if not errs:
        nan = PoseErrorSummary(math.nan, math.nan, math.nan, math.nan)
        return EfficiencyResult(bound, nan, trials, failed)
    a = np.asarray(errs, dtype=float)
    ms = np.mean(a * a, axis=0)
    rms = PoseErrorSummary(
        translation_m=math.sqrt(ms[0] + ms[1]),
        radial_m=math.sqrt(ms[2]),
        lateral_m=math.sqrt(ms[3]),
        rotation_rad=math.sqrt(ms[4]),
    )
    return EfficiencyResult(bound, rms, trials, failed)
