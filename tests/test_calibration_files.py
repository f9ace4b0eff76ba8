"""Calibration YAML: round trip, located errors, id checks against the fleet config."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from calibration.affine import PairAffine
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
    write_text_atomic,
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


@pytest.mark.parametrize("rid", ["1e3", "3e-1", "1.0e1"])
def test_round_trip_of_a_robot_id_that_reads_as_a_number(rid: str) -> None:
    """A robot id such as '1e3' was written unquoted and read back as the float 1000.0 (the
    reader takes YAML 1.2 floats, the writer did not know them): neither the calibration file
    nor the fleet config that calibrate record embeds could be read again."""
    cal = dataclasses.replace(
        _cal(robot=rid), pair_affine=(PairAffine(rid, "r2", 0.01, 0.02, n_samples=5),)
    )
    back = parse_calibration(cal.to_yaml())
    assert back.robot_id == rid and back.pair_affine[0].robot_local == rid
    fleet = parse_fleet_config(
        f"""
robots:
  - {{id: '{rid}', body_height_m: 0.3, nodes: [{{id: 0, offset_m: [0, 0, 0]}}]}}
devices:
  - {{name: uwb0, driver: linktrack, url: /dev/relpose-test-absent, robot: '{rid}'}}
""",
        "fleet.yaml",
    )
    again = parse_fleet_config(fleet.to_yaml(), "again.yaml")
    assert list(again.robots) == [rid] and again.devices[0].robot == rid


def test_errors_name_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    good = _cal().to_yaml()
    path.write_text(good.replace("relpose.calibration/v1", "relpose.calibration/v0"))
    with pytest.raises(CalibrationError, match=r"bad\.yaml:1: schema"):
        load_calibration(path)
    path.write_text(good.replace("range_bias_m: 0.07", "range_bias_m: seven", 1))
    with pytest.raises(CalibrationError, match=r"bad.yaml:\d+: nodes\[1\].range_bias_m"):
        load_calibration(path)
    with pytest.raises(CalibrationError, match="duplicate node id 1"):
        parse_calibration(good.replace("id: 7", "id: 1"), "x.yaml")
    with pytest.raises(CalibrationError, match="cannot read"):
        load_calibration(tmp_path / "missing.yaml")


def _line_of(text: str, needle: str) -> int:
    return next(k for k, s in enumerate(text.splitlines(), 1) if needle in s)


@pytest.mark.parametrize(
    ("old", "new", "key", "match"),
    [
        (
            "source:\n  recording: cal.mcap\n  sha256: " + "ab" * 32 + "\n",
            "source: x\n",
            "source",
            "expected a mapping",
        ),
        (
            "residuals:\n  range_rmse_m: 0.031\n  range_median_abs_m: 0.02\n  n_samples: 100\n",
            "residuals: 5\n",
            "residuals",
            "expected a mapping",
        ),
        ("  n_samples: 100", "  n_samples: many", "residuals.n_samples", "expected an integer"),
        ("n_samples: 50", "n_samples: many", "nodes[0].n_samples", "expected an integer"),
        ("range_bias_m: 0.01", "range_bias_m: .nan", "nodes[0].range_bias_m", "finite"),
        ("[0.1, -0.2", "[.inf, -0.2", "nodes[0].offset_in_body_frame_m[0]", "finite"),
        ("range_bias_std_m: 0.001", "range_bias_std_m: -1", "nodes[0].range_bias_std_m", ">= 0"),
        ("notes: ''", "bogus: 1", "bogus", "unknown key"),
        ("range_bias_m: 0.01", "range_bias: 0.01", "nodes[0].range_bias", "unknown key"),
        ("method: static-session", "method: [a]", "method", "expected a scalar"),
        ("method: static-session", "method: 5", "method", "expected a string"),
        ("version:", "colour: red\n  version:", "tool.colour", "unknown key"),
        ("id: 1", "id: one", "nodes[0].id", "expected an integer"),
    ],
)
def test_bad_values_give_located_errors(old: str, new: str, key: str, match: str) -> None:
    text = _cal().to_yaml()
    assert old in text, old
    bad = text.replace(old, new, 1)
    line = _line_of(bad, new.split("\n")[0].strip())
    with pytest.raises(CalibrationError) as info:
        parse_calibration(bad, "cal/r1.yaml")
    msg = str(info.value)
    assert msg.startswith(f"cal/r1.yaml:{line}: {key}: "), msg
    assert match in msg, msg


def test_undecodable_or_empty_file_is_a_clean_error(tmp_path: Path) -> None:
    path = tmp_path / "r1.yaml"
    path.write_bytes(b"schema: relpose.calibration/v1\nnotes: caf\xe9\n")
    with pytest.raises(CalibrationError, match=r"r1\.yaml:2: <file>: not UTF-8 text at byte 41"):
        load_calibration(path)
    path.write_text("# nothing here\n")
    with pytest.raises(CalibrationError, match=r"r1\.yaml:1: <file>: empty calibration file"):
        load_calibration(path)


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
    fleet_path = tmp_path / "fleet.yaml"
    fleet_path.write_text(FLEET)
    fleet = parse_fleet_config(FLEET, str(fleet_path))
    where = f"{fleet_path}:5: robots[0].calibration (robot 'r1'): "
    with pytest.raises(CalibrationError) as info:
        resolve_calibrations(fleet)
    assert str(info.value).startswith(where + f"{tmp_path / 'cal' / 'r1.yaml'}: cannot read")
    save_calibration(_cal(), tmp_path / "cal" / "r1.yaml")
    done, cals = resolve_calibrations(fleet)
    ids, pos = done.node_positions("r1")
    assert ids == (1, 7) and pos[1, 0] == pytest.approx(0.7) and pos[1, 2] == pytest.approx(0.35)
    assert set(cals) == {"r1"}
    save_calibration(_cal(ids=(1, 2)), tmp_path / "cal" / "r1.yaml")
    text = (tmp_path / "cal" / "r1.yaml").read_text()
    with pytest.raises(CalibrationError) as info:
        resolve_calibrations(fleet)
    line = _line_of(text, "nodes:")
    assert str(info.value).startswith(where + f"{tmp_path / 'cal' / 'r1.yaml'}:{line}: nodes: ")
    assert "calibration node ids [1, 2]" in str(info.value)
    save_calibration(_cal(robot="r9"), tmp_path / "cal" / "r1.yaml")
    with pytest.raises(CalibrationError, match=r"r1\.yaml:\d+: robot_id: is 'r9', expected 'r1'"):
        resolve_calibrations(fleet)


def test_reference_without_a_fleet_file_names_robot_and_key(tmp_path: Path) -> None:
    fleet = parse_fleet_config(FLEET, str(tmp_path / "gone" / "fleet.yaml"))
    with pytest.raises(CalibrationError) as info:
        resolve_calibrations(fleet)
    assert str(info.value).startswith(
        f"{tmp_path / 'gone' / 'fleet.yaml'}: robots[0].calibration (robot 'r1'): "
    )


def test_atomic_write_keeps_the_old_file_and_no_temporary_when_it_fails(tmp_path: Path) -> None:
    path = tmp_path / "r1.yaml"
    write_text_atomic(path, "old\n")
    with pytest.raises(UnicodeEncodeError):
        write_text_atomic(path, "new \udcff")  # cannot be written as UTF-8
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r1.yaml"]
    write_text_atomic(path, "new\n")
    assert path.read_text() == "new\n" and path.stat().st_mode & 0o777 == 0o644
