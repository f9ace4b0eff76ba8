"""Sliding-window pose graph (Eq. 2) and its tightly-coupled variant, on synthetic trajectories."""

from __future__ import annotations

import itertools

import gtsam
import numpy as np
import pytest

from runtime.estimator.window import (
    Increment,
    RelativeEstimate,
    SlidingWindowEstimator,
    invert_relative,
    relative_from_joint,
)
from runtime.geometry import between, compose, wrap_angle

ODO_SIGMA = np.array([0.01, 0.01, 0.005])
CON_SIGMA = np.array([0.08, 0.08, 0.04])


def trajectories(n: int, robots: int = 2, dt_s: float = 0.1) -> dict[str, np.ndarray]:
    """Smooth curving paths, robot r starting at (1.5 r, 0.8 r, 0.4 r)."""
    out = {}
    for r in range(robots):
        pose = np.array([1.5 * r, 0.8 * r, 0.4 * r])
        path = [pose]
        for k in range(n - 1):
            pose = compose(pose, [0.2 * dt_s, 0.0, 0.4 * np.sin(0.07 * k + r) * dt_s])
            path.append(pose)
        out[str(r + 1)] = np.array(path)
    return out


def make_data(paths, rng=None, constraint_epochs=None):
    """Per-epoch (t_s, odometry, constraints) with optional noise from rng."""
    ids = list(paths)
    n = len(paths[ids[0]])
    data = []
    for k in range(n):
        odo = {}
        for r in ids:
            if k == 0:
                odo[r] = None
                continue
            d = between(paths[r][k - 1], paths[r][k])
            if rng is not None:
                d = d + rng.normal(0.0, ODO_SIGMA)
            odo[r] = Increment(d, np.diag(ODO_SIGMA**2))
        cons = []
        if constraint_epochs is None or k in constraint_epochs:
            for a in range(len(ids)):
                for b in range(a + 1, len(ids)):
                    t = between(paths[ids[a]][k], paths[ids[b]][k])
                    if rng is not None:
                        t = t + rng.normal(0.0, CON_SIGMA)
                    cons.append((ids[a], ids[b], t, np.diag(CON_SIGMA**2)))
        data.append((0.1 * k, odo, cons))
    return data


