"""YAML features at the edge of the fleet config loader: merge keys, tags, aliases, ids.

Every bad document is a located :class:`ConfigError` (file, line, dotted key), never a PyYAML
or Python traceback; the standard merge key ``<<`` works like keys written in place.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from runtime.config import ConfigError, parse_fleet_config

REPO = Path(__file__).resolve().parents[1]

ROBOTS = """\
robots:
  - id: r1
    body_height_m: 0.3
    nodes: [{id: 0, offset_m: [0.1, 0, 0]}]
  - id: r2
    body_height_m: 0.3
    nodes: [{id: 1, offset_m: [0.1, 0, 0]}]
"""

# devices sharing common settings through an anchor and the merge key
MERGED_DEVICES = (
    ROBOTS
    + """\
devices:
  - &uwb
    name: uwb0
    driver: linktrack
    url: /dev/uwb0
    baudrate: 921600
    robot: r1
  - <<: *uwb
    name: uwb1
    url: /dev/uwb1
    robot: r2
"""
)


def _line_of(text: str, needle: str) -> int:
    assert text.count(needle) == 1, needle
    return text[: text.index(needle)].count("\n") + 1


def _error(tmp_path: Path, text: str) -> ConfigError:
    path = tmp_path / "fleet.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        parse_fleet_config(text, str(path))
    return info.value


def _assert_located(err: ConfigError, tmp_path: Path, line: int, key: str, words: str) -> None:
    path = tmp_path / "fleet.yaml"
    assert (err.file, err.line, err.key) == (str(path), line, key), str(err)
    assert str(err).startswith(f"{path}:{line}: {key}: "), str(err)
    assert words in err.message, str(err)


# --- 1. merge keys --------------------------------------------------------------------------


def test_merge_key_shares_device_settings_and_explicit_keys_override() -> None:
    cfg = parse_fleet_config(MERGED_DEVICES, "fleet.yaml")
    uwb0, uwb1 = cfg.devices
    assert (uwb0.name, uwb0.url, uwb0.robot) == ("uwb0", "/dev/uwb0", "r1")
    assert (uwb1.name, uwb1.driver, uwb1.url, uwb1.baudrate, uwb1.robot) == (
        "uwb1",
        "linktrack",
        "/dev/uwb1",
        921600,
        "r2",
    )


def test_merge_key_in_flow_style_and_before_or_after_explicit_keys() -> None:
    # the review's merge_devices.yaml, plus an explicit key written before the merge key
    text = ROBOTS + (
        "devices:\n"
        "  - &uwb {name: uwb0, driver: linktrack, url: /dev/uwb0, baudrate: 921600, robot: r1}\n"
        "  - {<<: *uwb, name: uwb1, url: /dev/uwb1, robot: r2}\n"
        "  - {name: uwb2, url: /dev/uwb2, <<: *uwb, baudrate: 115200, robot: r2}\n"
    )
    cfg = parse_fleet_config(text, "fleet.yaml")
    assert [(d.name, d.url, d.baudrate, d.robot) for d in cfg.devices] == [
        ("uwb0", "/dev/uwb0", 921600, "r1"),
        ("uwb1", "/dev/uwb1", 921600, "r2"),
        ("uwb2", "/dev/uwb2", 115200, "r2"),
    ]


def test_merge_of_a_list_earlier_mappings_win_and_free_sections_merge() -> None:
    text = ROBOTS + (
        "devices:\n"
        "  - {name: uwb0, url: /dev/uwb0, robot: r1,\n"
        "     <<: [{driver: linktrack, baudrate: 1}, {driver: mavlink, baudrate: 2, node_id: 0}]}\n"
        "estimator:\n"
        "  <<: {epoch_period_s: 0.1, window: 5}\n"
        "  window: 7\n"
    )
    cfg = parse_fleet_config(text, "fleet.yaml")
    dev = cfg.devices[0]
    assert (dev.driver, dev.baudrate, dev.node_id) == ("linktrack", 1, 0)
    assert cfg.estimator == {"epoch_period_s": 0.1, "window": 7}
    # merged keys are located like keys written in place (for the estimator's own checks)
    assert cfg.key_lines["estimator.epoch_period_s"] == _line_of(text, "{epoch_period_s")
    assert cfg.key_lines["estimator.window"] == _line_of(text, "window: 7")
    assert "estimator.<<" not in cfg.key_lines


def test_merged_unknown_key_is_rejected(tmp_path: Path) -> None:
    text = MERGED_DEVICES.replace("  - <<: *uwb\n", "  - <<: [*uwb, {id: 3}]\n")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, "{id: 3}"), "devices[1].id", "unknown key")
    assert f"'<<' on line {_line_of(text, '<<:')}" in err.message


def test_explicit_duplicate_next_to_a_merge_key_is_rejected(tmp_path: Path) -> None:
    text = MERGED_DEVICES.replace("    name: uwb1\n", "    name: uwb1\n    name: uwb9\n")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, "name: uwb9"), "devices[1].name", "duplicate")


def test_merged_value_is_type_checked(tmp_path: Path) -> None:
    text = MERGED_DEVICES.replace("  - <<: *uwb\n", "  - <<: [{baudrate: fast}, *uwb]\n")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, "fast"), "devices[1].baudrate", "integer")


def test_merged_url_clash_names_the_merging_entry(tmp_path: Path) -> None:
    text = MERGED_DEVICES.replace("    url: /dev/uwb1\n", "")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, "/dev/uwb0"), "devices[1].url", "already used")
    assert f"'<<' on line {_line_of(text, '<<:')}" in err.message


@pytest.mark.parametrize("value", ["3", "[1, 2]", "[{driver: linktrack}, x]"])
def test_merge_key_needs_mappings(tmp_path: Path, value: str) -> None:
    text = MERGED_DEVICES.replace("  - <<: *uwb\n", f"  - driver: linktrack\n    <<: {value}\n")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, "<<:"), "devices[1].<<", "mapping")


# --- 2./3. tags and scalars that do not construct -------------------------------------------


@pytest.mark.parametrize(
    ("old", "new", "key", "words"),
    [
        ("- id: r1", "- id: !!python/object:os.system x", "robots[0].id",
         "unsupported YAML tag '!!python/object:os.system'"),
        ("- id: r1", "- id: !robot r1", "robots[0].id", "unsupported YAML tag '!robot'"),
        ("body_height_m: 0.3", "body_height_m: !!float 0.3x", "robots[0].body_height_m",
         "'0.3x' is not a valid !!float"),
        ("nodes: [{id: 0,", "nodes: [{id: !!int zero,", "robots[0].nodes[0].id",
         "'zero' is not a valid !!int"),
        ("- id: r1", "- id: !!timestamp soon", "robots[0].id", "!!timestamp"),
        ("- id: r1", "- id: !!binary a", "robots[0].id", "not a valid !!binary (failed"),
        ("robots:", "local_robot: !!bool maybe\nrobots:", "local_robot", "!!bool"),
        ("robots:", "estimator: {window: !!python/name:os.system ''}\nrobots:",
         "estimator.window", "unsupported YAML tag '!!python/name:os.system'"),
        ("robots:", "outputs: !!python/object:x {jsonl: e.jsonl}\nrobots:", "outputs",
         "unsupported YAML tag '!!python/object:x'"),
        ("robots:", "robots: !!set", "robots", "unsupported YAML tag '!!set'"),
        ("nodes: [{id: 0, offset_m: [0.1, 0, 0]}]", "nodes: !!omap [{0: 1}]",
         "robots[0].nodes", "unsupported YAML tag '!!omap'"),
    ],
)  # fmt: skip
def test_bad_tag_or_scalar_is_located(
    tmp_path: Path, old: str, new: str, key: str, words: str
) -> None:
    assert old in ROBOTS, old
    text = ROBOTS.replace(old, new, 1)
    err = _error(tmp_path, text)
    needle = new.split("\n")[0]  # the line holding the tag
    _assert_located(err, tmp_path, _line_of(text, needle), key, words)


def test_standard_tags_still_work() -> None:
    text = ROBOTS.replace("body_height_m: 0.3\n    nodes: [{id: 0", "body_height_m: !!float 1\n"
                          "    nodes: [{id: !!int '0'", 1)  # fmt: skip
    cfg = parse_fleet_config(text.replace("- id: r2", "- id: !!str r2"), "fleet.yaml")
    assert cfg.robots["r1"].body_height_m == 1.0 and cfg.robots["r1"].nodes[0].id == 0
    assert "r2" in cfg.robots


# --- 4. recursive aliases -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("tail", "needle", "key"),
    [
        ("estimator: {a: &x [*x]}\n", "*x", "estimator.a[0]"),
        ("outputs:\n  udp: &u\n    host: x\n    port: *u\n", "*u", "outputs.udp.port"),
        ("recording: &m {<<: *m}\n", "*m", "recording.<<"),
        ("estimator:\n  ranging: &r\n    - 1\n    - {deep: [*r]}\n", "*r",
         "estimator.ranging[1].deep[0]"),
    ],
)  # fmt: skip
def test_recursive_alias_is_located(tmp_path: Path, tail: str, needle: str, key: str) -> None:
    text = ROBOTS + tail
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, needle), key, "recursive alias")


def test_shared_non_recursive_alias_is_fine() -> None:
    text = ROBOTS + "estimator: {stages: &s [ranging, window]}\noutputs: {stages: *s}\n"
    cfg = parse_fleet_config(text, "fleet.yaml")
    assert cfg.outputs["stages"] == ["ranging", "window"] == cfg.estimator["stages"]


@pytest.mark.parametrize("section", ["estimator", "outputs", "devices"])
def test_exponential_aliases_are_refused_not_expanded(tmp_path: Path, section: str) -> None:
    """Billion laughs: nine lines whose aliases expand to 10^9 values stop the loader with a
    located error instead of taking minutes and gigabytes."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]" for i in range(1, 9)]
    body, deeper = "\n    ".join(lines), "\n        ".join(lines)
    tail = {
        "estimator": f"estimator:\n  junk:\n    {body}\n",
        "outputs": f"outputs:\n  junk:\n    {body}\n",
        "devices": "devices:\n  - name: d\n    driver: linktrack\n    url: /dev/x\n"
        f"    robot: r1\n    options:\n      junk:\n        {deeper}\n",
    }[section]
    err = _error(tmp_path, ROBOTS + tail)
    assert "aliases expanding" in str(err) and str(tmp_path / "fleet.yaml") in str(err)
    assert err.key.startswith(section)


