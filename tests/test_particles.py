"""Particle filter of Eq. 3-6 and the range-weighted baseline [10], on synthetic trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.estimator.particles import (
    RelativeParticleFilter,
    effective_sample_size,
    systematic_resample,
    weighted_pose_stats,
)
from runtime.estimator.range_pf import RangeParticleFilter
from runtime.estimator.tight_window import PairRanges
from runtime.estimator.window import Increment, RelativeEstimate
from runtime.geometry import between, compose, node_ranges, wrap_angle

ODO_SIGMA = np.array([0.01, 0.01, 0.005])
MEAS_SIGMA = np.array([0.1, 0.1, 0.05])
NODES = np.array(
    [[0.25, 0.25, 0.30], [-0.25, 0.25, 0.30], [-0.25, -0.25, 0.40], [0.25, -0.25, 0.30]]
)
IDX_I, IDX_J = (a.ravel() for a in np.meshgrid(range(4), range(4), indexing="ij"))


def trajectories(n: int, robots: int = 3, dt_s: float = 0.1) -> dict[str, np.ndarray]:
    out = {}
    for r in range(robots):
        pose = np.array([1.5 * r, 0.8 * r, 0.4 * r])
        path = [pose]
        for k in range(n - 1):
            pose = compose(pose, [0.2 * dt_s, 0.0, 0.4 * np.sin(0.07 * k + r) * dt_s])
            path.append(pose)
        out[str(r + 1)] = np.array(path)
    return out


def epochs(paths, rng):
    """(t_s, odometry, relative-pose measurements, pair ranges) per epoch."""
    ids = list(paths)
    for k in range(len(paths[ids[0]])):
        odo = {
            r: None
            if k == 0
            else Increment(between(paths[r][k - 1], paths[r][k]) + rng.normal(0.0, ODO_SIGMA))
            for r in ids
        }
        meas, ranges = [], []
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                t = between(paths[ids[a]][k], paths[ids[b]][k])
                meas.append(
                    (ids[a], ids[b], t + rng.normal(0.0, MEAS_SIGMA), np.diag(MEAS_SIGMA**2))
                )
                r = node_ranges(t, NODES, NODES, IDX_I, IDX_J) + rng.normal(0.0, 0.05, 16)
                ranges.append(PairRanges(ids[a], ids[b], NODES, NODES, IDX_I, IDX_J, r, 0.05))
        yield 0.1 * k, odo, meas, ranges


def errors(paths, k, out):
    errs = []
    for (i, j), (pose, cov) in out.items():
        e = pose - between(paths[i][k], paths[j][k])
        e[2] = wrap_angle(e[2])
        errs.append((e, cov))
    return errs


def test_pf_converges_on_synthetic_trajectory():
    paths = trajectories(200)
    pf = RelativeParticleFilter(list(paths), np.random.default_rng(1))
    trans, rot = [], []
    for k, (t_s, odo, meas, _r) in enumerate(epochs(paths, np.random.default_rng(2))):
        out = pf.step(t_s, odo, meas)
        assert set(out) == {("1", "2"), ("1", "3"), ("2", "3")}
        if k >= 50:
            for e, _c in errors(paths, k, out):
                trans.append(np.hypot(e[0], e[1]))
                rot.append(abs(e[2]))
    assert np.mean(trans) < 0.10
    assert np.mean(rot) < 0.05
    assert pf.counters()["resamples"] > 0


def test_pf_with_measurement_covariance_is_consistent():
    paths = trajectories(200)
    pf = RelativeParticleFilter(
        list(paths),
        np.random.default_rng(4),
        use_covariance=True,
        sigma_d_m=0.02,
        sigma_theta_rad=0.01,
        roughening=0.1,
    )
    nees = []
    for k, (t_s, odo, meas, _r) in enumerate(epochs(paths, np.random.default_rng(5))):
        out = pf.step(t_s, odo, meas)
        if k >= 50:
            nees += [e @ np.linalg.solve(c, e) for e, c in errors(paths, k, out)]
    assert 1.5 < np.mean(nees) < 5.0


def test_same_seed_same_output_other_seed_differs():
    paths = trajectories(40)
    data = list(epochs(paths, np.random.default_rng(7)))

    def run(seed):
        pf = RelativeParticleFilter(list(paths), np.random.default_rng(seed), particles=200)
        return [pf.step(t, o, m) for t, o, m, _r in data][-1]

    a, b, c = run(3), run(3), run(4)
    for pair in a:
        np.testing.assert_array_equal(a[pair].pose_i_j, b[pair].pose_i_j)
        np.testing.assert_array_equal(a[pair].covariance, b[pair].covariance)
    assert any(not np.array_equal(a[p].pose_i_j, c[p].pose_i_j) for p in a)


def _initialized_pair(seed=0, **kw):
    pf = RelativeParticleFilter(["1", "2"], np.random.default_rng(seed), particles=300, **kw)
    pf.step(0.0, {}, [("1", "2", np.array([2.0, 0.0, 0.0]), np.diag(MEAS_SIGMA**2))])
    return pf


def test_resampling_triggers_by_effective_sample_size():
    pf = _initialized_pair(ess_threshold=0.5)
    before = pf.counters().get("resamples", 0)
    # a sharp, offset measurement makes the weights degenerate: ESS collapses, resample
    pf.step(0.1, {}, [("1", "2", np.array([2.3, 0.1, 0.05]), np.diag(MEAS_SIGMA**2))])
    assert pf.counters()["resamples"] == before + 1
    np.testing.assert_allclose(pf.weights("2"), 1.0 / 300)
    # never below a zero threshold: weights are kept instead
    pf0 = _initialized_pair(ess_threshold=0.0)
    pf0.step(0.1, {}, [("1", "2", np.array([2.3, 0.1, 0.05]), np.diag(MEAS_SIGMA**2))])
    assert pf0.counters().get("resamples", 0) == 0
    assert effective_sample_size(pf0.weights("2")) < 150


@pytest.mark.parametrize("lambda_is", ["variance", "std"])
def test_update_follows_eq_5_6_with_chosen_lambda_reading(lambda_is):
    pf = _initialized_pair(ess_threshold=0.0, lambda_is=lambda_is, lambda_d=0.5, lambda_theta=0.1)
    parts = pf.particles("2")
    w0 = pf.weights("2")
    t_hat = np.array([2.1, -0.1, 0.03])
    pf.update([("1", "2", t_hat, None)])
    # robot 2 is weighted in its own frame (Algorithm 1: robot i uses T_i_j): T̂_2_1 vs x_2^-1 x_1
    pred = between(parts, np.zeros(3))
    e = between(t_hat, np.zeros(3)) - pred
    e[:, 2] = wrap_angle(e[:, 2])
    ld, lt = (0.5, 0.1) if lambda_is == "variance" else (0.25, 0.01)
    d2 = (e[:, 0] ** 2 + e[:, 1] ** 2) / ld + e[:, 2] ** 2 / lt
    expected = w0 * np.exp(-0.5 * (d2 - d2.min()))
    np.testing.assert_allclose(pf.weights("2"), expected / expected.sum(), rtol=1e-9)


def test_accepts_window_output_mapping_like_constraint_list():
    cov = np.diag(MEAS_SIGMA**2)
    a, b = _initialized_pair(seed=9), _initialized_pair(seed=9)
    t = np.array([2.05, 0.02, 0.01])
    a.step(0.1, {}, [("1", "2", t, cov)])
    b.step(0.1, {}, {("1", "2"): RelativeEstimate(t, cov)})
    np.testing.assert_array_equal(a.particles("2"), b.particles("2"))


def test_systematic_resample_counts_follow_weights():
    rng = np.random.default_rng(0)
    w = rng.random(400) ** 3
    w /= w.sum()
    idx = systematic_resample(w, rng)
    counts = np.bincount(idx, minlength=400)
    assert counts.sum() == 400
    assert np.all(np.abs(counts - 400 * w) <= 1.0 + 1e-9)


def test_circular_mean_across_the_wrap():
    samples = np.array([[0.0, 0.0, np.pi - 0.01], [0.0, 0.0, -np.pi + 0.01]])
    mean, cov = weighted_pose_stats(samples, np.array([0.5, 0.5]))
    assert abs(wrap_angle(mean[2] - np.pi)) < 1e-9
    assert cov[2, 2] == pytest.approx(1e-4)


def test_bad_input_counted_and_reset_reinitializes():
    pf = _initialized_pair()
    cov = np.diag(MEAS_SIGMA**2)
    pf.step(
        0.1,
        {"1": Increment(np.array([np.nan, 0, 0])), "2": "junk"},
        [("1", "9", np.zeros(3), cov), ("1", "2", [np.inf, 0, 0], cov), 42],
    )
    pf.step(0.05, {}, [])
    c = pf.counters()
    assert c["measurements_unknown_robot"] == 1
    assert c["measurements_invalid"] == 2
    assert c["odometry_invalid"] == 2
    assert c["time_not_advancing"] == 1
    pf.reset_robot("2")
    assert not pf.initialized("2") and ("1", "2") not in pf.estimates()
    out = pf.step(0.2, {}, [("1", "2", np.array([-3.0, 1.0, 2.0]), cov)])
    assert np.hypot(*(out[("1", "2")].pose_i_j[:2] - [-3.0, 1.0])) < 1.0


def test_range_pf_baseline_tracks_from_ring_initialization():
    paths = trajectories(200, robots=2)
    pf = RangeParticleFilter(
        list(paths), np.random.default_rng(3), sigma_d_m=0.02, sigma_theta_rad=0.02, roughening=0.2
    )
    trans, rot = [], []
    for k, (t_s, odo, _m, ranges) in enumerate(epochs(paths, np.random.default_rng(6))):
        if k % 10 == 5:  # an NLOS outlier on one range every 10 epochs
            r = ranges[0].range_m.copy()
            r[3] += 2.0
            ranges = [ranges[0]._replace(range_m=r)]
        out = pf.step(t_s, odo, ranges)
        if k >= 100:
            for e, _c in errors(paths, k, out):
                trans.append(np.hypot(e[0], e[1]))
                rot.append(abs(e[2]))
    assert pf.counters()["ring_initializations"] == 1
    assert np.mean(trans) < 0.10
    assert np.mean(rot) < 0.10


def test_range_pf_ring_is_at_the_horizontal_distance_of_an_elevated_peer():
    """The ring is in the plane: a peer whose nodes are 1.25 m higher (MURP's elevated robot)
    put it at the 3-D range, 0.25 m too wide at 3 m."""
    high = NODES + np.array([0.0, 0.0, 1.25])
    t = np.array([3.0, 0.0, 0.0])
    r = node_ranges(t, NODES, high, IDX_I, IDX_J)
    pf = RangeParticleFilter(["1", "2"], np.random.default_rng(0), ring_sigma_m=0.01)
    vague = 1e3  # σ of the ranges: the update leaves the ring as it was drawn
    pf.step(0.0, {}, [PairRanges("1", "2", NODES, high, IDX_I, IDX_J, r, vague)])
    assert pf.counters()["ring_initializations"] == 1 and "resamples" not in pf.counters()
    radius = np.hypot(*pf.particles("2")[:, :2].T)  # about robot 1 at the origin
    assert abs(np.mean(radius) - 3.0) < 0.1  # (the 3-D ranges average 3.26 m)


def test_range_pf_counts_bad_ranges_and_uses_initial_constraints():
    pf = RangeParticleFilter(["1", "2"], np.random.default_rng(0), particles=200)
    t = np.array([2.0, 0.5, 0.3])
    r = node_ranges(t, NODES, NODES, IDX_I, IDX_J)
    r[0] = -1.0
    pr = PairRanges("1", "2", NODES, NODES, IDX_I, IDX_J, r, 0.05)
    out = pf.step(0.0, {}, [pr], initial=[("1", "2", t, np.diag(MEAS_SIGMA**2))])
    assert pf.counters()["ranges_invalid"] == 1
    assert pf.counters()["initializations"] == 1 and "ring_initializations" not in pf.counters()
    assert np.hypot(*(out[("1", "2")].pose_i_j[:2] - t[:2])) < 0.2


def test_pf_on_window_output_with_covariance_scale_stays_consistent():
    """T̂ from Eq. 2 fed every epoch is correlated; covariance_scale keeps the PF honest."""
    from runtime.estimator.window import SlidingWindowEstimator

    paths = trajectories(200)
    ids = list(paths)
    nees = {}
    for scale in (1.0, 10.0):
        pf = RelativeParticleFilter(
            ids,
            np.random.default_rng(1),
            use_covariance=True,
            sigma_d_m=0.02,
            sigma_theta_rad=0.01,
            covariance_scale=scale,
        )
        win = SlidingWindowEstimator(ids, window=30)
        values, trans = [], []
        for k, (t_s, odo, meas, _r) in enumerate(epochs(paths, np.random.default_rng(3))):
            out = pf.step(t_s, odo, win.update(t_s, odo, meas))
            if k >= 50:
                for e, c in errors(paths, k, out):
                    values.append(e @ np.linalg.solve(c, e))
                    trans.append(np.hypot(e[0], e[1]))
        nees[scale] = np.mean(values)
        assert np.mean(trans) < 0.08
    assert nees[1.0] > 6.0  # overconfident: the same information counted every epoch
    assert 1.5 < nees[10.0] < 5.5


def _jump_run(outlier_epochs: int):
    """Two robots: 60 epochs of consistent T_1_2, then robot 2 jumps 5 m / 1 rad (a data gap
    in which it moved) for ``outlier_epochs`` epochs, then back to the old pose."""
    pf = RelativeParticleFilter(
        ["1", "2"],
        np.random.default_rng(8),
        use_covariance=True,
        sigma_d_m=0.02,
        sigma_theta_rad=0.01,
    )
    rng = np.random.default_rng(9)
    before, after = np.array([2.0, 0.5, 0.3]), np.array([-2.0, 3.5, 1.3])
    cov = np.diag(MEAS_SIGMA**2)
    still = {"1": Increment(np.zeros(3)), "2": Increment(np.zeros(3))}
    outs = []
    for k in range(60 + outlier_epochs + 5):
        truth = after if 60 <= k < 60 + outlier_epochs else before
        meas = [("1", "2", truth + rng.normal(0.0, MEAS_SIGMA), cov)]
        out = pf.step(0.1 * k, still, meas)
        outs.append((out[("1", "2")], set(pf.reinitialized)))
    return pf, outs, after


def test_lost_belief_is_reinitialized_from_the_measurement():
    pf, outs, after = _jump_run(outlier_epochs=20)
    # epochs 60, 61: no particle explains the measurement; at the third the robot is redrawn
    assert [bool(r) for _e, r in outs[60:64]] == [False, False, True, False]
    assert outs[62][1] == {"2"} and pf.counters()["reinitializations"] == 2  # and back
    est, _ = outs[70]
    assert np.hypot(*(est.pose_i_j[:2] - after[:2])) < 0.1
    assert abs(wrap_angle(est.pose_i_j[2] - after[2])) < 0.05
    assert np.all(np.linalg.eigvalsh(est.covariance) > 1e-6)  # not collapsed onto one particle


def test_a_short_outlier_does_not_reinitialize():
    pf, outs, _ = _jump_run(outlier_epochs=2)
    assert "reinitializations" not in pf.counters()
    est, _ = outs[-1]
    assert np.hypot(*(est.pose_i_j[:2] - np.array([2.0, 0.5]))) < 0.1


def _peer_particles_after(odometry_noise: bool, odometry: dict) -> np.ndarray:
    """Robot 2's particles (S, 3) after one prediction: first placed exactly at (3, 0, 0)
    in robot 1's frame, Eq. 4's fixed noise nearly off."""
    pf = RelativeParticleFilter(
        ["1", "2"], np.random.default_rng(3), particles=20000, sigma_d_m=1e-6,
        sigma_theta_rad=1e-6, use_covariance=True, odometry_noise=odometry_noise,
    )  # fmt: skip
    pf.update([("1", "2", np.array([3.0, 0.0, 0.0]), np.diag([1e-12, 1e-12, 1e-12]))])
    pf.predict(odometry, 1.0)
    return pf.particles("2")


def test_prediction_adds_the_odometry_covariance_to_eq_4():
    cov = np.diag([0.04, 0.01, 0.09])  # σ 0.2 m, 0.1 m, 0.3 rad, in robot 2's body frame
    inc = Increment(np.array([0.5, 0.0, 0.0]), cov)
    off = _peer_particles_after(False, {"2": inc})
    assert np.std(off, axis=0).max() < 1e-5  # Eq. 4 alone: the reported increment
    on = _peer_particles_after(True, {"2": inc})
    np.testing.assert_allclose(np.mean(on[:, :2], axis=0), [3.5, 0.0], atol=0.01)
    # the increment's noise in the robot's body frame (heading 0 here: the frame's axes)
    body_x, body_y = on[:, 0] - 3.0, on[:, 1]
    assert np.std(body_x) == pytest.approx(0.2, rel=0.03)
    assert np.std(body_y) == pytest.approx(0.1, rel=0.03)
    assert np.std(on[:, 2]) == pytest.approx(0.3, rel=0.03)


def test_an_increment_with_a_broken_covariance_is_counted_and_not_applied():
    # as in the window: a NaN or indefinite covariance makes the whole increment suspect
    for broken in (np.full((3, 3), np.nan), np.diag([0.04, -0.01, 0.09])):
        pf = RelativeParticleFilter(
            ["1", "2"], np.random.default_rng(3), particles=2000, sigma_d_m=1e-6,
            sigma_theta_rad=1e-6, use_covariance=True, odometry_noise=True, max_speed=(0, 0),
        )  # fmt: skip
        pf.update([("1", "2", np.array([3.0, 0.0, 0.0]), np.diag([1e-12, 1e-12, 1e-12]))])
        pf.predict({"2": Increment(np.array([0.5, 0.0, 0.0]), broken)}, 1.0)
        assert pf.counters()["odometry_invalid"] == 1
        np.testing.assert_allclose(pf.particles("2").mean(axis=0), [3.0, 0.0, 0.0], atol=1e-4)
        # the reference's: it does not move, and its noise does not reach the peer
        pf.predict({"1": Increment(np.array([0.5, 0.0, 0.0]), broken)}, 1.0)
        assert pf.counters()["odometry_invalid"] == 2
        assert np.isfinite(pf.particles("2")).all()
        pose = pf.estimates()[("1", "2")].pose_i_j
        np.testing.assert_allclose(pose, [3.0, 0.0, 0.0], atol=1e-4)
        # without the odometry noise the covariance is not read: the increment applies
        off = _peer_particles_after(False, {"2": Increment(np.array([0.5, 0.0, 0.0]), broken)})
        np.testing.assert_allclose(off.mean(axis=0), [3.5, 0.0, 0.0], atol=1e-4)


def test_a_turning_reference_shakes_its_peers_by_its_odometry_noise():
    # robot 1 turns 90° in place with σ_θ = 0.1 rad; robot 2 (static) sits 3 m ahead: in the
    # reference's dead-reckoned frame it moves about 0.3 m sideways and 0.1 rad
    cov = np.diag([1e-10, 1e-10, 0.01])
    odometry = {
        "1": Increment(np.array([0.0, 0.0, np.pi / 2]), cov),
        "2": Increment(np.zeros(3), np.diag([1e-12, 1e-12, 1e-12])),
    }
    off = _peer_particles_after(False, odometry)
    assert np.std(off, axis=0).max() < 1e-5
    on = _peer_particles_after(True, odometry)
    assert np.std(on[:, 0]) < 0.03  # radial: second order
    assert np.std(on[:, 1]) == pytest.approx(0.3, rel=0.03)
    assert np.std(on[:, 2]) == pytest.approx(0.1, rel=0.03)
    # the frame turns about the reference: a peer pushed to +y is turned by +θ
    assert np.corrcoef(on[:, 1], on[:, 2])[0, 1] > 0.99


def test_motion_noise_matches_the_exact_composition_of_both_robots_errors():
    # the reference at heading 1.1 turns by 1.2 rad, the peer at heading -2 (2 m away) moves
    # and turns, both with anisotropic correlated covariances: the peer's particle covariance
    # (linearized model) against samples of R₁·(R₀·(δ_ref + η_ref))⁻¹·(x₀·(δ_p + η_p))
    rng = np.random.default_rng(11)
    cov_ref = np.array([[0.010, 0.004, 0.002], [0.004, 0.006, -0.001], [0.002, -0.001, 0.008]])
    cov_p = np.array([[0.020, -0.005, 0.003], [-0.005, 0.008, 0.001], [0.003, 0.001, 0.012]])
    d_ref, d_p = np.array([0.2, -0.1, 1.2]), np.array([0.3, 0.05, -0.4])
    pf = RelativeParticleFilter(
        ["1", "2"], np.random.default_rng(5), particles=40000, sigma_d_m=1e-6,
        sigma_theta_rad=1e-6, use_covariance=True, odometry_noise=True,
    )  # fmt: skip
    tiny = np.diag([1e-12, 1e-12, 1e-12])
    pf.update([("1", "2", np.array([1.2, 1.6, -0.9]), tiny)])  # heading -2 after the first turn
    pf.predict({"1": Increment(np.array([0.0, 0.0, 1.1])), "2": Increment(np.zeros(3))}, 1.0)
    r0, x0 = pf.particles("1")[0], pf.particles("2").mean(axis=0)
    pf.predict({"1": Increment(d_ref, cov_ref), "2": Increment(d_p, cov_p)}, 1.0)
    got = pf.particles("2")
    n = 40000
    true_ref = compose(r0, d_ref + rng.multivariate_normal(np.zeros(3), cov_ref, n))
    peer = compose(x0, d_p + rng.multivariate_normal(np.zeros(3), cov_p, n))
    exact = compose(compose(r0, d_ref), between(true_ref, peer))
    np.testing.assert_allclose(got.mean(axis=0), exact.mean(axis=0), atol=0.01)
    c_got, c_exact = np.cov(got.T), np.cov(exact.T)
    scale = np.sqrt(np.outer(np.diag(c_exact), np.diag(c_exact)))
    np.testing.assert_allclose(c_got / scale, c_exact / scale, atol=0.05)


@pytest.mark.parametrize("odometry_noise", [False, True])
def test_rows_around_the_reference_move_as_adjacent_rows_do(odometry_noise):
    """With the reference between two peers (rows 0 and 2 filtered: the indexed-copy path of
    the prediction) the filter draws and moves the particles of every robot exactly as with
    the reference first (rows 1 and 2: the view path); a peer reset meanwhile leaves its row
    out of both."""
    paths = trajectories(40)
    orders = (("1", "2", "3"), ("2", "1", "3"))
    options = {"particles": 64, "reference": "2", "use_covariance": True}
    pfs = [
        RelativeParticleFilter(
            order, np.random.default_rng(5), odometry_noise=odometry_noise, **options
        )
        for order in orders
    ]
    for k, (t, odo, meas, _) in enumerate(epochs(paths, np.random.default_rng(6))):
        odo = {
            r: None if inc is None else Increment(inc.delta, np.diag(ODO_SIGMA**2))
            for r, inc in odo.items()
        }
        for pf in pfs:
            if k == 20:
                pf.reset_robot("3")
            pf.step(t, odo, meas)
        for robot in orders[0]:
            np.testing.assert_array_equal(pfs[0].particles(robot), pfs[1].particles(robot))
            np.testing.assert_array_equal(pfs[0].weights(robot), pfs[1].weights(robot))
    assert pfs[0].counters()["resamples"] > 10


def test_an_absurd_measurement_does_not_poison_the_other_robots():
    """One T_1_2 of 1e160 m overflows d² to inf; summed into the weights (0·inf = NaN) it made
    every robot's weights NaN for good, the reference's and robot 3's included (found in
    review). Capped, it only reinitializes robot 2, and every estimate stays finite."""
    paths = trajectories(80)
    pf = RelativeParticleFilter(list(paths), np.random.default_rng(1), use_covariance=True)
    for k, (t_s, odo, meas, _r) in enumerate(epochs(paths, np.random.default_rng(2))):
        if k == 40:
            meas = [("1", "2", np.array([1e160, 0.0, 0.0]), 1e-4 * np.eye(3)), *meas[1:]]
        out = pf.step(t_s, odo, meas)
        assert all(np.isfinite(pose).all() and np.isfinite(cov).all() for pose, cov in out.values())
        assert all(np.isfinite(pf.weights(r)).all() for r in paths)
    for e, _c in errors(paths, k, out):
        assert np.hypot(e[0], e[1]) < 0.3


def test_an_ill_conditioned_measurement_inverted_for_the_init_does_not_raise():
    # PD (eigenvalues about 3e-12, 1e-11 and 35) and valid, but T_j_i's covariance from the
    # inversion at (-95 m, -75 m) came out not positive definite: cholesky raised out of step
    pose = np.array([-94.85763860461043, -74.87195945672973, -2.83877931863236])
    cov = np.array([
        [5.501490933612024, -9.744639009466528, -8.20325005457569],
        [-9.744639009466528, 17.260410054444737, 14.530190352192731],
        [-8.20325005457569, 14.530190352192731, 12.231831747067492],
    ])  # fmt: skip
    pf = RelativeParticleFilter(["a", "b"], np.random.default_rng(0), use_covariance=True)
    out = pf.step(0.0, {}, [("b", "a", pose, cov)])
    assert pf.initialized("b") and pf.counters()["init_covariance_clipped"] == 1
    assert np.isfinite(out[("a", "b")].pose_i_j).all()


def test_pair_estimate_across_the_heading_wrap_keeps_a_small_heading_variance():
    # T_1_2 with θ near π: the particles' relative headings straddle ±π, and the estimate's
    # θ deviations must be wrapped (else a particle at −π + ε deviates by 2π − 2ε)
    pf = RelativeParticleFilter(["1", "2"], np.random.default_rng(5), particles=400)
    pf.step(0.0, {}, [("1", "2", np.array([2.0, 0.5, np.pi - 0.05]), None)])
    rel = between(pf.particles("1"), pf.particles("2"))
    assert (rel[:, 2] > 0).any() and (rel[:, 2] < 0).any()
    w = pf.weights("1") * pf.weights("2")
    mean, cov = weighted_pose_stats(rel, w / w.sum())
    est = pf.estimates()[("1", "2")]
    np.testing.assert_allclose(est.pose_i_j, mean, atol=1e-12)
    np.testing.assert_allclose(est.covariance, cov, atol=1e-12)
    assert est.covariance[2, 2] < 0.2  # λ_θ = 0.1: the initial spread, not ~π²


def test_without_odometry_the_particles_diffuse_by_the_speed_bound():
    # Eq. 4's σ_d, σ_θ per step with odometry; without it σ = max(σ, max_speed · dt)
    dt = 0.4
    spread = {}
    for odometry in ({"2": Increment(np.zeros(3))}, {}):
        pf = RelativeParticleFilter(
            ["1", "2"], np.random.default_rng(6), particles=4000, ess_threshold=0.0
        )
        pf.step(0.0, {}, [("1", "2", np.array([2.0, 0.0, 0.0]), None)])
        before = pf.particles("2")
        pf.predict(odometry, dt)
        d = pf.particles("2") - before
        d[:, 2] = wrap_angle(d[:, 2])
        spread[bool(odometry)] = d.std(axis=0)
    np.testing.assert_allclose(spread[True], [0.1, 0.1, 0.05], rtol=0.06)
    np.testing.assert_allclose(spread[False], [0.5 * dt, 0.5 * dt, 1.0 * dt], rtol=0.06)


def test_update_with_covariance_adds_the_peers_covariance_rotated_into_the_robots_frame():
    # Eq. 6 with use_covariance: d² = eᵀ (Σ_meas + Rᵀ P R)⁻¹ e, e = T_2_3 − x_2^-1 x̂_3, with
    # P the peer's particle covariance and R the rotation of robot 2's mean heading
    # (d(x_2^-1 x_3)/d x_3); rebuilt here from the public particles and weights.
    pf = RelativeParticleFilter(
        ["1", "2", "3"], np.random.default_rng(7), particles=500, use_covariance=True,
        ess_threshold=0.0,
    )  # fmt: skip
    pf.step(
        0.0,
        {},
        [
            ("1", "2", np.array([2.0, 0.0, 1.0]), np.diag([0.01, 0.01, 0.01])),
            ("1", "3", np.array([0.0, 3.0, 0.0]), np.diag([0.09, 0.0025, 0.01])),
        ],
    )
    parts2, w2 = pf.particles("2"), pf.weights("2")
    mean2, _ = weighted_pose_stats(parts2, w2)
    mean3, cov3 = weighted_pose_stats(pf.particles("3"), pf.weights("3"))
    c, s = np.cos(mean2[2]), np.sin(mean2[2])
    rot_t = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # Rᵀ
    cov_meas = np.diag([0.04, 0.04, 0.02])
    info = np.linalg.inv(cov_meas + rot_t @ cov3 @ rot_t.T)
    t_23 = between(mean2, mean3) + np.array([0.1, -0.05, 0.02])
    pf.update([("2", "3", t_23, cov_meas)])
    e = t_23 - between(parts2, mean3)
    e[:, 2] = wrap_angle(e[:, 2])
    d2 = np.einsum("si,ij,sj->s", e, info, e)
    expected = w2 * np.exp(-0.5 * (d2 - d2.min()))
    np.testing.assert_allclose(pf.weights("2"), expected / expected.sum(), rtol=1e-9)


def test_roughening_jitter_follows_gordons_k_e_n_to_the_minus_one_over_d():
    # Roughening adds N(0, (K · E · S^(-1/3))²) per component after a resampling, E the
    # resampled set's range in that component (d = 3 dimensions). Uniform weights: the
    # systematic resampling keeps every particle once, in place, so the jitter is the change.
    k, n = 0.2, 2000
    pf = RelativeParticleFilter(
        ["1", "2"], np.random.default_rng(8), particles=n, roughening=k, ess_threshold=2.0
    )  # above 1: every update resamples
    pf.step(0.0, {}, [("1", "2", np.array([2.0, 0.0, 0.0]), None)])
    np.testing.assert_allclose(pf.weights("2"), 1.0 / n)
    before = pf.particles("2")
    pf.update([])
    jitter = pf.particles("2") - before
    expect = k * np.ptp(before[:, :2], axis=0) * n ** (-1.0 / 3.0)
    np.testing.assert_allclose(jitter[:, :2].std(axis=0), expect, rtol=0.08)
