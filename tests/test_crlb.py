"""Cramér-Rao bound of Eq. 1 and the efficiency of the per-epoch solver against it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.estimator.crlb import (
    all_pairs,
    crlb_covariance,
    fisher_information,
    monte_carlo_efficiency,
    square_bound_approximation,
    square_layout,
    summarize_covariance,
)
from runtime.geometry import node_ranges

REPO = Path(__file__).resolve().parents[1]


def test_fisher_information_matches_finite_differences():
    ni, nj = square_layout(0.4, 0.3), square_layout(0.6, 1.0)
    ii, jj = all_pairs(4, 4)
    pose = np.array([2.0, -1.0, 0.7])
    eps = 1e-6
    jac = np.empty((16, 3))
    for c in range(3):
        d = np.zeros(3)
        d[c] = eps
        jac[:, c] = (
            node_ranges(pose + d, ni, nj, ii, jj) - node_ranges(pose - d, ni, nj, ii, jj)
        ) / (2 * eps)
    np.testing.assert_allclose(
        fisher_information(pose, ni, nj, ii, jj, 0.1), jac.T @ jac / 0.01, rtol=1e-6
    )


@pytest.mark.parametrize("side", [0.3, 0.5, 0.7])
@pytest.mark.parametrize("heading", [0.0, 0.6, 2.0])
def test_square_far_field_approximation(side, heading):
    sigma, d = 0.1, 15.0
    nodes = square_layout(side, 0.3)
    ii, jj = all_pairs(4, 4)
    for bearing in (0.0, 1.1):
        pose = np.array([d * math.cos(bearing), d * math.sin(bearing), heading])
        bound = summarize_covariance(crlb_covariance(pose, nodes, nodes, ii, jj, sigma), pose)
        rot, lat = square_bound_approximation(side, sigma, d)
        assert bound.rotation_rad == pytest.approx(rot, rel=0.03)
        assert bound.lateral_m == pytest.approx(lat, rel=0.03)
        assert bound.radial_m == pytest.approx(sigma / 4.0, rel=0.03)  # 16 ranges along the LOS


def test_bound_is_infinite_for_unobservable_rotation():
    ni = square_layout(0.5)
    nj = np.zeros((4, 3))
    ii, jj = all_pairs(4, 4)
    assert np.all(np.isinf(crlb_covariance([3.0, 0.0, 0.0], ni, nj, ii, jj, 0.1)))


@pytest.mark.parametrize(
    ("side", "sigma", "distance", "heading"),
    [(0.5, 0.05, 3.0, 0.5), (0.3, 0.1, 5.0, -2.0)],
)
def test_per_epoch_solver_is_efficient(side, sigma, distance, heading):
    nodes = square_layout(side, 0.3)
    pose = np.array([distance * math.cos(0.4), distance * math.sin(0.4), heading])
    res = monte_carlo_efficiency(pose, nodes, nodes, sigma, 500, np.random.default_rng(7))
    ratios = res.ratios()
    assert res.n_failed == 0
    assert 0.9 <= ratios["translation_m"] <= 1.1
    assert 0.9 <= ratios["rotation_rad"] <= 1.1
    assert 0.9 <= ratios["lateral_m"] <= 1.1


def test_experiment_crlb_command_json():
    out = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "experiment", "crlb", "--trials", "60", "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    data = json.loads(out.stdout)
    assert data["trials"] == 60 and data["failed"] == 0
    assert set(data["ratio"]) == {"translation_m", "radial_m", "lateral_m", "rotation_rad"}
    rot, lat = square_bound_approximation(0.5, 0.05, 3.0)
    assert data["bound"]["rotation_rad"] == pytest.approx(rot, rel=0.05)
    assert data["bound"]["lateral_m"] == pytest.approx(lat, rel=0.05)
    assert 0.7 < data["ratio"]["translation_m"] < 1.3
    table = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "experiment", "crlb", "--trials", "20"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    assert "| rotation_rad |" in table and "RMS/CRLB" in table
