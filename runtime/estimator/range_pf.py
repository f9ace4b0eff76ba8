"""Baseline [10] of the paper: the particle filter weighted directly by the UWB ranges.

Same robots, gauge, motion model (Eq. 4), resampling and output as
:class:`runtime.estimator.particles.RelativeParticleFilter`; only the update differs. For a
pair (i, j) with ranges r_m between nodes ``idx_i[m]`` of i and ``idx_j[m]`` of j, robot i's
particles are weighted by

    log w^(s) += −Σ_m ρ((r_m − d(x_i^(s)^-1 · x̂_j, C_i^k, C_j^l)) / σ_m)

with ``runtime.geometry.node_ranges`` on the particle stack (3-D node offsets), x̂_j the peer's
current mean, and ρ the Huber loss (robust against NLOS outliers; ``huber_k=None`` gives the
plain Gaussian ½z²). Symmetrically for robot j with x̂_i. The peer's position uncertainty is
added to σ_m² (its mean horizontal variance).

Initialization without a prior: a robot's particles are spread on a ring around an
initialized peer at the mean measured range (± its spread plus ``ring_sigma_m``), with uniform
bearing and heading; or, if the caller passes Eq. 1 constraints, from those.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from runtime.estimator.particles import RelativeParticleFilter
from runtime.estimator.tight_window import PairRanges, valid_pair_ranges
from runtime.estimator.window import RelativeEstimate
from runtime.geometry import between, compose, node_ranges

FloatArray = NDArray[np.float64]


class RangeParticleFilter(RelativeParticleFilter):
    """PF of reference [10]: Eq. 4 motion, weights from the UWB ranges (robust Gaussian).

    Extra parameters: ``huber_k`` (standard deviations, ``None`` = Gaussian), ``ring_sigma_m``
    (radial spread of the ring initialization), ``max_range_m`` (longer ranges are dropped).
    Everything else as the parent.
    """

    def __init__(
        self,
        robot_ids: Iterable[str],
        rng: np.random.Generator,
        *,
        huber_k: float | None = 3.0,
        ring_sigma_m: float = 0.3,
        max_range_m: float = math.inf,
        **kwargs: Any,
    ) -> None:
        super().__init__(tuple(robot_ids), rng, **kwargs)
        self.max_range_m = float(max_range_m)
        self.huber_k = None if huber_k is None else float(huber_k)
        self.ring_sigma_m = float(ring_sigma_m)

    def _ring_initialize(self, robot: str, peer: str, ranges: PairRanges) -> None:
        """Particles on a ring of the measured range around the peer, bearing/heading uniform:
        the ring is in the plane, so each range counts by its horizontal part (nodes at other
        heights: MURP's elevated robot has 1.25 m, which put the ring 0.25 m too wide at 3 m)."""
        centre = self._mean(peer)[0]
        dz = ranges.nodes_i[ranges.idx_i, 2] - ranges.nodes_j[ranges.idx_j, 2]
        horizontal = np.sqrt(np.maximum(np.square(ranges.range_m) - np.square(dz), 0.0))
        radius_m = float(np.mean(horizontal))
        spread_m = float(np.std(horizontal)) + self.ring_sigma_m
        n = self.n_particles
        radius = np.abs(radius_m + spread_m * self.rng.standard_normal(n))
        bearing = self.rng.uniform(-math.pi, math.pi, n)
        local = np.column_stack(
            [
                radius * np.cos(bearing),
                radius * np.sin(bearing),
                self.rng.uniform(-math.pi, math.pi, n),
            ]
        )
        row = self._index[robot]
        self._set_particles(row, compose(centre, local).T)
        self._logw[row] = 0.0
        self._init[row] = True
        self._count("ring_initializations")

    def update_ranges(self, ranges: Iterable[Any]) -> None:
        """Weight update from pair ranges, then resampling when the ESS is low."""
        good: list[PairRanges] = []
        for item in ranges or ():
            clean, dropped, reason = valid_pair_ranges(item, self.robot_ids, self.max_range_m)
            if dropped:
                self._count(reason, dropped)
            if clean is not None:
                good.append(clean)
        for pr in good:
            if self.initialized(pr.robot_i) and not self.initialized(pr.robot_j):
                self._ring_initialize(pr.robot_j, pr.robot_i, pr)
            elif self.initialized(pr.robot_j) and not self.initialized(pr.robot_i):
                self._ring_initialize(pr.robot_i, pr.robot_j, pr)
        means, covs = self._all_stats()
        for pr in good:
            i, j = self._index[pr.robot_i], self._index[pr.robot_j]
            if not (self._init[i] and self._init[j]):
                self._count("ranges_uninitialized")
                continue
            for row, peer in ((i, j), (j, i)):
                if row == self._ref:
                    continue
                parts = self._X[:, row].T  # (S, 3)
                # T_i_j per particle of i, or T_i_j = x̂_i^-1 · x_j^(s) for particles of j
                t_ij = between(parts, means[peer]) if row == i else between(means[peer], parts)
                predicted = node_ranges(t_ij, pr.nodes_i, pr.nodes_j, pr.idx_i, pr.idx_j)
                var = np.square(pr.sigma_m) + 0.5 * (covs[peer, 0, 0] + covs[peer, 1, 1])
                z = (pr.range_m - predicted) / np.sqrt(var)
                self._logw[row] -= _loss(z, self.huber_k).sum(axis=1)
        self._resample_where_needed()

    def step(  # type: ignore[override]
        self,
        t_s: float,
        odometry: Mapping[str, Any],
        ranges: Iterable[Any],
        initial: Any = None,
    ) -> dict[tuple[str, str], RelativeEstimate]:
        """One epoch: predict (Eq. 4), initialize from ``initial`` constraints if given (the
        frame moving to a robot they measure when they do not reach the reference, as the
        parent's update does), weigh by the ranges, resample, estimate. Never raises on bad
        input."""
        if self._advance(t_s, odometry):
            if initial is not None:
                self._first_fixes(initial)
            self.update_ranges(ranges)
            self._count("epochs")
        return self.estimates()


def _loss(z: FloatArray, huber_k: float | None) -> FloatArray:
    """Huber ρ(z) (or ½z² when ``huber_k`` is None), elementwise."""
    if huber_k is None:
        return 0.5 * z * z
    a = np.abs(z)
    return np.where(a <= huber_k, 0.5 * z * z, huber_k * a - 0.5 * huber_k * huber_k)
