"""Per-robot-pair affine range correction: fit, YAML, runtime model, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from calibration.affine import (
    AffineBiasModel,
    PairAffine,
    affine_table,
    fit_pair_affine,
    pair_key,
)
from calibration.check import range_residuals
from calibration.files import (
    CalibrationError,
    combined_bias_model,
    load_calibration,
    parse_calibration,
    resolve_calibrations,
    save_calibration,
)
from calibration.joint import solve_with_pair_affine
from calibration.solve import (
    IdentifiabilityError,
    StaticProblem,
    concat_observations,
    make_observations,
    solve_static_session,
)
from runtime.config import parse_fleet_config
from runtime.geometry import between
from tests.cli import relpose
from tests.test_calibration_cli import murp_recording  # noqa: F401  (fixture)
from tests.test_calibration_files import _cal
from tests.test_murp import synthetic  # noqa: F401  (fixture)

ROBOTS = {"a": (0, 1, 2), "b": (10, 11, 12), "c": (20, 21, 22)}
ROBOT_OF = {n: r for r, ids in ROBOTS.items() for n in ids}
RNG = np.random.default_rng(3)
XY = {n: tuple(RNG.uniform(-0.3, 0.3, 2)) for n in ROBOT_OF}
BIAS = {n: float(RNG.uniform(-0.08, 0.08)) for n in ROBOT_OF}
# true affine terms per robot pair: measured − (a·measured + c) = true + b_k + b_l + noise
AFFINE = {("a", "b"): (0.02, -0.05), ("a", "c"): (-0.015, 0.08), ("b", "c"): (0.01, 0.03)}


def _session(rng: np.random.Generator, n_poses: int = 40, outliers: float = 0.03):
    """Cross-robot ranges at random known poses 1-8 m apart, with the affine error."""
    pos = {n: (*XY[n], 0.0) for n in XY}
    parts = []
    for g in range(n_poses):
        world = {r: np.r_[rng.uniform(-4, 4, 2), rng.uniform(-np.pi, np.pi)] for r in ROBOTS}
        for ra in ROBOTS:
            for rb in ROBOTS:
                if ra == rb:
                    continue
                local = np.repeat(ROBOTS[ra], 3)
                peer = np.tile(ROBOTS[rb], 3)
                pose = between(world[ra], world[rb])
                obs = make_observations(local, peer, np.zeros(9), pose, 0.0, g)
                true = -range_residuals(obs, pos)
                biased = true + [BIAS[k] + BIAS[m] for k, m in zip(local, peer, strict=True)]
                a, c = AFFINE[pair_key(ra, rb)]
                r = (biased + c + rng.normal(0, 0.005, 9)) / (1.0 - a)
                bad = rng.random(9) < outliers
                r[bad] += rng.uniform(0.3, 1.5, bad.sum())
                parts.append(make_observations(local, peer, r, pose, 0.0, g))
    return concat_observations(parts)


def test_fit_recovers_known_affine_directly() -> None:
    rng = np.random.default_rng(5)
    n = 3000
    rows = {("a", "b"): (0.03, -0.07), ("b", "c"): (-0.02, 0.05)}
    local, peer, r, e = [], [], [], []
    for (ra, rb), (a, c) in rows.items():
        rr = rng.uniform(1.0, 9.0, n)
        ee = a * rr + c + rng.normal(0, 0.01, n)
        nlos = rng.random(n) < 0.05  # NLOS tail: the robust loss must ignore it
        ee[nlos] += 2.0
        rr[nlos] += 2.0  # on the measured range (the prediction rr - ee stays put)
        local += [rb] * n  # either direction names the same undirected pair
        peer += [ra] * n
        r.append(rr)
        e.append(ee)
    fits = fit_pair_affine(
        np.concatenate(e), np.concatenate(r), local, peer, np.concatenate(r) - 0.3
    )
    assert set(fits) == set(rows)
    for key, (a, c) in rows.items():
        assert fits[key].range_scale == pytest.approx(a, abs=1e-3)
        assert fits[key].range_offset_m == pytest.approx(c, abs=5e-3)
        assert fits[key].rmse_after_m < fits[key].rmse_before_m
        assert fits[key].range_scale_std < 1e-3


def test_range_noise_is_not_read_as_a_scale() -> None:
    """The scale is fitted against the model's predicted range, not the measured one: the
    measured range carries the residual's own noise, and regressing on it had read 0.1 m of
    range noise over 2-4 m as a +2.8 % scale (±0.12 %) where there is none (errors in
    variables)."""
    rng = np.random.default_rng(7)
    n = 20000
    for true_a, true_c in ((0.0, 0.0), (0.02, -0.05)):
        d = rng.uniform(2.0, 4.0, n)
        r = (d + true_c + rng.normal(0, 0.1, n)) / (1.0 - true_a)  # r - (a r + c) = d + noise
        fit = fit_pair_affine(r - d, r, ["a"] * n, ["b"] * n, d)[("a", "b")]
        assert abs(fit.range_scale - true_a) < 3 * fit.range_scale_std + 1e-4, fit
        assert abs(fit.range_offset_m - true_c) < 3 * fit.range_offset_std_m + 1e-4, fit


def test_standard_deviations_count_geometries_not_repeated_rows() -> None:
    """20 rows of each geometry share its error (a pose held while recording at 1 Hz): the
    reported scale and offset stds match their spread over a Monte Carlo when the fit is
    told the geometries; counting rows they came out about √20 too small."""
    rng = np.random.default_rng(11)
    n_geo, rows = 40, 20
    geometry = np.repeat(np.arange(n_geo), rows)
    fits, naive = [], []
    for _ in range(300):
        d = np.repeat(rng.uniform(1.0, 5.0, n_geo), rows)
        e = np.repeat(rng.normal(0.0, 0.05, n_geo), rows) + rng.normal(0.0, 0.005, d.size)
        args = (e, d + e, ["a"] * d.size, ["b"] * d.size, d)
        fits.append(fit_pair_affine(*args, geometry=geometry)[("a", "b")])
        naive.append(fit_pair_affine(*args)[("a", "b")])
    for attr in ("range_scale", "range_offset_m"):
        spread = float(np.std([getattr(f, attr) for f in fits]))
        std_name = "range_scale_std" if attr == "range_scale" else "range_offset_std_m"
        reported = float(np.median([getattr(f, std_name) for f in fits]))
        assert 0.75 < reported / spread < 1.33, (attr, reported, spread)
        counted_rows = float(np.median([getattr(f, std_name) for f in naive]))
        assert counted_rows / spread < 0.4, (attr, counted_rows, spread)


def test_a_pair_seen_in_one_geometry_has_no_uncertainty_to_report() -> None:
    # 30 rows of one pose: their spread of geometry medians is zero, and the std had fallen
    # to its 1e-4 m floor (28x below the rows' 2 cm noise), with no warning (a review)
    rng = np.random.default_rng(3)
    e = 0.05 + rng.normal(0.0, 0.02, 30)
    d = np.full(30, 3.0)
    with pytest.raises(IdentifiabilityError, match=r"1 distinct geometries .* record more poses"):
        fit_pair_affine(
            e, d + e, ["a"] * 30, ["b"] * 30, d, estimate_scale=False, geometry=np.zeros(30)
        )


def test_joint_solve_recovers_known_affine_and_offsets() -> None:
    obs = _session(np.random.default_rng(11))
    nodes = tuple(ROBOT_OF)
    problem = StaticProblem(nodes=nodes, initial_xy_m={n: (0.0, 0.0) for n in nodes})
    result, fits, n_fits = solve_with_pair_affine(obs, problem, ROBOT_OF)
    assert 2 <= n_fits <= 8
    for key, (a, _) in AFFINE.items():
        assert fits[key].range_scale == pytest.approx(a, abs=1e-3), key
    worst = max(np.hypot(*np.subtract(result.offsets_xy_m[n], XY[n])) for n in nodes)
    assert worst < 0.005
    # the constants c_ij trade off against robot-level means of the node biases (3 pairs,
    # 3 robots); what is determined is the corrected range, which must be the true distance
    table = affine_table(list(fits.values()), ROBOT_OF)
    model = AffineBiasModel(node_m=result.bias_m, affine=table)
    clean = _session(np.random.default_rng(12), n_poses=10, outliers=0.0)
    pos = {n: (*XY[n], 0.0) for n in XY}
    true_d = clean.range_m - range_residuals(clean, pos)
    err = model.correct(clean.local_node, clean.peer_node, clean.range_m) - true_d
    assert np.sqrt(np.mean(err**2)) < 0.01 and np.max(np.abs(err)) < 0.025
    # a single pass (no alternation) leaves the scale error in the offsets and biases
    single = solve_static_session(obs, problem)
    worst_single = max(np.hypot(*np.subtract(single.offsets_xy_m[n], XY[n])) for n in nodes)
    assert worst_single > 2 * worst


def test_scale_refused_at_a_fixed_distance() -> None:
    r = np.full(50, 3.0) + np.linspace(-0.3, 0.3, 50)
    with pytest.raises(IdentifiabilityError, match=r"robot pair a-b: .*spans only 0\.00 m"):
        fit_pair_affine(np.zeros(50), r, ["a"] * 50, ["b"] * 50, np.full(50, 3.0))
    fits = fit_pair_affine(
        np.full(50, 0.04), r, ["a"] * 50, ["b"] * 50, np.full(50, 3.0), estimate_scale=False
    )
    assert fits[("a", "b")].range_scale == 0.0
    assert fits[("a", "b")].range_offset_m == pytest.approx(0.04)
    assert math.isnan(fits[("a", "b")].range_scale_std)
    with pytest.raises(IdentifiabilityError, match="only 2 ranges"):
        fit_pair_affine(np.zeros(2), r[:2], ["a"] * 2, ["b"] * 2, r[:2], estimate_scale=False)


def _with_affine(robot="r1", peer="r2", scale=0.02, offset=-0.05):
    return dataclasses.replace(
        _cal(robot=robot, ids=(1, 7) if robot == "r1" else (3,)),
        pair_affine=(PairAffine(robot, peer, scale, offset, 0.001, 0.002, 500, 3.2, 0.1, 0.08),),
    )


def test_yaml_round_trip_and_runtime_model(tmp_path: Path) -> None:
    path = tmp_path / "r1.yaml"
    save_calibration(_with_affine(), path)
    text = path.read_text()
    assert "pair_affine_corrections:" in text and "robot_peer: r2" in text
    back = load_calibration(path)
    (p,) = back.pair_affine
    assert (p.robot_local, p.robot_peer, p.range_scale, p.range_offset_m) == (
        "r1",
        "r2",
        0.02,
        -0.05,
    )
    assert p.n_samples == 500 and p.center_distance_span_m == pytest.approx(3.2)
    r2 = _with_affine(robot="r2", peer="r1")
    model = combined_bias_model([back, r2])
    assert isinstance(model, AffineBiasModel)
    # node 1 (r1, bias 0.01) to node 3 (r2, bias 0.03): 4 − 0.04 − (0.02·4 − 0.05)
    assert model.correct([1], [3], [4.0]) == pytest.approx([4.0 - 0.04 - 0.03])
    assert model.correct([3], [1], [4.0]) == pytest.approx([4.0 - 0.04 - 0.03])
    # within one robot no pair term applies
    assert model.correct([1], [7], [1.0]) == pytest.approx([1.0 - 0.08])
    with pytest.raises(CalibrationError, match="robot pair r1-r2: two different"):
        combined_bias_model([back, _with_affine(robot="r2", peer="r1", offset=0.0)])


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("range_scale: 0.02", "range_scale: big", r"range_scale: expected a number"),
        ("range_scale: 0.02", "range_scale: 0.7", r"range_scale: \|range_scale\| must be below"),
        ("robot_local: r1", "robot_local: r9", r"robot_local: must be this file's robot_id"),
        ("robot_peer: r2", "robot_peer: r1", r"robot_peer: equals robot_local"),
        ("robot_peer: r2", "robot_peer: 2.0", r"robot_peer: expected a string or an integer"),
        ("robot_peer: r2", "robot_peer: null", r"robot_peer: expected a string or an integer"),
        ("robot_local: r1", "robot_local: true", r"robot_local: expected a string or an integer"),
        ("range_offset_m: -0.05", "range_ofset_m: -0.05", r"range_ofset_m: unknown key"),
        ("range_scale_std: 0.001", "range_scale_std: -1", r"range_scale_std: must be >= 0"),
    ],
)
def test_bad_affine_entry_gives_a_located_error(old: str, new: str, match: str) -> None:
    text = _with_affine().to_yaml()
    assert old in text
    bad = text.replace(old, new)
    line = next(k for k, s in enumerate(bad.splitlines(), 1) if new in s)
    with pytest.raises(CalibrationError) as info:
        parse_calibration(bad, "cal/r1.yaml")
    msg = str(info.value)
    assert msg.startswith(f"cal/r1.yaml:{line}: pair_affine_corrections[0]."), msg
    assert __import__("re").search(match, msg), msg


def test_resolve_refuses_disagreeing_pair_corrections(tmp_path: Path) -> None:
    fleet = parse_fleet_config(
        """
