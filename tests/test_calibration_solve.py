"""Calibration solver: known offsets and biases recovered, rank deficiency reported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.check import range_residuals
from calibration.solve import (
    Gauge,
    IdentifiabilityError,
    StaticProblem,
    check_bias_identifiable,
    concat_observations,
    make_observations,
    solve_static_session,
)
from runtime.geometry import between

MURP_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "murp"
needs_murp = pytest.mark.skipif(not (MURP_DIR / "01").is_dir(), reason="no shared MURP data")

# robot -> node ids; offsets (x, y) and z offsets in the body frame; biases per node
ROBOTS = {"a": (0, 1, 2, 3), "b": (10, 11, 12, 13), "c": (20, 21, 22)}
HEIGHT = {"a": 0.3, "b": 0.3, "c": 1.0}
RNG = np.random.default_rng(7)
TRUE_XY = {n: tuple(RNG.uniform(-0.3, 0.3, 2)) for ids in ROBOTS.values() for n in ids}
TRUE_Z = {n: float(RNG.uniform(0.0, 0.1)) for ids in ROBOTS.values() for n in ids}
TRUE_BIAS = {n: float(RNG.uniform(-0.1, 0.1)) for ids in ROBOTS.values() for n in ids}


def _session(rng: np.random.Generator, robots=ROBOTS, n_poses=8, noise_m=0.005, outliers=0.02):
    """Ranges between every cross-robot node pair at random known world poses."""
    pos = {n: (*TRUE_XY[n], TRUE_Z[n]) for n in TRUE_XY}
    parts = []
    for g in range(n_poses):
        world = {r: np.r_[rng.uniform(-4, 4, 2), rng.uniform(-np.pi, np.pi)] for r in robots}
        for ra, ids_a in robots.items():
            for rb, ids_b in robots.items():
                if ra == rb:
                    continue
                local = np.repeat(ids_a, len(ids_b))
                peer = np.tile(ids_b, len(ids_a))
                pose = between(world[ra], world[rb])
                obs = make_observations(
                    local, peer, np.zeros(local.size), pose, HEIGHT[rb] - HEIGHT[ra], g
                )
                true = -range_residuals(obs, pos)
                bias_of = np.vectorize(TRUE_BIAS.__getitem__)
                bias = bias_of(local) + bias_of(peer)
                r = true + bias + rng.normal(0, noise_m, local.size)
                bad = rng.random(local.size) < outliers
                r[bad] += rng.uniform(0.3, 1.5, bad.sum())
                parts.append(make_observations(local, peer, r, pose, HEIGHT[rb] - HEIGHT[ra], g))
    return concat_observations(parts)


def _problem(robots=ROBOTS, **kw) -> StaticProblem:
    nodes = tuple(n for ids in robots.values() for n in ids)
    return StaticProblem(
        nodes=nodes, initial_xy_m={n: (0.0, 0.0) for n in nodes}, z_offset_m=TRUE_Z, **kw
    )


def test_recovers_offsets_and_biases_within_1cm() -> None:
    obs = _session(np.random.default_rng(1))
    res = solve_static_session(obs, _problem())
    for n in TRUE_XY:
        assert np.hypot(*np.subtract(res.offsets_xy_m[n], TRUE_XY[n])) < 0.01, n
        assert abs(res.bias_m[n] - TRUE_BIAS[n]) < 0.01, n
        assert res.offsets_xy_std_m[n][0] < 0.01
    assert res.rmse_m < 0.01
    # the robust loss does not let the 2 % outliers pull the fit: most residuals are noise
    assert res.median_abs_m < 0.006


def test_plain_least_squares_is_hurt_by_outliers() -> None:
    obs = _session(np.random.default_rng(1), outliers=0.1)
    robust = solve_static_session(obs, _problem())
    # (its residual scale, inflated by the outliers, fails the ±2 cm check: judged on its error)
    plain = solve_static_session(obs, _problem(), loss="linear", max_std_m=None)
    err = lambda r: max(abs(r.bias_m[n] - TRUE_BIAS[n]) for n in TRUE_BIAS)  # noqa: E731
    assert err(robust) < 0.01 < err(plain)


def test_bias_only_with_known_offsets() -> None:
    obs = _session(np.random.default_rng(2), n_poses=2)
    prob = _problem(estimate_offsets=False)
    prob = StaticProblem(**{**prob.__dict__, "initial_xy_m": TRUE_XY})
    res = solve_static_session(obs, prob)
    assert max(abs(res.bias_m[n] - TRUE_BIAS[n]) for n in TRUE_BIAS) < 0.01
    assert res.offsets_xy_m[0] == pytest.approx(TRUE_XY[0])


def test_two_robots_cross_pairs_only_is_reported() -> None:
    robots = {"a": ROBOTS["a"], "b": ROBOTS["b"]}
    obs = _session(np.random.default_rng(3), robots=robots)
    with pytest.raises(IdentifiabilityError, match=r"odd cycle.*need at least 3 robots"):
        solve_static_session(obs, _problem(robots))
    # without the biases the same session has full rank (the unmodelled ±0.1 m biases stay
    # in the residuals and fail the ±2 cm check: judged on its rank)
    res = solve_static_session(obs, _problem(robots, estimate_bias=False), max_std_m=None)
    assert res.n_samples == obs.size


def test_intra_robot_triangle_makes_biases_separable() -> None:
    check_bias_identifiable([0, 1, 10], [0, 0, 1], [10, 1, 10])
    with pytest.raises(IdentifiabilityError, match="ranges for nodes \\[3\\]"):
        check_bias_identifiable([0, 1, 3], [0], [1])


def test_single_pose_layout_is_reported() -> None:
    robots = {"a": ROBOTS["a"], "b": ROBOTS["b"]}
    obs = _session(np.random.default_rng(4), robots=robots, n_poses=1, outliers=0.0)
    with pytest.raises(IdentifiabilityError, match=r"lacks pose diversity.*at least 2 poses"):
        solve_static_session(obs, _problem(robots, estimate_bias=False))


def test_gauge_fixes_a_shared_layout_at_one_heading() -> None:
    # all robots share one layout and face the same way: a common shift is unobservable
    # until the operator reference (origin at the centroid, slot 0 on +x) fixes it
    rng = np.random.default_rng(5)
    ang = np.radians([0, 120, 240])
    layout = 0.3 * np.c_[np.cos(ang), np.sin(ang)]
    ids = {"a": (0, 1, 2), "b": (3, 4, 5), "c": (6, 7, 8)}
    world = {"a": [0, 0, 0.0], "b": [3, 0.5, 0.0], "c": [-1, 3, 0.0]}
    parts = []
    for ra in ids:
        for rb in ids:
            if ra != rb:
                local = np.repeat(ids[ra], 3)
                peer = np.tile(ids[rb], 3)
                pose = between(world[ra], world[rb])
                obs = make_observations(local, peer, np.zeros(9), pose, 0.0)
                pos = {n: (*layout[n % 3], 0.0) for n in range(9)}
                r = -range_residuals(obs, pos) + rng.normal(0, 0.001, 9)
                parts.append(make_observations(local, peer, r, pose, 0.0))
    obs = concat_observations(parts)
    base = dict(
        nodes=tuple(range(9)),
        initial_xy_m={k: (0.2 * np.cos(a + 0.2), 0.2 * np.sin(a + 0.2)) for k, a in enumerate(ang)},
        slot_of_node={n: n % 3 for n in range(9)},
        estimate_bias=False,
    )
    with pytest.raises(IdentifiabilityError, match="pose diversity"):
        solve_static_session(obs, StaticProblem(**base))
    gauge = Gauge(slots=(0, 1, 2), origin_at_centroid=True, x_axis_slots=(0,))
    res = solve_static_session(obs, StaticProblem(**base, gauges=(gauge,)))
    for n in range(3):
        assert np.hypot(*np.subtract(res.offsets_xy_m[n], layout[n])) < 0.01


def test_repeated_rows_of_one_static_pose_count_once_in_the_covariance() -> None:
    # a static pose logged at 1 Hz: 60 rows per node pair whose geometry is the same; their
    # noise averages, their geometry adds nothing, so the std must stay that of one pose
    one = _session(np.random.default_rng(8), n_poses=3, outliers=0.0)
    rng = np.random.default_rng(9)
    logged = concat_observations(
        [
            make_observations(
                one.local_node,
                one.peer_node,
                one.range_m + rng.normal(0, 0.005, one.size),
                one.pose_local_peer + rng.normal(0, 1e-4, one.pose_local_peer.shape),
                one.dz_m,
                one.group,
            )
            for _ in range(60)
        ]
    )
    single = solve_static_session(one, _problem(), max_std_m=None)
    many = solve_static_session(logged, _problem(), max_std_m=None)
    for n in TRUE_XY:
        ratio = np.divide(many.offsets_xy_std_m[n], single.offsets_xy_std_m[n])
        assert np.all((ratio > 0.5) & (ratio < 2.0)), (n, ratio)  # not 1/sqrt(60) = 0.13
    with pytest.raises(IdentifiabilityError, match="distinct relative pose"):
        solve_static_session(
            logged,
            _problem(),
            max_std_m=0.1 * max(max(v) for v in single.offsets_xy_std_m.values()),
        )


@needs_murp
def test_murp_trial_01_biases_reduce_range_error_on_trial_08() -> None:
    import dataclasses

    from calibration.murp import murp_problem, trial_observations
    from runtime.datasets.murp import README_LAYOUT_XY_M, load_trial

    static = trial_observations(load_trial(MURP_DIR, 1), median_static=True)
    assert static.size == 216  # 6 directed agent pairs x 36 antenna pairs, one static pose
    # the free layout is not determined by one collinear, common-heading static pose
    with pytest.raises(IdentifiabilityError, match="lacks pose diversity"):
        solve_static_session(static, murp_problem(README_LAYOUT_XY_M), loss="cauchy")
    problem = dataclasses.replace(murp_problem(README_LAYOUT_XY_M), estimate_offsets=False)
    res = solve_static_session(static, problem, loss="cauchy")
    # agent 1 (elevated) reads long, the ground robots short (README "What to expect")
    assert np.mean([res.bias_m[n] for n in range(6)]) > 0.05
    assert np.mean([res.bias_m[n] for n in range(6, 18)]) < 0
    pos = {n: (*README_LAYOUT_XY_M[n % 6], 0.0) for n in range(18)}
    moving = trial_observations(load_trial(MURP_DIR, 8))
    before = range_residuals(moving, pos)
    after = range_residuals(moving, pos, res.bias_m)
    assert np.sqrt(np.mean(after**2)) < 0.9 * np.sqrt(np.mean(before**2))
