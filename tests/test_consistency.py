import numpy as np
import pytest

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


def test_final_stage_is_consistent_on_a_calibrated_simulation():
    # 40 s of the paper's test case 2 with the calibrated range bias: the default final
    # stage's NEES lies within its 95 % bounds; the independent-error model of Eq. 1 is
    # overconfident by an order of magnitude on the same data.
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
    assert pf.consistent, pf
    assert nees(est, run.truth, "ranging").consistent
    plain = dataclasses.replace(
        opts, ranging=dataclasses.replace(opts.ranging, correlated_fraction=0.0)
    )
    pipe = Pipeline(run.robots, plain, seed=3, bias=bias)
    est = [e for epoch in run.epochs for e in pipe.process(epoch)]
    assert nees(est, run.truth, "ranging").mean > 3 * nees(est, run.truth, "ranging").upper_95
