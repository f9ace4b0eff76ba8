import numpy as np
import pytest

from runtime.estimator.estimates import PairEstimate
from runtime.evaluation import (
    TruthTrack,
    evaluate,
    format_table,
    load_estimates_csv,
    truth_from_messages,
)
from runtime.geometry import between
from runtime.outputs import CsvOutput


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


def test_bad_csv_names_line(tmp_path):
    f = tmp_path / "bad.csv"
    f.write_text("t,robot_i,robot_j,x,y,theta\n1,a,b,0,0,0\n2,a,b,zero,0,0\n")
    with pytest.raises(ValueError, match=r"bad.csv: line 3"):
        load_estimates_csv(f)
