"""MURP trials as calibration input: static-session observations and the MURP gauge.

Ranges of a base agent's antenna to a target agent's antenna at the motion-capture relative
pose T_A_B of each window (see :mod:`runtime.datasets.murp`). The layout is identical on
every agent (README), so antenna k of every agent shares one layout slot; the operator
reference is the README's: body origin at the hexagon centre, antennas 1 and 6 at +x.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from calibration.solve import (
    Gauge,
    RangeObservations,
    StaticProblem,
    concat_observations,
    make_observations,
)
from runtime.datasets.murp import AGENTS, ANTENNAS_PER_AGENT, MurpTrial, node_id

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
