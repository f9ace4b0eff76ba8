"""The static solve alternated with the per-robot-pair affine fit.

Per-node offsets and biases (:func:`calibration.solve.solve_static_session`) are solved on
ranges corrected by the current pair scale, r − a·r; the pair terms a, c
(:func:`calibration.affine.fit_pair_affine`) are refitted on the raw residuals
r − d(C_k, T·C_l) − b_k − b_l of the new solve; repeated until the pair terms settle. A range
scale error otherwise leaks into the offsets and biases (a 2 % scale at 1-8 m is ±7 cm of
range), which a single pass would leave there. The pair constant c is not fed back: with
three robots the node biases can absorb any three pair constants (robot-level means), so
feeding c back would let c and the biases trade off without end when the pair terms are
fitted on other recordings than the node solve. c is what the node biases leave.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import numpy as np

from calibration.affine import (
    DEFAULT_MIN_SPAN_M,
    PairAffine,
    affine_table,
    fit_pair_affine,
)
from calibration.check import range_residuals
from calibration.solve import (
    DEFAULT_F_SCALE_M,
    DEFAULT_LOSS,
    DEFAULT_MAX_STD_M,
    CalibrationResult,
    RangeObservations,
    StaticProblem,
    geometry_index,
    solve_static_session,
)

# Stop when no pair term moves by more than this (scale, and offset in m).
TOLERANCE = 1e-4


def affine_residual_fit(
    obs: RangeObservations,
    result: CalibrationResult,
    problem: StaticProblem,
    robot_of_node: Mapping[int, str],
    *,
    estimate_scale: bool = True,
    min_span_m: float = DEFAULT_MIN_SPAN_M,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
) -> dict[tuple[str, str], PairAffine]:
    """Pair terms fitted on the cross-robot rows of ``obs`` (raw ranges) after ``result``."""
    pos = {
        n: (x, y, float(problem.z_offset_m.get(n, 0.0)))
        for n, (x, y) in result.offsets_xy_m.items()
    }
    obs = obs.between(pos)
    local = [robot_of_node[int(n)] for n in obs.local_node]
    peer = [robot_of_node[int(n)] for n in obs.peer_node]
    cross = np.array([a != b for a, b in zip(local, peer, strict=True)], dtype=bool)
    return fit_pair_affine(
        range_residuals(obs, pos, result.bias_m)[cross],
        obs.range_m[cross],
        [r for r, c in zip(local, cross, strict=True) if c],
        [r for r, c in zip(peer, cross, strict=True) if c],
        np.hypot(obs.pose_local_peer[cross, 0], obs.pose_local_peer[cross, 1]),
        estimate_scale=estimate_scale,
        min_span_m=min_span_m,
        loss=loss,
        f_scale_m=f_scale_m,
        geometry=geometry_index(obs)[cross],
    )


def solve_with_pair_affine(
    obs: RangeObservations,
    problem: StaticProblem,
    robot_of_node: Mapping[int, str],
    *,
    affine_obs: RangeObservations | None = None,
    estimate_scale: bool = True,
    min_span_m: float = DEFAULT_MIN_SPAN_M,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
    max_std_m: float | None = DEFAULT_MAX_STD_M,
    max_iterations: int = 8,
) -> tuple[CalibrationResult, dict[tuple[str, str], PairAffine], int]:
    """Alternate the per-node solve on ``obs`` and the pair fit on ``affine_obs`` (default
    ``obs``) until the pair terms settle; returns the last solve, the last pair fit (made on
    that solve's residuals; ``rmse_before_m`` from the first solve, without pair terms) and the
    number of pair fits. Raises
    :class:`calibration.solve.IdentifiabilityError` as the two steps do."""
    target = obs if affine_obs is None else affine_obs
    kw = {"loss": loss, "f_scale_m": f_scale_m}
    result = solve_static_session(obs, problem, max_std_m=max_std_m, **kw)
    affine: dict[tuple[str, str], PairAffine] = {}
    fits = 0
    for fits in range(1, max_iterations + 1):
        new = affine_residual_fit(
            target,
            result,
            problem,
            robot_of_node,
            estimate_scale=estimate_scale,
            min_span_m=min_span_m,
            **kw,
        )
        settled = bool(affine) and all(
            abs(new[k].range_scale - affine[k].range_scale) < TOLERANCE
            and abs(new[k].range_offset_m - affine[k].range_offset_m) < TOLERANCE
            for k in new
        )
        if not affine:
            first = new  # the per-node model alone: the "before" of every pair
        affine = new
        if settled or fits == max_iterations:
            break
        if not estimate_scale:
            break
        scale, _ = affine_table(list(affine.values()), robot_of_node).lookup(
            obs.local_node, obs.peer_node
        )
        corr = obs.range_m * (1.0 - scale)
        result = solve_static_session(
            dataclasses.replace(obs, range_m=corr), problem, max_std_m=max_std_m, **kw
        )
    affine = {
        k: dataclasses.replace(p, rmse_before_m=first[k].rmse_before_m) for k, p in affine.items()
    }
    return result, affine, fits
