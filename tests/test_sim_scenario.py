"""Scenario files: bad input stops with an error naming the file, line and key."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.config import ConfigError
from sim.paths import make_trajectories
from sim.scenario import load_scenario, parse_scenario
from sim.session import simulate

BASE = """\
name: t
duration_s: 30
area_m: {x: [0, 10], y: [0, 8]}
robots:
  - id: a
    body_height_m: 0.3
    nodes:
      - {id: 0, offset_m: [0.2, 0.2, 0.0]}
      - {id: 1, offset_m: [-0.2, 0.2, 0.0]}
  - id: b
    body_height_m: 0.3
    nodes:
      - {id: 2, offset_m: [0.2, 0.0, 0.0]}
paths:
  a:
    kind: waypoints
    start: [1, 1, 0]
    waypoints: [[5, 1], [5, 5]]
    max_speed_mps: 0.2
  b: {kind: static, start: [3, 3, 0]}
uwb:
  preset: paper
  rate_hz: 50
odometry:
  format: odometry
"""


def _err(old: str, new: str) -> ConfigError:
    assert old in BASE
    with pytest.raises(ConfigError) as info:
        parse_scenario(BASE.replace(old, new, 1), "scn.yaml")
    return info.value


def test_base_scenario_is_valid() -> None:
    sc = parse_scenario(BASE, "scn.yaml")
    assert sc.uwb.common_offset_m == 0.2 and sc.uwb.multipath_sigma_m == 0.09
    assert sc.paths["a"].waypoints == ((5.0, 1.0), (5.0, 5.0))
    assert sc.robots["b"].nodes[0].id == 2


@pytest.mark.parametrize(
    ("old", "new", "line", "key", "words"),
    [
        ("name: t\n", "name: t\nwind: 3\n", 2, "wind", "unknown key"),
        ("  rate_hz: 50", "  rate_hz: 50\n  colour: red", 24, "uwb.colour", "unknown key"),
        ("    max_speed_mps: 0.2", "    max_speed_mps: -0.2", 19, "paths.a.max_speed_mps", "> 0"),
        ("[[5, 1], [5, 5]]", "[[5, 1], [12, 5]]", 18, "paths.a.waypoints[1]", "outside the area"),
        ("start: [3, 3, 0]", "start: [3, 30, 0]", 20, "paths.b.start", "outside the area"),
        ("{id: 2, offset_m", "{id: 1, offset_m", 13, "robots[1].nodes[0].id", "duplicate node id"),
        ("  b: {kind: static", "  c: {kind: static", 20, "paths.c", "unknown robot"),
        ("  rate_hz: 50", "  rate_hz: 0", 23, "uwb.rate_hz", "> 0"),
        ("preset: paper", "preset: perfect", 22, "uwb.preset", "one of"),
        ("format: odometry", "format: gps", 25, "odometry.format", "one of"),
        ("kind: waypoints", "kind: teleport", 16, "paths.a.kind", "one of"),
        ("area_m: {x: [0, 10]", "area_m: {x: [10, 0]", 3, "area_m.x", "min < max"),
        ("duration_s: 30", "duration_s: -5", 2, "duration_s", "> 0"),
        ("  b: {kind: static, start: [3, 3, 0]}\n", "", 15, "paths.b", "no path"),
    ],
)
def test_bad_scenarios_name_line_and_key(
    old: str, new: str, line: int, key: str, words: str
) -> None:
    err = _err(old, new)
    assert (err.file, err.line, err.key) == ("scn.yaml", line, key), str(err)
    assert words in err.message


def test_path_leaving_the_area_is_reported_at_the_path() -> None:
    # waypoints inside, but the start heading sends the robot out before it can turn
    text = BASE.replace("start: [1, 1, 0]", "start: [9.9, 4, 0]").replace(
        "[[5, 1], [5, 5]]", "[[9.95, 4.5], [5, 5]]"
    )
    sc = parse_scenario(text, "scn.yaml")
    with pytest.raises(ConfigError) as info:
        make_trajectories(sc, {r: np.random.default_rng(0) for r in sc.robots})
    assert (info.value.line, info.value.key) == (16, "paths.a")
    assert "leaves the area" in info.value.message


def test_unknown_preset_lists_the_presets() -> None:
    with pytest.raises(ConfigError, match=r"paper_tc1_0\.5"):
        load_scenario("no_such_preset")


@pytest.mark.parametrize(
    ("old", "new", "line", "key", "words"),
    [
        # 3 nodes hearing 2 peers: NodeFrame3 of 36 bytes, 921600 baud carry 2560 of them a second
        ("  rate_hz: 50", "  rate_hz: 3000", 23, "uwb.rate_hz", "at most 2560 Hz"),
        # ODOMETRY is about 240 bytes: a 115200 baud port carries some 47 a second
        (
            "  format: odometry",
            "  format: odometry\n  rate_hz: 60",
            26,
            "odometry.rate_hz",
            "47 Hz",
        ),
    ],
)
def test_a_stream_the_serial_port_cannot_carry_is_an_error_at_its_rate(
    old: str, new: str, line: int, key: str, words: str
) -> None:
    sc = parse_scenario(BASE.replace(old, new, 1), "scn.yaml").with_duration(2.0)
    with pytest.raises(ConfigError) as info:
        simulate(sc, seed=0)
    assert (info.value.file, info.value.line, info.value.key) == ("scn.yaml", line, key)
    assert "baud" in info.value.message and words in info.value.message


def test_a_rate_not_given_is_located_at_its_section() -> None:
    sc = parse_scenario(BASE, "scn.yaml")
    assert sc.line_of("uwb.rate_hz") == 23  # given
    assert sc.line_of("odometry.rate_hz") == 25  # the section's first key
    assert parse_scenario(BASE.replace("odometry:\n  format: odometry\n", "")).lines == {
        "uwb.rate_hz": 23
    }


def test_streams_the_ports_carry_simulate() -> None:
    # just below each limit (NodeFrame3 2560 Hz; ODOMETRY 40 Hz, LOCAL_POSITION_NED 100 Hz)
    for old, new in (
        ("  rate_hz: 50", "  rate_hz: 2500"),
        ("  format: odometry", "  format: odometry\n  rate_hz: 40"),
        ("  format: odometry", "  format: local_position_ned\n  rate_hz: 100"),
    ):
        sc = parse_scenario(BASE.replace(old, new, 1), "scn.yaml").with_duration(1.0)
        assert simulate(sc, seed=0).devices
