"""MURP loader: file parsing, ground truth, node ids and the README odometry model."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from runtime.datasets.murp import (
    README_LAYOUT_XY_M,
    MurpFormatError,
    load_trial,
    node_id,
    synthesize_odometry,
    trial_file,
    true_increments,
)
from runtime.geometry import between, compose, node_ranges, wrap_angle

MURP_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "murp"
needs_murp = pytest.mark.skipif(not (MURP_DIR / "01").is_dir(), reason="no shared MURP data")


def _write_trial(root: Path, trial: int, poses: dict[int, np.ndarray], heights: dict[int, float]):
    """A synthetic MURP trial whose ranges are the README layout's true ranges + 0.1 m."""
    n = next(iter(poses.values())).shape[0]
    lay = np.c_[README_LAYOUT_XY_M, np.zeros(6)]
    for a in (1, 2, 3):
        for b in (1, 2, 3):
            if a == b:
                continue
            path = trial_file(root, trial, a, b)
            path.parent.mkdir(parents=True, exist_ok=True)
            header = ["t"] + [f"{p}_{k}" for p in "AB" for k in ("x", "y", "z", "yaw")]
            pairs = [f"{i}_{j}" for i in range(1, 7) for j in range(1, 7)]
            cols = [p + s for s in ("", "_std", "_t") for p in pairs]
            with path.open("w", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(header + cols)
                for k in range(n):
                    pa, pb = poses[a][k], poses[b][k]
                    na, nb = lay.copy(), lay.copy()
                    na[:, 2], nb[:, 2] = heights[a], heights[b]
                    i, j = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
                    true = node_ranges(between(pa, pb), na, nb, i.ravel(), j.ravel())
                    row = [float(k)]
                    for p, h in ((pa, heights[a]), (pb, heights[b])):
                        row += [p[0], p[1], h, np.degrees(p[2])]
                    row += list(true + 0.1) + [0.01] * 36 + list(true)
                    w.writerow(row)


@pytest.fixture()
def synthetic(tmp_path: Path) -> tuple[Path, dict[int, np.ndarray]]:
    t = np.arange(5.0)
    poses = {
        1: np.stack([0.1 * t, 0 * t, 0.2 * t], axis=1),
        2: np.stack([3 + 0 * t, 1 + 0.2 * t, np.full(5, 3.0)], axis=1),
        3: np.stack([-2 + 0 * t, -1 + 0 * t, -0.5 + 0 * t], axis=1),
    }
    _write_trial(tmp_path, 7, poses, {1: 1.75, 2: 0.5, 3: 0.5})
    return tmp_path, poses


def test_node_ids() -> None:
    assert node_id(1, 1) == 0
    assert node_id(2, 1) == 6
    assert node_id(3, 6) == 17


def test_load_synthetic_trial(synthetic) -> None:
    root, poses = synthetic
    tr = load_trial(root, 7)
    assert tr.n_windows == 5
    np.testing.assert_allclose(tr.poses_w[1], np.c_[poses[2][:, :2], wrap_angle(poses[2][:, 2])])
    np.testing.assert_allclose(tr.truth(1, 2), between(poses[1], poses[2]), atol=1e-9)
    np.testing.assert_allclose(tr.heights_m[:, 0], [1.75, 0.5, 0.5])
    err = tr.range_m[(2, 3)] - tr.true_range_m[(2, 3)]
    np.testing.assert_allclose(err, 0.1, atol=1e-9)
    local, peer, ranges = tr.directed_ranges(2, 3)
    assert local[7] == node_id(2, 2) and peer[7] == node_id(3, 2)
    assert ranges[0, 7] == tr.range_m[(2, 3)][0, 1, 1]


def test_bad_value_names_file_line_column(synthetic) -> None:
    root, _ = synthetic
    path = trial_file(root, 7, 2, 1)
    lines = path.read_text().splitlines()
    fields = lines[3].split(",")
    fields[1] = "oops"
    lines[3] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(MurpFormatError, match=r"07_base-2_targ-1.*:4: column 'A_x'"):
        load_trial(root, 7)


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        (1, "inf", r"07_base-2_targ-1.*:4: column 'A_x': inf is not finite"),
        (1, "", r"07_base-2_targ-1.*:4: column 'A_x': nan is not finite"),
        (0, "nan", r"07_base-2_targ-1.*:4: column 't': nan is not finite"),
    ],
)
def test_a_pose_or_time_that_is_not_finite_is_a_located_error(synthetic, column, value, message):
    # (a NaN time had been blamed on another file; an inf pose ended in a traceback after a
    # short recording was written)
    root, _ = synthetic
    path = trial_file(root, 7, 2, 1)
    lines = path.read_text().splitlines()
    fields = lines[3].split(",")
    fields[column] = value
    lines[3] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(MurpFormatError, match=message):
        load_trial(root, 7)


