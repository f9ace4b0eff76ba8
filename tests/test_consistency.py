import numpy as np
import pytest
from scipy.stats import chi2

from runtime.estimator.estimates import PairEstimate
from runtime.evaluation import TruthTrack
from runtime.experiments.consistency import nees


def _estimates(scale, rng):
    """Errors drawn from covariance P, reported with covariance scale·P."""
    p = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.01]])
    chol = np.linalg.cholesky(p)
    out = []
    for k in range(4000):
        t = 0.05 * k
        e = chol @ rng.standard_normal(3)
        out.append(
            PairEstimate(
                int(t * 1e9), "a", "b", "pf", 2 + e[0], 1 + e[1], e[2], tuple((scale * p).ravel())
            )
        )
    return out


def test_nees_of_a_consistent_estimator_is_three_and_flags_bad_covariances():
    t = np.linspace(0, 300, 3001)
    truth = {
        "a": TruthTrack(t, np.zeros((t.size, 3))),
        "b": TruthTrack(t, np.tile([2.0, 1.0, 0.0], (t.size, 1))),
    }
    rng = np.random.default_rng(0)
    good = nees(_estimates(1.0, rng), truth, "pf", skip_s=0.0, decorrelation_s=0.05)
    assert abs(good.mean - 3.0) < 0.2 and good.consistent
    over = nees(_estimates(0.25, rng), truth, "pf", skip_s=0.0, decorrelation_s=0.05)
    assert over.mean > 10 and not over.consistent  # overconfident: P four times too small


def test_correlation_time_follows_the_nodes_speed():
    # T = √(2π)·L/v epochs while both robots have odometry; 1 without; capped.
    from runtime.batching import OdometryIncrement
    from runtime.estimator.pipeline import Pipeline, PipelineOptions, RobotNodes

    square = np.array([[0.25, 0.25, 0.3], [-0.25, 0.25, 0.3], [-0.25, -0.25, 0.3]])
    robots = {"a": RobotNodes((0, 1, 2), square), "b": RobotNodes((5, 6, 7), square)}
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging",)))
    period, length = 0.02, pipe.options.ranging.correlation_length_m

    def inc(speed_mps, turn_rps=0.0):
        delta = np.array([speed_mps * period, 0.0, turn_rps * period])
        return OdometryIncrement(delta, None, False, period)

    moving = pipe._decorrelation(inc(0.2), inc(0.2), "a", "b")
    expected = np.sqrt(2 * np.pi) * length / np.hypot(0.2, 0.2) / period
    assert moving == pytest.approx(expected)  # 6.2 s: 310 epochs
    one_stands = pipe._decorrelation(inc(0.2), inc(0.0), "a", "b")
    assert one_stands == pytest.approx(expected * np.sqrt(2))
    turning = pipe._decorrelation(inc(0.0), inc(0.0, 1.0), "a", "b")
    radius = np.sqrt(np.mean(np.sum(square[:, :2] ** 2, axis=1)))
    assert turning == pytest.approx(np.sqrt(2 * np.pi) * length / radius / period)
    cap = pipe.options.ranging_correlation_max_s / period
    assert pipe._decorrelation(inc(0.0), inc(0.0), "a", "b") == pytest.approx(cap)
    assert pipe._decorrelation(None, inc(0.2), "a", "b") == 1.0
    fixed = Pipeline(robots, PipelineOptions(stages=("ranging",), ranging_correlation_s=4.0))
    assert fixed._decorrelation(inc(0.2), inc(0.0), "a", "b") == pytest.approx(4.0 / period)


def test_final_stage_covariance_is_near_consistent_on_a_calibrated_simulation():
    # 40 s of the paper's test case 2 with the calibrated range bias: Eq. 1's NEES lies within
    # its 95 % bounds and the final stage's within a factor 2 of them; the independent-error
    # model of Eq. 1 is overconfident by an order of magnitude on the same data. The strict
    # test of the final stage is the Monte Carlo over 120 s runs (`relpose experiment nees
    # --runs 5`, docs/results.md): one 40 s run is mostly start-up and one correlated stretch
    # (pf 7.1 / 2.4 / 4.0 / 4.1 with seeds 0-3, bounds about 2.0 … 4.1).
    import dataclasses

    from runtime.estimator.pipeline import Pipeline, PipelineOptions
    from runtime.experiments.tables import calibration_bias, record
    from sim.scenario import load_scenario

    scenario = load_scenario("paper_tc2").with_duration(40.0)
    run = record(scenario, 3)
    bias = calibration_bias(scenario, 3)
    opts = PipelineOptions(stages=("ranging", "window", "pf"))
    pipe = Pipeline(run.robots, opts, seed=3, bias=bias)
    est = [e for epoch in run.epochs for e in pipe.process(epoch)]
    pf = nees(est, run.truth, "pf")
    assert pf.lower_95 / 2 <= pf.mean <= 2 * pf.upper_95, pf
    assert nees(est, run.truth, "ranging").consistent
    plain = dataclasses.replace(
        opts, ranging=dataclasses.replace(opts.ranging, correlated_fraction=0.0)
    )
    pipe = Pipeline(run.robots, plain, seed=3, bias=bias)
    est = [e for epoch in run.epochs for e in pipe.process(epoch)]
    assert nees(est, run.truth, "ranging").mean > 3 * nees(est, run.truth, "ranging").upper_95


