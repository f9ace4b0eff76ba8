"""``relpose calibrate murp`` and ``relpose dataset murp --calibration``: real subprocesses on a
synthetic MURP trial whose every range reads 0.1 m long."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from calibration.files import load_calibration
from tests.cli import relpose
from tests.test_murp import synthetic  # noqa: F401  (fixture)


def ranging_error(recording: Path, config: Path | None, tmp: Path) -> dict:
    """Mean errors of the ranging stage over all pairs (replay, then eval --json)."""
    est = tmp / f"est-{'embedded' if config is None else config.parent.name}.csv"
    args = ["replay", str(recording), "--out", str(est), "--all-stages", "--no-progress"]
    proc = relpose(*args, *(["--config", str(config)] if config is not None else []))
    assert proc.returncode == 0, proc.stderr
    proc = relpose("eval", str(est), "--truth", str(recording), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)
    (row,) = [r for r in rows if r["stage"] == "ranging" and r["robot_i"] == "all"]
    return row


def test_calibrate_then_convert_with_the_calibration(synthetic, tmp_path: Path) -> None:  # noqa: F811
    root, _ = synthetic
    cal = tmp_path / "cal"
    proc = relpose(
        "calibrate", "murp", str(root), "--trials", "7", "--pair", "none", "--out", str(cal)
    )
    assert proc.returncode == 0, proc.stderr
    converted = cal / "trials" / "07" / "recording.mcap"
    assert converted.is_file()
    for rid in "123":
        c = load_calibration(cal / f"{rid}.yaml")
        assert c.robot_id == rid and c.source_recording == str(converted)
    proc = relpose(
        "calibrate", "check", str(converted), "--json",
        "--calibration", *(str(cal / f"{r}.yaml") for r in "123"),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    check = json.loads(proc.stdout)
    assert check["before"]["rmse_m"] == pytest.approx(0.1, abs=0.002)
    assert check["after"]["rmse_m"] < 0.005

    plain, calibrated = tmp_path / "plain", tmp_path / "calibrated"
    proc = relpose("dataset", "murp", str(root), "--trial", "7", "--out", str(plain))
    assert proc.returncode == 0, proc.stderr
    proc = relpose(
        "dataset", "murp", str(root), "--trial", "7", "--out", str(calibrated),
        "--calibration", str(cal),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    fleet = (calibrated / "fleet.yaml").read_text()
    for rid in "123":
        assert f"calibration: calibration/{rid}.yaml" in fleet
        copied = calibrated / "calibration" / f"{rid}.yaml"
        assert copied.read_bytes() == (cal / f"{rid}.yaml").read_bytes()
    assert "calibration:" not in (plain / "fleet.yaml").read_text()

    before = ranging_error(plain / "recording.mcap", plain / "fleet.yaml", tmp_path)
    after = ranging_error(calibrated / "recording.mcap", calibrated / "fleet.yaml", tmp_path)
    assert before["trans_mean_m"] > 0.05
    assert after["trans_mean_m"] < 0.1 * before["trans_mean_m"], (before, after)
    # the recording's embedded config carries the same relative references
    embedded = ranging_error(calibrated / "recording.mcap", None, tmp_path)
    assert embedded["trans_mean_m"] == pytest.approx(after["trans_mean_m"], abs=1e-9)


def test_convert_with_a_bad_calibration_folder(synthetic, tmp_path: Path) -> None:  # noqa: F811
    root, _ = synthetic
    missing = tmp_path / "nothing"
    proc = relpose(
        "dataset", "murp", str(root), "--trial", "7", "--out", str(tmp_path / "a"),
        "--calibration", str(missing),
    )  # fmt: skip
    assert proc.returncode == 2
    assert str(missing / "1.yaml") in proc.stderr and "cannot read" in proc.stderr
    assert not (tmp_path / "a").exists()  # refused before the folder is made
    # robot 1's file copied over robot 2's: robot id and node ids do not match
    cal = tmp_path / "cal"
    proc = relpose(
        "calibrate", "murp", str(root), "--trials", "7", "--pair", "none", "--out", str(cal)
    )
    assert proc.returncode == 0, proc.stderr
    (cal / "2.yaml").write_bytes((cal / "1.yaml").read_bytes())
    proc = relpose(
        "dataset", "murp", str(root), "--trial", "7", "--out", str(tmp_path / "b"),
        "--calibration", str(cal),
    )  # fmt: skip
    assert proc.returncode == 2
    assert str(cal / "2.yaml") in proc.stderr, proc.stderr
    assert not (tmp_path / "b").exists()  # robot 1's good file was not copied first
    line = next(
        k for k, text in enumerate((cal / "2.yaml").read_text().splitlines(), 1)
        if text.startswith("robot_id:")
    )  # fmt: skip
    assert f"{cal / '2.yaml'}:{line}: robot_id: calibration is for robot '1'" in proc.stderr


def test_calibrate_murp_bad_trials(synthetic, tmp_path: Path) -> None:  # noqa: F811
    root, _ = synthetic
    proc = relpose("calibrate", "murp", str(root), "--trials", "7,x", "--out", str(tmp_path / "c"))
    assert proc.returncode == 2 and "--trials '7,x'" in proc.stderr
    proc = relpose("calibrate", "murp", str(root), "--trials", "7,8", "--out", str(tmp_path / "c"))
    assert proc.returncode == 2 and "08" in proc.stderr, proc.stderr


def test_replay_replaces_an_existing_output(synthetic, tmp_path: Path) -> None:  # noqa: F811
    root, _ = synthetic
    proc = relpose("dataset", "murp", str(root), "--trial", "7", "--out", str(tmp_path / "t"))
    assert proc.returncode == 0, proc.stderr
    est = tmp_path / "est.csv"
    est.write_text("stale,rows\n1,2\n")
    runs = []
    for _ in range(2):
        proc = relpose("replay", str(tmp_path / "t" / "recording.mcap"), "--out", str(est),
                       "--no-progress")  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        runs.append(est.read_text())
    assert runs[0] == runs[1] and runs[0].startswith("t,robot_i,robot_j,x,y,theta")