def test_a_failed_conversion_leaves_the_previous_outputs_as_they_were(
    synthetic, tmp_path, monkeypatch
):
    from runtime.commands.dataset import convert_murp_trial
    from runtime.datasets import murp

    root, _ = synthetic
    out = tmp_path / "out"
    _, rec, fleet = convert_murp_trial(root, 7, out)
    before = rec.read_bytes(), fleet.read_bytes()

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(murp, "node_frames", full_disk)  # fails once the recording is begun
    assert "No space left on device" in convert_murp_trial(root, 7, out)
    assert (rec.read_bytes(), fleet.read_bytes()) == before
    assert sorted(p.name for p in out.iterdir()) == ["fleet.yaml", "recording.mcap"]  # no .part


@pytest.mark.parametrize(
    ("column", "value", "message"),
    [
        (0, "-5", r"07_base-1_targ-2.*:2: column 't': -5.0 is negative"),
        (9, "1e7", r"07_base-2_targ-1.*:4: column '1_1': 10000000.0 m is beyond"),
    ],
)
def test_a_time_or_range_a_recording_cannot_hold_is_a_located_error(
    synthetic, column, value, message
):
    # A negative time or a range past int24 millimetres had ended `dataset murp` in a
    # traceback from the recording writer or the frame encoder (found in review).
    root, _ = synthetic
    path = trial_file(root, 7, 1, 2) if column == 0 else trial_file(root, 7, 2, 1)
    lines = path.read_text().splitlines()
    row = 1 if column == 0 else 3
    fields = lines[row].split(",")
    fields[column] = value
    lines[row] = ",".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(MurpFormatError, match=message):
        load_trial(root, 7)


def test_a_byte_that_is_not_utf8_is_a_located_error(synthetic) -> None:
    root, _ = synthetic
    path = trial_file(root, 7, 2, 1)
    raw = bytearray(path.read_bytes())
    raw[500] = 0xFF
    path.write_bytes(bytes(raw))
    line = raw.count(b"\n", 0, 500) + 1
    with pytest.raises(MurpFormatError, match=rf"07_base-2_targ-1.*:{line}: byte 500: not UTF-8"):
        load_trial(root, 7)


def test_missing_file_and_column(synthetic) -> None:
    root, _ = synthetic
    with pytest.raises(MurpFormatError, match="missing MURP file"):
        load_trial(root, 8)
    path = trial_file(root, 7, 3, 1)
    text = path.read_text().replace("A_yaw", "A_heading", 1)
    path.write_text(text)
    with pytest.raises(MurpFormatError, match="missing column 'A_yaw'"):
        load_trial(root, 7)


def test_odometry_draw_order_by_hand() -> None:
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.3], [1.5, 1.5, -0.2], [1.5, 1.5, -0.2]])
    odo = synthesize_odometry(poses, trial=4, agent=2)
    rng = np.random.default_rng(4002)
    s = rng.standard_normal()
    e = rng.standard_normal((3, 2))
    f = rng.standard_normal(3)
    # increment 2 by hand: T_1^-1 T_2 in the body frame of epoch 1
    c, sn = np.cos(0.3), np.sin(0.3)
    dx, dy = c * 0.5 + sn * 1.0, -sn * 0.5 + c * 1.0
    dth = -0.5
    sig_t = 0.02 + 0.05 * np.hypot(dx, dy)
    sig_th = 0.005 + 0.05 * 0.5
    lam = 1 + 0.02 * s
    expected = [lam * dx + sig_t * e[1, 0], lam * dy + sig_t * e[1, 1], dth + sig_th * f[1]]
    np.testing.assert_allclose(odo[1], expected, atol=1e-12)
    # a standing robot still gets the base noise
    np.testing.assert_allclose(odo[2, :2], 0.02 * e[2], atol=1e-12)
    np.testing.assert_allclose(odo[2, 2], 0.005 * f[2], atol=1e-12)
    # same seed, same draws; another agent, other draws
    np.testing.assert_array_equal(odo, synthesize_odometry(poses, trial=4, agent=2))
    assert not np.allclose(odo, synthesize_odometry(poses, trial=4, agent=3))


def test_true_increments_integrate_back() -> None:
    poses = np.array([[0.0, 0.0, 3.0], [1.0, 0.5, -3.0], [1.5, 1.5, 0.2]])
    u = true_increments(poses)
    assert abs(u[0, 2] - wrap_angle(-6.0 + 2 * np.pi)) < 1e-12
    np.testing.assert_allclose(compose(poses[1], u[1]), poses[2], atol=1e-12)


@needs_murp
def test_real_trial_01_truth_matches_true_ranges() -> None:
    tr = load_trial(MURP_DIR, 1)
    assert tr.n_windows == 74
    lay = np.c_[README_LAYOUT_XY_M, np.zeros(6)]
    i, j = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
    for a, b in ((1, 2), (1, 3), (2, 3)):
        truth = tr.truth(a, b)
        for k in (0, 40):
            na, nb = lay.copy(), lay.copy()
            na[:, 2], nb[:, 2] = tr.heights_m[a - 1, k], tr.heights_m[b - 1, k]
            pred = node_ranges(truth[k], na, nb, i.ravel(), j.ravel())
            assert np.max(np.abs(pred - tr.true_range_m[(a, b)][k].ravel())) < 0.005
    # base/target files are near transposes of each other
    d = tr.range_m[(1, 2)] - tr.range_m[(2, 1)].transpose(0, 2, 1)
    assert np.nanmean(np.abs(d)) < 0.01


