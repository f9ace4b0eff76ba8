"""Consistency of the estimators' covariances: normalized estimation error squared (NEES).

For an estimate T̂_i_j with covariance P and truth T_i_j, NEES ε = eᵀ P⁻¹ e with
e = (x̂ − x, ŷ − y, wrap(θ̂ − θ)). For a consistent 3-dof estimator ε follows χ²(3): its
mean is n = 3, and the mean of N independent samples has the two-sided 95 % bounds
χ²ₙₙ(0.025)/N … χ²ₙₙ(0.975)/N (Bar-Shalom, Li, Kirubarajan 2001, ch. 5.4.2).

Consecutive epochs are strongly correlated, so N is not the number of epochs. Two ways of
choosing it live here:

- :func:`nees`: N = span / ``decorrelation_s`` × pairs, an assumed decorrelation time (the
  historical per-run check, kept for comparison).
- :func:`monte_carlo_nees`: M independent simulation runs (seeds); N is the effective sample
  size N = K · s²_ε / (s²_ȳ · τ) of each run, summed over runs, where ȳ is the per-epoch mean
  over pairs, τ = 1 + 2 Σ ρ(t) its integrated autocorrelation time in epochs (:func:`tau_int`:
  ACF over the runs about their pooled mean, window chosen by Sokal's automatic windowing with
  c = 5: Sokal 1997, "Monte Carlo methods in statistical mechanics", §3), and s²_ε / s²_ȳ the
  effective number of independent pairs. Beside it, the per-epoch test of
  Bar-Shalom eq. 5.4.2-5 (the M-run average at each epoch against χ²(nM)/M, which needs no
  correlation model) and a Student-t interval of the M run means (which needs none either).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import correlate
from scipy.stats import chi2
from scipy.stats import t as student_t

from runtime.estimator.estimates import PairEstimate
from runtime.evaluation import TruthTrack
from runtime.geometry import between, wrap_angle

DOF = 3  # (x, y, θ)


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


@dataclass(frozen=True)
class NeesSeries:
    """NEES of one stage per epoch and pair: ``values[k, p]`` at ``times_s[k]`` for
    ``pairs[p]``; NaN where the pair has no estimate or a singular covariance."""

    stage: str
    times_s: np.ndarray
    pairs: tuple[tuple[str, str], ...]
    values: np.ndarray

    @property
    def n(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.values)))

    @property
    def span_s(self) -> float:
        return float(self.times_s[-1] - self.times_s[0]) if self.times_s.size else 0.0

    @property
    def epoch_s(self) -> float:
        """Median epoch period (s)."""
        return float(np.median(np.diff(self.times_s))) if self.times_s.size > 1 else float("nan")

    def complete(self) -> np.ndarray:
        """Rows (epochs) where every pair has a finite NEES."""
        return self.values[np.all(np.isfinite(self.values), axis=1)]


def chi2_mean_bounds(n_samples: float, dof: int = DOF) -> tuple[float, float]:
    """Two-sided 95 % bounds of the mean of ``n_samples`` independent χ²(dof) draws
    (Bar-Shalom et al. eq. 5.4.2-5: N·ε̄ ~ χ²(dof·N)); N may be fractional."""
    lo, hi = chi2.ppf([0.025, 0.975], dof * n_samples) / n_samples
    return float(lo), float(hi)


def nees_series(
    estimates: Sequence[PairEstimate],
    truth: dict[str, TruthTrack],
    stage: str,
    *,
    skip_s: float = 10.0,
) -> NeesSeries:
    """ε = eᵀP⁻¹e of each estimate of ``stage`` after ``skip_s`` of start-up, by epoch and pair."""
    sel = [e for e in estimates if e.stage == stage]
    if sel:
        t0 = min(e.t_s for e in sel)
        sel = [e for e in sel if e.t_s >= t0 + skip_s]
    pairs = tuple(sorted({(e.robot_i, e.robot_j) for e in sel}))
    times_ns = np.array(sorted({e.t_ns for e in sel}), dtype=np.int64)
    values = np.full((times_ns.size, len(pairs)), np.nan)
    if not sel:
        return NeesSeries(stage, times_ns * 1e-9, pairs, values)
    row = {t: k for k, t in enumerate(times_ns.tolist())}
    col = {p: k for k, p in enumerate(pairs)}
    by_robot: dict[str, list[int]] = {}
    for idx, e in enumerate(sel):
        by_robot.setdefault(e.robot_i, []).append(idx)
        by_robot.setdefault(e.robot_j, []).append(idx)
    t_s = np.array([e.t_s for e in sel])
    pose = {r: truth[r].pose_at(t_s) for r in by_robot}
    for idx, e in enumerate(sel):
        true = between(pose[e.robot_i][idx], pose[e.robot_j][idx])
        err = np.array([e.x_m - true[0], e.y_m - true[1], float(wrap_angle(e.theta_rad - true[2]))])
        cov = np.asarray(e.covariance, dtype=float).reshape(3, 3)
        if not (np.all(np.isfinite(err)) and np.all(np.isfinite(cov))):
            continue
        try:
            value = float(err @ np.linalg.solve(cov, err))
        except np.linalg.LinAlgError:
            continue
        values[row[e.t_ns], col[(e.robot_i, e.robot_j)]] = value
    return NeesSeries(stage, times_ns * 1e-9, pairs, values)


def nees(
    estimates: list[PairEstimate],
    truth: dict[str, TruthTrack],
    stage: str,
    *,
    skip_s: float = 10.0,
    decorrelation_s: float = 4.0,
) -> NeesResult:
    """Mean NEES of one stage's estimates (after ``skip_s`` of start-up) and its 95 % bounds,
    with N = span / ``decorrelation_s`` × pairs independent samples (an assumed time)."""
    return fixed_decorrelation(nees_series(estimates, truth, stage, skip_s=skip_s), decorrelation_s)


def fixed_decorrelation(series: NeesSeries, decorrelation_s: float = 4.0) -> NeesResult:
    """:func:`nees` on a computed series."""
    finite = series.values[np.isfinite(series.values)]
    if finite.size == 0:
        return NeesResult(series.stage, 0, 0, float("nan"), float("nan"), float("nan"))
    n_ind = max(1, int(series.span_s / decorrelation_s) * len(series.pairs))
    lo, hi = chi2_mean_bounds(n_ind)
    return NeesResult(series.stage, finite.size, n_ind, float(np.mean(finite)), lo, hi)


@dataclass(frozen=True)
class Correlation:
    """Correlation of NEES series: τ (epochs) of the per-epoch pair mean ȳ, and the effective
    number of independent pairs s²_ε / s²_ȳ (deviations of ε about each pair's mean over the
    runs, of ȳ about its mean over the runs, as in :func:`tau_int`), so that
    K · s²_ε / (s²_ȳ · τ) = var(ε) / var(time mean of a run)."""

    tau_epochs: float
    effective_pairs: float

    def n_effective(self, epochs: int) -> float:
        """Effective independent samples of ``epochs`` epochs: K · pairs_eff / τ."""
        return epochs * self.effective_pairs / self.tau_epochs


def tau_int(runs: Sequence[np.ndarray], window_c: float = 5.0) -> float:
    """Integrated autocorrelation time τ = 1 + 2 Σ_{t=1..W} ρ(t) (epochs) of independent runs
    of one stationary series (Sokal 1997, eq. 3.19 and the automatic window: the smallest W
    with W ≥ c·τ(W)). The autocovariance is averaged over the runs, each about the runs'
    pooled mean (they share one expectation under the hypothesis tested), which avoids the
    downward bias of centring a short run on its own mean and keeps the between-run spread."""
    k_min = min(r.size for r in runs)
    if k_min < 2:
        raise ValueError(f"NEES series too short for an autocorrelation time ({k_min} epochs)")
    pooled = float(np.mean(np.concatenate(runs)))
    acov = np.zeros(k_min)
    for r in runs:
        d = np.asarray(r, dtype=float) - pooled
        acov += correlate(d, d, mode="full", method="fft")[d.size - 1 : d.size - 1 + k_min] / d.size
    if acov[0] <= 0:
        return 1.0
    taus = 2.0 * np.cumsum(acov / acov[0]) - 1.0
    short = np.arange(k_min) < window_c * taus
    window = int(np.argmin(short)) if not short.all() else k_min - 1
    return float(max(taus[window], 1.0))


def correlation(runs: Sequence[np.ndarray]) -> Correlation:
    """τ (:func:`tau_int` of the pair means) and effective pairs of the (K_i, P) complete
    NEES arrays of independent runs."""
    tau = tau_int([r.mean(axis=1) for r in runs])
    pair_means = np.concatenate(runs).mean(axis=0)
    dev_eps = np.concatenate([(r - pair_means).ravel() for r in runs])
    dev_y = np.concatenate([r.mean(axis=1) for r in runs]) - pair_means.mean()
    var_y = float(np.mean(dev_y**2))
    pairs = float(np.mean(dev_eps**2) / var_y) if var_y > 0 else float(runs[0].shape[1])
    return Correlation(tau, pairs)


@dataclass(frozen=True)
class RunNees:
    """One run's mean NEES with bounds from its own effective sample size."""

    seed: int
    stage: str
    n: int
    epochs: int
    mean: float
    tau_s: float
    effective_pairs: float
    n_effective: float
    lower_95: float
    upper_95: float
    fixed: NeesResult

    @property
    def consistent(self) -> bool:
        return self.lower_95 <= self.mean <= self.upper_95

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "stage": self.stage,
            "n": self.n,
            "epochs": self.epochs,
            "mean": self.mean,
            "tau_s": self.tau_s,
            "effective_pairs": self.effective_pairs,
            "n_effective": self.n_effective,
            "lower_95": self.lower_95,
            "upper_95": self.upper_95,
            "consistent": self.consistent,
            "fixed_decorrelation": self.fixed.__dict__ | {"consistent": self.fixed.consistent},
        }