@pytest.mark.parametrize(
    ("tail", "needle", "key"),
    [
        ("estimator:\n  x: " + "[" * 400 + "]" * 400 + "\n", "x: [", "estimator.x" + "[0]" * 62),
        ("outputs: " + "{a: " * 400 + "1" + "}" * 400 + "\n", "outputs", "outputs" + ".a" * 62
         + ".<key>"),
    ],
)  # fmt: skip
def test_deep_nesting_is_refused_located_not_a_recursion_error(
    tmp_path: Path, tail: str, needle: str, key: str
) -> None:
    """400 nested lists or mappings: a located error, not Python's RecursionError."""
    text = ROBOTS + tail
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, needle), key, "more than 64 levels deep")


def test_deep_nesting_through_aliases_is_refused_at_the_alias(tmp_path: Path) -> None:
    """Each anchor 30 levels deep around an alias to the one before: 40 lines nest 1200 levels
    (a RecursionError when read), refused at the first alias that nests past 64."""
    lines = ["a0: &a0 " + "[" * 30 + "1" + "]" * 30]
    lines += [f"a{i}: &a{i} " + "[" * 30 + f"*a{i - 1}" + "]" * 30 for i in range(1, 40)]
    text = ROBOTS + "estimator:\n  " + "\n  ".join(lines) + "\n"
    err = _error(tmp_path, text)
    # a1's alias sits at level 32 (root, estimator, 30 lists) and a0 has 31 levels: 63
    key = "estimator.a2" + "[0]" * 30
    _assert_located(err, tmp_path, _line_of(text, "*a1]"), key, "alias *a1 nests more than 64")


