"""The estimator's hot-path shortcuts agree with the plain computations they replace.

Cached cosines and sines of the particle headings, the batched pair statistics of the PF, the
multiplied-out window output covariance, the per-problem bookkeeping of the batched Eq. 1
solver, its ladder of damping factors tried at once and its cache of node-pair geometry
(issue 5, speed).
"""

from __future__ import annotations

import numpy as np
import pytest

import runtime.estimator.ranging as ranging_module
from runtime.estimator.crlb import all_pairs, square_layout
from runtime.estimator.particles import RelativeParticleFilter, weighted_pose_stats
from runtime.estimator.range_pf import RangeParticleFilter
from runtime.estimator.ranging import (
    RangingOptions,
    RangingProblem,
    _solve3,
    solve_relative_pose,
    solve_relative_poses,
)
from runtime.estimator.tight_window import PairRanges
from runtime.estimator.window import (
    Increment,
    SlidingWindowEstimator,
    pair_indices,
    relative_from_joint,
    relative_poses_batch,
)
from runtime.geometry import between, compose, node_ranges

ROBOTS = ("a", "b", "c")
NODES = square_layout(0.5, 0.3)
II, JJ = all_pairs(4, 4)


def _truth(k: int) -> dict[str, np.ndarray]:
    return {
        r: np.array([2.0 * n + 0.05 * k, 1.0 * n - 0.02 * k, 0.3 * n + 0.04 * k])
        for n, r in enumerate(ROBOTS)
    }


def _measurements(k: int, rng: np.random.Generator) -> list:
    poses = _truth(k)
    out = []
    for n, i in enumerate(ROBOTS):
        for j in ROBOTS[n + 1 :]:
            t = between(poses[i], poses[j]) + rng.normal(0.0, [0.05, 0.05, 0.02])
            out.append((i, j, t, np.diag([0.05, 0.05, 0.02]) ** 2))
    return out


def _odometry(k: int, rng: np.random.Generator) -> dict[str, Increment]:
    a, b = _truth(k - 1), _truth(k)
    return {r: Increment(between(a[r], b[r]) + rng.normal(0.0, 1e-3, 3)) for r in ROBOTS}


def _assert_trig_cached(pf: RelativeParticleFilter) -> None:
    theta = pf._X[2]
    np.testing.assert_allclose(pf._trig[0], np.cos(theta), rtol=0, atol=1e-15)
    np.testing.assert_allclose(pf._trig[1], np.sin(theta), rtol=0, atol=1e-15)


def _naive_estimates(pf: RelativeParticleFilter) -> dict[tuple[str, str], tuple]:
    """T_i_j statistics from the public particles and weights, without any cache."""
    out = {}
    for n, i in enumerate(ROBOTS):
        for j in ROBOTS[n + 1 :]:
            if not (pf.initialized(i) and pf.initialized(j)):
                continue
            rel = between(pf.particles(i), pf.particles(j))
            w = pf.weights(i) * pf.weights(j)
            out[(i, j)] = weighted_pose_stats(rel, w / w.sum())
    return out


@pytest.mark.parametrize("roughening", [0.0, 0.2])
def test_pf_heading_cache_and_estimates_match_plain_computation(roughening):
    rng = np.random.default_rng(3)
    pf = RelativeParticleFilter(
        ROBOTS, np.random.default_rng(4), particles=200, use_covariance=True, roughening=roughening
    )
    _assert_trig_cached(pf)
    resamples_seen = 0
    for k in range(1, 40):
        if k == 15:
            pf.reset_robot("b")  # re-initialized from the next measurement
        if k == 25:
            pf.reset_robot("a")  # the reference: everyone restarts
        out = pf.step(0.1 * k, _odometry(k, rng), _measurements(k, rng))
        _assert_trig_cached(pf)
        resamples_seen = pf.counters().get("resamples", 0)
        naive = _naive_estimates(pf)
        assert set(out) == set(naive)
        for pair, (mean, cov) in naive.items():
            np.testing.assert_allclose(out[pair].pose_i_j, mean, rtol=0, atol=1e-12)
            np.testing.assert_allclose(out[pair].covariance, cov, rtol=0, atol=1e-12)
    assert resamples_seen > 0  # the gather-on-resample path ran
    assert pf.counters()["initializations"] >= 3


