"""Bad input at the pipeline's entry: odometry glitches, malformed increments, time that does
not advance, ranges beyond the maximum. Each is counted, flagged where it touches an output,
and leaves the later epochs as good as without it."""

import math
from dataclasses import replace

import numpy as np
import pytest

from runtime.estimator.pipeline import Pipeline, PipelineOptions
from runtime.geometry import between
from tests.test_pipeline import make_epochs, static_and_circling

ALL = ("ranging", "window", "tight", "pf", "range_pf", "odometry")
FUSED = ("window", "tight", "pf", "range_pf", "odometry")
K = 30  # the epoch that carries the bad item
# What every stage tracks to on this case (tests/test_pipeline.py), m
LIMITS = {"odometry": 0.5, "ranging": 0.3, "window": 0.2, "tight": 0.3, "range_pf": 0.5, "pf": 0.4}


@pytest.fixture(scope="module")
def case():
    return static_and_circling(100)


def run(robots, epochs, **options):
    pipe = Pipeline(robots, PipelineOptions(stages=ALL, particles=200, **options), seed=3)
    return pipe, [pipe.process(ep) for ep in epochs]


def final_errors(outs, paths, last=20):
    """Mean position error of every stage over the last ``last`` epochs (epoch k at
    (k + 1) · 0.1 s, as make_epochs stamps them)."""
    errors: dict[str, list[float]] = {}
    for out in outs[-last:]:
        for e in out:
            k = round(e.t_ns / 1e8) - 1
            true = between(paths["a"][k], paths["b"][k])
            errors.setdefault(e.stage, []).append(math.hypot(e.x_m - true[0], e.y_m - true[1]))
    return {stage: float(np.mean(v)) for stage, v in errors.items()}


def with_odometry(epochs, k, **changes):
    """The epochs with robot b's increment at epoch k changed."""
    out = list(epochs)
    odometry = dict(out[k].odometry)
    odometry["b"] = replace(odometry["b"], **changes)
    out[k] = replace(out[k], odometry=odometry)
    return out


def all_finite(outs):
    return all(
        all(map(math.isfinite, (e.x_m, e.y_m, e.theta_rad, *e.covariance)))
        for out in outs
        for e in out
    )


def assert_tracking(outs, paths, stages=ALL):
    errors = final_errors(outs, paths)
    assert set(errors) == set(ALL)
    assert all(errors[s] < LIMITS[s] for s in stages), errors


@pytest.mark.parametrize("jump_m", [1e3, 1e6])
def test_an_odometry_jump_is_rejected_flagged_and_forgotten(case, jump_m):
    robots, paths, epochs = case
    bad = with_odometry(epochs, K, delta=np.array([jump_m, 0.0, 0.0]))
    pipe, outs = run(robots, bad)
    assert pipe.counters["odometry_implausible"] == 1
    flagged = {e.stage for e in outs[K] if "odometry_rejected" in e.quality}
    assert flagged == set(FUSED)
    assert not any("odometry_rejected" in e.quality for e in outs[K + 1])
    assert pipe.counters["odometry_restarts"] == 1  # the dead reckoning restarts at its fix
    assert pipe.diagnostics().get("window.solver_failures", 0) == 0
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_a_fast_but_plausible_increment_is_kept(case):
    robots, _, epochs = case
    bad = with_odometry(epochs, K, delta=np.array([1.9, 0.0, 0.0]))  # 19 m/s over 0.1 s
    pipe, outs = run(robots, bad)
    assert pipe.counters["odometry_implausible"] == 0
    assert not any("odometry_rejected" in e.quality for e in outs[K])
    strict, _ = run(robots, bad, odometry_max_speed=(5.0, 20.0))
    assert strict.counters["odometry_implausible"] == 1


