"""Consistency of the estimators' covariances: normalized estimation error squared (NEES).

For an estimate T̂_i_j with covariance P and truth T_i_j, NEES = eᵀ P⁻¹ e with
e = (x̂ − x, ŷ − y, wrap(θ̂ − θ)). For a consistent 3-dof estimator NEES follows χ²(3): its
mean is 3, and the mean over N independent epochs lies within the two-sided 95 % bounds
χ²₃ₙ(0.025)/N … χ²₃ₙ(0.975)/N. Consecutive epochs are strongly correlated, so N is taken as
the number of epochs one ``decorrelation_s`` apart (documented in docs/results.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from runtime.estimator.estimates import PairEstimate
from runtime.evaluation import TruthTrack
from runtime.geometry import between, wrap_angle


@dataclass(frozen=True)
class NeesResult:
    stage: str
    n: int
    n_independent: int
    mean: float
    lower_95: float
    upper_95: float

    @property
    def consistent(self) -> bool:
        return self.lower_95 <= self.mean <= self.upper_95


def nees(
    estimates: list[PairEstimate],
    truth: dict[str, TruthTrack],
    stage: str,
    *,
    skip_s: float = 10.0,
    decorrelation_s: float = 4.0,
) -> NeesResult:
    """Mean NEES of one stage's estimates (after ``skip_s`` of start-up) and its 95 % bounds."""
    sel = [e for e in estimates if e.stage == stage]
    if not sel:
        return NeesResult(stage, 0, 0, float("nan"), float("nan"), float("nan"))
    t0 = min(e.t_s for e in sel)
    sel = [e for e in sel if e.t_s >= t0 + skip_s]
    values = []
    for e in sel:
        ti, tj = truth[e.robot_i].pose_at([e.t_s])[0], truth[e.robot_j].pose_at([e.t_s])[0]
        true = between(ti, tj)
        err = np.array([e.x_m - true[0], e.y_m - true[1], float(wrap_angle(e.theta_rad - true[2]))])
        cov = np.asarray(e.covariance, dtype=float).reshape(3, 3)
        if not (np.all(np.isfinite(err)) and np.all(np.isfinite(cov))):
            continue
        try:
            values.append(float(err @ np.linalg.solve(cov, err)))
        except np.linalg.LinAlgError:
            continue
    if not values:
        return NeesResult(stage, 0, 0, float("nan"), float("nan"), float("nan"))
    span_s = max(e.t_s for e in sel) - min(e.t_s for e in sel)
    pairs = len({(e.robot_i, e.robot_j) for e in sel})
    n_ind = max(1, int(span_s / decorrelation_s) * pairs)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n_ind) / n_ind
    return NeesResult(stage, len(values), n_ind, float(np.mean(values)), float(lo), float(hi))
