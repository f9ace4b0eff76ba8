import json
from pathlib import Path

import numpy as np
import pytest

from drivers.recording import RecordingWriter
from runtime.estimator.estimates import PairEstimate
from runtime.evaluation import (
    TruthTrack,
    evaluate,
    format_table,
    load_estimates_csv,
    robots_without_truth,
    truth_from_messages,
)
from runtime.geometry import between
from runtime.outputs import CsvOutput
from tests.cli import relpose


def test_evaluate_known_errors(tmp_path):
    t = np.linspace(0, 10, 101)
    truth = {
        "1": TruthTrack(t, np.zeros((t.size, 3))),
        "2": TruthTrack(t, np.c_[1 + 0.1 * t, np.zeros_like(t), 0.05 * t]),
    }
    out = CsvOutput(tmp_path / "est.csv")
    for k, ts in enumerate([1.05, 2.0, 3.0, 4.0]):
        true = between(truth["1"].pose_at([ts])[0], truth["2"].pose_at([ts])[0])
        err = 0.1 if k % 2 else 0.3  # translation errors 0.3, 0.1, 0.3, 0.1
        est = true + np.array([0.0, err, np.radians(2.0)])
        out.write([PairEstimate(int(ts * 1e9), "1", "2", "pf", *est, (0.0,) * 9)])
    out.close()
    stats = evaluate(load_estimates_csv(tmp_path / "est.csv"), truth)
    s = stats[("pf", "1", "2")]
    assert s.n == 4
    assert s.trans_mean_m == pytest.approx(0.2, abs=1e-5)
    assert s.trans_std_m == pytest.approx(0.1, abs=1e-5)
    assert s.trans_rmse_m == pytest.approx(np.sqrt(0.05), abs=1e-5)
    assert s.rot_mean_deg == pytest.approx(2.0, abs=1e-3)
    assert stats[("pf", "all", "all")].n == 4
    assert "T_1_2" in format_table(stats)


def test_truth_interpolation_wraps_heading():
    track = truth_from_messages(
        [
            ("/truth/a", 0, {"x": 0, "y": 0, "theta": 3.1}),
            ("/truth/a", 10**9, {"x": 1, "y": 0, "theta": -3.1}),
        ]
    )["a"]
    p = track.pose_at([0.5, 2.0])
    assert abs(abs(p[0, 2]) - np.pi) < 1e-9  # through ±π, not through 0
    assert np.isnan(p[1]).all()


def test_truth_is_not_made_up_across_a_dropout():
    # samples every 0.1 s with 2 s missing (a motion-capture dropout left out as NaN): no
    # truth inside the gap, truth at its edges and elsewhere
    t = np.r_[np.arange(0.0, 1.01, 0.1), np.arange(3.0, 4.01, 0.1)]
    track = TruthTrack(t, np.c_[t, np.zeros_like(t), np.zeros_like(t)])
    got = track.pose_at(np.array([0.0, 0.55, 1.0, 1.5, 2.9, 3.0, 3.05, 4.0]))
    assert np.isnan(got[[3, 4], 0]).all()
    assert np.allclose(got[[0, 1, 2, 5, 6, 7], 0], [0.0, 0.55, 1.0, 3.0, 3.05, 4.0])


