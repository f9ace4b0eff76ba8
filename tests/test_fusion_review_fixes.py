"""Window, particle filter, dead reckoning and quality flags: defects a review found (stop
25), each pinned."""

from __future__ import annotations

import logging
import math
from dataclasses import replace

import numpy as np
import pytest

from runtime.batching import OdometryIncrement
from runtime.estimator.particles import RelativeParticleFilter
from runtime.estimator.pipeline import Pipeline, PipelineOptions, _carried
from runtime.estimator.window import Constraint, RelativeEstimate
from runtime.geometry import between, compose, inverse, wrap_angle
from tests.test_pipeline import make_epochs, robot, static_and_circling


def three_standing(n: int):
    """Robots a (the reference, at the origin), b and c standing 3 m from it and 4.2 m
    apart: robots, paths and n epochs of every pair's ranges and odometry."""
    robots = {"a": robot(0), "b": robot(10), "c": robot(20)}
    paths = {
        "a": np.zeros((n, 3)),
        "b": np.tile([3.0, 0.0, 0.5], (n, 1)),
        "c": np.tile([0.0, 3.0, -0.5], (n, 1)),
    }
    return robots, paths, make_epochs(robots, paths, np.random.default_rng(0))


def _far_apart(distance_m: float, n: int = 300):
    """Two standing robots ``distance_m`` apart at 50 Hz, odometry from the start and the
    ranges from 1 s on (b's node powers up later), odometry without a driver covariance."""
    robots = {"a": robot(0), "b": robot(10)}
    paths = {"a": np.zeros((n, 3)), "b": np.tile([distance_m, 0.0, 1.0], (n, 1))}
    epochs = make_epochs(robots, paths, np.random.default_rng(0))
    return robots, [
        replace(
            e,
            t_ns=(k + 1) * 20_000_000,
            ranges=e.ranges if k >= 50 else {},
            odometry={
                r: None if u is None else replace(u, covariance=None, duration_s=0.02)
                for r, u in e.odometry.items()
            },
        )
        for k, e in enumerate(epochs)
    ]


@pytest.mark.parametrize("distance_m", [25.0, 50.0])
def test_a_robot_joining_far_away_does_not_restart_the_window_every_other_epoch(distance_m):
    # Its linking constraint, inflated by the decorrelation (σ of metres), beside millimetres
    # of odometry: Cholesky found the next epoch indeterminate, the window restarted, the
    # robot joined the same way again, and half the epochs had no window estimate, unflagged.
    robots, epochs = _far_apart(distance_m)
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window")), seed=0)
    logging.disable(logging.WARNING)
    try:
        outs = [pipe.process(e) for e in epochs]
    finally:
        logging.disable(logging.NOTSET)
    window = [[e for e in out if e.stage == "window"] for out in outs[50:]]
    diagnostics = pipe.diagnostics()
    assert diagnostics.get("window.solver_failures", 0) <= 1
    assert sum(1 for w in window if w) >= len(window) - 1
    if diagnostics.get("window.solver_failures", 0):  # the restarted chains say so
        assert diagnostics["window.factorization_qr_fallbacks"] == 1
        after = next(k for k in range(1, len(window)) if window[k] and not window[k - 1])
        assert all("reinitialized" in e.quality for e in window[after])
        assert not any("reinitialized" in e.quality for w in window[after + 1 :] for e in w)