def test_nesting_up_to_the_limit_is_read() -> None:
    # 64 levels: the root, estimator, 61 lists and the number
    text = ROBOTS + "estimator:\n  x: " + "[" * 61 + "1" + "]" * 61 + "\n"
    value = parse_fleet_config(text, "fleet.yaml").estimator["x"]
    for _ in range(61):
        (value,) = value
    assert value == 1


# --- 5. ids that become file names ----------------------------------------------------------


@pytest.mark.parametrize(
    "rid", ["team1/a", "../x", ".hidden", "..", "a b", "r\\1", "é", "x" * 65, "a\x00b"]
)
def test_unsafe_robot_id_is_rejected(tmp_path: Path, rid: str) -> None:
    quoted = '"' + rid.replace("\\", "\\\\").replace("\x00", "\\0") + '"'
    text = ROBOTS.replace("  - id: r2\n", f"  - id: {quoted}\n")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, quoted), "robots[1].id", "letters, digits")


@pytest.mark.parametrize("name", ["..", ".uwb0", "a/b", "x" * 65])
def test_unsafe_device_name_is_rejected(tmp_path: Path, name: str) -> None:
    text = MERGED_DEVICES.replace("name: uwb1", f"name: '{name}'")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, f"'{name}'"), "devices[1].name", "letters")


