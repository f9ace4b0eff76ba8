"""Fleet configuration: validation errors name file, line and key; valid configs round-trip."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from runtime.config import ConfigError, load_fleet_config, parse_fleet_config

VALID = """\
local_robot: r1
robots:
  - id: r1
    body_height_m: 0.3
    nodes:
      - {id: 0, offset_m: [0.25, 0.25, 0.05]}
      - {id: 1, offset_m: [-0.25, 0.25, 0.0]}
  - id: r2
    body_height_m: 0.5
    calibration: cal/r2.yaml
    nodes:
      - {id: 7}
devices:
  - name: uwb0
    driver: linktrack
    url: /dev/uwb0
    baudrate: 921600
    robot: r1
    node_id: 0
  - name: odom1
    driver: mavlink
    url: "udpin:127.0.0.1:14550"
    robot: r1
    options: {message_set: odometry}
estimator:
  window: 30
outputs:
  jsonl: out.jsonl
"""


def test_valid_config_parses_and_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "fleet.yaml"
    path.write_text(VALID)
    cfg = load_fleet_config(path)
    assert list(cfg.robots) == ["r1", "r2"]
    assert cfg.robots["r2"].calibration == tmp_path / "cal" / "r2.yaml"
    assert cfg.estimator == {"epoch_period_s": 0.02, "window": 30}
    assert cfg.devices[1].options == {"message_set": "odometry"}
    assert cfg.robot_of_node(7) == "r2"
    ids, pos = cfg.node_positions("r1")
    assert ids == (0, 1)
    np.testing.assert_allclose(pos, [[0.25, 0.25, 0.35], [-0.25, 0.25, 0.3]])
    with pytest.raises(ValueError, match="calibration"):
        cfg.node_positions("r2")
    with pytest.raises(KeyError):
        cfg.robot_of_node(3)
    again = parse_fleet_config(cfg.to_yaml(), str(path))
    assert again == cfg


def _error(text: str) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        parse_fleet_config(text, "fleet.yaml")
    return info.value


def _replace(old: str, new: str) -> str:
    assert old in VALID
    return VALID.replace(old, new, 1)


@pytest.mark.parametrize(
    ("text", "line", "key", "words"),
    [
        (_replace("local_robot: r1\n", "local_robot: r1\ncolour: red\n"), 2, "colour", "unknown"),
        (
            _replace("    body_height_m: 0.3\n", "    body_height_m: 0.3\n    wheels: 4\n"),
            5,
            "robots[0].wheels",
            "unknown",
        ),
        (
            _replace("body_height_m: 0.3", "body_height_m: tall"),
            4,
            "robots[0].body_height_m",
            "number",
        ),
        (
            _replace("{id: 1, offset_m", "{id: 0, offset_m"),
            7,
            "robots[0].nodes[1].id",
            "duplicate node id 0",
        ),
        (
            _replace("      - {id: 7}", "      - {id: 9223372036854775808}"),
            12,
            "robots[1].nodes[0].id",
            "must be <= 255 (LinkTrack node ids are one byte)",
        ),
        (
            _replace("node_id: 0", "node_id: 256"),
            19,
            "devices[0].node_id",
            "must be <= 255",
        ),
        (
            _replace("      - {id: 7}", "      - {id: 1}"),
            12,
            "robots[1].nodes[0].id",
            "duplicate node id 1",
        ),
        (
            _replace("[-0.25, 0.25, 0.0]", "[-0.25, 0.25]"),
            7,
            "robots[0].nodes[1].offset_m",
            "3 numbers",
        ),
        (
            _replace("    robot: r1\n    node_id: 0\n", "    node_id: 0\n"),
            14,
            "devices[0].robot",
            "without a robot",
        ),
        (
            _replace("    robot: r1\n    options", "    robot: r9\n    options"),
            23,
            "devices[1].robot",
            "unknown robot 'r9'",
        ),
        (_replace("node_id: 0", "node_id: 7"), 19, "devices[0].node_id", "not a node of"),
        (_replace("driver: mavlink", "driver: ros"), 21, "devices[1].driver", "one of"),
        (_replace("baudrate: 921600", "baudrate: fast"), 17, "devices[0].baudrate", "integer"),
        (
            _replace("  window: 30", "  epoch_period_s: -1"),
            26,
            "estimator.epoch_period_s",
            "> 0",
        ),
        (_replace("  - id: r2", "  - id: r1"), 8, "robots[1].id", "duplicate robot id"),
        (
            _replace("    calibration: cal/r2.yaml\n", ""),
            11,
            "robots[1].nodes[0].offset_m",
            "missing",
        ),
        (_replace("local_robot: r1", "local_robot: r5"), 1, "local_robot", "unknown robot"),
    ],
)
def test_each_error_names_line_and_key(text: str, line: int, key: str, words: str) -> None:
    err = _error(text)
    assert (err.file, err.line, err.key) == ("fleet.yaml", line, key), str(err)
    assert words in err.message
    assert str(err).startswith(f"fleet.yaml:{line}: {key}: ")


def test_yaml_syntax_error_reports_its_line() -> None:
    err = _error(_replace("    nodes:\n      - {id: 0,", "    nodes:\n      - {id: 0,: ]"))
    assert err.line == 6
    assert "syntax" in err.message


def test_duplicate_yaml_key_is_rejected() -> None:
    err = _error(_replace("    body_height_m: 0.3\n", "    body_height_m: 0.3\n    id: r3\n"))
    assert (err.line, err.key) == (5, "robots[0].id")


def test_config_check_cli(tmp_path: Path) -> None:
    # config check also loads referenced calibration files (calibration/files.py): leave none
    good = tmp_path / "good.yaml"
    text = _replace("    calibration: cal/r2.yaml\n", "")
    good.write_text(text.replace("{id: 7}", "{id: 7, offset_m: [0, 0, 0]}"))
    bad = tmp_path / "bad.yaml"
    bad.write_text(_replace("driver: mavlink", "driver: ros"))
    run = [sys.executable, "-m", "runtime.cli", "config", "check"]
    ok = subprocess.run([*run, str(good)], capture_output=True, text=True, check=False)
    assert ok.returncode == 0, ok.stderr
    assert "robot r1 [local]" in ok.stdout and "device uwb0: linktrack /dev/uwb0" in ok.stdout
    ko = subprocess.run([*run, str(bad)], capture_output=True, text=True, check=False)
    assert ko.returncode == 2
    assert f"{bad}:21: devices[1].driver:" in ko.stderr


def test_bad_estimator_value_names_its_line(tmp_path: Path) -> None:
    from runtime.session import pipeline_options

    path = tmp_path / "fleet.yaml"
    path.write_text(
        _replace("  window: 30\n", "  window: 30\n  odometry_sigma_per_motion: [0.05]\n")
    )
    config = load_fleet_config(path)
    with pytest.raises(ConfigError, match=rf"{path}:27: estimator\.odometry_sigma_per_motion: 2"):
        pipeline_options(config)