def test_bad_csv_names_line(tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("t,robot_i,robot_j,x,y,theta\n1,a,b,0,0,0\n2,a,b,zero,0,0\n")
    with pytest.raises(ValueError, match=r"bad.csv: line 3"):
        load_estimates_csv(f)


@pytest.fixture()
def truth_recording(tmp_path: Path) -> Path:
    """Robots 1, 2 and 3 standing still from 0 to 1 s (2 m and 3 m in front of robot 1)."""
    path = tmp_path / "truth.mcap"
    with RecordingWriter(path) as w:
        for k in range(11):
            t_ns = k * 100_000_000
            w.write_json("/truth/1", t_ns, {"x": 0.0, "y": 0.0, "theta": 0.0})
            w.write_json("/truth/2", t_ns, {"x": 2.0, "y": 0.0, "theta": 0.0})
            w.write_json("/truth/3", t_ns, {"x": 3.0, "y": 0.0, "theta": 0.0})
    return path


HEADER = "t,robot_i,robot_j,x,y,theta,stage\n"


def test_non_finite_or_empty_values_are_refused_with_their_line(tmp_path: Path) -> None:
    f = tmp_path / "est.csv"
    f.write_text(HEADER + "0.5,1,2,2.0,0,0,pf\n0.6,1,2,nan,0,inf,pf\n")
    with pytest.raises(ValueError, match=r"est\.csv: line 3: non-finite x=nan, theta=inf"):
        load_estimates_csv(f)
    f.write_text(HEADER + "0.5,1,2,2.0\n")
    with pytest.raises(ValueError, match=r"est\.csv: line 2: no value for y, theta"):
        load_estimates_csv(f)
    f.write_bytes(HEADER.encode() + b"0.5,1,2,2.0,0,\xff,pf\n")
    with pytest.raises(ValueError, match=r"est\.csv: line 2: not UTF-8 text at byte 48"):
        load_estimates_csv(f)


def test_robots_without_truth_are_counted(tmp_path: Path) -> None:
    f = tmp_path / "est.csv"
    f.write_text(HEADER + "0.5,1,2,2,0,0,pf\n0.5,r1,2,2,0,0,pf\n0.6,r1,r9,2,0,0,pf\n")
    truth = {r: TruthTrack(np.array([0.0, 1.0]), np.zeros((2, 3))) for r in "123"}
    assert robots_without_truth(load_estimates_csv(f), truth) == {"r1": 2, "r9": 1}


def test_eval_cli_header_only_and_unknown_robots(truth_recording: Path, tmp_path: Path) -> None:
    f = tmp_path / "est.csv"
    f.write_text(HEADER)
    proc = relpose("eval", str(f), "--truth", str(truth_recording))
    assert proc.returncode == 1 and "no estimates (header only)" in proc.stderr
    f.write_text(HEADER + "0.5,r1,r2,2,0,0,pf\n")
    proc = relpose("eval", str(f), "--truth", str(truth_recording))
    assert proc.returncode == 1
    assert "'r1' (1 rows), 'r2' (1 rows); truth robots: 1, 2, 3" in proc.stderr
    assert "no estimate could be scored" in proc.stderr
    f.write_text(HEADER + "0.5,1,2,2.1,0,0,pf\n0.5,r1,2,2,0,0,pf\n")
    proc = relpose("eval", str(f), "--truth", str(truth_recording))
    assert proc.returncode == 0, proc.stderr
    assert "'r1' (1 rows)" in proc.stderr and "| pf | T_1_2 | 1 | 0.100" in proc.stdout


def test_eval_cli_json_is_valid_with_unscored_pairs(truth_recording: Path, tmp_path: Path) -> None:
    f = tmp_path / "est.csv"  # pair 1-3 lies after the truth's end: no error, NaN statistics
    f.write_text(HEADER + "0.5,1,2,2.1,0,0,pf\n5.0,1,3,3,0,0,pf\n")
    proc = relpose("eval", str(f), "--truth", str(truth_recording), "--json")
    assert proc.returncode == 0, proc.stderr
    assert "NaN" not in proc.stdout
    rows = {(r["robot_i"], r["robot_j"]): r for r in json.loads(proc.stdout)}
    assert rows[("1", "3")]["n"] == 0 and rows[("1", "3")]["trans_mean_m"] is None
    assert rows[("1", "2")]["trans_mean_m"] == pytest.approx(0.1)
    assert rows[("all", "all")]["n"] == 1
    # not silently: the row outside the truth's span is counted in a warning
    assert "outside the truth's time span" in proc.stderr and "pf (1)" in proc.stderr


def test_csv_damage_names_the_physical_line(tmp_path: Path) -> None:
    """A stray quote (a field running to the csv module's size limit) is a located error, not
    a traceback; line numbers count the blank lines the reader skips."""
    f = tmp_path / "est.csv"
    rows = "".join(f"0.{k},1,2,2.0,0,0,pf\n" for k in range(5))
    f.write_text(HEADER + rows + '0.6,1,2,"2.0,0,0,pf\n' + "9,1,2,2,0,0,pf\n" * 20000)
    with pytest.raises(ValueError, match=r"est\.csv: line \d+: field larger than field limit"):
        load_estimates_csv(f)
    f.write_text(HEADER + "0.5,1,2,2.0,0,0,pf\n\n\n0.6,1,2,zero,0,0,pf\n")
    with pytest.raises(ValueError, match=r"est\.csv: line 5: column 'x': not a number: 'zero'"):
        load_estimates_csv(f)
    # an extra field: the columns have shifted (it had been scored)
    f.write_text(HEADER + "0.5,1,2,2.0,0,0,pf,9\n")
    with pytest.raises(ValueError, match=r"est\.csv: line 2: 8 fields, the header has 7"):
        load_estimates_csv(f)
    # a byte-order mark is not part of the first column's name
    f.write_bytes(b"\xef\xbb\xbf" + (HEADER + "0.5,1,2,2.0,0,0,pf\n").encode())
    assert load_estimates_csv(f).t_s.tolist() == [0.5]


def test_truth_samples_that_are_not_finite_are_left_out_and_counted() -> None:
    """A motion-capture dropout written as NaN must not spread through the interpolation
    (np.unwrap carried one NaN heading into every later sample); a value that is no number
    at all (or too large for a float) is a located error."""
    from collections import Counter

    nan = float("nan")
    messages = [
        ("/truth/1", k * 100_000_000, {"x": 0.1 * k, "y": 0.0, "theta": nan if k == 3 else 0.1})
        for k in range(10)
    ]
    skipped: Counter[str] = Counter()
    track = truth_from_messages(messages, skipped)["1"]
    assert skipped == {"/truth/1": 1}
    pose = track.pose_at(np.array([0.25, 0.85]))
    assert np.all(np.isfinite(pose)) and pose[1, 0] == pytest.approx(0.85)
    for bad in (
        {"x": 10**400, "y": 0, "theta": 0},
        {"x": "a", "y": 0, "theta": 0},
        {"x": 1},
        {"x": "1.0", "y": 0, "theta": 0},  # a number in a string had been taken
        {"x": 1.0, "y": True, "theta": 0},  # and a boolean
    ):
        with pytest.raises(ValueError, match=r"/truth/1 at log time 7 ns: expected numbers"):
            truth_from_messages([("/truth/1", 7, bad)])