def test_robots_back_ranging_only_each_other_rejoin_the_window():
    # b and c return after more than a minute and range only each other, while a stayed in
    # the graph on its odometry: their constraint linked to nothing in the graph, for good.
    n = 200
    robots, paths, epochs = three_standing(n)
    gap_ns = 70 * 10**9
    epochs = epochs[:30] + [
        replace(e, t_ns=e.t_ns + gap_ns, ranges={("b", "c"): e.ranges[("b", "c")]})
        for e in epochs[30:]
    ]
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window", "pf"), particles=100))
    outs = [pipe.process(e) for e in epochs]
    for out in outs[31:]:  # the PF's frame moves to b (a is reset with them, and away)
        assert {("window", "b", "c"), ("pf", "b", "c")} <= {
            (e.stage, e.robot_i, e.robot_j) for e in out
        }
    assert pipe.diagnostics()["pf.reference_moves"] == 1
    late = [e for out in outs[-20:] for e in out if e.stage in ("window", "pf")]
    rel = between(paths["b"][0], paths["c"][0])  # T_b_c
    assert all(np.hypot(e.x_m - rel[0], e.y_m - rel[1]) < 0.2 for e in late if e.robot_j == "c")
    assert pipe.diagnostics().get("window.constraints_unanchored", 0) <= 1


def test_dead_reckoning_starts_from_eq1s_own_covariance():
    # The first fix's covariance had kept the window's decorrelation inflation: the odometry
    # stage started with σ about 15 times Eq. 1's, and its NEES was 0.0007.
    robots, _, epochs = static_and_circling(60)
    epochs[0] = replace(epochs[0], odometry=dict(epochs[1].odometry))  # scale > 1 at once
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "odometry")), seed=0)
    first = pipe.process(epochs[0])
    ranging = next(e for e in first if e.stage == "ranging")
    odometry = next(e for e in first if e.stage == "odometry")
    np.testing.assert_allclose(odometry.covariance, ranging.covariance, rtol=1e-12)


def test_the_carried_pose_and_its_jacobians_match_compose_and_finite_differences():
    rng = np.random.default_rng(1)
    for _ in range(20):
        da, pose, db = rng.normal(size=3), 3.0 * rng.normal(size=3), rng.normal(size=3)

        def f(x, t, y):
            return compose(compose(inverse(x), t), y)

        base = f(da, pose, db)
        carried, jacobians = _carried(da, pose, db)
        np.testing.assert_allclose([*carried[:2], wrap_angle(carried[2])], base, atol=1e-12)
        for which, jac in enumerate(jacobians):
            num = np.empty((3, 3))
            for k in range(3):
                args = [da.copy(), pose.copy(), db.copy()]
                args[which][k] += 1e-7
                diff = f(*args) - base
                diff[2] = wrap_angle(diff[2])
                num[:, k] = diff / 1e-7
            np.testing.assert_allclose(jac, num, atol=2e-6)


def _three_ranges_of_one_node_pair(epochs, first=40, last=50):
    """Epochs ``first`` to ``last`` with three ranges of one node pair only (Eq. 1 singular)."""
    out = list(epochs)
    for k in range(first, last):
        batch = out[k].ranges[("a", "b")]
        keep = np.flatnonzero((batch.node_a == batch.node_a[0]) & (batch.node_b == batch.node_b[0]))
        keep = np.resize(keep, 3)
        few = replace(
            batch,
            node_a=batch.node_a[keep],
            node_b=batch.node_b[keep],
            range_m=batch.range_m[keep],
            measured_by_a=batch.measured_by_a[keep],
            host_time_ns=batch.host_time_ns[keep],
        )
        out[k] = replace(out[k], ranges={("a", "b"): few})
    return out


def test_fused_estimates_say_no_ranging_when_eq1_gave_no_usable_fix():
    # A singular Eq. 1 (three ranges of one node pair) enters no stage, yet the fused
    # estimates had carried an empty quality, as if a fix had been fused.
    robots, _, epochs = static_and_circling(60)
    bad = _three_ranges_of_one_node_pair(epochs)
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window", "pf")), seed=0)
    outs = [pipe.process(e) for e in bad]
    for out in outs[40:50]:
        fused = [e for e in out if e.stage in ("window", "pf")]
        assert fused and all("no_ranging" in e.quality for e in fused)
    assert not any("no_ranging" in e.quality for e in outs[55] if e.stage == "window")


