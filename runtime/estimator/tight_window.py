"""Tightly-coupled variant of Eq. 2: the UWB ranges enter the window directly.

Instead of (or besides) the per-epoch relative pose T̄_i_j of Eq. 1, every range
r_(i^k, j^l) between node k of robot i and node l of robot j becomes a residual
``d(x_i^-1 · x_j, C_i^k, C_j^l) − r`` on the two robots' poses of that epoch, with the 3-D node
offsets of both robots (planar poses, node heights from the floor: ``runtime.geometry``).
A pair with one or two ranges, too few for Eq. 1, still constrains the window.

The ranges of one pair and epoch form one ``gtsam.CustomFactor`` with an analytic Jacobian
(``node_ranges_jacobian`` chained through ``between``): one Python callback per pair and
linearization instead of one per range. The robust option is a per-range Huber weight applied
inside the callback (iteratively reweighted least squares; iSAM2 takes Gauss-Newton steps, so
at convergence this is the Huber M-estimate per range, not per factor).

A robot enters the window only through an Eq. 1 constraint that links it to a robot already in
it (ranges alone give no unique initial value; see window.py): that linking constraint enters as
a factor, the others only with ``constraint_factors=True``, so the ranges are not counted twice.
Ranges of a pair with a robot outside the window are counted (``ranges_unanchored``) and skipped.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any, NamedTuple

import gtsam
import numpy as np
from numpy.typing import NDArray

from runtime.estimator.window import (
    RelativeEstimate,
    SlidingWindowEstimator,
    adjoint,
    coordinate_jacobian,
)
from runtime.geometry import node_ranges_jacobian

FloatArray = NDArray[np.float64]


class PairRanges(NamedTuple):
    """The ranges between the nodes of robots i and j in one epoch.

    ``nodes_i`` (K, 3) and ``nodes_j`` (L, 3) are node positions in each robot's body frame
    with z from the floor; range m is between ``nodes_i[idx_i[m]]`` and ``nodes_j[idx_j[m]]``
    (either direction of measurement), with standard deviation ``sigma_m`` (scalar or (M,)).
    """

    robot_i: str
    robot_j: str
    nodes_i: FloatArray
    nodes_j: FloatArray
    idx_i: NDArray[np.intp]
    idx_j: NDArray[np.intp]
    range_m: FloatArray
    sigma_m: FloatArray | float


def valid_pair_ranges(
    item: Any, robots: Iterable[str], max_range_m: float = math.inf
) -> tuple[PairRanges | None, int, str]:
    """Check one pair's ranges; keep the good ones.

    Returns ``(clean or None, number of ranges dropped, reason)``: non-finite, non-positive
    or beyond-``max_range_m`` ranges, bad sigmas and node indices out of range are dropped
    (as Eq. 1 drops them).
    """
    try:
        robot_i, robot_j, nodes_i, nodes_j, idx_i, idx_j, range_m, sigma_m = item
        nodes_i = np.asarray(nodes_i, dtype=float).reshape(-1, 3)
        nodes_j = np.asarray(nodes_j, dtype=float).reshape(-1, 3)
        idx_i = np.asarray(idx_i, dtype=np.intp).reshape(-1)
        idx_j = np.asarray(idx_j, dtype=np.intp).reshape(-1)
        range_m = np.asarray(range_m, dtype=float).reshape(-1)
        sigma = np.broadcast_to(np.asarray(sigma_m, dtype=float), range_m.shape).copy()
    except (TypeError, ValueError):
        return None, 0, "ranges_invalid"
    robots = set(robots)
    if robot_i not in robots or robot_j not in robots or robot_i == robot_j:
        return None, range_m.size, "ranges_unknown_robot"
    if not (idx_i.size == idx_j.size == range_m.size):
        return None, range_m.size, "ranges_invalid"
    ok = (
        np.isfinite(range_m)
        & (range_m > 0.0)
        & (range_m <= max_range_m)
        & np.isfinite(sigma)
        & (sigma > 0.0)
        & (idx_i >= 0)
        & (idx_i < nodes_i.shape[0])
        & (idx_j >= 0)
        & (idx_j < nodes_j.shape[0])
    )
    if not (np.all(np.isfinite(nodes_i)) and np.all(np.isfinite(nodes_j))):
        return None, range_m.size, "ranges_invalid"
    dropped = int(range_m.size - np.count_nonzero(ok))
    if not np.any(ok):
        return None, dropped, "ranges_invalid"
    clean = PairRanges(
        robot_i, robot_j, nodes_i, nodes_j, idx_i[ok], idx_j[ok], range_m[ok], sigma[ok]
    )
    return clean, dropped, "ranges_invalid"


def _range_error_factory(ranges: PairRanges, huber_k: float | None):
    """The CustomFactor callback: residuals d(T_i_j) − r (whitened outside) and Jacobians."""
    nodes_i, nodes_j = ranges.nodes_i, ranges.nodes_j
    idx_i, idx_j = ranges.idx_i, ranges.idx_j
    measured = ranges.range_m
    sigma = np.asarray(ranges.sigma_m, dtype=float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac: list | None) -> FloatArray:
        ki, kj = this.keys()
        xi, xj = values.atPose2(ki), values.atPose2(kj)
        t = xi.between(xj)
        t_vec = np.array([t.x(), t.y(), t.theta()])
        predicted, d_dt = node_ranges_jacobian(t_vec, nodes_i, nodes_j, idx_i, idx_j)
        err = predicted - measured
        scale = None
        if huber_k is not None:
            z = np.abs(err) / sigma
            scale = np.sqrt(np.minimum(1.0, huber_k / np.maximum(z, 1e-12)))
            err = err * scale
        if jac is not None:
            # T_i_j · Exp(ξ_j − Ad(T_i_j^-1) ξ_i); (x, y, θ) of T moves by blkdiag(R, 1) ξ_T
            d_dxi_t = d_dt @ coordinate_jacobian(t_vec[2])
            inv = t.inverse()
            h_i = -d_dxi_t @ adjoint([inv.x(), inv.y(), inv.theta()])
            h_j = d_dxi_t
            if scale is not None:
                h_i = h_i * scale[:, None]
                h_j = h_j * scale[:, None]
            jac[0] = h_i
            jac[1] = h_j
        return err

    return error


class TightWindowEstimator(SlidingWindowEstimator):
    """Eq. 2 with range factors between node positions instead of Eq. 1 constraints.

    Same parameters as :class:`SlidingWindowEstimator`, plus ``constraint_factors``
    (whether Eq. 1 constraints passed to :meth:`update` also enter as factors; they always
    serve to initialize new chains) and ``range_robust`` (``"huber"`` or ``None``) with
    ``range_huber_k`` in standard deviations. ``correlated_fraction`` ρ and
    ``correlation_length_m`` L give the ranges of one pair and epoch the correlated error
    model of Eq. 1 (:class:`runtime.estimator.ranging.RangingOptions`): covariance
    σσᵀ ∘ ((1 − ρ)·I + ρ·K) instead of diag(σ²); ρ = 0 keeps them independent. Ranges
    beyond ``max_range_m`` are dropped (counted as ``ranges_invalid``), as Eq. 1 drops them.
    """

    def __init__(
        self,
        robot_ids: Iterable[str],
        window: int,
        *,
        constraint_factors: bool = False,
        range_robust: str | None = "huber",
        range_huber_k: float = 2.5,
        correlated_fraction: float = 0.0,
        correlation_length_m: float = 0.7,
        max_range_m: float = math.inf,
        **kwargs: Any,
    ) -> None:
        super().__init__(tuple(robot_ids), window, **kwargs)
        self.max_range_m = float(max_range_m)
        self.correlated_fraction = float(correlated_fraction)
        self.correlation_length_m = float(correlation_length_m)
        if range_robust not in (None, "huber"):
            raise ValueError(f"range_robust must be None or 'huber', got {range_robust!r}")
        self.use_constraint_factors = bool(constraint_factors)
        self.range_huber_k = float(range_huber_k) if range_robust == "huber" else None
        self._pending_ranges: list[PairRanges] = []

    def update(  # type: ignore[override]
        self,
        t_s: float,
        odometry: Mapping[str, Any],
        constraints: Iterable[Any] = (),
        ranges: Iterable[Any] = (),
    ) -> dict[tuple[str, str], RelativeEstimate]:
        """One epoch: odometry, optional Eq. 1 constraints (initialization), pair ranges.

        ``ranges`` holds :class:`PairRanges` items (or 8-tuples in that order). Returns
        T̂_i_j for every pair i < j, as :meth:`SlidingWindowEstimator.update`.
        """
        pending = []
        for item in ranges or ():
            clean, dropped, reason = valid_pair_ranges(item, self.robot_ids, self.max_range_m)
            if dropped:
                self._count(reason, dropped)
            if clean is not None:
                pending.append(clean)
        self._pending_ranges = pending
        try:
            return super().update(t_s, odometry, constraints)
        finally:
            self._pending_ranges = []

    def _range_noise(self, pr: PairRanges) -> gtsam.noiseModel.Base:
        """Diagonal σ, or the correlated error covariance of the pair's ranges."""
        sigma = np.asarray(pr.sigma_m, dtype=float)
        if self.correlated_fraction <= 0.0 or sigma.size < 2:
            return gtsam.noiseModel.Diagonal.Sigmas(sigma)
        a, b = pr.nodes_i[pr.idx_i, :2], pr.nodes_j[pr.idx_j, :2]
        dist2 = ((a[:, None] - a[None]) ** 2).sum(-1) + ((b[:, None] - b[None]) ** 2).sum(-1)
        rho = self.correlated_fraction
        corr = rho * np.exp(-dist2 / (2.0 * self.correlation_length_m**2))
        corr[np.diag_indices_from(corr)] = 1.0
        return gtsam.noiseModel.Gaussian.Covariance(corr * np.outer(sigma, sigma))

    def _add_extra_factors(self, graph: gtsam.NonlinearFactorGraph, t_s: float) -> None:
        for pr in self._pending_ranges:
            if pr.robot_i not in self._key or pr.robot_j not in self._key:
                self._count("ranges_unanchored", int(pr.range_m.size))
                continue
            noise = self._range_noise(pr)
            keys = [self._key[pr.robot_i], self._key[pr.robot_j]]
            graph.add(gtsam.CustomFactor(noise, keys, _range_error_factory(pr, self.range_huber_k)))
            self._count("range_factors")
            self._count("ranges_used", int(pr.range_m.size))
            self._last_constraint_t[pr.robot_i] = t_s
            self._last_constraint_t[pr.robot_j] = t_s