@pytest.mark.parametrize(
    "changes",
    [
        {"delta": np.array([np.nan, 0.0, 0.0])},
        {"covariance": np.full((3, 3), np.inf)},
        {"covariance": -np.eye(3)},
        {"duration_s": math.nan},
    ],
    ids=["nan-delta", "inf-covariance", "negative-covariance", "nan-duration"],
)
def test_a_malformed_increment_is_rejected_and_no_stage_goes_non_finite(case, changes):
    robots, paths, epochs = case
    pipe, outs = run(robots, with_odometry(epochs, K, **changes))
    assert pipe.counters["odometry_invalid"] == 1
    assert {e.stage for e in outs[K] if "odometry_rejected" in e.quality} == set(FUSED)
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_an_increment_with_an_absurd_covariance_is_rejected_as_implausible(case):
    """A positive definite but absurd covariance (σ of 1e153 m) says less than the speed bound:
    rejected and flagged, instead of throwing the window's solver and the particles (drawn
    from it) off by 1e151 m (found in review)."""
    robots, paths, epochs = case
    pipe, outs = run(robots, with_odometry(epochs, K, covariance=np.diag([1e306, 0.1, 0.1])))
    assert pipe.counters["odometry_implausible"] == 1
    assert {e.stage for e in outs[K] if "odometry_rejected" in e.quality} == set(FUSED)
    assert pipe.diagnostics().get("window.solver_failures", 0) == 0
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_an_epoch_that_does_not_advance_time_is_counted_and_skipped(case):
    robots, paths, epochs = case
    bad = list(epochs)
    bad[K] = replace(bad[K], t_ns=bad[K - 1].t_ns)  # a repeat of the previous time
    bad.insert(K + 1, replace(bad[K - 5], index=-1))  # and one from the past
    pipe, outs = run(robots, bad)
    assert outs[K] == [] and outs[K + 1] == []
    assert pipe.counters["epochs_time_not_advancing"] == 2
    assert pipe.counters["epochs"] == len(bad) - 2
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_a_range_beyond_the_maximum_reaches_no_stage(case):
    robots, _, epochs = case
    bad = list(epochs)
    batch = bad[K].ranges[("a", "b")]
    huge = batch.range_m.copy()
    huge[0] = 1e6
    bad[K] = replace(bad[K], ranges={("a", "b"): replace(batch, range_m=huge)})
    pipe, outs = run(robots, bad)
    diag = pipe.diagnostics()
    assert diag["ranging_invalid_ranges_dropped"] == 1
    assert diag["tight.ranges_invalid"] == 1 and diag["range_pf.ranges_invalid"] == 1
    _, clean_outs = run(robots, epochs)
    tight = [e for e in outs[-1] if e.stage == "tight"]
    tight_clean = [e for e in clean_outs[-1] if e.stage == "tight"]
    assert tight[0].x_m == pytest.approx(tight_clean[0].x_m, abs=0.01)
    assert tight[0].y_m == pytest.approx(tight_clean[0].y_m, abs=0.01)


def test_odometry_max_speed_must_be_positive():
    with pytest.raises(ValueError, match=r"estimator: odometry_max_speed: must be > 0"):
        PipelineOptions.from_mapping({"odometry_max_speed": [0.0, 1.0]})
    with pytest.raises(ValueError, match=r"estimator\.odometry_max_speed: 2 finite"):
        PipelineOptions.from_mapping({"odometry_max_speed": [1.0]})


def carried_away(case, metres=3.0):
    """Robot b carried ``metres`` along x at epoch K while its odometry says nothing."""
    robots, paths, _ = case
    moved = {"a": paths["a"], "b": paths["b"].copy()}
    moved["b"][K:, 0] += metres
    epochs = make_epochs(robots, moved, np.random.default_rng(8))
    odometry = dict(epochs[K].odometry)
    odometry["b"] = None
    epochs[K] = replace(epochs[K], odometry=odometry)
    return robots, moved, epochs


def test_a_robot_carried_away_is_found_again(case):
    # Every Eq. 1 fix then says b is 3 m from where the window holds it; the window's robust
    # loss would take each for an outlier (3.5 m off 70 epochs later). After 3 epochs of
    # disagreement the window restarts b's chain at its fix and the filters follow.
    robots, moved, epochs = carried_away(case)
    pipe, outs = run(robots, epochs)
    assert pipe.counters["window_lost_resets"] == 1
    flagged = {
        (k, e.stage) for k, out in enumerate(outs) for e in out if "reinitialized" in e.quality
    }
    k_reset = min(k for k, _ in flagged)
    assert K < k_reset <= K + 4 and {(k_reset, "window"), (k_reset, "pf")} <= flagged
    assert_tracking(outs, moved, FUSED)  # (Eq. 1 is not concerned)
    true = between(moved["a"][K + 10], moved["b"][K + 10])
    window = next(e for e in outs[K + 10] if e.stage == "window")
    assert math.hypot(window.x_m - true[0], window.y_m - true[1]) < 0.5


def test_a_small_displacement_is_left_to_the_window(case):
    # 0.3 m: within what Eq. 1 and the window's covariance allow, no restart
    robots, _, epochs = carried_away(case, metres=0.3)
    pipe, outs = run(robots, epochs)
    assert pipe.counters["window_lost_resets"] == 0
    assert not any("reinitialized" in e.quality for out in outs for e in out if e.stage == "window")
