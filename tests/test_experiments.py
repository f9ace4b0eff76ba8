"""The paper's tables on short simulated runs, their figures, and ``relpose bench pipeline``."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.commands.bench_pipeline import polygon_nodes, synthetic_epochs
from runtime.estimator.pipeline import PipelineOptions
from runtime.experiments.stages import StageRunner
from runtime.experiments.tables import (
    PAPER_TABLE_I,
    format_table1,
    format_table2,
    table1,
    table2,
)
from tests.cli import relpose
from tests.test_murp import synthetic  # noqa: F401  (fixture)

REPO = Path(__file__).resolve().parents[1]


def _relpose(*args: str) -> subprocess.CompletedProcess:
    proc = relpose(*args, timeout_s=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def tc1():
    return table1(0.5, duration_s=40.0, seed=3, windows=(5, 30))


def test_table1_rows_shape_and_paper_values(tc1):
    methods = [r.method for r in tc1.rows]
    assert methods[:4] == ["odometry", "ranging", "window_5", "window_30"]
    epochs = len(tc1.run.epochs)
    assert epochs == pytest.approx(40.0 * 50, rel=0.02)
    for row in tc1.rows:
        assert row.n > 0.9 * epochs, row.method
        assert math.isfinite(row.trans_mean_m) and math.isfinite(row.rot_std_deg)
        paper = PAPER_TABLE_I[0.5].get(row.method)
        assert row.paper_trans_m == (None if paper is None else paper[0])
    # pipeline stages that produced nothing are listed, not silently dropped
    assert set(tc1.missing) | set(methods) >= {"ranging", "window_5", "window_30", "pf"}
    assert ("robot2", "robot1") in tc1.tracks["ranging"]


def test_table1_window_beats_ranging(tc1):
    rows = {r.method: r for r in tc1.rows}
    assert rows["window_30"].trans_mean_m <= rows["ranging"].trans_mean_m
    assert rows["window_30"].rot_mean_deg < rows["ranging"].rot_mean_deg
    assert rows["window_30"].trans_std_m < rows["ranging"].trans_std_m
    # the per-epoch ranging error of the paper preset is of the paper's order (±50 % here)
    assert 0.5 < rows["ranging"].trans_mean_m / PAPER_TABLE_I[0.5]["ranging"][0][0] < 1.5


def test_table1_markdown_and_figures(tc1, tmp_path):
    from runtime.experiments.plots import write_figures

    text = format_table1({0.5: tc1})
    lines = text.splitlines()
    assert lines[0].count("|") == 6
    ranging = [line for line in lines if line.startswith("| Pose est. with ranging")]
    assert len(ranging) == 1 and "| 0.39 ± 0.24 |" in ranging[0]
    paths = write_figures(tc1, tmp_path)
    assert [p.name for p in paths] == [
        "table1_0.5_trajectories.png",
        "table1_0.5_translation.png",
        "table1_0.5_rotation.png",
    ]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 10_000


def test_table2_json_cli_rows_and_timing(tmp_path):
    out = _relpose(
        "experiment",
        "table2",
        "--duration",
        "12",
        "--json",
        "--out",
        str(tmp_path),
    )
    data = json.loads(out.stdout)
    rows = {r["method"]: r for r in data["rows"]}
    assert {"odometry", "ranging", "window_30"} <= set(rows)
    assert rows["ranging"]["paper_trans_m"][0] == 0.528
    assert rows["ranging"]["paper_ms"] == 21.0
    assert rows["ranging"]["ms_per_epoch_p50"] > 0
    assert rows["odometry"]["ms_per_epoch_p50"] is None
    assert rows["window_30"]["n"] > 0
    assert data["timing_ms"]["total"]["p50"] >= data["timing_ms"]["ranging"]["p50"]
    assert len(data["figures"]) == 3 and all(Path(f).exists() for f in data["figures"])


def test_table2_markdown_has_time_column():
    result = table2(duration_s=6.0, seed=1)
    text = format_table2(result)
    ranging = next(line for line in text.splitlines() if line.startswith("| Pose est."))
    cells = [c.strip() for c in ranging.strip("|").split("|")]
    assert cells[-1] == "21"
    assert "/" in cells[-2]


def test_polygon_nodes_side():
    for k, side in ((3, 0.4), (4, 0.5), (6, 0.3)):
        pts = polygon_nodes(k, side)
        gaps = np.linalg.norm(pts - np.roll(pts, 1, axis=0), axis=1)
        np.testing.assert_allclose(gaps, side)


def test_stage_runner_times_every_stage():
    fleet, epochs = synthetic_epochs(2, 4, 40, np.random.default_rng(0))
    runner = StageRunner(fleet, PipelineOptions(stages=("ranging", "range_pf", "pf")))
    for e in epochs:
        out = runner.process(e)
    # the window runs (and is timed) to feed the PF although it emits nothing itself
    assert runner.timed_stages == ("ranging", "window", "range_pf", "pf")
    assert {e.stage for e in out} == {"ranging", "range_pf", "pf"}
    assert all(len(v) == 40 for v in runner.times_ms.values())
    assert len(runner.total_ms) == 40
    assert all(t > 0 for t in runner.total_ms)
    with pytest.raises(ValueError, match="clock must be one of"):
        StageRunner(fleet, PipelineOptions(), clock="sundial")


def test_bench_pipeline_prints_keys():
    out = _relpose(
        "bench",
        "pipeline",
        "--robots",
        "3",
        "--nodes",
        "4",
        "--window",
        "30",
        "--particles",
        "500",
        "--epochs",
        "30",
        "--warmup",
        "5",
        "--json",
        "--scaling",
        "--scaling-epochs",
        "3",
    )
    data = json.loads(out.stdout)
    for stage in ("ranging", "window", "pf", "total"):
        assert data[f"{stage}_ms_p50"] > 0
        assert data[f"{stage}_ms_p99"] >= data[f"{stage}_ms_p50"]
    for stage in ("ranging", "window", "pf"):
        assert data["total_ms_p50"] >= data[f"{stage}_ms_p50"]
    assert [row["robots"] for row in data["scaling"]] == list(range(2, 11))
    assert all(isinstance(row["fits_50hz_one_core"], bool) for row in data["scaling"])
    assert data["ten_robots_fit_50hz_one_core"] is data["scaling"][-1]["fits_50hz_one_core"]


def test_bench_pipeline_rejects_unknown_stage():
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "bench", "pipeline", "--stages", "ranging,nope"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode != 0
    assert "unknown stage 'nope'" in proc.stderr


SHARED = Path(__file__).resolve().parents[2] / "shared"
MURP = SHARED / "data" / "murp"


def test_evaluate_recording_scores_every_stage_and_pair(tmp_path):
    from runtime.experiments.murp import evaluate_recording
    from sim.scenario import load_scenario
    from sim.session import simulate, write_session

    sim = simulate(load_scenario("paper_tc2").with_duration(8.0), seed=2)
    rec, _ = write_session(sim, tmp_path / "run")
    ev = evaluate_recording(rec, stages=("ranging", "window"), window=30)
    assert ev.epochs == pytest.approx(8.0 * 50, rel=0.02)
    got = {(r.stage, r.robot_i, r.robot_j): r for r in ev.results}
    pairs = [("robot1", "robot2"), ("robot1", "robot3"), ("robot2", "robot3"), ("all", "all")]
    assert set(got) == {(s, *p) for s in ("ranging", "window") for p in pairs}
    for r in got.values():
        assert r.missing_after_window == 0
        assert 0.0 < r.stats.trans_mean_m < 1.5
    assert got[("window", "all", "all")].stats.n == 3 * got[("window", "robot1", "robot2")].stats.n
    assert ev.final_stage() == "window"


def test_evaluate_recording_applies_a_calibration_folder(tmp_path):
    # The paper preset reads every range 0.2 m long: per-node biases of 0.1 m in calibration
    # files (one per robot, as `relpose calibrate solve` writes them) remove it.
    from calibration.files import Calibration, NodeCalibration, save_calibration
    from runtime.experiments.murp import evaluate_recording
    from sim.scenario import load_scenario
    from sim.session import simulate, write_session

    sim = simulate(load_scenario("paper_tc2").with_duration(8.0), seed=2)
    rec, _ = write_session(sim, tmp_path / "run")
    config = sim.fleet_config("/dev/null")
    for rid, robot in config.robots.items():
        nodes = tuple(
            NodeCalibration(n.id, n.offset_m, (0.0, 0.0, 0.0), 0.1, 0.01, 100) for n in robot.nodes
        )
        save_calibration(
            Calibration(rid, nodes, "test", 0.05, 0.03, 100, "none", "0"), tmp_path / f"{rid}.yaml"
        )
    plain = evaluate_recording(rec, stages=("ranging",), window=30)
    cal = evaluate_recording(rec, stages=("ranging",), window=30, calibration_dir=tmp_path)
    err = {
        name: next(r for r in ev.results if r.robot_i == "all").stats.trans_mean_m
        for name, ev in (("plain", plain), ("cal", cal))
    }
    assert err["cal"] < 0.9 * err["plain"]
    (tmp_path / "robot2.yaml").unlink()
    with pytest.raises(ValueError, match=r"robot2\.yaml"):
        evaluate_recording(rec, stages=("ranging",), calibration_dir=tmp_path)


def test_evaluate_recording_applies_the_recordings_own_calibration(synthetic, tmp_path):  # noqa: F811
    # A trial converted with `dataset murp --calibration` references calibration files in its
    # embedded config; they are scored as replay applies them, offsets and range biases (the
    # Session that decoded the epochs applied the offsets, and its bias model was dropped).
    from calibration.files import Calibration, NodeCalibration, save_calibration
    from runtime.config import parse_fleet_config
    from runtime.datasets.murp import load_trial, write_trial_recording
    from runtime.experiments.murp import evaluate_recording

    root, _ = synthetic  # every range 0.1 m long
    trial = load_trial(root, 7)
    plain, fleet = write_trial_recording(trial, tmp_path / "plain")
    cal = tmp_path / "cal"
    cal.mkdir()
    for rid, robot in parse_fleet_config(fleet.read_text(), str(fleet)).robots.items():
        nodes = tuple(
            NodeCalibration(n.id, n.offset_m, (0.0, 0.0, 0.0), 0.05, 0.01, 100) for n in robot.nodes
        )
        save_calibration(
            Calibration(rid, nodes, "test", 0.05, 0.03, 100, "none", "0"), cal / f"{rid}.yaml"
        )
    calibrated, _ = write_trial_recording(trial, tmp_path / "calibrated", calibration_dir=cal)

    def ranging_error(rec: Path, calibration_dir: Path | None = None) -> float:
        ev = evaluate_recording(rec, stages=("ranging",), window=2, calibration_dir=calibration_dir)
        (row,) = [r for r in ev.results if r.robot_i == "all"]
        return row.stats.trans_mean_m

    own, folder, none = ranging_error(calibrated), ranging_error(plain, cal), ranging_error(plain)
    assert own == pytest.approx(folder, abs=1e-9)
    assert own < 0.5 * none, (own, none)


@pytest.mark.skipif(not (MURP / "13").is_dir(), reason="MURP data not present")
def test_murp_trial13_cli_all_pairs():
    out = _relpose("experiment", "murp", str(MURP), "--trials", "13", "--json")
    data = json.loads(out.stdout)
    (ev,) = data["evaluations"]
    rows = {(r["stage"], r["robot_i"], r["robot_j"]): r for r in ev["results"]}
    for pair in (("1", "2"), ("1", "3"), ("2", "3")):
        assert rows[("ranging", *pair)]["n"] > 150
        assert rows[("ranging", *pair)]["missing_after_window"] == 0
    # scored at the measurement time, the per-epoch solve is at the README's level (≈0.45 m)
    assert rows[("ranging", "all", "all")]["trans_mean_m"] < 0.6
    assert (
        rows[("window", "all", "all")]["rot_mean_deg"]
        < rows[("ranging", "all", "all")]["rot_mean_deg"]
    )
