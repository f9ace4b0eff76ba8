"""Start-up validation: `relpose config check` runs every check `relpose run` makes.

Each bad value is a located ConfigError (file, the offending key's own line, the dotted key),
the same one from :func:`runtime.service.validate_config` (what `config check` calls) and from
constructing the :class:`runtime.service.Service` (what `relpose run` does), and the CLI
prints it without a traceback, exit status 2.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Literal

import pytest

from drivers.base import OptionError, make_decoder, type_error
from runtime.config import ConfigError, load_fleet_config
from runtime.estimator.estimates import PairEstimate
from runtime.outputs import UdpOutput
from runtime.service import Service, validate_config

REPO = Path(__file__).resolve().parents[1]

BASE = """\
robots:
  - id: r1
    body_height_m: 0.30
    nodes:
      - {id: 0, offset_m: [0.25, 0.25, 0.05]}
      - {id: 1, offset_m: [-0.25, 0.25, 0.05]}
  - id: r2
    body_height_m: 0.50
    nodes:
      - {id: 7, offset_m: [0.25, 0.25, 0.05]}
      - {id: 8, offset_m: [-0.25, 0.25, 0.05]}
devices:
  - name: r1-uwb0
    driver: linktrack
    url: loop://uwb0
    robot: r1
    node_id: 0
    options: {}
  - name: r1-odom
    driver: mavlink
    url: "udpin:127.0.0.1:14599"
    robot: r1
    options: {message_set: odometry}
  - name: r2-odom
    driver: serial-odometry
    url: loop://odom2
    robot: r2
    options: {source: pose}
estimator:
  epoch_period_s: 0.02
  range_sigma_m: 0.1
