"""Facing-dependent bias as a prior in the static solve; prior files; the MURP prior fit."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from calibration.facing import (
    FacingPrior,
    FacingPriorError,
    parse_facing_prior,
    row_facing_cosines,
    solve_static_with_facing,
    solve_static_with_free_facing,
)
from calibration.files import (
    Calibration,
    NodeCalibration,
    load_calibration,
    save_calibration,
    stamp,
)
from calibration.murp import murp_facing_prior
from calibration.solve import (
    Gauge,
    IdentifiabilityError,
    StaticProblem,
    concat_observations,
    make_observations,
    solve_static_session,
)
from runtime.commands.calibrate import _murp_layout
from runtime.estimator.bias import FacingTerm, facing_cosines
from runtime.geometry import between, node_ranges
from tests.cli import relpose
from tests.test_murp import synthetic  # noqa: F401  (fixture)

ANGLES = np.radians([30.0, 90.0, 150.0, 210.0, 270.0, 330.0])
LAYOUT = 0.32 * np.stack([np.cos(ANGLES), np.sin(ANGLES)], axis=1)  # antenna 1..6
HEIGHT = {"1": 1.2, "2": 0.4, "3": 0.4}
ROBOTS = {r: tuple(range(6 * k, 6 * k + 6)) for k, r in enumerate(HEIGHT)}
ROBOT_OF = {n: r for r, ids in ROBOTS.items() for n in ids}
BIAS = dict(enumerate(np.random.default_rng(4).uniform(-0.1, 0.1, 18).tolist()))
PRIOR = FacingPrior(
    {
        ("1", "2"): FacingTerm(0.06, 0.0),
        ("1", "3"): FacingTerm(0.04, 0.01),
        ("2", "3"): FacingTerm(-0.02, 0.005),
    },
    "test",
)


def _session(rng: np.random.Generator, n_poses: int = 30, prior: FacingPrior = PRIOR):
    """Ranges with per-node biases and the facing term, cosines from the estimator's
    ``facing_cosines``; the three robots stand still and turn in place (as MURP 01-07)."""
    nodes = np.c_[LAYOUT, np.zeros(6)]
    places = {"1": (0.0, 0.0), "2": (3.0, 0.5), "3": (-1.0, 3.0)}
    parts = []
    for g in range(n_poses):
        world = {r: np.r_[places[r], rng.uniform(-np.pi, np.pi)] for r in ROBOTS}
        for ra in ROBOTS:
            for rb in ROBOTS:
                if ra == rb:
                    continue
                ii, jj = np.repeat(np.arange(6), 6), np.tile(np.arange(6), 6)
                pose = between(world[ra], world[rb])
                na = nodes + np.array([0.0, 0.0, HEIGHT[ra]])
                nb = nodes + np.array([0.0, 0.0, HEIGHT[rb]])
                d = node_ranges(pose, na, nb, ii, jj)
                ci, cj = facing_cosines(pose, na, nb, ii, jj)
                local, peer = np.array(ROBOTS[ra])[ii], np.array(ROBOTS[rb])[jj]
                term = prior.terms.get(tuple(sorted((ra, rb))), FacingTerm(0.0, 0.0))
                r = d + term(ci, cj) + rng.normal(0, 0.003, 36)
                r += [BIAS[k] + BIAS[m] for k, m in zip(local, peer, strict=True)]
                dz = HEIGHT[rb] - HEIGHT[ra]
                parts.append(make_observations(local, peer, r, pose, dz, g))
    return concat_observations(parts)


def _problem() -> StaticProblem:
    return StaticProblem(
        nodes=tuple(range(18)),
        initial_xy_m=dict.fromkeys(range(6), (0.0, 0.0)),
        slot_of_node={n: n % 6 for n in range(18)},
        gauges=(Gauge(tuple(range(6)), True, (0, 5)),),
    )


def test_row_cosines_match_the_estimator() -> None:
    obs = _session(np.random.default_rng(2), n_poses=2)
    pos = {n: (*LAYOUT[n % 6], 0.0) for n in range(18)}
    ca, cb = row_facing_cosines(obs, pos)
    rows = obs.group == 1
    sub = obs.select(rows)
    first = sub.select(np.all(sub.pose_local_peer == sub.pose_local_peer[0], axis=1))
    na = np.c_[LAYOUT, np.zeros(6)]
    ref_i, ref_j = facing_cosines(
        first.pose_local_peer[0],
        na,
        na + np.array([0.0, 0.0, first.dz_m[0]]),
        first.local_node % 6,
        first.peer_node % 6,
    )
    mask = rows.copy()
    mask[rows] = np.all(sub.pose_local_peer == sub.pose_local_peer[0], axis=1)
    np.testing.assert_allclose(ca[mask], ref_i, atol=1e-12)
    np.testing.assert_allclose(cb[mask], ref_j, atol=1e-12)


def test_facing_prior_removes_the_radial_error() -> None:
    obs = _session(np.random.default_rng(9))
    plain = solve_static_session(obs, _problem())
    radial = [np.hypot(*plain.offsets_xy_m[k]) - 0.32 for k in range(6)]
    # the a-terms (+0.06, +0.04, -0.02) look like a radius change: ranges alone are fooled
    assert max(abs(v) for v in radial) > 0.01
    result, solves = solve_static_with_facing(obs, _problem(), PRIOR, ROBOT_OF)
    assert 2 <= solves <= 10
    for k in range(6):
        assert np.hypot(*np.subtract(result.offsets_xy_m[k], LAYOUT[k])) < 0.005, k
    for n in range(18):
        assert result.bias_m[n] == pytest.approx(BIAS[n], abs=0.01)
    assert result.rmse_m < 0.006 < plain.rmse_m


# as on MURP: a facing term only between the ground robots and the elevated robot 1
ELEVATED = FacingPrior({("1", "2"): FacingTerm(0.07, 0.0), ("1", "3"): FacingTerm(0.05, 0.0)}, "t")


def test_free_facing_terms_are_estimated_with_the_layout() -> None:
    obs = _session(np.random.default_rng(5), prior=ELEVATED)
    plain = solve_static_session(obs, _problem())
    radial = [np.hypot(*plain.offsets_xy_m[k]) - 0.32 for k in range(6)]
    assert np.mean(radial) < -0.01  # the two pairs' terms pull the fitted radius inwards
    result, prior, solves = solve_static_with_free_facing(
        obs, _problem(), [("2", "1"), ("1", "3")], ROBOT_OF
    )
    assert 3 <= solves <= 10
    for k in range(6):
        assert np.hypot(*np.subtract(result.offsets_xy_m[k], LAYOUT[k])) < 0.003, k
    assert set(prior.terms) == {("1", "2"), ("1", "3")}
    assert prior.terms[("1", "2")].mean_cos_m == pytest.approx(0.07, abs=0.003)
    assert prior.terms[("1", "3")].mean_cos_m == pytest.approx(0.05, abs=0.003)
    assert 0 < result.terms_std_m["facing[1-2]"] < 0.003
    for n in range(18):
        assert result.bias_m[n] == pytest.approx(BIAS[n], abs=0.005)
    # the facing-prior solve with the estimated terms lands on the same layout
    again, _ = solve_static_with_facing(obs, _problem(), prior, ROBOT_OF)
    for k in range(6):
        assert np.hypot(*np.subtract(again.offsets_xy_m[k], result.offsets_xy_m[k])) < 1e-3


def test_free_facing_terms_on_every_pair_are_refused() -> None:
    obs = _session(np.random.default_rng(6), n_poses=8, prior=ELEVATED)
    every = [("1", "2"), ("1", "3"), ("2", "3")]
    with pytest.raises(IdentifiabilityError, match="at least one robot pair must have no facing"):
        solve_static_with_free_facing(obs, _problem(), every, ROBOT_OF)
    with pytest.raises(ValueError, match="without ranges in the session: 1-4"):
        solve_static_with_free_facing(obs, _problem(), [("1", "4")], {**ROBOT_OF, 99: "4"})


def test_prior_file_round_trip_and_located_errors() -> None:
    text = PRIOR.to_yaml()
    back = parse_facing_prior(text, "p.yaml")
    assert back.terms[("1", "3")] == FacingTerm(0.04, 0.01) and back.source == "test"
    bad = text.replace("mean_cos_m: 0.04", "mean_cos_m: lots")
    line = next(k for k, s in enumerate(bad.splitlines(), 1) if "lots" in s)
    with pytest.raises(FacingPriorError, match=rf"^p\.yaml:{line}: pairs\[1\]\.mean_cos_m: "):
        parse_facing_prior(bad, "p.yaml")
    dup = text.replace("robot_peer: '3'\n  mean_cos_m: 0.04", "robot_peer: '2'\n  mean_cos_m: 0.04")
    with pytest.raises(FacingPriorError, match=r"pairs\[1\]\.robot_peer: duplicate robot pair"):
        parse_facing_prior(dup, "p.yaml")
    with pytest.raises(FacingPriorError, match="schema"):
        parse_facing_prior(text.replace("facing-prior/v1", "facing-prior/v0"), "p.yaml")
    null = text.replace("robot_peer: '3'\n  mean_cos_m: 0.04", "robot_peer: ~\n  mean_cos_m: 0.04")
    with pytest.raises(FacingPriorError, match=r"robot_peer: expected a string or an integer"):
        parse_facing_prior(null, "p.yaml")  # before: robot 'None'


def test_murp_prior_from_truth(synthetic) -> None:  # noqa: F811
    # the synthetic trial reads every range 0.1 m long whatever the facing
    root, _ = synthetic
    prior, fits = murp_facing_prior(root, [7], LAYOUT)
    assert set(prior.terms) == {("1", "2"), ("1", "3"), ("2", "3")}
    for key, f in fits.items():
        assert f.intercepts_m[None] == pytest.approx(0.1, abs=1e-6), key
        assert abs(f.facing.mean_cos_m) < 1e-6 and abs(f.facing.product_cos_m) < 1e-6
    assert "MURP trials 07" in prior.source


def test_cli_facing_prior_solve_and_check(synthetic, tmp_path) -> None:  # noqa: F811
    root, _ = synthetic
    rec = tmp_path / "rec"
    assert relpose("dataset", "murp", str(root), "--trial", "7", "--out", str(rec)).returncode == 0
    cal = tmp_path / "cal"
    base = ["calibrate", "solve", str(rec / "recording.mcap"), "--fix-offsets"]
    assert relpose(*base, "--out", str(cal)).returncode == 0
    prior = tmp_path / "facing.yaml"
    proc = relpose(
        "calibrate",
        "facing-prior",
        "--murp",
        str(root),
        "--trials",
        "7",
        "--layout-from",
        str(cal / "1.yaml"),
        "--out",
        str(prior),
    )
    assert proc.returncode == 0, proc.stderr
    assert "pair 2-3: mean_cos +0.0000 m" in proc.stdout
    # a hand-written prior: the solve subtracts its term, check reports against it
    prior.write_text(PRIOR.to_yaml())
    proc = relpose(*base, "--facing-prior", str(prior), "--out", str(tmp_path / "fac"))
    assert proc.returncode == 0, proc.stderr
    assert "solves to a fixed point" in proc.stdout
    assert "facing term from the prior" in load_calibration(tmp_path / "fac" / "1.yaml").method
    refused = tmp_path / "refused"
    proc = relpose(*base, "--facing-prior", str(prior), "--per-pair-offset", "--out", str(refused))
    assert proc.returncode == 2 and "not combined" in proc.stderr
    assert not refused.exists()  # a refused command leaves no empty folder behind
    cals = [str(tmp_path / "fac" / f"{r}.yaml") for r in "123"]
    chk = ["calibrate", "check", str(rec / "recording.mcap"), "--json", "--calibration", *cals]
    plain = json.loads(relpose(*chk).stdout)["after"]
    with_prior = json.loads(relpose(*chk, "--facing-prior", str(prior)).stdout)["after"]
    # with the prior in the model, check reproduces the solve's own residuals
    solved = load_calibration(tmp_path / "fac" / "1.yaml").residual_median_abs_m
    assert with_prior["median_abs_m"] == pytest.approx(solved, abs=1e-5)
    assert abs(plain["median_abs_m"] - solved) > 1e-3
    prior.write_text(PRIOR.to_yaml().replace("mean_cos_m: 0.06", "mean_cos_m: x"))
    proc = relpose(*chk, "--facing-prior", str(prior))
    assert proc.returncode == 2 and "pairs[0].mean_cos_m: expected a number" in proc.stderr


def test_cli_free_facing_terms(synthetic, tmp_path) -> None:  # noqa: F811
    # the synthetic trial reads every range 0.1 m long whatever the facing: terms come out 0
    root, _ = synthetic
    rec = tmp_path / "rec"
    assert relpose("dataset", "murp", str(root), "--trial", "7", "--out", str(rec)).returncode == 0
    base = ["calibrate", "solve", str(rec / "recording.mcap"), "--fix-offsets"]
    proc = relpose(*base, "--facing-free", "1-2,3-1", "--out", str(tmp_path / "cal"))
    assert proc.returncode == 0, proc.stderr
    for pair in ("1-2", "1-3"):
        found = re.search(rf"facing term pair {pair}: mean_cos ([-+.0-9]+) ± ", proc.stdout)
        assert found and abs(float(found.group(1))) < 1e-3, proc.stdout
    prior = parse_facing_prior((tmp_path / "cal" / "facing.yaml").read_text(), "facing.yaml")
    assert set(prior.terms) == {("1", "2"), ("1", "3")} and "recording.mcap" in prior.source
    assert "facing term estimated for robot pairs 1-2, 3-1" in (
        load_calibration(tmp_path / "cal" / "1.yaml").method
    )
    proc = relpose(*base, "--facing-free", "1-4", "--out", str(tmp_path / "x"))
    assert proc.returncode == 2
    assert "'1-4' is not a pair A-B of two calibrated robots" in proc.stderr
    bad = relpose(*base, "--facing-free", "1-2", "--per-pair-offset", "--out", "x")
    assert bad.returncode == 2 and "not combined" in bad.stderr


MURP_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "murp"


@pytest.mark.skipif(not (MURP_DIR / "07").is_dir(), reason="no shared MURP data")
def test_murp_layout_with_free_facing_terms_within_3cm_of_the_readme() -> None:
    # calibration trials 01-07 (every third window, for speed); the README layout enters only
    # the comparison. The coplanar ground pair 2-3 has no facing term and fixes the radius.
    from calibration.murp import murp_problem, trial_observations
    from runtime.datasets.murp import README_LAYOUT_XY_M, load_trial

    obs = concat_observations([trial_observations(load_trial(MURP_DIR, k)) for k in range(1, 8)])
    obs = obs.select(obs.group % 3 == 0)
    robot_of = {n: str(n // 6 + 1) for n in range(18)}
    free = [("1", "2"), ("1", "3")]
    result, prior, _ = solve_static_with_free_facing(
        obs, murp_problem([(0.0, 0.0)] * 6), free, robot_of, loss="cauchy"
    )
    readme = README_LAYOUT_XY_M
    errors = [np.hypot(*np.subtract(result.offsets_xy_m[k], readme[k])) for k in range(6)]
    assert max(errors) < 0.03, errors
    assert all(0.03 < prior.terms[p].mean_cos_m < 0.12 for p in free)


def test_murp_layout_follows_node_ids_not_file_order(tmp_path) -> None:
    def cal(ids):
        nodes = tuple(
            NodeCalibration(n, (0.01 * n, -0.02 * n, 0.0), (0.0, 0.0, math.nan), 0.0, 0.0, 1)
            for n in ids
        )
        return stamp(Calibration("2", nodes, "test", 0.0, 0.0, 1, "x.mcap", "ab" * 32))

    path = tmp_path / "2.yaml"
    save_calibration(cal([11, 6, 9, 7, 10, 8]), path)  # agent 2, listed out of order
    layout = _murp_layout(str(path))
    assert layout == [pytest.approx((0.01 * n, -0.02 * n)) for n in range(6, 12)]
    save_calibration(cal([6, 7, 8, 9, 10, 16]), path)  # slot 4 twice, slot 5 missing
    with pytest.raises(ValueError, match=r"2\.yaml: MURP needs the 6 antennas.*16"):
        _murp_layout(str(path))
