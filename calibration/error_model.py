"""Range-error correlation model of Eq. 1 (``RangingOptions.correlated_fraction``, L) from data.

The model (docs/method.md): the errors of two ranges a = (k, l) and b = (k', l') of one robot
pair in one epoch correlate as ρ·exp(−(|C_i^k − C_i^k'|² + |C_j^l − C_j^l'|²)/(2L²)) over the
horizontal body-frame node distances. Given per-epoch range errors against the truth (motion
capture), :func:`fit_error_correlation` removes each node pair's constant (what a bias
calibration removes), drops NLOS-sized errors, takes the correlation between every two node
pairs over the epochs and fits ρ and L by least squares.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ErrorCorrelationFit:
    """ρ (correlated fraction of the variance), L (m), the per-range error std after the
    constants, and how many node-pair correlations entered the fit."""

    correlated_fraction: float
    correlation_length_m: float
    range_std_m: float
    n_correlations: int


def fit_error_correlation(
    sessions: Sequence[tuple[ArrayLike, ArrayLike, ArrayLike, ArrayLike]],
    *,
    outlier_m: float = 0.5,
    min_epochs: int = 30,
) -> ErrorCorrelationFit:
    """Fit the correlation model to range errors.

    ``sessions``: one item per robot pair and recording, ``(errors, nodes_i_xy, nodes_j_xy,
    pairs)`` with ``errors`` (N epochs, M node pairs; NaN where missing), the nodes' body
    positions (K, 2) and (L, 2), and ``pairs`` (M, 2) the node indices (k, l) of each column.
    Raises ``ValueError`` when no two columns share ``min_epochs`` finite epochs.
    """
    dist2, corr, variances = [], [], []
    for errors, nodes_i, nodes_j, pairs in sessions:
        e = np.array(errors, dtype=float)
        e = e - np.nanmedian(e, axis=0)
        e[np.abs(e) > outlier_m] = np.nan
        ni, nj = np.asarray(nodes_i, float), np.asarray(nodes_j, float)
        kl = np.asarray(pairs, dtype=np.intp)
        a, b = ni[kl[:, 0]], nj[kl[:, 1]]
        d2 = ((a[:, None] - a[None]) ** 2).sum(-1) + ((b[:, None] - b[None]) ** 2).sum(-1)
        ok = np.isfinite(e)
        variances.append(np.nanvar(e, axis=0))
        for p in range(e.shape[1]):
            for q in range(p + 1, e.shape[1]):
                m = ok[:, p] & ok[:, q]
                if m.sum() >= min_epochs and np.std(e[m, p]) > 0 and np.std(e[m, q]) > 0:
                    dist2.append(d2[p, q])
                    corr.append(np.corrcoef(e[m, p], e[m, q])[0, 1])
    if not corr:
        raise ValueError(
            f"no two node pairs share {min_epochs} epochs with finite errors: "
            "too little data for the error correlation"
        )
    d2v, cv = np.asarray(dist2), np.asarray(corr)
    fit = least_squares(
        lambda x: x[0] * np.exp(-d2v / (2.0 * x[1] ** 2)) - cv,
        [0.5, 0.5],
        bounds=([0.0, 0.05], [0.99, 10.0]),
    )
    std = float(np.sqrt(np.nanmean(np.concatenate(variances))))
    return ErrorCorrelationFit(float(fit.x[0]), float(fit.x[1]), std, int(cv.size))
