"""Fitting the correlated range-error model of Eq. 1 (ρ, L) from errors against truth."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.error_model import fit_error_correlation

MURP = Path(__file__).resolve().parents[2] / "shared" / "data" / "murp"
SQUARE = np.array([[0.25, 0.25], [-0.25, 0.25], [-0.25, -0.25], [0.25, -0.25]])


def _session(rho, length_m, rng, n=3000):
    idx = np.array([(k, m) for k in range(4) for m in range(4)])
    a, b = SQUARE[idx[:, 0]], SQUARE[idx[:, 1]]
    d2 = ((a[:, None] - a[None]) ** 2).sum(-1) + ((b[:, None] - b[None]) ** 2).sum(-1)
    cov = 0.01 * ((1 - rho) * np.eye(16) + rho * np.exp(-d2 / (2 * length_m**2)))
    err = rng.standard_normal((n, 16)) @ np.linalg.cholesky(cov).T
    err += rng.normal(0.0, 0.1, 16)  # constant per node pair: removed by the fit
    err[rng.random(err.shape) < 0.02] = 3.0  # NLOS outliers: dropped
    err[rng.random(err.shape) < 0.05] = np.nan
    return err, SQUARE, SQUARE, idx


@pytest.mark.parametrize(("rho", "length_m"), [(0.8, 0.7), (0.4, 0.5)])
def test_known_correlation_model_is_recovered(rho, length_m):
    rng = np.random.default_rng(4)
    fit = fit_error_correlation([_session(rho, length_m, rng) for _ in range(2)])
    assert fit.correlated_fraction == pytest.approx(rho, abs=0.05)
    assert fit.correlation_length_m == pytest.approx(length_m, rel=0.15)
    assert fit.range_std_m == pytest.approx(0.1, rel=0.1)


def test_too_little_data_says_so():
    err, ni, nj, idx = _session(0.5, 0.5, np.random.default_rng(1), n=10)
    with pytest.raises(ValueError, match="too little data"):
        fit_error_correlation([(err, ni, nj, idx)])


@pytest.mark.skipif(not (MURP / "08").is_dir(), reason="MURP data not present")
def test_murp_error_model_cli():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime.cli",
            "calibrate",
            "error-model",
            "--murp",
            str(MURP),
            "--trials",
            "8,9",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    fit = json.loads(proc.stdout)
    assert 0.1 < fit["correlated_fraction"] < 0.7 and 0.2 < fit["correlation_length_m"] < 2.0