def run_nees(seed: int, series: NeesSeries, decorrelation_s: float = 4.0) -> RunNees:
    """A single run's mean NEES; its N from the run's own τ and effective pairs."""
    fixed = fixed_decorrelation(series, decorrelation_s)
    rows = series.complete()
    if rows.shape[0] < 2:
        nan = float("nan")
        k = rows.shape[0]
        return RunNees(seed, series.stage, fixed.n, k, nan, nan, nan, nan, nan, nan, fixed)
    corr = correlation([rows])
    n_eff = corr.n_effective(rows.shape[0])
    lo, hi = chi2_mean_bounds(n_eff)
    return RunNees(
        seed,
        series.stage,
        fixed.n,
        rows.shape[0],
        float(rows.mean()),
        corr.tau_epochs * series.epoch_s,
        corr.effective_pairs,
        n_eff,
        lo,
        hi,
        fixed,
    )


@dataclass(frozen=True)
class MonteCarloNees:
    """Average NEES over M independent runs and their epochs (ANEES) with derived bounds.

    ``mean`` is the mean of the run means; ``lower_95 … upper_95`` are χ²(nN)/N with
    N = Σ_runs K_i · pairs_eff / τ (τ and pairs_eff pooled over the runs).
    ``t_interval`` is the Student-t 95 % interval of E[ε] from the spread of the M run means;
    ``spread_ratio`` the observed variance of the run means over the 2n/N_i predicted.
    ``epoch_coverage`` is the fraction of (epoch, pair) whose M-run average lies within
    ``epoch_bounds`` = χ²(nM)/M (0.95 expected when consistent; Bar-Shalom eq. 5.4.2-5, the
    runs aligned by epoch index after the start-up skip, cut to the shortest).
    """

    stage: str
    runs: tuple[RunNees, ...]
    mean: float
    tau_s: float
    effective_pairs: float
    n_effective: float
    lower_95: float
    upper_95: float
    t_interval: tuple[float, float]
    spread_ratio: float
    epoch_coverage: float
    epoch_bounds: tuple[float, float]

    @property
    def consistent(self) -> bool:
        return self.lower_95 <= self.mean <= self.upper_95

    @property
    def t_consistent(self) -> bool:
        return self.t_interval[0] <= DOF <= self.t_interval[1]

    def to_json(self) -> dict[str, Any]:
        return {
            "stage": self.stage,
            "runs": [r.to_json() for r in self.runs],
            "mean": self.mean,
            "tau_s": self.tau_s,
            "effective_pairs": self.effective_pairs,
            "n_effective": self.n_effective,
            "lower_95": self.lower_95,
            "upper_95": self.upper_95,
            "consistent": self.consistent,
            "t_interval": list(self.t_interval),
            "t_consistent": self.t_consistent,
            "spread_ratio": self.spread_ratio,
            "epoch_coverage": self.epoch_coverage,
            "epoch_bounds": list(self.epoch_bounds),
        }