def test_dataset_murp_cli_writes_recording_and_fleet(synthetic, tmp_path: Path) -> None:
    import subprocess
    import sys

    from drivers.recording import RecordingReader, decode_recording
    from drivers.records import RangeSample
    from runtime.config import load_fleet_config

    root, poses = synthetic
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime.cli",
            "dataset",
            "murp",
            str(root),
            "--trial",
            "7",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    fleet = load_fleet_config(out / "fleet.yaml")
    assert sorted(fleet.robots) == ["1", "2", "3"]
    ids, pos = fleet.node_positions("2")
    assert ids == tuple(range(6, 12))
    np.testing.assert_allclose(pos[:, :2], README_LAYOUT_XY_M)
    np.testing.assert_allclose(pos[:, 2], 0.5)
    assert fleet.robot_of_node(17) == "3"

    tr = load_trial(root, 7)
    reader = RecordingReader(out / "recording.mcap")
    ranges: dict[tuple[int, int, int], float] = {}
    odo: dict[str, list] = {"1": [], "2": [], "3": []}
    from drivers.base import make_decoder

    decoders = {n: make_decoder(i.driver, i.options) for n, i in reader.devices.items()}
    for dev, t_ns, item in decode_recording(reader):
        for m in decoders[dev].measurements(item, t_ns):
            if isinstance(m, RangeSample):
                ranges[(t_ns, m.local_node_id, m.peer_node_id)] = m.range_m
            else:
                odo[reader.devices[dev].robot].append(m)
    # one NodeFrame2 per node per window, 12 peers each, ranges to the millimetre
    assert len(ranges) == 5 * 18 * 12
    assert ranges[(2_000_000_000, 7, 13)] == pytest.approx(tr.range_m[(2, 3)][2, 1, 1], abs=6e-4)
    assert ranges[(0, 13, 0)] == pytest.approx(tr.range_m[(3, 1)][0, 1, 0], abs=6e-4)
    # odometry increments are the README model's (to the sentence's 1e-6 precision)
    inc = np.array([[s.dx_m, s.dy_m, s.dtheta_rad] for s in odo["2"][1:]])
    np.testing.assert_allclose(inc, synthesize_odometry(tr.poses_w[1], 7, 2), atol=1e-5)
    truth = list(reader.json_messages("/truth/3"))
    assert len(truth) == 5 and truth[4][1] == 4_000_000_000
    assert truth[4][2]["x"] == pytest.approx(poses[3][4, 0])


@needs_murp
def test_real_trial_13_data_gap_pf_redrawn_and_flagged(tmp_path: Path) -> None:
    # 42 s of every device's bytes lost (as a corrupt recording chunk loses them): robots 2
    # and 3 drive on meanwhile; after the gap the window follows the ranges again, and the PF,
    # whose particles stayed behind, is redrawn around the window's estimate and flagged.
    from drivers.recording import RecordingReader
    from runtime.config import parse_fleet_config
    from runtime.datasets.murp import write_trial_recording
    from runtime.experiments.tables import decode_epochs, run_pipeline
    from runtime.session import pipeline_options

    write_trial_recording(load_trial(MURP_DIR, 13), tmp_path)
    reader = RecordingReader(tmp_path / "recording.mcap")
    config = parse_fleet_config(reader.config_yaml, "murp13")
    chunks = list(reader.chunks())
    start = min(t for _d, t, _b in chunks)
    kept = [c for c in chunks if not 85e9 <= c[1] - start < 127e9]
    robots, epochs = decode_epochs(config, kept)
    est = run_pipeline(robots, epochs, pipeline_options(config), 0)
    flagged = [e for e in est if "reinitialized" in e.quality]
    # the PF redrawn; the window's chains restarted too (the batcher breaks every odometry
    # chain across the skipped stretch), each flagged once, at its first epoch after the gap
    assert {e.stage for e in flagged} == {"pf", "window"}
    after = [(e.t_ns - start) * 1e-9 for e in flagged if e.stage == "pf"]
    assert 127 <= min(after) <= 132
    rejoined = [(e.t_ns - start) * 1e-9 for e in flagged if e.stage == "window"]
    assert min(rejoined) >= 127 and max(rejoined) <= 132
    window = {(e.t_ns, e.robot_i, e.robot_j): e for e in est if e.stage == "window"}
    gaps = [
        np.hypot(e.x_m - w.x_m, e.y_m - w.y_m)
        for e in est
        if e.stage == "pf" and e.t_ns - start > 135e9
        for w in [window[(e.t_ns, e.robot_i, e.robot_j)]]
    ]
    assert np.median(gaps) < 0.1  # the PF follows the window again