outputs: {stages: [window]}
recording: {flush_interval_s: 0.5}
"""

# (old text, new text, expected key, unique text on the line the error must name, words)
E = "range_sigma_m: 0.1"  # where estimator keys are added
CASES = [
    # decoder options, built as the session builds them
    ("options: {}", "options: {bogus: 1}", "devices[0].options.bogus", "bogus", "unknown option"),
    ("options: {}", "options: {kinds: node_frame2}", "devices[0].options.kinds", "kinds", "list"),
    ("options: {}", "options:\n      kinds: [bogus]", "devices[0].options.kinds", "kinds", "kind"),
    ("{source: pose}", "{max_gap_s: soon}", "devices[2].options.max_gap_s", "max_gap", "number"),
    ("{source: pose}", "{bogus: 1}", "devices[2].options.bogus", "bogus", "unknown option"),
    ("{source: pose}", "{source: ticks}", "devices[2].options.source", "ticks", "ticks_per_m"),
    ("{message_set: odometry}", "{message_set: odometri}", "devices[1].options.message_set",
     "odometri", "odometri"),
    # device entries
    ("name: r1-uwb0", "name: r1 uwb/0", "devices[0].name", "r1 uwb/0", "letters, digits"),
    ('14599"\n    robot: r1', '14599"\n    baudrate: 57600\n    robot: r1',
     "devices[1].baudrate", "57600", "no baud rate"),
    ("odom2\n    robot: r2", "odom2\n    robot: r1  # 2nd", "devices[2].robot", "2nd",
     "one odometry source"),
    # URLs no source can open (they had passed and been retried as file names for ever):
    # MAVProxy's `udp:` for `udpin:`, a misspelt pyserial scheme
    ('"udpin:127.0.0.1:14599"', '"udp:127.0.0.1:14599"', "devices[1].url", "udp:127",
     "unknown URL prefix udp: (known: tcp:, tlog:, udpin:, udpout:"),
    ("loop://odom2", "lop://odom2", "devices[2].url", "lop://", "unknown URL scheme lop://"),
    # estimator values: types, ranges, enums; nested keys at their own line
    ("epoch_period_s: 0.02", "epoch_period_s: 1.0e-10", "estimator.epoch_period_s", "1.0e-10",
     ">= 0.001"),
    (E, f"{E}\n  window: 0", "estimator.window", "window: 0", ">= 1"),
    (E, f"{E}\n  window: '30'", "estimator.window", "window: '30'", "integer"),
    (E, f"{E}\n  particles: 0", "estimator.particles", "particles", ">= 1"),
    (E, "range_sigma_m: -1", "estimator.range_sigma_m", "range_sigma_m", "> 0"),
    (E, "range_sigma_m: small", "estimator.range_sigma_m", "range_sigma_m", "number"),
    (E, f"{E}\n  lambda_is: bogus", "estimator.lambda_is", "lambda_is", "'variance', 'std'"),
    (E, f"{E}\n  window_robust: bogus", "estimator.window_robust", "window_robust", "'cauchy'"),
    (E, f"{E}\n  ranging_correlation_s: x", "estimator.ranging_correlation_s", "correlation_s",
     "number or null"),
    (E, f"{E}\n  ranging:\n    loss: l2", "estimator.ranging.loss", "loss", "'linear'"),
    (E, f"{E}\n  ranging:\n    loss: huber\n    correlated_fraction: 2.0",
     "estimator.ranging.correlated_fraction", "correlated_fraction", "[0, 1)"),
    (E, f"{E}\n  ranging: fast", "estimator.ranging", "ranging", "mapping"),
    (E, f"{E}\n  stages: pf", "estimator.stages", "stages: pf", "list"),
    (E, f"{E}\n  latency_s: -5", "estimator.latency_s", "latency_s", ">= 0"),
    (E, f"{E}\n  latency_s: soon", "estimator.latency_s", "latency_s", "number"),
    # upper bounds, instead of an OverflowError, a MemoryError or numpy's "Maximum allowed
    # dimension exceeded" without file, line or key
    ("epoch_period_s: 0.02", "epoch_period_s: 1.0e+300", "estimator.epoch_period_s",
     "1.0e+300", "<= 3600"),
    (E, f"{E}\n  latency_s: 1.0e+300", "estimator.latency_s", "latency_s", "<= 3600"),
    (E, f"{E}\n  particles: 1000000000000", "estimator.particles", "particles", "<= 1000000"),
    (E, f"{E}\n  particles: 99999999999999999999", "estimator.particles", "particles",
     "<= 1000000"),
    (E, f"{E}\n  window: 100000", "estimator.window", "window: 1", "<= 3000"),
    (E, f"{E}\n  ranging:\n    grid_bearings: 100000000000", "estimator.ranging.grid_bearings",
     "grid_bearings", "<= 1024"),
    # outputs and recording
    ("{stages: [window]}", "{stages: [pff]}", "outputs.stages[0]", "pff", "known: odometry"),
    ("{stages: [window]}", "\n  stages:\n    - window\n    - pff", "outputs.stages[1]", "- pff",
     "unknown stage"),
    ("{stages: [window]}", "{stages: [tight]}", "outputs.stages[0]", "tight", "not computed"),
    ("{stages: [window]}", "{udp: 'localhost:99999'}", "outputs.udp", "99999", "1-65535"),
    ("{stages: [window]}", "\n  udp:\n    port: 0", "outputs.udp.port", "port", "1-65535"),
    ("{stages: [window]}", "\n  udp:\n    host: x y\n    port: 9", "outputs.udp.host", "x y",
     "resolve"),
    ("{flush_interval_s: 0.5}", "{chunk_bytes: null}", "recording.chunk_bytes", "null",
     "positive integer"),
    ("{flush_interval_s: 0.5}", "{flush_interval_s: soon}", "recording.flush_interval_s", "soon",
     "> 0"),
    ("{flush_interval_s: 0.5}", "{flush_interval_s: 0}", "recording.flush_interval_s", "flush",
     "> 0"),
]  # fmt: skip


def _write(tmp_path: Path, old: str, new: str) -> tuple[Path, str]:
    assert old in BASE, old
    text = BASE.replace(old, new, 1)
    path = tmp_path / "fleet.yaml"
    path.write_text(text)
    return path, text


def _line_of(text: str, needle: str) -> int:
    assert text.count(needle) == 1, needle
    return text[: text.index(needle)].count("\n") + 1


def _first_error(make) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        make()
    return info.value


@pytest.mark.parametrize(("old", "new", "key", "needle", "words"), CASES)
def test_config_check_and_run_report_the_same_located_error(
    tmp_path: Path, old: str, new: str, key: str, needle: str, words: str
) -> None:
    path, text = _write(tmp_path, old, new)
    check = _first_error(lambda: validate_config(load_fleet_config(path)))
    assert (check.file, check.line, check.key) == (str(path), _line_of(text, needle), key), str(
        check
    )
    assert words in check.message, str(check)
    run = _first_error(lambda: Service(load_fleet_config(path)))
    assert str(run) == str(check)


def test_valid_base_config_passes_every_check(tmp_path: Path) -> None:
    path, _ = _write(tmp_path, "range_sigma_m: 0.1", "range_sigma_m: 0.1")
    session = validate_config(load_fleet_config(path))
    assert set(session.devices) == {"r1-uwb0", "r1-odom", "r2-odom"}
    assert session.pipeline.options.stages == ("ranging", "window", "pf")


def test_robot_with_calibration_and_no_nodes_is_rejected_at_its_line(tmp_path: Path) -> None:
    old = (
        "    body_height_m: 0.50\n    nodes:\n      - {id: 7, offset_m: [0.25, 0.25, 0.05]}\n"
        "      - {id: 8, offset_m: [-0.25, 0.25, 0.05]}\n"
    )
    path, text = _write(tmp_path, old, "    body_height_m: 0.50\n    calibration: cal/r2.yaml\n")
    err = _first_error(lambda: load_fleet_config(path))
    assert err.key == "robots[1].nodes" and err.line == _line_of(text, "- id: r2")
    assert "node ids" in err.message


def test_one_linktrack_port_per_node(tmp_path: Path) -> None:
    extra = "  - {name: r1-uwb0b, driver: linktrack, url: 'loop://b', robot: r1, node_id: 0}\n"
    path, text = _write(tmp_path, "estimator:\n", extra + "estimator:\n")
    err = _first_error(lambda: load_fleet_config(path))
    assert err.key == "devices[3].node_id" and err.line == _line_of(text, "r1-uwb0b")
    assert "already behind device 'r1-uwb0'" in err.message


def test_two_paths_of_one_port_are_a_located_error(tmp_path: Path) -> None:
    """A udev by-id name and the ttyUSB it points to, given to two devices: the second
    reader had retried for ever on the first's lock ("is a second copy running?")."""
    port = tmp_path / "ttyUSB0"
    port.write_bytes(b"")
    (tmp_path / "by-id").symlink_to(port)
    extra = f"  - {{name: r1-uwb1, driver: linktrack, url: '{tmp_path / 'by-id'}', robot: r1}}\n"
    path, text = _write(tmp_path, "url: loop://uwb0", f"url: '{port}'")
    text = text.replace("estimator:\n", extra + "estimator:\n", 1)
    path.write_text(text)
    check = _first_error(lambda: validate_config(load_fleet_config(path)))
    assert (check.key, check.line) == ("devices[3].url", _line_of(text, "r1-uwb1"))
    assert f"is {port}, the port of device 'r1-uwb0'" in check.message
    assert str(_first_error(lambda: Service(load_fleet_config(path)))) == str(check)
    # on another robot: another host's port in a fleet (config check), this host's for run
    other = path.with_name("other.yaml")
    other.write_text(
        text.replace("name: r1-uwb1", "name: r2-uwb1").replace("robot: r1}", "robot: r2}")
    )
    validate_config(load_fleet_config(other))
    assert "the port of device 'r1-uwb0'" in str(
        _first_error(lambda: Service(load_fleet_config(other)))
    )
    (tmp_path / "by-id").unlink()  # not there (yet): left to the port readers
    validate_config(load_fleet_config(path))


