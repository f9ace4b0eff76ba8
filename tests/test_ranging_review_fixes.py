"""Eq. 1 and the bias model: defects a review found (stop 25), each pinned."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.estimator.bias import (
    FacingTerm,
    RangeBiasModel,
    fit_constant_bias,
    solve_with_bias,
)
from runtime.estimator.crlb import all_pairs, square_layout
from runtime.estimator.ranging import RangingOptions, RangingQuality, solve_relative_pose
from runtime.geometry import node_ranges

TRUTH = np.array([3.0, 1.0, 0.7])


def test_the_bias_model_judges_validity_on_the_measured_range():
    # A placeholder 0 or a negative reading minus a negative bias became a positive range,
    # and one just beyond the maximum passed by a positive bias.
    model = RangeBiasModel(constant_m=-0.12)
    corrected = model.correct([1, 1, 1], [11, 12, 13], [0.0, -0.05, 2.0], max_range_m=10.0)
    assert np.isnan(corrected[:2]).all() and corrected[2] == 2.12
    far = RangeBiasModel(constant_m=0.10).correct([1], [11], [10.05], max_range_m=10.0)
    assert np.isnan(far).all()


@pytest.mark.parametrize("facing", [None, FacingTerm(0.0, 0.0)])
def test_solve_with_bias_drops_the_readings_solve_relative_pose_drops(facing):
    ni = nj = square_layout(0.5)
    ii, jj = all_pairs(4, 4)
    r = node_ranges(TRUTH, ni, nj, ii, jj)
    r[[0, 1]], r[2] = [0.0, -0.05], 100.05  # two placeholders, one beyond 100 m
    options = RangingOptions(max_range_m=100.0)
    ids_i, ids_j = [1, 2, 3, 4], [11, 12, 13, 14]
    for constant in (-0.12, 0.10):
        model = RangeBiasModel(constant_m=constant, facing=facing)
        res = solve_with_bias(ni, nj, ids_i, ids_j, ii, jj, r, 0.1, model, options=options)
        assert res.n_dropped == 3, constant
        assert res.flags & RangingQuality.INVALID_RANGES_DROPPED


def test_a_node_without_a_position_does_not_make_the_cold_start_nan():
    # Its ranges were dropped, but the cold start's centres averaged over every node: each
    # candidate was NaN and so was the pose returned.
    ni = nj = square_layout(0.5)
    ii, jj = all_pairs(4, 4)
    sel = np.array([0, 1, 4, 5, 6, 9, 12, 13, 14, 15])  # some missing, node 3's among them
    ii, jj = ii[sel], jj[sel]
    r = node_ranges(TRUTH, ni, nj, ii, jj)
    bad = ni.copy()
    bad[3] = np.nan
    res = solve_relative_pose(bad, nj, ii, jj, r, 0.1)
    assert res.pose is not None and np.allclose(res.pose, TRUTH, atol=1e-5)
    assert res.n_dropped == int((ii == 3).sum())
    assert res.flags & RangingQuality.INVALID_RANGES_DROPPED


def test_solve_with_bias_keeps_the_cold_starts_mirror_ambiguity():
    ni = np.array([[0.3, 0.0, 0.2], [-0.3, 0.0, 0.2]])  # collinear: the mirror fits as well
    ii, jj = all_pairs(2, 2)
    r = node_ranges([3.0, 1.5, 0.6], ni, ni, ii, jj)
    assert solve_relative_pose(ni, ni, ii, jj, r, 0.05).flags & RangingQuality.MIRROR_AMBIGUOUS
    facing = RangeBiasModel(constant_m=0.0, facing=FacingTerm(1e-9, 0.0))
    res = solve_with_bias(ni, ni, [1, 2], [11, 12], ii, jj, r, 0.05, facing)
    assert res.flags & RangingQuality.MIRROR_AMBIGUOUS


def test_a_bias_near_the_outlier_bound_is_not_cut_by_the_global_median():
    # The 0.5 m outlier cut was taken around the median of every row: a node whose real
    # offset was near it lost the upper tail of its errors and read low (0.65 → 0.53 m).
    rng = np.random.default_rng(0)
    loc = np.repeat([1, 2, 3, 4], 4 * 500)
    peer = np.tile(np.repeat([11, 12, 13, 14], 500), 4)
    e = np.where(loc == 4, 0.60, 0.0) + 0.05 + rng.normal(0.0, 0.1, loc.size)
    for per in ("pair", "node"):
        model = fit_constant_bias(loc, peer, e, per=per)
        peers = [11, 12, 13, 14]
        assert model.constant_bias([4] * 4, peers).mean() == pytest.approx(0.65, abs=0.01)
        assert model.constant_bias([1] * 4, peers).mean() == pytest.approx(0.05, abs=0.01)