def pose_error(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    e = np.asarray(est) - truth
    e[2] = wrap_angle(e[2])
    return e


def run(est: SlidingWindowEstimator, data):
    outs = []
    for t_s, odo, cons in data:
        outs.append(est.update(t_s, odo, cons))
    return outs


def test_noise_free_two_robots_recovers_truth():
    paths = trajectories(60)
    est = SlidingWindowEstimator(["1", "2"], window=10, robust=None)
    outs = run(est, make_data(paths, constraint_epochs=set(range(0, 60, 3))))
    for k, out in enumerate(outs):
        truth = between(paths["1"][k], paths["2"][k])
        np.testing.assert_allclose(pose_error(out[("1", "2")].pose_i_j, truth), 0.0, atol=1e-6)
    assert est.counters()["epochs"] == 60


def test_gauge_invariance_of_relative_poses():
    paths = trajectories(50, robots=3)
    data = make_data(paths, rng=np.random.default_rng(3))
    a = run(SlidingWindowEstimator(["1", "2", "3"], window=8, reference="1"), data)[-1]
    b = run(
        SlidingWindowEstimator(["1", "2", "3"], window=8, reference="3", gauge_sigma=(1e-3, 1e-3)),
        data,
    )[-1]
    for pair in a:
        np.testing.assert_allclose(a[pair].pose_i_j, b[pair].pose_i_j, atol=1e-5)
        np.testing.assert_allclose(a[pair].covariance, b[pair].covariance, rtol=1e-3, atol=1e-9)


def batch_solution(data, ids, reference):
    """Full-batch LM over every epoch with the same factors; latest relative pose + cov."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    n = len(ids)
    keys = {}
    for k, (_t, odo, cons) in enumerate(data):
        for m, r in enumerate(ids):
            keys[(k, r)] = k * n + m
            values.insert(k * n + m, gtsam.Pose2())
            if k == 0:
                sig = [1e-6, 1e-6, 1e-6] if r == reference else [100.0, 100.0, 10.0]
                graph.add(
                    gtsam.PriorFactorPose2(
                        keys[(k, r)], gtsam.Pose2(), gtsam.noiseModel.Diagonal.Sigmas(sig)
                    )
                )
            else:
                d = odo[r].delta
                graph.add(
                    gtsam.BetweenFactorPose2(
                        keys[(k - 1, r)],
                        keys[(k, r)],
                        gtsam.Pose2(*d),
                        gtsam.noiseModel.Diagonal.Sigmas(ODO_SIGMA),
                    )
                )
        for ri, rj, t, cov in cons:
            graph.add(
                gtsam.BetweenFactorPose2(
                    keys[(k, ri)],
                    keys[(k, rj)],
                    gtsam.Pose2(*t),
                    gtsam.noiseModel.Gaussian.Covariance(cov),
                )
            )
    # initialize from odometry and the first constraints, then solve
    init = gtsam.Values()
    last = len(data) - 1
    for k in range(len(data)):
        for r in ids:
            if k == 0:
                p = np.zeros(3)
                for ri, rj, t, _c in data[0][2]:
                    if ri == reference and rj == r:
                        p = t
            else:
                q = init.atPose2(keys[(k - 1, r)])
                p = compose([q.x(), q.y(), q.theta()], data[k][1][r].delta)
            init.insert(keys[(k, r)], gtsam.Pose2(*p))
    result = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
    marg = gtsam.Marginals(graph, result)
    out = {}
    for a in range(n):
        for b in range(a + 1, n):
            ka, kb = keys[(last, ids[a])], keys[(last, ids[b])]
            joint = marg.jointMarginalCovariance([ka, kb]).fullMatrix()
            pa, pb = result.atPose2(ka), result.atPose2(kb)
            out[(ids[a], ids[b])] = relative_from_joint(
                [pa.x(), pa.y(), pa.theta()], [pb.x(), pb.y(), pb.theta()], joint
            )
    return out


@pytest.mark.parametrize("window", [40, 6])
def test_fixed_lag_equals_full_batch(window):
    """Marginalization keeps information: a short window ends where the full batch does."""
    ids = ["1", "2", "3"]
    paths = trajectories(40, robots=3)
    data = make_data(paths, rng=np.random.default_rng(11), constraint_epochs=set(range(0, 40, 4)))
    batch = batch_solution(data, ids, "1")
    est = SlidingWindowEstimator(ids, window=window, robust=None, extra_iterations=2)
    out = run(est, data)[-1]
    for pair, ref in batch.items():
        np.testing.assert_allclose(pose_error(out[pair].pose_i_j, ref.pose_i_j), 0.0, atol=2e-4)
        np.testing.assert_allclose(out[pair].covariance, ref.covariance, rtol=0.02, atol=1e-7)


def test_marginalized_constraint_still_informs_estimate():
    """Constraints only in the first 3 epochs, window 3: at epoch 30 they are long gone."""
    paths = trajectories(31)
    data = make_data(paths, constraint_epochs={0, 1, 2})
    est = SlidingWindowEstimator(["1", "2"], window=3, robust=None)
    out = run(est, data)
    final = out[-1][("1", "2")]
    np.testing.assert_allclose(
        pose_error(final.pose_i_j, between(paths["1"][30], paths["2"][30])), 0.0, atol=1e-6
    )
    # dropped (not marginalized) constraints would leave only the 100 m weak prior
    assert np.sqrt(final.covariance[0, 0]) < 0.5
    assert np.sqrt(final.covariance[2, 2]) < 0.2


@pytest.mark.parametrize(("window", "every"), [(5, 1), (5, 2), (6, 3)])
def test_window_holds_between_w_and_w_plus_m_epochs(window, every):
    paths = trajectories(25)
    est = SlidingWindowEstimator(["1", "2"], window=window, marginalize_every=every)
    sizes = []
    for k, item in enumerate(make_data(paths)):
        est.update(*item)
        if k >= window + every:
            sizes.append(est.epochs_in_window())
    assert min(sizes) >= window and max(sizes) <= window + every
    if every == 1:
        assert set(sizes) == {window}


def test_the_smoothers_factor_slots_stay_bounded_over_a_long_run():
    # marginalized factors leave their slots empty; without reuse gtsam's factor list held
    # every factor ever added (110 000 slots for 158 live ones after 20 000 epochs: memory
    # that grew for as long as the service ran)
    paths = trajectories(3000)
    est = SlidingWindowEstimator(["1", "2"], window=30)
    for k, item in enumerate(make_data(paths)):
        est.update(*item)
        if k == 500:
            early = est._smoother.getFactors().size()
    assert est._smoother.getFactors().size() <= early + 10


def test_odometry_only_epochs_grow_covariance():
    paths = trajectories(40)
    data = make_data(paths, rng=np.random.default_rng(5), constraint_epochs=set(range(10)))
    est = SlidingWindowEstimator(["1", "2"], window=15)
    traces = [np.trace(o[("1", "2")].covariance) for o in run(est, data)]
    growing = traces[10:]
    assert all(b > a for a, b in itertools.pairwise(growing))
    assert traces[-1] > 2.0 * traces[9]


def test_missing_odometry_is_a_random_walk_that_stays_connected():
    paths = trajectories(30)
    data = make_data(paths, constraint_epochs=set(range(10)))
    for k in range(10, 30):  # robot 2 loses odometry, no constraints either
        data[k][1]["2"] = None
    est = SlidingWindowEstimator(["1", "2"], window=8, random_walk_speed=(0.5, 1.0))
    outs = run(est, data)
    sig = [np.sqrt(o[("1", "2")].covariance[0, 0]) for o in outs[10:]]
    assert all(b > a for a, b in itertools.pairwise(sig))
    assert sig[-1] < 50.0  # connected: far below the 100 m weak prior
    # the speed bound: after 2 s without odometry robot 2 may be 0.5 m/s × 2 s away (σ linear
    # in the time; the per-epoch factors had added up to 0.5·√(0.1·2) = 0.22 m)
    assert sig[-1] == pytest.approx(0.5 * 2.0, rel=0.1)
    assert est.counters()["odometry_missing"] == 20


def test_a_robot_without_any_odometry_but_fixes_every_epoch_keeps_a_steady_covariance():
    # the speed bound grows from the robot's last fix: with a fix every epoch the window's
    # smoothing holds for good (the bound had grown with the uptime: σ v·√(2·T·Δt))
    paths = trajectories(400)
    data = make_data(paths, rng=np.random.default_rng(3))
    for k in range(len(data)):
        data[k][1]["2"] = None
    est = SlidingWindowEstimator(["1", "2"], window=30, random_walk_speed=(0.5, 1.0))
    sig = np.array([np.sqrt(o[("1", "2")].covariance[0, 0]) for o in run(est, data)])
    # smoothed below one fix's σ (0.08 m) throughout (it had risen to one fix's: 0.080-0.090)
    assert np.median(sig[100:390]) < 0.75 * CON_SIGMA[0]


def test_nees_is_consistent_on_simulation():
    ids = ["1", "2", "3"]
    paths = trajectories(150, robots=3)
    data = make_data(paths, rng=np.random.default_rng(21))
    est = SlidingWindowEstimator(ids, window=30, robust=None)
    nees = []
    for k, out in enumerate(run(est, data)):
        if k < 30:
            continue
        for (i, j), (pose, cov) in out.items():
            e = pose_error(pose, between(paths[i][k], paths[j][k]))
            nees.append(e @ np.linalg.solve(cov, e))
    # mean of χ²(3) samples: 3; wide band since successive epochs are correlated
    assert 2.2 < np.mean(nees) < 3.9
    assert np.mean(np.array(nees) > 7.81) < 0.10  # 95 % point of χ²(3)


def test_bad_input_is_counted_never_raised():
    paths = trajectories(5)
    data = make_data(paths)
    est = SlidingWindowEstimator(["1", "2"], window=4)
    est.update(*data[0])
    _t, odo, cons = data[1]
    bad = [
        ("1", "9", cons[0][2], cons[0][3]),
        ("1", "2", [np.nan, 0.0, 0.0], cons[0][3]),
        ("1", "2", cons[0][2], -np.eye(3)),
        ("1", "1", cons[0][2], cons[0][3]),
        "garbage",
    ]
    odo = dict(odo, **{"7": Increment(np.zeros(3))})
    odo["2"] = Increment(np.array([np.inf, 0.0, 0.0]))
    out = est.update(0.1, odo, cons + bad)
    assert ("1", "2") in out
    c = est.counters()
    assert c["constraints_unknown_robot"] == 2
    assert c["constraints_invalid"] == 3
    assert c["odometry_invalid"] == 1
    assert c["odometry_unknown_robot"] == 1
    # time going backwards or standing still: ignored, counted, previous output returned
    again = est.update(0.1, data[2][1], data[2][2])
    back = est.update(0.05, data[2][1], data[2][2])
    assert est.counters()["time_not_advancing"] == 2
    np.testing.assert_array_equal(again[("1", "2")].pose_i_j, out[("1", "2")].pose_i_j)
    np.testing.assert_array_equal(back[("1", "2")].pose_i_j, out[("1", "2")].pose_i_j)
    est.update(float("nan"), {}, [])
    assert est.counters()["time_not_advancing"] == 3


def test_reset_robot_reinitializes_without_prior():
    paths = trajectories(20)
    data = make_data(paths)
    est = SlidingWindowEstimator(["1", "2"], window=10, robust=None)
    run(est, data[:10])
    # robot 2 is carried away (kidnapped): its constraints now say something else entirely
    moved = {k: compose(paths["2"][k], [3.0, -2.0, 2.5]) for k in range(10, 20)}
    est.reset_robot("2")
    for k in range(10, 20):
        t = between(paths["1"][k], moved[k])
        odo = dict(data[k][1])
        if k > 10:
            odo["2"] = Increment(between(moved[k - 1], moved[k]), np.diag(ODO_SIGMA**2))
        out = est.update(0.1 * k, odo, [("1", "2", t, np.diag(CON_SIGMA**2))])
        np.testing.assert_allclose(pose_error(out[("1", "2")].pose_i_j, t), 0.0, atol=1e-6)
    assert est.counters()["robot_resets"] == 1


def test_discontinuity_starts_a_new_chain_at_the_next_constraint():
    paths = trajectories(12)
    data = make_data(paths, constraint_epochs={0, 1, 2, 8, 9, 10, 11})
    data[6][1]["2"] = Increment(np.zeros(3), None, discontinuity=True)
    est = SlidingWindowEstimator(["1", "2"], window=20, robust=None)
    outs = run(est, data)
    # from the break to the next constraint robot 2 is outside the graph: no estimate
    assert ("1", "2") in outs[5]
    assert all(("1", "2") not in outs[k] for k in (6, 7))
    for k in (8, 11):
        truth = between(paths["1"][k], paths["2"][k])
        np.testing.assert_allclose(pose_error(outs[k][("1", "2")].pose_i_j, truth), 0.0, atol=1e-6)
    c = est.counters()
    assert c["odometry_discontinuities"] == 1 and c["chains_restarted"] == 1
    assert c["gauge_priors"] == 1


def test_every_chain_broken_takes_a_new_gauge():
    paths = trajectories(12)
    data = make_data(paths, constraint_epochs={0, 1, 2, 8, 9, 10, 11})
    for r in ("1", "2"):
        data[5][1][r] = Increment(np.zeros(3), None, discontinuity=True)
    est = SlidingWindowEstimator(["1", "2"], window=4, robust=None)
    outs = run(est, data)
    assert est.counters()["gauge_priors"] == 2
    truth = between(paths["1"][11], paths["2"][11])
    np.testing.assert_allclose(pose_error(outs[11][("1", "2")].pose_i_j, truth), 0.0, atol=1e-6)


def test_invert_relative_matches_numeric_jacobian():
    pose = np.array([1.2, -0.7, 0.9])
    a = np.array([[0.04, 0.01, 0.002], [0.01, 0.09, -0.003], [0.002, -0.003, 0.01]])
    inv = invert_relative(RelativeEstimate(pose, a))
    np.testing.assert_allclose(inv.pose_i_j, between(pose, np.zeros(3)), atol=1e-12)
    jac = np.empty((3, 3))
    h = 1e-6
    for c in range(3):
        d = np.zeros(3)
        d[c] = h
        jac[:, c] = pose_error(between(pose + d, np.zeros(3)), between(pose - d, np.zeros(3))) / (
            2 * h
        )
    np.testing.assert_allclose(inv.covariance, jac @ a @ jac.T, atol=1e-8)


# ---------------------------------------------------------------- tightly-coupled variant
NODES = np.array(
    [[0.25, 0.25, 0.30], [-0.25, 0.25, 0.30], [-0.25, -0.25, 0.45], [0.25, -0.25, 0.30]]
)


def test_range_factor_jacobian_matches_numeric():
    from runtime.estimator.tight_window import PairRanges, _range_error_factory

    idx_i, idx_j = np.array([0, 1, 2, 3, 0]), np.array([1, 2, 3, 0, 2])
    pr = PairRanges("1", "2", NODES, NODES * 1.3, idx_i, idx_j, np.full(5, 2.0), 0.05)
    fn = _range_error_factory(pr, None)
    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(5), [0, 1], fn)
    xi, xj = gtsam.Pose2(0.3, -0.2, 0.7), gtsam.Pose2(2.1, 1.4, -2.0)
    values = gtsam.Values()
    values.insert(0, xi)
    values.insert(1, xj)
    lin = factor.linearize(values)
    a, _b = lin.jacobian()
    h = 1e-6
    numeric = np.empty((5, 6))
    for c in range(6):
        d = np.zeros(6)
        d[c] = h
        plus, minus = gtsam.Values(), gtsam.Values()
        plus.insert(0, xi.retract(d[:3]))
        plus.insert(1, xj.retract(d[3:]))
        minus.insert(0, xi.retract(-d[:3]))
        minus.insert(1, xj.retract(-d[3:]))
        numeric[:, c] = (factor.unwhitenedError(plus) - factor.unwhitenedError(minus)) / (2 * h)
    np.testing.assert_allclose(a, numeric, atol=1e-6)


def _two_range_data(paths, n_ranges):
    from runtime.estimator.tight_window import PairRanges
    from runtime.geometry import node_ranges

    out = []
    for k in range(len(paths["1"])):
        if not n_ranges:
            out.append([])
            continue
        t = between(paths["1"][k], paths["2"][k])
        idx_i = np.array([(k + m) % 4 for m in range(n_ranges)])
        idx_j = np.array([(2 * k + 3 * m + 1) % 4 for m in range(n_ranges)])
        r = node_ranges(t, NODES, NODES, idx_i, idx_j)
        out.append([PairRanges("1", "2", NODES, NODES, idx_i, idx_j, r, 0.05)])
    return out


def test_tight_window_uses_pairs_with_two_ranges():
    from runtime.estimator.tight_window import TightWindowEstimator

    paths = trajectories(60)
    data = make_data(paths, rng=np.random.default_rng(8), constraint_epochs={0})
    results = {}
    for n_ranges in (0, 2):
        ranges = _two_range_data(paths, n_ranges)
        est = TightWindowEstimator(["1", "2"], window=20)
        for (t_s, odo, cons), rs in zip(data, ranges, strict=True):
            out = est.update(t_s, odo, cons, rs)
        results[n_ranges] = out[("1", "2")]
        if n_ranges:
            assert est.counters()["ranges_used"] == 2 * 60
    truth = between(paths["1"][-1], paths["2"][-1])
    err2 = np.abs(pose_error(results[2].pose_i_j, truth))
    err0 = np.abs(pose_error(results[0].pose_i_j, truth))
    assert np.hypot(err2[0], err2[1]) < 0.05 and err2[2] < 0.05
    assert np.trace(results[2].covariance[:2, :2]) < 0.25 * np.trace(results[0].covariance[:2, :2])
    assert np.hypot(err2[0], err2[1]) < np.hypot(err0[0], err0[1])


def test_tight_window_noise_free_recovers_truth_and_counts_bad_ranges():
    from runtime.estimator.tight_window import PairRanges, TightWindowEstimator

    paths = trajectories(25)
    data = make_data(paths, constraint_epochs={0})
    ranges = _two_range_data(paths, 4)
    est = TightWindowEstimator(["1", "2"], window=10, range_robust=None)
    for k, ((t_s, odo, cons), rs) in enumerate(zip(data, ranges, strict=True)):
        pr = rs[0]
        bad = PairRanges(
            "1",
            "2",
            NODES,
            NODES,
            np.append(pr.idx_i, [0, 9]),
            np.append(pr.idx_j, [1, 1]),
            np.append(pr.range_m, [np.nan, 2.0]),
            0.05,
        )
        out = est.update(t_s, odo, cons, [bad, ("1", "7", NODES, NODES, [0], [0], [1.0], 0.1)])
        truth = between(paths["1"][k], paths["2"][k])
        np.testing.assert_allclose(pose_error(out[("1", "2")].pose_i_j, truth), 0.0, atol=1e-5)
    c = est.counters()
    assert c["ranges_invalid"] == 2 * 25
    assert c["ranges_unknown_robot"] == 25


def test_tight_window_correlated_range_errors_weaken_the_common_mode():
    # Four ranges per epoch whose errors share most of their variance: a common error does
    # not average out (the distance, here x, is known less well) while differences between
    # ranges become more precise (heading better); noise-free data, same estimate.
    from runtime.estimator.tight_window import TightWindowEstimator

    paths = trajectories(30)
    data = make_data(paths, constraint_epochs={0})
    ranges = _two_range_data(paths, 4)
    covs, poses = {}, {}
    for rho in (0.0, 0.8):
        est = TightWindowEstimator(
            ["1", "2"], window=10, range_robust=None, correlated_fraction=rho
        )
        for (t_s, odo, cons), rs in zip(data, ranges, strict=True):
            out = est.update(t_s, odo, cons, rs)
        covs[rho], poses[rho] = out[("1", "2")].covariance, out[("1", "2")].pose_i_j
    np.testing.assert_allclose(poses[0.8], poses[0.0], atol=1e-4)
    assert covs[0.8][0, 0] > 1.3 * covs[0.0][0, 0]
    assert covs[0.8][2, 2] < covs[0.0][2, 2]


def test_robots_joining_as_robot_i_start_at_the_inverse_of_their_constraints():
    # The reference "a" is in the graph; "b" joins through T_b_a and "c" through T_c_b (each
    # the constraint's robot_i): their initial values are a · T_b_a⁻¹ and b · T_c_b⁻¹. With
    # the loop closed by T_a_c, one iSAM2 step lands on the (consistent) truth only from there.
    cov = np.diag(CON_SIGMA**2)
    world = {"a": np.zeros(3), "b": np.array([3.0, 1.0, 2.5]), "c": np.array([-1.0, 4.0, -2.0])}
    cons = [
        (i, j, between(world[i], world[j]), cov) for i, j in (("b", "a"), ("c", "b"), ("a", "c"))
    ]
    out = SlidingWindowEstimator(["a", "b", "c"], window=3).update(0.0, {}, cons)
    for pair in (("a", "b"), ("a", "c"), ("b", "c")):
        np.testing.assert_allclose(
            out[pair].pose_i_j, between(*(world[r] for r in pair)), atol=1e-9
        )


def test_an_asymmetric_covariance_is_used_as_its_symmetric_part():
    # _valid_covariance symmetrizes (M + Mᵀ)/2: a constraint whose covariance came with
    # rounding asymmetry gives the output of its symmetric part, not of one triangle.
    sym = np.array([[0.010, 0.002, 0.001], [0.002, 0.020, 0.003], [0.001, 0.003, 0.005]])
    skew = np.array([[0.0, 0.001, -0.0005], [-0.001, 0.0, 0.0008], [0.0005, -0.0008, 0.0]])
    pose = np.array([2.0, -1.0, 0.3])
    outs = []
    for cov in (sym, sym + skew):
        est = SlidingWindowEstimator(["a", "b"], window=3)
        est.update(0.0, {}, [("a", "b", pose, cov)])
        outs.append(est.update(0.1, {}, [("a", "b", pose + 0.01, cov)])[("a", "b")])
    np.testing.assert_allclose(outs[1].pose_i_j, outs[0].pose_i_j, atol=1e-12)
    np.testing.assert_allclose(outs[1].covariance, outs[0].covariance, atol=1e-12)


def test_a_decorrelation_below_one_makes_a_constraint_invalid():
    # The decorrelation inflates a covariance for errors correlated over several epochs: a
    # factor below 1 (or not finite) would claim more than one fix's information.
    pose, cov = np.array([2.0, 0.0, 0.0]), np.diag(CON_SIGMA**2)
    est = SlidingWindowEstimator(["a", "b"], window=3)
    est.update(0.0, {}, [("a", "b", pose, cov, 0.5), ("a", "b", pose, cov, float("inf"))])
    assert est.counters()["constraints_invalid"] == 2
    assert est.update(0.1, {}, [("a", "b", pose, cov, 2.0)])  # ≥ 1: taken
    assert est.counters()["constraints_invalid"] == 2
