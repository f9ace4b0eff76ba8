"""Calibration YAML: round trip, located errors, id checks against the fleet config."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from calibration.files import (
    Calibration,
    CalibrationError,
    NodeCalibration,
    apply_calibration,
    combined_bias_model,
    load_calibration,
    parse_calibration,
    resolve_calibrations,
    save_calibration,
    stamp,
)
from runtime.config import parse_fleet_config

FLEET = """
robots:
  - id: r1
    body_height_m: 0.3
    calibration: cal/r1.yaml
    nodes:
      - {id: 1}
      - {id: 7}
  - id: r2
    body_height_m: 0.3
    nodes:
      - {id: 3, offset_m: [0.1, 0.0, 0.0]}
"""


def _cal(ids=(1, 7), robot="r1") -> Calibration:
    nodes = tuple(
        NodeCalibration(n, (0.1 * n, -0.2, 0.05), (0.002, 0.003, math.nan), 0.01 * n, 0.001, 50)
        for n in ids
    )
    return stamp(
        Calibration(robot, nodes, "static-session", 0.031, 0.02, 100, "cal.mcap", "ab" * 32)
    )


def test_round_trip(tmp_path: Path) -> None:
    cal = _cal()
    path = tmp_path / "r1.yaml"
    save_calibration(cal, path)
    text = path.read_text()
    assert "offset_in_body_frame_m" in text and "schema: relpose.calibration/v1" in text
    back = load_calibration(path)
    assert back.robot_id == "r1" and back.node_ids == (1, 7)
    assert back.nodes[1].offset_in_body_frame_m == pytest.approx((0.7, -0.2, 0.05))
    assert math.isnan(back.nodes[0].offset_std_m[2])
    assert back.source_sha256 == "ab" * 32 and back.tool_version
    assert back.created_utc.endswith("Z")
    assert combined_bias_model([back]).constant_bias([1], [7]) == pytest.approx([0.08])


def test_errors_name_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    good = _cal().to_yaml()
    path.write_text(good.replace("relpose.calibration/v1", "relpose.calibration/v0"))
    with pytest.raises(CalibrationError, match=r"bad\.yaml: schema"):
        load_calibration(path)
    path.write_text(good.replace("range_bias_m: 0.07", "range_bias_m: seven", 1))
    with pytest.raises(CalibrationError, match=r"bad.yaml: nodes\[1\].range_bias_m"):
        load_calibration(path)
    with pytest.raises(CalibrationError, match="duplicate node id 1"):
        parse_calibration(good.replace("id: 7", "id: 1"), "x.yaml")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")


def test_apply_fills_offsets_and_refuses_mismatch(tmp_path: Path) -> None:
    fleet = parse_fleet_config(FLEET, str(tmp_path / "fleet.yaml"))
    robot = fleet.robots["r1"]
    assert robot.calibration == tmp_path / "cal" / "r1.yaml"
    done = apply_calibration(robot, _cal())
    assert done.nodes[0].offset_m == pytest.approx((0.1, -0.2, 0.05))
    with pytest.raises(CalibrationError, match=r"missing \[7\], unexpected \[8\]"):
        apply_calibration(robot, _cal(ids=(1, 8)))
    with pytest.raises(CalibrationError, match="calibration is for robot 'r2'"):
        apply_calibration(robot, _cal(robot="r2"))


def test_resolve_calibrations_from_fleet_reference(tmp_path: Path) -> None:
    (tmp_path / "cal").mkdir()
    fleet = parse_fleet_config(FLEET, str(tmp_path / "fleet.yaml"))
    with pytest.raises(CalibrationError, match="cannot read"):
        resolve_calibrations(fleet)
    save_calibration(_cal(), tmp_path / "cal" / "r1.yaml")
    done, cals = resolve_calibrations(fleet)
    ids, pos = done.node_positions("r1")
    assert ids == (1, 7) and pos[1, 0] == pytest.approx(0.7) and pos[1, 2] == pytest.approx(0.35)
    assert set(cals) == {"r1"}
    save_calibration(_cal(ids=(1, 2)), tmp_path / "cal" / "r1.yaml")
    with pytest.raises(CalibrationError, match=r"r1\.yaml: robot 'r1': calibration node ids"):
        resolve_calibrations(fleet)
