"""Eq. 1 per-epoch solver, cold initialisation, robust loss, flags, range-bias models, MURP."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from runtime.estimator.bias import (
    FacingTerm,
    RangeBiasModel,
    facing_cosines,
    fit_constant_bias,
    fit_facing_bias,
    solve_with_bias,
)
from runtime.estimator.crlb import all_pairs, crlb_covariance, square_layout
from runtime.estimator.ranging import (
    RangingOptions,
    RangingProblem,
    RangingQuality,
    index_ranges,
    solve_relative_pose,
    solve_relative_poses,
)
from runtime.geometry import between, node_ranges, wrap_angle

MURP = Path(__file__).resolve().parents[2] / "shared" / "data" / "murp"
HEX_XY = np.array(
    [
        [0.284, 0.160],
        [0.006, 0.320],
        [-0.271, 0.160],
        [-0.271, -0.160],
        [0.006, -0.320],
        [0.284, -0.160],
    ]
)


def hexagon(height_m: float) -> np.ndarray:
    return np.column_stack([HEX_XY, np.full(6, height_m)])


def pose_error(est: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    return float(np.hypot(*(est[:2] - truth[:2]))), abs(float(wrap_angle(est[2] - truth[2])))


def random_pose(rng: np.random.Generator, d_min: float, d_max: float) -> np.ndarray:
    d = rng.uniform(d_min, d_max)
    phi = rng.uniform(-np.pi, np.pi)
    return np.array([d * math.cos(phi), d * math.sin(phi), rng.uniform(-np.pi, np.pi)])


def test_cold_init_finds_global_optimum_squares():
    rng = np.random.default_rng(5)
    ii, jj = all_pairs(4, 4)
    misses = 0
    n = 150
    for _ in range(n):
        ni = square_layout(rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.5))
        nj = square_layout(rng.uniform(0.3, 0.7), rng.uniform(0.1, 0.5))
        truth = random_pose(rng, 1.0, 25.0)
        res = solve_relative_pose(ni, nj, ii, jj, node_ranges(truth, ni, nj, ii, jj), 0.05)
        assert res.flags & RangingQuality.NO_PRIOR_INIT
        t_err, r_err = pose_error(res.pose, truth)
        misses += t_err > 1e-4 or r_err > 1e-4
    assert misses <= 1, f"{misses}/{n} cold starts missed the global optimum"


def test_cold_init_finds_global_optimum_murp_hexagon_with_height_difference():
    rng = np.random.default_rng(6)
    ni, nj = hexagon(1.75), hexagon(0.50)
    ii, jj = all_pairs(6, 6)
    misses = 0
    for _ in range(100):
        truth = random_pose(rng, 1.0, 12.0)
        res = solve_relative_pose(ni, nj, ii, jj, node_ranges(truth, ni, nj, ii, jj), 0.1)
        t_err, r_err = pose_error(res.pose, truth)
        misses += t_err > 1e-4 or r_err > 1e-4
    assert misses <= 1


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_cold_init_reaches_the_basin_of_the_truth_with_noise(loss):
    # With noise the optimum is unknown, but the cold start must do at least as well as LM
    # started from the true pose, to the solver's tolerance: each stops within its decrement
    # tolerance in χ² (half that in cost) of the same minimum. A wrong basin costs more by
    # orders of magnitude.
    rng = np.random.default_rng(9)
    opt = RangingOptions(loss=loss)
    for n in range(60):
        if n % 2:
            ni, nj = square_layout(rng.uniform(0.3, 0.7), 0.3), square_layout(0.5, 0.3)
            ii, jj = all_pairs(4, 4)
        else:
            ni, nj = hexagon(1.75), hexagon(0.5)
            ii, jj = all_pairs(6, 6)
        truth = random_pose(rng, 1.0, 15.0)
        r = node_ranges(truth, ni, nj, ii, jj) + rng.normal(0.0, 0.1, ii.size)
        cold = solve_relative_pose(ni, nj, ii, jj, r, 0.1, options=opt)
        from_truth = solve_relative_pose(ni, nj, ii, jj, r, 0.1, initial_guess=truth, options=opt)
        assert cold.cost <= from_truth.cost + opt.decrement_tolerance


def test_cold_init_from_a_few_ranges_only():
    # Only 5 of 16 ranges: still 3 unknowns, solvable.
    ni = nj = square_layout(0.5, 0.3)
    ii = np.array([0, 1, 2, 3, 0])
    jj = np.array([0, 1, 2, 3, 2])
    truth = np.array([2.0, -1.5, 2.0])
    res = solve_relative_pose(ni, nj, ii, jj, node_ranges(truth, ni, nj, ii, jj), 0.05)
    assert res.n_ranges == 5
    assert pose_error(res.pose, truth)[0] < 1e-4


def test_warm_start_is_used_and_converges_fast():
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([3.0, 1.0, 0.5])
    r = node_ranges(truth, ni, nj, ii, jj)
    res = solve_relative_pose(
        ni, nj, ii, jj, r, 0.05, initial_guess=truth + np.array([0.1, -0.1, 0.05])
    )
    assert not res.flags & RangingQuality.NO_PRIOR_INIT
    assert res.iterations <= 8
    # noise-free: far inside the 0.03σ at which the solver stops (σ_r = 0.05 m)
    assert pose_error(res.pose, truth)[0] < 1e-4


def test_bad_warm_start_falls_back_to_cold_init():
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([8.0, 2.0, 0.5])
    r = node_ranges(truth, ni, nj, ii, jj)
    # From this guess behind robot i, LM alone stalls (iteration limit, RMS residual ≈ 13σ).
    res = solve_relative_pose(ni, nj, ii, jj, r, 0.05, initial_guess=[-7.62, -2.46, 0.05])
    assert res.flags & RangingQuality.WARM_START_REJECTED
    assert res.flags & RangingQuality.NO_PRIOR_INIT
    assert pose_error(res.pose, truth)[0] < 1e-4


def test_both_directions_and_index_ranges():
    ids_i, ids_j = [10, 11, 12, 13], [20, 21, 22, 23]
    ni, nj = square_layout(0.4, 0.3), square_layout(0.6, 0.5)
    truth = np.array([-2.0, 2.5, -1.0])
    ii, jj = all_pairs(4, 4)
    r = node_ranges(truth, ni, nj, ii, jj)
    # Directed samples as measured: i's nodes to j's, j's nodes to i's, and one stranger.
    local = np.concatenate([np.take(ids_i, ii), np.take(ids_j, jj), [99]])
    peer = np.concatenate([np.take(ids_j, jj), np.take(ids_i, ii), [10]])
    rr = np.concatenate([r, r + 0.01, [5.0]])
    idx_i, idx_j, ranges, unmatched = index_ranges(ids_i, ids_j, local, peer, rr)
    assert unmatched == 1
    assert ranges.size == 32
    np.testing.assert_allclose(
        node_ranges(truth, ni, nj, idx_i, idx_j), ranges - np.repeat([0.0, 0.01], 16)
    )
    res = solve_relative_pose(ni, nj, idx_i, idx_j, ranges, 0.05)
    assert res.n_ranges == 32
    none = index_ranges([], ids_j, local, peer, rr)
    assert none[0].size == 0 and none[3] == rr.size
    # Each pair measured once exact and once +1 cm: the solution fits the mean.
    assert res.rms_residual_m == pytest.approx(0.005, abs=5e-4)


def test_covariance_matches_crlb_at_the_solution():
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([4.0, -1.0, 1.0])
    r = node_ranges(truth, ni, nj, ii, jj)
    independent = RangingOptions(correlated_fraction=0.0)
    res = solve_relative_pose(ni, nj, ii, jj, r, 0.07, options=independent)
    np.testing.assert_allclose(res.covariance, crlb_covariance(truth, ni, nj, ii, jj, 0.07), 1e-6)
    # Residual scaling inflates by the reduced chi-square when it exceeds one.
    rng = np.random.default_rng(3)
    noisy = r + rng.normal(0.0, 0.2, r.size)
    plain = solve_relative_pose(ni, nj, ii, jj, noisy, 0.05, options=RangingOptions(loss="linear"))
    scaled = solve_relative_pose(
        ni,
        nj,
        ii,
        jj,
        noisy,
        0.05,
        options=RangingOptions(loss="linear", covariance_scaling="residual"),
    )
    factor = plain.chi2 / (16 - 3)
    assert factor > 4
    np.testing.assert_allclose(scaled.covariance, plain.covariance * factor, rtol=1e-9)


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_robust_loss_resists_positive_nlos_outliers(loss):
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([3.0, 0.8, -0.7])
    rng = np.random.default_rng(11)
    worse = 0
    for _ in range(20):
        r = node_ranges(truth, ni, nj, ii, jj) + rng.normal(0.0, 0.03, 16)
        bad = rng.choice(16, size=3, replace=False)
        r[bad] += rng.uniform(0.8, 2.0, 3)
        ls = solve_relative_pose(ni, nj, ii, jj, r, 0.03, options=RangingOptions(loss="linear"))
        rob = solve_relative_pose(ni, nj, ii, jj, r, 0.03, options=RangingOptions(loss=loss))
        e_ls, e_rob = pose_error(ls.pose, truth)[0], pose_error(rob.pose, truth)[0]
        assert rob.flags & RangingQuality.OUTLIERS_REJECTED
        assert rob.n_outliers >= 2
        worse += e_rob > 0.3 * e_ls
    assert worse <= 2


def test_invalid_ranges_are_dropped_and_counted():
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([2.0, 2.0, 0.3])
    r = node_ranges(truth, ni, nj, ii, jj)
    r[[0, 1, 2, 3]] = [np.nan, -1.0, 0.0, 150.0]
    jj = jj.copy()
    jj[4] = 7  # unknown node index
    sigma = np.full(16, 0.05)
    sigma[5] = np.inf
    res = solve_relative_pose(ni, nj, ii, jj, r, sigma, initial_guess=[np.nan, 0.0, 0.0])
    assert res.n_dropped == 6 and res.n_ranges == 10
    assert res.flags & RangingQuality.INVALID_RANGES_DROPPED
    assert res.flags & RangingQuality.NO_PRIOR_INIT  # a non-finite guess is no guess
    assert pose_error(res.pose, truth)[0] < 1e-4


@pytest.mark.parametrize("n_valid", [0, 1, 2])
def test_too_few_ranges_gives_no_pose(n_valid):
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    r = np.full(16, np.nan)
    r[:n_valid] = 2.0
    res = solve_relative_pose(ni, nj, ii, jj, r, 0.05)
    assert res.pose is None and not res.ok
    assert res.flags & RangingQuality.TOO_FEW_RANGES
    assert np.all(np.isinf(res.covariance))
    empty = solve_relative_pose(ni, nj, [], [], [], 0.05)
    assert empty.pose is None and empty.n_ranges == 0


def test_mismatched_lengths_raise_a_clear_error():
    ni = square_layout(0.5)
    with pytest.raises(ValueError, match="same length"):
        solve_relative_pose(ni, ni, [0, 1], [0, 1, 2], [1.0, 1.0, 1.0], 0.05)


def test_coincident_nodes_are_ill_conditioned():
    ni = square_layout(0.5, 0.3)
    nj = np.tile([[0.0, 0.0, 0.3]], (4, 1))  # all peer nodes at one point: θ unobservable
    ii, jj = all_pairs(4, 4)
    truth = np.array([3.0, 1.0, 0.4])
    res = solve_relative_pose(ni, nj, ii, jj, node_ranges(truth, ni, nj, ii, jj), 0.05)
    assert res.flags & RangingQuality.ILL_CONDITIONED
    assert res.flags & RangingQuality.SINGULAR
    assert np.all(np.isinf(res.covariance)) and not res.ok
    assert pose_error(res.pose, truth)[0] < 1e-4  # the position is still determined


def test_collinear_layouts_are_mirror_ambiguous():
    line = np.array([[0.3, 0.0, 0.3], [-0.3, 0.0, 0.3]])
    ii, jj = all_pairs(2, 2)
    truth = np.array([2.0, 1.0, 0.4])
    res = solve_relative_pose(line, line, ii, jj, node_ranges(truth, line, line, ii, jj), 0.05)
    assert res.flags & RangingQuality.MIRROR_AMBIGUOUS
    mirrored = np.array([truth[0], -truth[1], -truth[2]])
    assert min(pose_error(res.pose, truth)[0], pose_error(res.pose, mirrored)[0]) < 1e-4


def test_constant_bias_fit_and_correction():
    ids_i, ids_j = np.arange(4), np.arange(4, 8)
    ni, nj = square_layout(0.5, 0.3), square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    node_bias = np.array([0.05, -0.02, 0.03, 0.0, -0.1, -0.06, -0.08, -0.12])
    rng = np.random.default_rng(2)
    # Calibration: many true poses, errors = node bias sum + small noise.
    loc, peer, err = [], [], []
    for _ in range(50):
        loc.append(ids_i[ii])
        peer.append(ids_j[jj])
        err.append(node_bias[ids_i[ii]] + node_bias[ids_j[jj]] + rng.normal(0, 0.01, 16))
    loc, peer, err = np.concatenate(loc), np.concatenate(peer), np.concatenate(err)
    for per in ("node", "pair"):
        model = fit_constant_bias(loc, peer, err, per=per)
        pred = model.constant_bias(ids_i[ii], ids_j[jj])
        np.testing.assert_allclose(pred, node_bias[ids_i[ii]] + node_bias[ids_j[jj]], atol=0.01)
    model = fit_constant_bias(loc, peer, err, per="node")
    truth = np.array([2.5, -0.5, 1.2])
    r = node_ranges(truth, ni, nj, ii, jj) + node_bias[ids_i[ii]] + node_bias[ids_j[jj]]
    raw = solve_relative_pose(ni, nj, ii, jj, r, 0.05)
    corrected = solve_with_bias(ni, nj, ids_i, ids_j, ii, jj, r, 0.05, model)
    assert pose_error(corrected.pose, truth)[0] < 0.02 < pose_error(raw.pose, truth)[0]
    # Reversed direction lookup of directed pair constants.
    directed = RangeBiasModel(pair_m={(1, 5): 0.2})
    np.testing.assert_allclose(directed.constant_bias([5, 1, 2], [1, 5, 5]), [0.2, 0.2, 0.0])


def test_facing_cosines_geometry():
    ni = np.array([[0.3, 0.0, 0.5], [-0.3, 0.0, 0.5]])
    nj = np.array([[0.3, 0.0, 0.5], [-0.3, 0.0, 0.5]])
    # j 3 m ahead, turned around: i's front node and j's front node face each other.
    ci, cj = facing_cosines([3.0, 0.0, np.pi], ni, nj, [0, 1, 0], [0, 1, 1])
    np.testing.assert_allclose(ci, [1.0, -1.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(cj, [1.0, -1.0, -1.0], atol=1e-12)


def test_facing_bias_fit_and_fixed_point_solve():
    ids_i, ids_j = np.arange(6), np.arange(6, 12)
    ni, nj = hexagon(0.5), hexagon(0.5)
    ii, jj = all_pairs(6, 6)
    true_term = FacingTerm(mean_cos_m=-0.055, product_cos_m=0.02)
    rng = np.random.default_rng(4)
    cks, cls, errs = [], [], []
    for _ in range(40):
        pose = random_pose(rng, 1.5, 6.0)
        ck, cl = facing_cosines(pose, ni, nj, ii, jj)
        cks.append(ck)
        cls.append(cl)
        errs.append(-0.1 + true_term(ck, cl) + rng.normal(0, 0.01, ck.size))
    fit = fit_facing_bias(np.concatenate(cks), np.concatenate(cls), np.concatenate(errs))
    assert fit.facing.mean_cos_m == pytest.approx(-0.055, abs=0.005)
    assert fit.facing.product_cos_m == pytest.approx(0.02, abs=0.005)
    assert fit.intercepts_m[None] == pytest.approx(-0.1, abs=0.005)
    assert fit.rms_after_m < 0.012 < fit.rms_before_m
    model = RangeBiasModel(constant_m=fit.intercepts_m[None], facing=fit.facing)
    const_only = RangeBiasModel(constant_m=fit.intercepts_m[None])
    truth = np.array([2.0, 0.5, 2.8])
    ck, cl = facing_cosines(truth, ni, nj, ii, jj)
    r = node_ranges(truth, ni, nj, ii, jj) - 0.1 + true_term(ck, cl)
    res = solve_with_bias(ni, nj, ids_i, ids_j, ii, jj, r, 0.05, model)
    ref = solve_with_bias(ni, nj, ids_i, ids_j, ii, jj, r, 0.05, const_only)
    assert res.flags & RangingQuality.NO_PRIOR_INIT
    assert pose_error(res.pose, truth)[0] < 0.3 * pose_error(ref.pose, truth)[0]
    # correct() with stored node positions agrees with the array path at the same pose.
    positions = {int(k): tuple(p) for k, p in zip(ids_i, ni, strict=True)}
    positions |= {int(k): tuple(p) for k, p in zip(ids_j, nj, strict=True)}
    stored = RangeBiasModel(
        constant_m=model.constant_m, facing=model.facing, node_positions_m=positions
    )
    corrected = stored.correct(ids_i[ii], ids_j[jj], r, truth)
    np.testing.assert_allclose(corrected, r - model.bias(ids_i[ii], ids_j[jj], ck, cl))


def _murp_rows(trial: int, a: int, b: int) -> list[dict[str, str]]:
    path = MURP / f"{trial:02d}" / f"{trial:02d}_base-{a}_targ-{b}_win-1_step-1.csv"
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _murp_arrays(rows: list[dict[str, str]]) -> tuple[np.ndarray, np.ndarray, float, float]:
    def f(row: dict[str, str], key: str) -> float:
        return float(row[key]) if row[key] not in ("", "nan") else math.nan

    truth = np.array(
        [
            between(
                [f(r, "A_x"), f(r, "A_y"), math.radians(f(r, "A_yaw"))],
                [f(r, "B_x"), f(r, "B_y"), math.radians(f(r, "B_yaw"))],
            )
            for r in rows
        ]
    )
    ranges = np.array([[f(r, f"{i}_{j}") for i in range(1, 7) for j in range(1, 7)] for r in rows])
    z_a = float(np.nanmean([f(r, "A_z") for r in rows]))
    z_b = float(np.nanmean([f(r, "B_z") for r in rows]))
    return truth, ranges, z_a, z_b


@pytest.mark.murp
@pytest.mark.skipif(not (MURP / "13").is_dir(), reason="MURP data (../shared) not present")
def test_murp_trial13_pair_2_3_per_epoch_solve():
    truth, ranges, z_a, z_b = _murp_arrays(_murp_rows(13, 2, 3))
    ni, nj = hexagon(z_a), hexagon(z_b)
    ii, jj = all_pairs(6, 6)
    # Constant bias of the pair from the stationary calibration trial 01.
    cal_truth, cal_ranges, cz_a, cz_b = _murp_arrays(_murp_rows(1, 2, 3))
    cal_err = np.concatenate(
        [
            r - node_ranges(t, hexagon(cz_a), hexagon(cz_b), ii, jj)
            for t, r in zip(cal_truth, cal_ranges, strict=True)
        ]
    )
    bias = RangeBiasModel(constant_m=float(np.nanmedian(cal_err)))
    assert -0.15 < bias.constant_m < -0.03  # the README: pair 2-3 reads short
    errors = {"raw": [], "bias": []}
    prev = {"raw": None, "bias": None}
    ids_i, ids_j = np.arange(6, 12), np.arange(12, 18)
    for t, r in zip(truth, ranges, strict=True):
        for name in errors:
            if name == "raw":
                res = solve_relative_pose(ni, nj, ii, jj, r, 0.1, initial_guess=prev[name])
            else:
                res = solve_with_bias(
                    ni, nj, ids_i, ids_j, ii, jj, r, 0.1, bias, initial_guess=prev[name]
                )
            assert res.pose is not None
            prev[name] = res.pose
            errors[name].append(pose_error(res.pose, t))
    raw = np.mean(errors["raw"], axis=0)
    corrected = np.mean(errors["bias"], axis=0)
    assert raw[0] < 0.6 and math.degrees(raw[1]) < 10.0
    assert corrected[0] < raw[0]


def test_batched_solves_match_single_solves_and_isolate_bad_problems():
    # Several pairs in one call: same results as one by one, whatever the others contain
    # (a warm start in the wrong half-plane, too few ranges, different lengths).
    rng = np.random.default_rng(21)
    problems, truths = [], []
    ni, nj = square_layout(0.5, 0.3), hexagon(0.5)
    ii, jj = all_pairs(4, 6)
    for n in range(6):
        keep = rng.random(ii.size) < (0.2 if n == 4 else 0.8)
        truth = random_pose(rng, 2.0, 12.0)
        r = node_ranges(truth, ni, nj, ii, jj) + rng.normal(0.0, 0.1, ii.size)
        guess = truth + rng.normal(0.0, 0.2, 3)
        if n == 2:
            guess = np.array([-truth[0], -truth[1], truth[2] + np.pi])
        problems.append(RangingProblem(ni, nj, ii[keep], jj[keep], r[keep], 0.1, guess))
        truths.append(truth)
    problems.append(RangingProblem(ni, nj, ii[:2], jj[:2], r[:2], 0.1, truths[0]))
    batched = solve_relative_poses(problems)
    assert batched[-1].pose is None and batched[-1].flags & RangingQuality.TOO_FEW_RANGES
    assert pose_error(batched[2].pose, truths[2])[0] < 0.5
    for p, b in zip(problems, batched, strict=True):
        one = solve_relative_poses([p])[0]  # solved alone
        assert b.flags == one.flags and b.n_ranges == one.n_ranges
        if one.pose is not None:
            np.testing.assert_allclose(b.pose, one.pose, atol=1e-9)
            np.testing.assert_allclose(b.covariance, one.covariance, rtol=1e-9)


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.8])
def test_correlated_error_covariance_matches_monte_carlo(rho):
    # Ranges whose errors share a fraction rho of their variance through the kernel over the
    # node positions: the covariance reported at the truth is the spread of the solutions.
    ni, nj = square_layout(0.5, 0.3), square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([5.0, 2.0, 0.7])
    sigma = 0.1
    opt = RangingOptions(loss="linear", correlated_fraction=rho, correlation_length_m=0.7)
    dist2 = ((ni[ii, None, :2] - ni[None, ii, :2]) ** 2).sum(-1) + (
        (nj[jj, None, :2] - nj[None, jj, :2]) ** 2
    ).sum(-1)
    cov_r = sigma**2 * ((1 - rho) * np.eye(ii.size) + rho * np.exp(-dist2 / (2 * 0.7**2)))
    chol = np.linalg.cholesky(cov_r)
    rng = np.random.default_rng(11)
    exact = node_ranges(truth, ni, nj, ii, jj)
    errors = []
    for _ in range(2000):
        r = exact + chol @ rng.standard_normal(ii.size)
        res = solve_relative_pose(ni, nj, ii, jj, r, sigma, initial_guess=truth, options=opt)
        errors.append([*(res.pose[:2] - truth[:2]), wrap_angle(res.pose[2] - truth[2])])
    empirical = np.cov(np.array(errors).T)
    reported = solve_relative_pose(ni, nj, ii, jj, exact, sigma, options=opt).covariance
    for k in range(3):
        assert empirical[k, k] == pytest.approx(reported[k, k], rel=0.12)
    plain = RangingOptions(loss="linear", correlated_fraction=0.0)
    independent = solve_relative_pose(ni, nj, ii, jj, exact, sigma, options=plain).covariance
    if rho == 0.8:  # the independent model misses it: x (along the line of sight) grows
        assert reported[0, 0] > 1.2 * independent[0, 0]


def test_the_ambiguity_flag_compares_the_runner_up_in_chi2_with_ambiguity_chi2():
    # Three nodes, one 1 cm off the line of the other two: the mirror image of the truth is a
    # distinct local minimum that fits almost, not exactly, as well. Its Δχ² is measured here
    # by a warm start in that basin (loss "linear": χ² = 2·cost), and the flag must switch
    # where ambiguity_chi2 crosses it (a cost difference compared with it flips at Δχ²/2).
    ni = np.array([[0.3, 0.0, 0.3], [-0.3, 0.0, 0.3], [0.0, 0.01, 0.3]])
    ii, jj = all_pairs(3, 3)
    truth = np.array([2.0, 1.0, 0.4])
    r = node_ranges(truth, ni, ni, ii, jj)
    sigma = 0.0075
    base = RangingOptions(loss="linear", correlated_fraction=0.0)
    best = solve_relative_pose(ni, ni, ii, jj, r, sigma, options=base)
    assert pose_error(best.pose, truth)[0] < 1e-6
    mirrored = [truth[0], -truth[1], -truth[2]]
    runner = solve_relative_pose(ni, ni, ii, jj, r, sigma, options=base, initial_guess=mirrored)
    assert not runner.flags & RangingQuality.NO_PRIOR_INIT  # it stayed in the mirror's basin
    assert pose_error(runner.pose, truth)[0] > 1.0
    delta_chi2 = runner.chi2 - best.chi2
    assert 1.0 < delta_chi2 < 10.0
    for factor, ambiguous in ((0.8, False), (1.2, True)):
        opt = RangingOptions(
            loss="linear", correlated_fraction=0.0, ambiguity_chi2=factor * delta_chi2
        )
        res = solve_relative_pose(ni, ni, ii, jj, r, sigma, options=opt)
        assert bool(res.flags & RangingQuality.MIRROR_AMBIGUOUS) == ambiguous, factor


def test_the_procrustes_candidates_alone_find_the_truth():
    # A one-point grid (one bearing and heading at two distances) and one LM iteration leave
    # the cold start to the multilateration + Procrustes candidates: from exact ranges (and
    # the known node heights) one of them is the truth, exactly.
    rng = np.random.default_rng(12)
    ii, jj = all_pairs(4, 4)
    opt = RangingOptions(grid_bearings=1, grid_headings=1, max_iterations=1)
    for _ in range(30):
        # irregular layouts, off the body origin (a square about it hides the |C|² terms)
        ni = square_layout(0.5, 0.3) + np.append(rng.uniform(-0.2, 0.2, 2), 0.0)
        nj = square_layout(0.5, 0.3) + np.column_stack(
            [rng.uniform(-0.1, 0.1, (4, 2)), np.zeros(4)]
        )
        truth = random_pose(rng, 1.5, 15.0)
        r = node_ranges(truth, ni, nj, ii, jj)
        res = solve_relative_pose(ni, nj, ii, jj, r, 0.05, options=opt)
        assert max(pose_error(res.pose, truth)) < 1e-4, truth


def test_outliers_are_counted_on_both_sides_of_the_fit():
    # A range shorter than the fit (a reflection reaching the other node first, a bias
    # over-correction) is as much an outlier as a longer one: n_outliers counts
    # |measured − predicted| / σ > outlier_sigma at the returned pose.
    ni = nj = square_layout(0.5, 0.3)
    ii, jj = all_pairs(4, 4)
    truth = np.array([3.0, 0.8, -0.7])
    rng = np.random.default_rng(4)
    r = node_ranges(truth, ni, nj, ii, jj) + rng.normal(0.0, 0.02, 16)
    r[[2, 7]] -= 1.0  # short
    r[11] += 1.0  # long
    res = solve_relative_pose(ni, nj, ii, jj, r, 0.03)
    u = (r - node_ranges(res.pose, ni, nj, ii, jj)) / 0.03
    assert (u < -4.0).sum() == 2 and (u > 4.0).sum() == 1
    assert res.n_outliers == 3
    assert res.flags & RangingQuality.OUTLIERS_REJECTED