def test_cli_prints_the_error_without_a_traceback_and_exits_2(tmp_path: Path) -> None:
    """The cases that were tracebacks: a TypeError from the decoder, an OverflowError in UDP."""
    for old, new, key in (
        ("options: {}", "options: {bogus: 1}", "devices[0].options.bogus"),
        ("{stages: [window]}", "{udp: 'localhost:99999'}", "outputs.udp"),
    ):
        path, _ = _write(tmp_path, old, new)
        for argv in (["config", "check", str(path)], ["run", "--config", str(path)]):
            proc = subprocess.run(
                [sys.executable, "-m", "runtime.cli", *argv],
                cwd=REPO,
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert proc.returncode == 2, (argv, proc.stderr)
            assert "Traceback" not in proc.stderr
            assert f"{path}:" in proc.stderr and f": {key}: " in proc.stderr, proc.stderr


def test_type_error_follows_the_annotation() -> None:
    assert type_error(3, float) is None and type_error(3.5, int) is not None
    assert type_error(True, int) is not None and type_error(True, bool) is None
    assert "finite" in (type_error(math.nan, float) or "")
    assert type_error("abc", tuple[str, ...]) is not None  # a string is not a list
    assert type_error(["a", "b"], tuple[str, ...]) is None
    assert type_error([1.0, 2.0], tuple[float, float, float]) is not None
    assert type_error(None, float | None) is None and type_error("x", float | None) is not None
    assert type_error("b", Literal["a", "b"]) is None and type_error("c", Literal["a"]) is not None


def test_make_decoder_raises_option_errors_not_type_errors() -> None:
    with pytest.raises(OptionError) as info:
        make_decoder("linktrack", {"bogus": 1})
    assert info.value.option == "bogus" and "kinds" in info.value.message
    with pytest.raises(OptionError) as info:
        make_decoder("mavlink", {"wheel_indices": [1, 1]})
    assert info.value.option == "wheel_indices"
    assert make_decoder("linktrack", {"kinds": ["node_frame2"]}).kinds == ("node_frame2",)


def test_udp_destination_checked_at_construction_and_send_errors_counted() -> None:
    with pytest.raises(ValueError, match="1-65535"):
        UdpOutput("127.0.0.1", 99999)
    out = UdpOutput("127.0.0.1", 9, max_datagram=10**6)  # not split: EMSGSIZE past 64 KiB
    try:
        cov = (0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.001)
        out.write([PairEstimate(1, "r1", "r2", "window", 1.0, 0.0, 0.0, cov, ())] * 400)
        assert out.dropped == 1
    finally:
        out.close()


@pytest.mark.parametrize(
    ("new", "key"),
    [
        ("{jsonl: /dev/null/x/e.jsonl}", "outputs.jsonl"),
        ("{stages: [window]}\nrecording: {path: /dev/null/x/run.mcap}", "recording.path"),
    ],
)
def test_unopenable_output_file_is_located_at_start(tmp_path: Path, new: str, key: str) -> None:
    text = BASE.replace("recording: {flush_interval_s: 0.5}\n", "")
    path = tmp_path / "fleet.yaml"
    path.write_text(text.replace("{stages: [window]}", new, 1))
    err = _first_error(lambda: Service(load_fleet_config(path)))
    assert err.key == key and "cannot open /dev/null/x/" in err.message


def test_tum_outputs_need_one_file_name_per_pair_and_a_bounded_file_count(tmp_path) -> None:
    def config(ids, stages=None):
        robots = "".join(
            f"  - id: {r}\n    body_height_m: 0.3\n    nodes: [{{id: {k}, offset_m: [0, 0, 0]}}]\n"
            for k, r in enumerate(ids)
        )
        outputs = f"outputs:\n  tum: {tmp_path / 'tum'}\n"
        if stages:
            outputs += f"  stages: [{', '.join(stages)}]\n"
        path = tmp_path / "fleet.yaml"
        path.write_text(f"robots:\n{robots}devices: []\n{outputs}")
        return load_fleet_config(path)

    err = _first_error(lambda: validate_config(config(["a", "b_c", "a_b", "c"])))
    assert err.key == "outputs.tum" and "T_a_b_c" in err.message, str(err)
    many = [f"r{k}" for k in range(20)]  # 190 pairs x the 3 default stages
    err = _first_error(lambda: validate_config(config(many)))
    assert err.key == "outputs.tum" and "570 TUM files" in err.message, str(err)
    validate_config(config(many, ["window", "pf"]))  # 380 files: fine