def _three_robot_pf():
    """A PF of robots A (the reference), B and C with covariance weights; a fix covariance."""
    pf = RelativeParticleFilter(
        ["A", "B", "C"],
        np.random.default_rng(0),
        particles=300,
        use_covariance=True,
        sigma_d_m=0.01,
        sigma_theta_rad=0.005,
    )
    return pf, np.diag([0.05**2, 0.05**2, 0.02**2])


def test_one_lost_robot_does_not_make_the_robots_measuring_it_lost():
    # B is carried 3 m away; C's measurement from the reference A still agrees with C, but
    # T_C_B did not (B's mean is what is wrong), and C was redrawn with B.
    pf, cov = _three_robot_pf()
    a, b, c = np.zeros(3), np.array([3.0, 0.0, 0.5]), np.array([0.0, 3.0, -0.5])

    def measurements(b):
        return [("A", "B", between(a, b), cov), ("A", "C", between(a, c), cov),
                ("B", "C", between(b, c), cov)]  # fmt: skip

    t = 0.0
    for _ in range(10):
        t += 0.1
        pf.step(t, {}, measurements(b))
    redrawn = []
    for _ in range(5):
        t += 0.1
        pf.step(t, {}, measurements(b + np.array([3.0, 0.0, 0.0])))
        redrawn += sorted(pf.reinitialized)
    assert redrawn == ["B"]


def test_roughening_measures_the_heading_spread_across_pi():
    # The range of wrapped headings of a cloud straddling ±π is about 2π: the jitter was 30
    # times what the cloud's real spread gives.
    spreads = {}
    for centre in (0.0, math.pi - 0.005):
        pf = RelativeParticleFilter(
            ["A", "B"], np.random.default_rng(1), particles=400, roughening=0.2
        )
        row = pf._index["B"]
        theta = wrap_angle(centre + 0.003 * np.random.default_rng(2).standard_normal(400))
        pf._set_particles(row, np.stack([np.zeros(400), np.zeros(400), theta]))
        pf._init[row] = True
        pf._resample(row, np.full(400, 1 / 400))
        after = pf.particles("B")[:, 2]
        spreads[centre] = float(np.std(wrap_angle(after - centre)))
    assert spreads[math.pi - 0.005] == pytest.approx(spreads[0.0], rel=0.3)


def test_a_lost_robot_ranged_by_one_peer_only_is_still_redrawn():
    # A(ref) - C - B, no A-B ranges; B carried 3 m: B's only direction has a peer (C) that
    # disagrees with B alone, so it counts (a first version of the rule above never redrew
    # B and redrew the innocent C over and over instead).
    pf, cov = _three_robot_pf()
    a, b, c = np.zeros(3), np.array([3.0, 0.0, 0.5]), np.array([0.0, 3.0, -0.5])

    def measurements(b):
        return [("A", "C", between(a, c), cov), ("B", "C", between(b, c), cov)]

    t = 0.0
    for _ in range(10):
        t += 0.1
        pf.step(t, {}, measurements(b))
    moved = b + np.array([3.0, 0.0, 0.0])
    redrawn = []
    for _ in range(12):
        t += 0.1
        out = pf.step(t, {}, measurements(moved))
        redrawn += sorted(pf.reinitialized)
    assert "B" in redrawn and redrawn.count("C") <= 1
    np.testing.assert_allclose(out[("B", "C")].pose_i_j[:2], between(moved, c)[:2], atol=0.1)


