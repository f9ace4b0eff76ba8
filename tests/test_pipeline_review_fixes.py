"""Pipeline orchestration: defects a review of pipeline.py, tight_window.py and range_pf.py
found, each pinned."""

from __future__ import annotations

from dataclasses import replace

import pytest

from runtime.estimator.pipeline import Pipeline, PipelineOptions
from tests.test_pipeline import static_and_circling

K = 30  # the epoch that carries the item under test


@pytest.fixture(scope="module")
def case():
    return static_and_circling(40)


def test_a_chain_restarted_in_the_tight_window_says_reinitialized(case):
    # A discontinuity in b's odometry: both windows restart b's chain at its next fix; the
    # window's estimates said so, the tightly-coupled window's did not.
    robots, _, epochs = case
    bad = list(epochs)
    odometry = dict(bad[K].odometry)
    odometry["b"] = replace(odometry["b"], discontinuity=True)
    bad[K] = replace(bad[K], odometry=odometry)
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window", "tight")), seed=3)
    outs = [pipe.process(ep) for ep in bad]
    assert pipe.diagnostics()["tight.chains_restarted"] == 1
    for stage in ("window", "tight"):
        flagged = [
            k for k, out in enumerate(outs) for e in out
            if e.stage == stage and "reinitialized" in e.quality
        ]  # fmt: skip
        assert flagged == [K], stage


ALL = ("ranging", "window", "tight", "pf", "range_pf", "odometry")


def _with_b_increment(epochs, change):
    """The epochs with robot b's increments from epoch K on changed by ``change``."""
    out = list(epochs)
    for k in range(K, len(out)):
        odometry = dict(out[k].odometry)
        odometry["b"] = change(odometry["b"])
        out[k] = replace(out[k], odometry=odometry)
    return out


def _run(robots, epochs):
    pipe = Pipeline(robots, PipelineOptions(stages=ALL, particles=100), seed=3)
    return pipe, [pipe.process(ep) for ep in epochs]


@pytest.mark.parametrize(
    "change",
    [
        lambda u: replace(u, covariance=u.covariance.ravel()),
        lambda u: replace(u, covariance=u.covariance.tolist()),
        lambda u: replace(u, delta=u.delta.reshape(1, 3)),
        lambda u: replace(u, delta=u.delta.reshape(3, 1)),
    ],
    ids=["flat-covariance", "list-covariance", "row-motion", "column-motion"],
)
def test_an_increment_the_checks_accept_reaches_every_stage_in_the_shapes_it_reads(case, change):
    # The entry checks reshape (a flat 9-element covariance is a valid 3×3 one), but the
    # increment went on as it came: the lost gate's J·Q·Jᵀ and the decorrelation's
    # unpacking of the motion raised out of the pipeline.
    robots, _, epochs = case
    pipe, outs = _run(robots, _with_b_increment(epochs, change))
    assert "odometry_invalid" not in pipe.counters
    assert outs == _run(robots, epochs)[1]


@pytest.mark.parametrize(
    "changes",
    [{"delta": None}, {"delta": "x"}, {"duration_s": None}, {"covariance": [[1.0]]}],
    ids=["no-motion", "bad-motion", "no-duration", "bad-covariance"],
)
def test_a_discontinuity_whose_motion_is_unusable_restarts_the_chains(case, changes):
    # No check reads a discontinuity's motion (no chain uses it), but the decorrelation did:
    # a caller's OdometryIncrement(None, None, True, 0.0) raised out of the pipeline.
    robots, _, epochs = case
    bad = _with_b_increment(epochs[: K + 1], lambda u: replace(u, discontinuity=True, **changes))
    pipe, outs = _run(robots, bad)
    assert pipe.diagnostics()["window.chains_restarted"] == 1
    assert "odometry_invalid" not in pipe.counters
    restarted = {e.stage for e in outs[K] if "reinitialized" in e.quality}
    assert restarted == {"window", "tight", "odometry"}


def test_dead_reckoning_says_reinitialized_only_when_its_chain_restarts():
    # b carried 3 m at K while its increment is missing: the dead reckoning restarts at K,
    # the window loses b 3 epochs later and restarts it. The dead-reckoned chain from K goes
    # on (the gate judged T̂, not the odometry), but its estimates said reinitialized too.
    from tests.test_pipeline_bad_input import carried_away

    robots, _, epochs = carried_away(static_and_circling(50))
    pipe, outs = _run(robots, epochs)
    assert pipe.counters["window_lost_resets"] == 1
    assert pipe.counters["odometry_restarts"] == 1
    flagged = {
        (k, e.stage) for k, out in enumerate(outs) for e in out if "reinitialized" in e.quality
    }
    k_lost = min(k for k, stage in flagged if stage == "window")
    assert k_lost > K
    assert [k for k, stage in sorted(flagged) if stage == "odometry"] == [K]


def test_the_range_pf_follows_robots_ranging_only_each_other_while_the_reference_is_away():
    # b and c range each other, a (the reference) never: the PF moves its frame to b
    # (reference_moves), but the range-weighted PF's own step never did, and had no estimate.
    import math

    import numpy as np

    from runtime.geometry import between
    from tests.test_fusion_review_fixes import three_standing

    n = 60
    robots, paths, epochs = three_standing(n)
    epochs = [replace(e, ranges={("b", "c"): e.ranges[("b", "c")]}) for e in epochs]
    options = PipelineOptions(stages=("ranging", "range_pf"), particles=200)
    pipe = Pipeline(robots, options, seed=0)
    outs = [pipe.process(e) for e in epochs]
    assert pipe.diagnostics()["range_pf.reference_moves"] == 1
    estimates = [e for out in outs[-20:] for e in out if e.stage == "range_pf"]
    assert len(estimates) == 20 and {(e.robot_i, e.robot_j) for e in estimates} == {("b", "c")}
    true = between(paths["b"][0], paths["c"][0])
    errors = [math.hypot(e.x_m - true[0], e.y_m - true[1]) for e in estimates]
    assert np.mean(errors) < 0.3, errors