robots:
  - {id: r1, body_height_m: 0.3, calibration: r1.yaml, nodes: [{id: 1}, {id: 7}]}
  - {id: r2, body_height_m: 0.3, calibration: r2.yaml, nodes: [{id: 3}]}
""",
        str(tmp_path / "fleet.yaml"),
    )
    save_calibration(_with_affine(), tmp_path / "r1.yaml")
    save_calibration(_with_affine(robot="r2", peer="r1"), tmp_path / "r2.yaml")
    _, cals = resolve_calibrations(fleet)
    assert cals["r2"].pair_affine[0].robot_peer == "r1"
    save_calibration(_with_affine(robot="r2", peer="r1", scale=0.0), tmp_path / "r2.yaml")
    with pytest.raises(CalibrationError, match=r"r1\.yaml, .*r2\.yaml: .*two different"):
        resolve_calibrations(fleet)


def test_cli_pair_offset_written_and_checked(murp_recording: Path, tmp_path: Path) -> None:  # noqa: F811
    # the synthetic trial barely moves: a range scale is refused, a pair offset is fitted
    cal_dir = tmp_path / "cal"
    args = ["calibrate", "solve", str(murp_recording), "--fix-offsets", "--out", str(cal_dir)]
    proc = relpose(*args, "--per-pair-affine")
    assert proc.returncode == 3
    assert "robot pair 1-2: the robot-centre distance spans only" in proc.stderr
    proc = relpose(*args, "--per-pair-offset")
    assert proc.returncode == 0, proc.stderr
    cal = load_calibration(cal_dir / "2.yaml")
    assert [(p.robot_local, p.robot_peer) for p in cal.pair_affine] == [("2", "1"), ("2", "3")]
    assert all(p.range_scale == 0.0 and abs(p.range_offset_m) < 0.003 for p in cal.pair_affine)
    assert "per-robot-pair offset" in cal.method
    proc = relpose(
        "calibrate",
        "check",
        str(murp_recording),
        "--json",
        "--calibration",
        *(str(cal_dir / f"{r}.yaml") for r in "123"),
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert set(out["per_robot_pair"]) == {"1-2", "1-3", "2-3"}
    assert out["per_robot_pair"]["2-3"]["before"]["rmse_m"] == pytest.approx(0.1, abs=0.002)
    assert out["per_robot_pair"]["2-3"]["after"]["rmse_m"] < 0.003
    assert "after_node_bias_only" in out


def test_runtime_session_applies_the_pair_terms(tmp_path: Path) -> None:
    from runtime.session import Session

    fleet = parse_fleet_config(
        """
robots:
  - {id: r1, body_height_m: 0.3, calibration: r1.yaml, nodes: [{id: 1}, {id: 7}]}
  - {id: r2, body_height_m: 0.3, calibration: r2.yaml, nodes: [{id: 3}]}
devices:
  - {name: uwb, driver: linktrack, url: /dev/null, robot: r1, node_id: 1}
""",
        str(tmp_path / "fleet.yaml"),
    )
    save_calibration(_with_affine(), tmp_path / "r1.yaml")
    save_calibration(_with_affine(robot="r2", peer="r1"), tmp_path / "r2.yaml")
    bias = Session(fleet).pipeline.bias
    assert isinstance(bias, AffineBiasModel)
    # what the pipeline calls: robot r1's node first, whichever node measured
    assert bias.correct([1, 7], [3, 3], [4.0, 2.0]) == pytest.approx(
        [4.0 - 0.04 - 0.03, 2.0 - 0.10 - (0.02 * 2.0 - 0.05)]
    )