def test_a_lost_belief_is_redrawn_with_the_fixs_own_covariance():
    cov = np.diag([0.05**2, 0.05**2, 0.02**2])
    pf = RelativeParticleFilter(
        ["A", "B"],
        np.random.default_rng(0),
        particles=2000,
        use_covariance=True,
        sigma_d_m=0.001,
        sigma_theta_rad=0.001,
    )
    t, b = 0.0, np.array([3.0, 0.0, 0.5])
    for _ in range(5):
        t += 0.1
        pf.step(t, {}, [Constraint("A", "B", b, cov * 100.0, 100.0)])
    for _ in range(3):  # carried 3 m: lost, redrawn at the third epoch
        t += 0.1
        pf.step(t, {}, [Constraint("A", "B", b + np.array([3.0, 0.0, 0.0]), cov * 100.0, 100.0)])
    assert pf.reinitialized == {"B"}
    assert np.std(pf.particles("B")[:, 0]) == pytest.approx(0.05, rel=0.15)


def test_stages_that_take_the_ranges_say_no_ranging_when_none_is_usable():
    # Placeholder zeros stay finite without a bias model: tight and range_pf dropped them all
    # (ranges_invalid) yet their estimates carried no flag.
    robots, _, epochs = static_and_circling(60)
    bad = list(epochs)
    for k in range(40, 50):
        batch = bad[k].ranges[("a", "b")]
        bad[k] = replace(bad[k], ranges={("a", "b"): replace(batch, range_m=0.0 * batch.range_m)})
    stages = ("ranging", "window", "tight", "range_pf")
    pipe = Pipeline(robots, PipelineOptions(stages=stages, particles=100), seed=0)
    outs = [pipe.process(e) for e in bad]
    for out in outs[40:50]:
        fused = [e for e in out if e.stage in ("tight", "range_pf")]
        assert fused and all("no_ranging" in e.quality for e in fused)
    assert not any("no_ranging" in e.quality for e in outs[55] if e.stage == "tight")
    # three ranges of one node pair: Eq. 1 is singular, but tight and range_pf use them
    few = _three_ranges_of_one_node_pair(epochs)
    pipe = Pipeline(robots, PipelineOptions(stages=stages, particles=100), seed=0)
    outs = [pipe.process(e) for e in few]
    for out in outs[40:50]:
        assert all("no_ranging" in e.quality for e in out if e.stage == "window")
        used = [e for e in out if e.stage in ("tight", "range_pf")]
        assert used and not any("no_ranging" in e.quality for e in used)


def test_the_lost_gate_carries_the_window_estimate_with_the_odometry_noise():
    # Robot a turns 1.2 rad in a 1 s epoch with 0.05 rad of odometry noise, and the fixes
    # show b where a one-σ heading error of that turn puts it (0.15 m at 3 m): consistent.
    # With T̂'s covariance taken as it was, such fixes were 8σ off and b was "lost".
    robots = {"a": robot(0), "b": robot(10)}
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window")), seed=0)
    prior = np.array([3.0, 0.0, 0.2])
    turn = np.array([0.0, 0.0, 1.2])
    ua = OdometryIncrement(turn, np.diag([1e-4, 1e-4, 0.05**2]), False, 1.0)
    ub = OdometryIncrement(np.zeros(3), np.diag([1e-6, 1e-6, 1e-6]), False, 1.0)
    fix = np.array(_carried(np.array([0.0, 0.0, 1.25]), prior, np.zeros(3))[0])
    eq1 = np.diag([0.02**2, 0.02**2, 0.01**2])
    for _ in range(5):
        pipe._window_out = {("a", "b"): RelativeEstimate(prior, np.diag([4e-4, 4e-4, 2.5e-5]))}
        assert (
            pipe._lost_robots([Constraint("a", "b", fix, eq1 * 50.0, 50.0)], {"a": ua, "b": ub})
            == set()
        )
    far = fix + np.array([1.0, 0.0, 0.0])  # a fix 1 m off is still gated out
    lost = set()
    for _ in range(3):
        pipe._window_out = {("a", "b"): RelativeEstimate(prior, np.diag([4e-4, 4e-4, 2.5e-5]))}
        lost |= pipe._lost_robots([Constraint("a", "b", far, eq1 * 50.0, 50.0)], {"a": ua, "b": ub})
    assert lost == {"b"}