def test_safe_ids_pass() -> None:
    rid = "Robot_2-b.v1" + "x" * 52  # 64 characters
    text = ROBOTS.replace("  - id: r2\n", f"  - id: {rid}\n")
    name = rid[:58] + "-uwb.0"  # 64 characters
    text += f"devices:\n  - {{name: {name}, driver: linktrack, url: u, robot: {rid}}}\n"
    cfg = parse_fleet_config(text, "fleet.yaml")
    assert rid in cfg.robots and cfg.devices[0].name == name


# --- the CLI prints each of them located, without a traceback -------------------------------


def _cli(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "runtime.cli", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_config_check_cli_reports_each_case_located(tmp_path: Path) -> None:
    cases = [
        (ROBOTS.replace("- id: r1", "- id: !!python/object:os.system x"), "robots[0].id", 2),
        (ROBOTS.replace("0.3\n", "!!float 0.3x\n", 1), "robots[0].body_height_m", 3),
        (ROBOTS + "estimator: {a: &x [*x]}\n", "estimator.a[0]", 8),
        (ROBOTS.replace("- id: r2", "- id: team1/a"), "robots[1].id", 5),
        (MERGED_DEVICES.replace("name: uwb1", "name: uwb0"), "devices[1].name", 16),
    ]
    for k, (text, key, line) in enumerate(cases):
        path = tmp_path / f"case{k}.yaml"
        path.write_text(text)
        argvs = [["config", "check", str(path)]]
        if key.startswith("robots[1]"):  # `relpose run` crashed on it at its first estimate
            argvs.append(["run", "--config", str(path)])
        for argv in argvs:
            proc = _cli(*argv)
            assert proc.returncode == 2, (argv, proc.stdout, proc.stderr)
            assert "Traceback" not in proc.stderr, proc.stderr
            assert f"{path}:{line}: {key}: " in proc.stderr, proc.stderr


def test_config_check_cli_accepts_merged_devices(tmp_path: Path) -> None:
    path = tmp_path / "fleet.yaml"
    path.write_text(MERGED_DEVICES)
    proc = _cli("config", "check", str(path))
    assert proc.returncode == 0, proc.stderr
    assert "device uwb1: linktrack /dev/uwb1 @921600 on r2" in proc.stdout


@pytest.mark.parametrize("other", ["/dev//uwb0", "/dev/./uwb0", "/dev/x/../uwb0"])
def test_two_spellings_of_one_port_are_one_url(tmp_path: Path, other: str) -> None:
    text = MERGED_DEVICES.replace("    url: /dev/uwb1\n", f"    url: {other}\n")
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, other), "devices[1].url", "already used")


@pytest.mark.parametrize(
    ("value", "reads_as"), [("010", "8"), ("0b11", "3"), ("1:30", "90"), ("1_0", "10")]
)
def test_yaml_11_number_forms_are_refused_at_their_key(
    tmp_path: Path, value: str, reads_as: str
) -> None:
    text = ROBOTS.replace("body_height_m: 0.3", f"body_height_m: {value}", 1)
    assert text != ROBOTS
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, value), "robots[0].body_height_m", "YAML 1.1")
    assert f"reads as {reads_as}" in err.message


@pytest.mark.parametrize(("value", "number"), [("-.25", -0.25), ("3e-1", 0.3), ("1.0e1", 10.0)])
def test_yaml_12_float_forms_are_numbers(value: str, number: float) -> None:
    """Plain scalars that YAML 1.1 reads as strings ("expected a number, got '-.25'") and
    YAML 1.2 as floats."""
    text = ROBOTS.replace("offset_m: [0.1, 0, 0]", f"offset_m: [0.1, {value}, 0]", 1)
    cfg = parse_fleet_config(text + f"estimator: {{range_sigma_m: {value}}}\n", "fleet.yaml")
    assert cfg.robots["r1"].nodes[0].offset_m == (0.1, number, 0.0)
    assert cfg.estimator["range_sigma_m"] == number


@pytest.mark.parametrize("value", ["'3e-1'", '"-.25"', "!!str 1.0e1"])
def test_quoted_or_tagged_float_forms_stay_strings(tmp_path: Path, value: str) -> None:
    text = ROBOTS.replace("body_height_m: 0.3", f"body_height_m: {value}", 1)
    err = _error(tmp_path, text)
    _assert_located(err, tmp_path, _line_of(text, value), "robots[0].body_height_m", "a number")