def test_range_pf_ring_initialization_keeps_heading_cache():
    rng = np.random.default_rng(7)
    pf = RangeParticleFilter(ROBOTS, np.random.default_rng(8), particles=100)
    for k in range(1, 6):
        poses = _truth(k)
        ranges = []
        for n, i in enumerate(ROBOTS):
            for j in ROBOTS[n + 1 :]:
                r = node_ranges(between(poses[i], poses[j]), NODES, NODES, II, JJ)
                r = r + rng.normal(0.0, 0.05, r.size)
                ranges.append(PairRanges(i, j, NODES, NODES, II, JJ, r, 0.05))
        pf.step(0.1 * k, _odometry(k, rng), ranges)
        _assert_trig_cached(pf)
    assert pf.counters()["ring_initializations"] == 2


def test_window_output_covariance_matches_per_pair_formula():
    rng = np.random.default_rng(11)
    n = 4
    poses = np.column_stack([rng.uniform(-5, 5, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    a = rng.normal(size=(3 * n, 3 * n))
    joint = a @ a.T + 0.1 * np.eye(3 * n)
    ia, ib = pair_indices(n)
    t_ij, covs = relative_poses_batch(poses[ia], poses[ib], joint, ia, ib)
    for m, (i, j) in enumerate(zip(ia, ib, strict=True)):
        block = np.r_[3 * i + np.arange(3), 3 * j + np.arange(3)]
        ref = relative_from_joint(poses[i], poses[j], joint[np.ix_(block, block)])
        np.testing.assert_array_equal(t_ij[m], between(poses[i], poses[j]))
        np.testing.assert_allclose(covs[m], ref.covariance, rtol=1e-10, atol=1e-12)


def test_pair_indices_cached_and_read_only():
    a, b = pair_indices(5)
    ra, rb = np.triu_indices(5, k=1)
    np.testing.assert_array_equal(a, ra)
    np.testing.assert_array_equal(b, rb)
    assert pair_indices(5)[0] is a
    with pytest.raises(ValueError):
        a[0] = 3


def test_batched_solves_match_single_solves_with_mixed_progress():
    """Problems that converge at different iterations (one from a poor warm start, one with
    an outlier, one with too few ranges) solved together give each one's single solve."""
    rng = np.random.default_rng(21)
    truths = [np.array([3.0, 1.0, 0.4]), np.array([-2.0, 4.0, -2.5]), np.array([6.0, -1.0, 3.0])]
    guesses = [truths[0] + [0.01, -0.01, 0.005], truths[1] + [0.8, -0.6, 0.5], truths[2]]
    problems = []
    for n, (truth, guess) in enumerate(zip(truths, guesses, strict=True)):
        r = node_ranges(truth, NODES, NODES, II, JJ) + rng.normal(0.0, 0.03, II.size)
        if n == 2:
            r[3] += 2.0  # an outlier: down-weighted by the Huber loss
        problems.append(RangingProblem(NODES, NODES, II, JJ, r, 0.05, guess))
    problems.append(RangingProblem(NODES, NODES, II[:2], JJ[:2], [1.0, 1.2], 0.05, truths[0]))
    batched = solve_relative_poses(problems)
    iterations = set()
    for p, res in zip(problems, batched, strict=True):
        single = solve_relative_poses([p])[0]  # solved alone
        assert res.flags == single.flags
        assert res.iterations == single.iterations
        if single.pose is None:
            assert res.pose is None
            continue
        iterations.add(res.iterations)
        np.testing.assert_allclose(res.pose, single.pose, rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.covariance, single.covariance, rtol=1e-7, atol=1e-14)
    assert len(iterations) > 1  # the problems really stopped at different iterations


def _hard_problems(rng, count):
    """Random Eq. 1 batches, many ill-conditioned: collinear or tiny layouts, gross errors,
    far-off starts, 3-16 ranges, every loss and several tolerances and iteration limits."""
    for _ in range(count):
        kind = rng.integers(4)
        nodes = NODES.copy()
        if kind == 1:
            nodes[:, 1] = 0.0  # collinear
        elif kind == 2:
            nodes *= 1e-4  # almost coincident
        m = int(rng.integers(3, 17))
        sel = rng.choice(16, m, replace=False)
        ii, jj = II[sel], JJ[sel]
        truth = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(-3, 3)])
        r = node_ranges(truth, nodes, nodes, ii, jj) + rng.normal(0, rng.choice([0.01, 2.0]), m)
        if kind == 3:
            r = np.abs(r * rng.uniform(0, 3, m))
        key = (nodes.tobytes(), nodes.tobytes(), ii.astype(np.intp).tobytes(),
               jj.astype(np.intp).tobytes())  # fmt: skip
        batch = int(rng.integers(1, 5))
        starts = truth + rng.normal(0, 1, (batch, 3)) * rng.choice([0.1, 3.0, 30.0], (batch, 1))
        opt = RangingOptions(
            loss=("huber", "cauchy", "linear")[rng.integers(3)],
            max_iterations=int(rng.choice([1, 2, 5, 50])),
            step_tolerance=float(rng.choice([1e-3, 1e-9, 0.0])),
        )
        yield [ranging_module._Problem(key, r, np.full(m, 10.0))] * batch, starts, opt


def test_damping_ladder_takes_the_sequential_levenberg_marquardt_steps(monkeypatch):
    """Trying λ, 10λ, 100λ, 1000λ in one batch gives bit for bit the poses, iteration counts
    and convergence of the one-λ-at-a-time method (a ladder of one rung), also on
    ill-conditioned problems where λ climbs to its 1e12 limit, with fewer residual
    evaluations."""
    evaluations = [0]
    residuals = ranging_module._Batch.residuals

    def counted(self, poses):
        evaluations[0] += 1
        return residuals(self, poses)

    monkeypatch.setattr(ranging_module._Batch, "residuals", counted)
    lm = ranging_module._levenberg_marquardt
    cases = list(_hard_problems(np.random.default_rng(5), 300))
    with np.errstate(all="ignore"):
        ladder = [lm(problems, starts, opt) for problems, starts, opt in cases]
        with_ladder, evaluations[0] = evaluations[0], 0
        monkeypatch.setattr(ranging_module, "_RUNGS", 1)
        sequential = [lm(problems, starts, opt) for problems, starts, opt in cases]
    for fits_a, fits_b in zip(ladder, sequential, strict=True):
        for a, b in zip(fits_a, fits_b, strict=True):
            assert np.array_equal(a.pose, b.pose, equal_nan=True)
            assert (a.iterations, a.converged) == (b.iterations, b.converged)
            assert np.array_equal(a.info, b.info, equal_nan=True)
    assert with_ladder < 0.8 * evaluations[0]  # the rejected steps cost no extra evaluations


def test_max_iterations_must_allow_a_step():
    with pytest.raises(ValueError, match="max_iterations"):
        RangingOptions(max_iterations=0)


def test_node_geometry_cache_follows_changed_node_positions():
    truth = np.array([2.0, 0.5, 0.3])
    moved = NODES.copy()
    moved[1, :2] += [0.15, -0.1]
    results = []
    for nodes in (NODES, moved, NODES):
        r = node_ranges(truth, nodes, nodes, II, JJ)  # exact ranges of these positions
        results.append(solve_relative_pose(nodes, nodes, II, JJ, r, 0.05, initial_guess=truth))
    for res in results:
        assert res.rms_residual_m < 1e-6  # fitted against the positions it was given
    np.testing.assert_array_equal(results[0].pose, results[2].pose)
    # the same ranges against the other layout do not fit: the cache does not mix them up
    r_moved = node_ranges(truth, moved, moved, II, JJ)
    mixed = solve_relative_pose(NODES, NODES, II, JJ, r_moved, 0.05, initial_guess=truth)
    assert mixed.rms_residual_m > 1e-3


def test_node_geometry_caches_stay_bounded_in_bytes_with_ever_new_long_epochs(monkeypatch):
    """Long epochs (epoch_period_s of a second) hold hundreds of ranges in an order new every
    epoch: the geometry caches must not keep an n x n kernel per epoch (a 1024-entry cache of
    them grew the service by about 18 MB an epoch). Retained memory measured with
    tracemalloc; the estimates are those of an uncached solve."""
    import gc
    import tracemalloc

    monkeypatch.setattr(ranging_module, "GEOMETRY_CACHE_BYTES", 8 * 2**20, raising=False)
    caches = (ranging_module._error_correlation, ranging_module._pair_geometry)
    for cached in caches:
        cached.cache_clear()
    truth = np.array([2.0, 0.5, 0.3])
    rng = np.random.default_rng(3)
    opts = RangingOptions(correlated_fraction=0.5)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        for _ in range(25):  # 25 epochs of 400 ranges (a 1.3 MB kernel each), new orders
            order = rng.permutation(np.tile(np.arange(len(II)), 25))
            ii, jj = II[order], JJ[order]
            r = node_ranges(truth, NODES, NODES, ii, jj) + rng.normal(0, 0.03, len(ii))
            solve_relative_pose(NODES, NODES, ii, jj, r, 0.05, initial_guess=truth, options=opts)
        gc.collect()
        retained = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
        for cached in caches:
            cached.cache_clear()
    assert retained < 12 * 2**20, f"{retained / 2**20:.0f} MB retained"
    # the bounded cache returns what an uncached computation gives
    r = node_ranges(truth, NODES, NODES, ii, jj) + rng.normal(0, 0.03, len(ii))
    first = solve_relative_pose(NODES, NODES, ii, jj, r, 0.05, initial_guess=truth, options=opts)
    again = solve_relative_pose(NODES, NODES, ii, jj, r, 0.05, initial_guess=truth, options=opts)
    np.testing.assert_array_equal(first.pose, again.pose)
    np.testing.assert_array_equal(first.covariance, again.covariance)


def test_pf_prediction_composes_odometry():
    """With no noise the prediction is exactly x · (dx, dy, dθ) (cached cos/sin of θ)."""
    pf = RelativeParticleFilter(
        ROBOTS, np.random.default_rng(1), particles=50, sigma_d_m=0.0, sigma_theta_rad=0.0
    )
    rng = np.random.default_rng(2)
    pf.step(0.0, {}, _measurements(0, rng))
    before = pf.particles("b")
    inc = Increment(np.array([0.3, -0.1, 0.7]))
    pf.predict({r: inc for r in ROBOTS}, 0.1)
    np.testing.assert_allclose(pf.particles("b"), compose(before, inc.delta), atol=1e-12)
    _assert_trig_cached(pf)


def test_damped_solve_flags_unsolvable_rows_and_solves_the_others():
    good = np.array([[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]])
    g = np.array([1.0, -2.0, 0.5])
    expected = np.linalg.solve(good + 0.1 * np.diag(np.diag(good)), g)
    h = np.stack([good, np.full((3, 3), np.nan), good, np.zeros((3, 3))])
    lam = np.array([0.1, 0.1, 0.1, 0.0])  # the last one is exactly singular: LAPACK refuses
    step, ok = _solve3(h, np.tile(g, (4, 1)), lam)
    assert ok == [True, False, True, False]
    np.testing.assert_allclose(step[0], expected, rtol=1e-12)
    np.testing.assert_array_equal(step[0], step[2])
    np.testing.assert_array_equal(step[[1, 3]], 0.0)
    step, ok = _solve3(h[[0, 2]], np.tile(g, (2, 1)), lam[[0, 2]])
    assert ok == [True, True]


def test_window_shared_robust_loss_downweights_an_outlier_constraint():
    """One loss object serves every constraint factor: Huber and Cauchy both resist a 3 m
    outlier constraint that pulls the plain Gaussian window away."""
    truth = np.array([2.0, 1.0, 0.5])
    cov = np.diag([0.05, 0.05, 0.02]) ** 2
    odo = {r: Increment(np.zeros(3), np.diag([1e-6, 1e-6, 1e-7])) for r in ROBOTS[:2]}
    errors = {}
    for robust in (None, "huber", "cauchy"):
        est = SlidingWindowEstimator(ROBOTS[:2], window=10, robust=robust)
        for k in range(12):
            pose = truth + (np.array([3.0, 0.0, 0.0]) if k == 11 else 0.0)
            out = est.update(0.1 * k, odo if k else {}, [("a", "b", pose, cov)])
        errors[robust] = float(np.hypot(*(out[("a", "b")].pose_i_j[:2] - truth[:2])))
    assert errors[None] > 0.1
    assert errors["huber"] < 0.5 * errors[None]
    assert errors["cauchy"] < errors["huber"]


def test_resampling_robots_together_equals_one_by_one():
    """The batched systematic resampling draws the same uniforms and picks the same particles
    as resampling each robot in turn, and leaves the generator in the same state."""
    pfs = [RelativeParticleFilter(ROBOTS, np.random.default_rng(11), particles=300) for _ in "ab"]
    state = np.random.default_rng(12)
    X = state.normal(size=(3, 3, 300))
    logw = state.normal(scale=3.0, size=(3, 300))
    for pf in pfs:
        pf._X[:] = X
        pf._trig[0], pf._trig[1] = np.cos(X[2]), np.sin(X[2])
        pf._logw[:] = logw
    rows = np.array([1, 2])
    w = np.exp(logw[rows] - logw[rows].max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    pfs[0]._resample_rows(rows, w)
    for row, weights in zip(rows, w, strict=True):
        pfs[1]._resample(int(row), weights)
    for name in ("_X", "_trig", "_logw"):
        np.testing.assert_array_equal(getattr(pfs[0], name), getattr(pfs[1], name))
    assert not np.array_equal(pfs[0]._X, X)  # something was resampled
    assert pfs[0].rng.random() == pfs[1].rng.random()
    assert pfs[0].counters()["resamples"] == pfs[1].counters()["resamples"] == 2
