"""MURP trials as calibration input: static-session observations and the MURP gauge.

Ranges of a base agent's antenna to a target agent's antenna at the motion-capture relative
pose T_A_B of each window (see :mod:`runtime.datasets.murp`). The layout is identical on
every agent (README), so antenna k of every agent shares one layout slot; the operator
reference is the README's: body origin at the hexagon centre, antennas 1 and 6 at +x.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from calibration.affine import pair_key
from calibration.error_model import ErrorCorrelationFit, fit_error_correlation
from calibration.facing import FacingPrior, row_facing_cosines
from calibration.solve import (
    Gauge,
    RangeObservations,
    StaticProblem,
    concat_observations,
    make_observations,
)
from runtime.datasets.murp import (
    AGENTS,
    ANTENNAS_PER_AGENT,
    README_LAYOUT_XY_M,
    MurpTrial,
    load_trial,
    node_id,
)
from runtime.estimator.bias import FacingFit, fit_facing_bias

FloatArray = NDArray[np.float64]

MURP_GAUGE = Gauge(slots=tuple(range(6)), origin_at_centroid=True, x_axis_slots=(0, 5))


def trial_observations(trial: MurpTrial, *, median_static: bool = False) -> RangeObservations:
    """Directed ranges of every ordered agent pair of a trial at the true relative poses.

    With ``median_static`` the trial is taken as one static pose: one row per directed pair
    with the median over the windows (field practice 4.3, step 2) and the median pose.
    """
    parts: list[RangeObservations] = []
    for a in AGENTS:
        for b in AGENTS:
            if a == b:
                continue
            local, peer, ranges = trial.directed_ranges(a, b)
            truth = trial.truth(a, b)
            dz = trial.heights_m[b - 1] - trial.heights_m[a - 1]
            if median_static:
                parts.append(
                    make_observations(
                        local,
                        peer,
                        np.nanmedian(ranges, axis=0),
                        np.median(truth, axis=0),
                        float(np.median(dz)),
                        trial.trial,
                    )
                )
                continue
            n = trial.n_windows
            parts.append(
                make_observations(
                    np.tile(local, n),
                    np.tile(peer, n),
                    ranges.ravel(),
                    np.repeat(truth, local.size, axis=0),
                    np.repeat(dz, local.size),
                    1000 * trial.trial + np.repeat(np.arange(n), local.size),
                )
            )
    return concat_observations(parts)


def murp_problem(
    initial_xy_m: Sequence[tuple[float, float]], *, estimate_bias: bool = True
) -> StaticProblem:
    """The MURP unknowns: 18 nodes, one planar offset per antenna index shared by the three
    agents (identical layout, README), per-node biases; gauge of the README (origin at the
    hexagon centre, antennas 1 and 6 symmetric about +x). ``initial_xy_m`` per antenna 1..6."""
    nodes = tuple(node_id(a, k) for a in AGENTS for k in range(1, ANTENNAS_PER_AGENT + 1))
    return StaticProblem(
        nodes=nodes,
        initial_xy_m={k: tuple(map(float, initial_xy_m[k])) for k in range(ANTENNAS_PER_AGENT)},
        slot_of_node={n: n % ANTENNAS_PER_AGENT for n in nodes},
        gauges=(MURP_GAUGE,),
        estimate_bias=estimate_bias,
    )


def murp_facing_prior(
    directory: str | Path, trials: Sequence[int], layout_xy_m: ArrayLike
) -> tuple[FacingPrior, dict[tuple[str, str], FacingFit]]:
    """Facing coefficients per robot pair from MURP trials' motion-capture truth.

    The error of every window-mean range is the CSV's measured − true range (``i_j`` −
    ``i_j_t``; true ranges from motion capture, independent of any layout we estimate); the
    cosines are taken at the motion-capture poses with the antenna *directions* of
    ``layout_xy_m`` (6 × 2, antenna 1..6). One linear fit per robot pair
    (:func:`runtime.estimator.bias.fit_facing_bias`: intercept, mean-cos and product terms,
    errors more than 0.5 m from the median left out). Returns the prior (robot ids "1".."3")
    and the fits.
    """
    layout = np.asarray(layout_xy_m, dtype=float).reshape(ANTENNAS_PER_AGENT, 2)
    pos = {
        node_id(a, k + 1): (float(layout[k, 0]), float(layout[k, 1]), 0.0)
        for a in AGENTS
        for k in range(ANTENNAS_PER_AGENT)
    }
    errs: dict[tuple[str, str], list[tuple[FloatArray, FloatArray, FloatArray]]] = {}
    for t in trials:
        trial = load_trial(directory, t)
        for a in AGENTS:
            for b in AGENTS:
                if a == b:
                    continue
                local, peer, meas = trial.directed_ranges(a, b)
                _, _, true = trial.directed_ranges(a, b, true=True)
                n = trial.n_windows
                obs = make_observations(
                    np.tile(local, n),
                    np.tile(peer, n),
                    (meas - true).ravel(),
                    np.repeat(trial.truth(a, b), local.size, axis=0),
                    np.repeat(trial.heights_m[b - 1] - trial.heights_m[a - 1], local.size),
                )
                ca, cb = row_facing_cosines(obs, pos)
                errs.setdefault(pair_key(str(a), str(b)), []).append((ca, cb, obs.range_m))
    fits: dict[tuple[str, str], FacingFit] = {}
    for key, parts in sorted(errs.items()):
        ca, cb, e = (np.concatenate([p[i] for p in parts]) for i in range(3))
        fits[key] = fit_facing_bias(ca, cb, e)
    source = (
        f"MURP trials {', '.join(f'{t:02d}' for t in trials)} ({directory}): measured - "
        "motion-capture true range per window, cosines at the motion-capture poses with the "
        "antenna directions " + np.array2string(layout, precision=3, separator=",")
    )
    return FacingPrior({k: f.facing for k, f in fits.items()}, source.replace("\n", "")), fits


def murp_error_correlation(directory: str | Path, trials: Sequence[int]) -> ErrorCorrelationFit:
    """:func:`calibration.error_model.fit_error_correlation` on MURP trials: window-mean range
    minus motion-capture true range, per robot pair (each pair once), README antenna layout."""
    n = ANTENNAS_PER_AGENT
    idx = np.array([(k, m) for k in range(n) for m in range(n)])
    sessions = []
    for number in trials:
        trial = load_trial(directory, number)
        for (a, b), ranges in trial.range_m.items():
            if a > b:
                continue
            err = (ranges - trial.true_range_m[(a, b)]).reshape(ranges.shape[0], -1)
            sessions.append((err, README_LAYOUT_XY_M, README_LAYOUT_XY_M, idx))
    return fit_error_correlation(sessions)