def _ar1_runs(scale, *, runs, epochs, pairs, corr_epochs, rng):
    """NEES series of M runs whose (x, y, θ) errors are AR(1) over epochs, each stationary
    N(0, P), reported with covariance scale·P (the NEES is then Σ z²/scale, z ~ AR(1) N(0, 1))."""
    from scipy.signal import lfilter

    from runtime.experiments.consistency import NeesSeries

    a = np.exp(-1.0 / corr_epochs)
    out = []
    for _ in range(runs):
        drive = rng.standard_normal((epochs, pairs, 3))
        drive[1:] *= np.sqrt(1 - a * a)  # z_k = a·z_(k-1) + √(1 − a²)·w_k, z_0 ~ N(0, 1)
        z = lfilter([1.0], [1.0, -a], drive, axis=0)
        values = np.sum(z * z, axis=2) / scale
        pair_names = tuple((f"r{p}", f"s{p}") for p in range(pairs))
        out.append(NeesSeries("pf", 0.02 * np.arange(epochs), pair_names, values))
    return out, (1 + a * a) / (1 - a * a)


def test_autocorrelation_time_and_pairs_of_ar1_errors():
    # NEES of AR(1) errors with coefficient a has ACF a^(2t): τ = (1 + a²) / (1 − a²).
    from runtime.experiments.consistency import correlation

    rng = np.random.default_rng(1)
    series, tau = _ar1_runs(1.0, runs=10, epochs=4000, pairs=3, corr_epochs=20, rng=rng)
    corr = correlation([s.values for s in series])
    assert corr.tau_epochs == pytest.approx(tau, rel=0.25)
    assert corr.effective_pairs == pytest.approx(3.0, rel=0.15)  # independent pairs
    # the same errors for all three pairs: one effective pair
    same = [s.values[:, :1].repeat(3, axis=1) for s in series]
    assert correlation(same).effective_pairs == pytest.approx(1.0, abs=1e-9)


def test_monte_carlo_bounds_hold_their_level_where_a_fixed_decorrelation_does_not():
    # 30 sets of 5 consistent runs with errors correlated over ~40 epochs: the effective-sample
    # bounds accept about 95 % of them; bounds counting every epoch as independent accept few.
    from runtime.experiments.consistency import monte_carlo_nees

    rng = np.random.default_rng(2)
    accepted = naive = 0
    trials = 30
    for _ in range(trials):
        series, _ = _ar1_runs(1.0, runs=5, epochs=3000, pairs=3, corr_epochs=40, rng=rng)
        mc = monte_carlo_nees(range(5), series, decorrelation_s=0.02)
        accepted += mc.consistent
        n_all = sum(r.fixed.n_independent for r in mc.runs)  # every epoch and pair
        lo, hi = chi2.ppf([0.025, 0.975], 3 * n_all) / n_all
        naive += lo <= mc.mean <= hi
    assert accepted >= 0.8 * trials
    assert naive <= 0.5 * trials


def test_monte_carlo_flags_wrong_covariances_and_reports_the_per_epoch_test():
    from runtime.experiments.consistency import chi2_mean_bounds, monte_carlo_nees

    rng = np.random.default_rng(3)
    good, _ = _ar1_runs(1.0, runs=5, epochs=3000, pairs=3, corr_epochs=40, rng=rng)
    mc = monte_carlo_nees([7, 8, 9, 10, 11], good)
    assert mc.consistent and mc.t_consistent
    assert [r.seed for r in mc.runs] == [7, 8, 9, 10, 11]
    assert mc.mean == pytest.approx(np.mean([r.mean for r in mc.runs]))
    assert (mc.lower_95, mc.upper_95) == pytest.approx(chi2_mean_bounds(mc.n_effective))
    assert mc.epoch_bounds == pytest.approx(chi2_mean_bounds(5))
    assert 0.9 <= mc.epoch_coverage <= 0.99  # Bar-Shalom's per-epoch test: 95 % expected
    for scale, side in ((0.7, "over"), (1.4, "under")):
        bad, _ = _ar1_runs(scale, runs=5, epochs=3000, pairs=3, corr_epochs=40, rng=rng)
        mc = monte_carlo_nees(range(5), bad)
        assert not mc.consistent, side
        assert (mc.mean > mc.upper_95) == (side == "over")
        assert mc.epoch_coverage < 0.9


def test_nees_cli_monte_carlo_over_seeds(tmp_path):
    # Real subprocesses: two seeds in two worker processes, JSON per run and pooled.
    import json
    import subprocess
    import sys

    from runtime.experiments.consistency import chi2_mean_bounds

    cmd = [sys.executable, "-m", "runtime.cli", "experiment", "nees", "--duration", "16"]
    cmd += ["--stages", "pf", "--seed", "4", "--runs", "2", "--jobs", "2", "--json"]
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=300)
    out = json.loads(done.stdout)
    assert out["seeds"] == [4, 5]
    (pf,) = out["stages"]
    assert pf["stage"] == "pf" and [r["seed"] for r in pf["runs"]] == [4, 5]
    assert pf["mean"] == pytest.approx(np.mean([r["mean"] for r in pf["runs"]]))
    assert [pf["lower_95"], pf["upper_95"]] == pytest.approx(chi2_mean_bounds(pf["n_effective"]))
    for r in pf["runs"]:
        assert r["fixed_decorrelation"]["n"] == r["n"] > 0
    bad = subprocess.run([*cmd[:-5], "--runs", "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--runs" in bad.stderr