def monte_carlo_nees(
    seeds: Sequence[int], series: Sequence[NeesSeries], decorrelation_s: float = 4.0
) -> MonteCarloNees:
    """ANEES of one stage over independent runs (one series per seed), Bar-Shalom ch. 5.4.2,
    with the runs' time correlation handled by their effective sample size (module docstring)."""
    if not series or len(seeds) != len(series):
        raise ValueError("monte_carlo_nees: one series per seed, at least one")
    stage = series[0].stage
    per_run = tuple(run_nees(s, x, decorrelation_s) for s, x in zip(seeds, series, strict=True))
    rows = [x.complete() for x in series]
    if any(r.shape[0] < 2 for r in rows):
        short = [s for s, r in zip(seeds, rows, strict=True) if r.shape[0] < 2]
        raise ValueError(f"stage {stage}: too few complete epochs in the runs of seeds {short}")
    corr = correlation(rows)
    n_runs = np.array([corr.n_effective(r.shape[0]) for r in rows])
    means = np.array([r.mean() for r in rows])
    n_total = float(n_runs.sum())
    lo, hi = chi2_mean_bounds(n_total)
    m = len(rows)
    if m > 1:
        half = student_t.ppf(0.975, m - 1) * means.std(ddof=1) / np.sqrt(m)
        t_int = (float(means.mean() - half), float(means.mean() + half))
        spread = float(means.var(ddof=1) / np.mean(2 * DOF / n_runs))
    else:
        t_int, spread = (float("nan"), float("nan")), float("nan")
    k_min = min(r.shape[0] for r in rows)
    avg = np.mean([r[:k_min] for r in rows], axis=0)
    e_lo, e_hi = chi2_mean_bounds(m)
    coverage = float(np.mean((avg >= e_lo) & (avg <= e_hi)))
    epoch_s = float(np.median([x.epoch_s for x in series]))
    return MonteCarloNees(
        stage,
        per_run,
        float(means.mean()),
        corr.tau_epochs * epoch_s,
        corr.effective_pairs,
        n_total,
        lo,
        hi,
        t_int,
        spread,
        coverage,
        (e_lo, e_hi),
    )


def simulate_nees_series(
    scenario_name: str,
    seed: int,
    *,
    duration_s: float | None = None,
    calibrated: bool = False,
    stages: tuple[str, ...] = ("ranging", "window", "pf"),
    skip_s: float = 10.0,
) -> dict[str, NeesSeries]:
    """Simulate a preset with ``seed`` (and its calibrated range bias), run the default
    pipeline through ``stages`` and return each stage's NEES series (picklable, for workers)."""
    from runtime.estimator.pipeline import Pipeline
    from runtime.experiments.tables import calibration_bias, pipeline_options, record
    from sim.scenario import load_scenario

    scenario = load_scenario(scenario_name)
    if duration_s is not None:
        scenario = scenario.with_duration(duration_s)
    run = record(scenario, seed)
    bias = calibration_bias(scenario, seed) if calibrated else None
    pipe = Pipeline(run.robots, pipeline_options(stages=stages), seed=seed, bias=bias)
    estimates = [e for epoch in run.epochs for e in pipe.process(epoch)]
    return {s: nees_series(estimates, run.truth, s, skip_s=skip_s) for s in stages}
