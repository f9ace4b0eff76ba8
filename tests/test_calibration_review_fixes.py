"""Regression tests of the calibration review: each fails without its fix."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest

from calibration.affine import PairAffine
from calibration.facing import FacingPriorError, load_facing_prior
from calibration.files import CalibrationError, resolve_calibrations, save_calibration
from calibration.sessions import SEGMENT_TOPIC, median_per_group, session_observations
from calibration.solve import (
    StaticProblem,
    concat_observations,
    make_observations,
    solve_static_session,
)
from drivers.linktrack import encode_node_frame2
from drivers.recording import RecordingError, RecordingReader, RecordingWriter
from runtime.cli import main
from runtime.config import parse_fleet_config
from runtime.geometry import between, wrap_angle
from tests.test_calibration_files import _cal

LAYOUT = np.array([[0.3, 0.0], [-0.15, 0.26], [-0.15, -0.26]])
BIAS_M = 0.05


def _fleet_yaml(robots: tuple[str, ...]) -> str:
    """Robots with three nodes each (ids 3r, 3r+1, 3r+2), one UWB device per robot."""
    out = "robots:\n"
    for r, rid in enumerate(robots):
        nodes = ", ".join(
            f"{{id: {3 * r + k}, offset_m: [{LAYOUT[k, 0]}, {LAYOUT[k, 1]}, 0]}}" for k in range(3)
        )
        out += f"  - {{id: '{rid}', body_height_m: 0.3, nodes: [{nodes}]}}\n"
    out += "devices:\n"
    for rid in robots:
        url = f"/dev/relpose-test-absent-{rid}"
        out += f"  - {{name: uwb-{rid}, driver: linktrack, url: {url}, robot: '{rid}'}}\n"
    return out


def _segment_recording(path: Path, robots: tuple[str, ...] = ("a", "b", "c")) -> Path:
    """Six static segments at random tape-measured poses; every node ranges every other
    node (the true distance plus a 0.05 m bias per node)."""
    rng = np.random.default_rng(0)
    with RecordingWriter(path, config_yaml=_fleet_yaml(robots)) as w:
        for rid in robots:
            w.add_device(f"uwb-{rid}", driver="linktrack", robot=rid, port="/dev/null")
        t = 1_000_000_000
        for seg in range(6):
            poses = {
                r: [*rng.uniform(-3, 3, 2).tolist(), rng.uniform(-np.pi, np.pi)] for r in robots
            }
            w.write_json(SEGMENT_TOPIC, t, {"index": seg, "event": "start", "poses": poses})
            world = {}
            for rid, (x, y, th) in poses.items():
                c, s = np.cos(th), np.sin(th)
                world[rid] = np.array([x, y]) + LAYOUT @ np.array([[c, s], [-s, c]])
            nodes = [(3 * r + k, world[rid][k]) for r, rid in enumerate(robots) for k in range(3)]
            for nid, p in nodes:
                peers = [
                    (mid, float(np.linalg.norm(p - q)) + 2 * BIAS_M, -80.0, -78.0)
                    for mid, q in nodes
                    if mid != nid
                ]
                ms = (t + 1_000_000) // 1_000_000
                frame = encode_node_frame2(nid, peers, local_time_ms=ms, system_time_ms=ms)
                w.write_chunk(f"uwb-{robots[nid // 3]}", t + 1_000_000, frame)
            w.write_json(SEGMENT_TOPIC, t + 2_000_000, {"index": seg, "event": "end"})
            t += 10_000_000
    return path


@pytest.fixture(scope="module")
def recordings(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("review")
    return {
        "abc": _segment_recording(root / "abc.mcap"),
        "abcd": _segment_recording(root / "abcd.mcap", ("a", "b", "c", "d")),
    }


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# 2: --static median of the relative heading is circular


def test_static_median_of_headings_near_pi_is_pi() -> None:
    th = np.array([np.pi - 0.003, -np.pi + 0.003, np.pi - 0.003, -np.pi + 0.003])
    pose = np.column_stack([[2.0, 2.1, 2.2, 2.3], [0.3, 0.3, 0.4, 0.4], th])
    obs = make_observations([0] * 4, [3] * 4, [2.5] * 4, pose, 0.0, 0)
    med = median_per_group(obs)
    assert med.size == 1
    assert med.pose_local_peer[0, :2] == pytest.approx([2.15, 0.35])
    assert abs(float(wrap_angle(med.pose_local_peer[0, 2] - np.pi))) < 1e-3
    assert -np.pi <= med.pose_local_peer[0, 2] <= np.pi


# 1: residuals over the rows the solve used; nothing written before every output is made


@pytest.mark.parametrize(
    ("names", "extra"),
    [(["abc"], ["--robots", "a,b"]), (["abc", "abcd"], [])],
    ids=["robot-subset", "second-recording-with-more-robots"],
)
def test_solve_reports_residuals_over_the_calibrated_nodes(
    recordings: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    names: list[str],
    extra: list[str],
) -> None:
    out = tmp_path / "cal"
    paths = [str(recordings[n]) for n in names]
    rc, _, err = _run(capsys, "calibrate", "solve", *paths, "--out", str(out), *extra)
    assert rc == 0, err
    robots = sorted(p.stem for p in out.glob("*.yaml"))
    assert robots == (["a", "b"] if extra else ["a", "b", "c"])
    lines = (out / "residuals.csv").read_text().splitlines()
    nodes = {int(v) for line in lines[1:] for v in line.split(",")[:2]}
    assert nodes == set(range(3 * len(robots)))
    assert not list(out.glob(".*.tmp"))


# 3: calibrate record embeds the config with absolute calibration paths


def test_record_embeds_the_config_with_absolute_calibration_paths(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    site = tmp_path / "site"
    (site / "cal").mkdir(parents=True)
    save_calibration(_cal(ids=(0,), robot="a"), site / "cal" / "a.yaml")
    (site / "fleet.yaml").write_text(
        """
robots:
  - {id: a, body_height_m: 0.3, calibration: cal/a.yaml, nodes: [{id: 0}]}
  - {id: b, body_height_m: 0.3, nodes: [{id: 1, offset_m: [0, 0, 0]}]}
devices:
  - {name: uwb0, driver: linktrack, url: /dev/relpose-test-absent, robot: a, node_id: 0}
"""
    )
    rec = tmp_path / "elsewhere" / "cal.mcap"
    rec.parent.mkdir()
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    rc, _, err = _run(
        capsys,
        "calibrate",
        "record",
        "--config",
        str(site / "fleet.yaml"),
        "--out",
        str(rec),
        "--segments",
        "1",
        "--segment-s",
        "0.05",
    )
    assert rc == 0, err
    reader = RecordingReader(rec)
    embedded = parse_fleet_config(reader.config_yaml, f"{reader.files[0]}:config")
    assert embedded.robots["a"].calibration == (site / "cal" / "a.yaml").absolute()


# 7: --segment-s validated before anything is opened


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf"])
def test_record_refuses_bad_segment_length_before_opening_anything(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    value: str,
) -> None:
    (tmp_path / "fleet.yaml").write_text(_fleet_yaml(("a", "b")))
    out = tmp_path / "cal.mcap"
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    argv = ["--config", str(tmp_path / "fleet.yaml"), "--out", str(out), "--segments", "1"]
    rc, _, err = _run(capsys, "calibrate", "record", *argv, "--segment-s", value)
    assert rc == 2
    assert f"--segment-s {float(value)}: must be a finite number of seconds > 0" in err
    assert not out.exists()


def test_record_stops_when_stdin_closes_before_the_operator_confirms(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # one Enter for three segments (nohup, </dev/null): the segments nobody confirmed are not
    # recorded back to back as if the robots had been moved
    (tmp_path / "fleet.yaml").write_text(_fleet_yaml(("a", "b")))
    out = tmp_path / "cal.mcap"
    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    argv = ["--config", str(tmp_path / "fleet.yaml"), "--out", str(out), "--segments", "3"]
    rc, _, err = _run(capsys, "calibrate", "record", *argv, "--segment-s", "0.05")
    assert rc == 2
    assert "standard input closed before the operator confirmed" in err
    reader = RecordingReader(out)
    starts = [m for _, _, m in reader.json_messages(SEGMENT_TOPIC) if m.get("event") == "start"]
    assert len(starts) == 1


# 9: --method intra node positions within 1..K


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--left-node", "0"], "--left-node: node position 0 outside 1..3"),
        (["--x-axis-nodes", "0"], "--x-axis-nodes: node position 0 outside 1..3"),
        (["--x-axis-nodes", "9"], "--x-axis-nodes: node position 9 outside 1..3"),
        (
            ["--x-axis-nodes", "1,x"],
            "--x-axis-nodes '1,x': expected comma-separated node positions",
        ),
        (["--left-node", "2,3"], "--left-node '2,3': expected one node position"),
        # ranges among one robot's nodes cannot tell its layout from the mirror image
        ([], "robot 'a': --method intra needs --left-node"),
    ],
)
def test_intra_refuses_node_positions_outside_the_robot(
    recordings: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    flags: list[str],
    message: str,
) -> None:
    rc, _, err = _run(
        capsys,
        "calibrate",
        "solve",
        str(recordings["abc"]),
        "--method",
        "intra",
        "--robots",
        "a",
        "--no-bias",
        *flags,
        "--out",
        str(tmp_path / "cal"),
    )
    assert rc == 2
    assert message in err
    assert not (tmp_path / "cal").exists()


# 4: malformed segment markers and truth messages are located errors


def _one_message_recording(path: Path, topic: str, obj: dict) -> Path:
    with RecordingWriter(path, config_yaml=_fleet_yaml(("a", "b"))) as w:
        w.add_device("uwb-a", driver="linktrack", robot="a", port="/dev/null")
        w.write_json(topic, 1_000_000_000, obj)
        frame = encode_node_frame2(0, [(3, 2.0, -80.0, -78.0)], local_time_ms=1, system_time_ms=1)
        w.write_chunk("uwb-a", 1_001_000_000, frame)
    return path


@pytest.mark.parametrize(
    ("topic", "obj", "message"),
    [
        (
            SEGMENT_TOPIC,
            {"index": 0, "event": "start", "poses": {"a": [1.0, 2.0]}},
            "poses.a: expected [x, y, theta], got [1.0, 2.0]",
        ),
        (
            SEGMENT_TOPIC,
            {"index": 0, "event": "start", "poses": {"a": [1.0, 2.0, "x"]}},
            "poses.a[2]: expected a finite number, got 'x'",
        ),
        (SEGMENT_TOPIC, {"index": "zero", "event": "start"}, "index: expected an integer >= 0"),
        (SEGMENT_TOPIC, {"index": 0, "event": "begin"}, "event: expected 'start' or 'end'"),
        ("/truth/a", {"x": 1.0, "y": 2.0}, "theta: missing"),
        ("/truth/a", {"x": "nan", "y": 2.0, "theta": 0.0}, "x: expected a finite number"),
        ("/truth/a", {"x": 1.0, "y": 2.0, "theta": 0.0, "z": None}, "z: expected a finite"),
    ],
)
def test_malformed_markers_and_truth_name_file_topic_and_time(
    tmp_path: Path, topic: str, obj: dict, message: str
) -> None:
    path = _one_message_recording(tmp_path / "bad.mcap", topic, obj)
    config = parse_fleet_config(_fleet_yaml(("a", "b")), "fleet.yaml")
    with pytest.raises(RecordingError) as info:
        session_observations(RecordingReader(path), config)
    assert str(info.value).startswith(f"{path}: topic {topic} at log time 1000000000 ns: ")
    assert message in str(info.value)


def test_cli_solve_reports_a_malformed_marker(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _one_message_recording(
        tmp_path / "bad.mcap", SEGMENT_TOPIC, {"event": "start", "index": 1.5}
    )
    rc, _, err = _run(capsys, "calibrate", "solve", str(path), "--out", str(tmp_path / "cal"))
    assert rc == 2
    assert f"{path}: topic {SEGMENT_TOPIC} at log time 1000000000 ns: index:" in err


# 5: flags the chosen method or options would ignore are refused


MAX_STD = ["--max-std", "0.1"]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--left-node", "2"], "--left-node applies only to --method intra (got --method static)"),
        (["--bias-from", "x.yaml"], "--bias-from applies only to --method rotation"),
        (["--affine-from", "x.mcap"], "--affine-from needs --per-pair-affine or --per-pair-offset"),
        (["--per-pair-offset", "--affine-min-span", "0.5"], "--affine-min-span needs"),
        (["--method", "intra", "--per-pair-affine"], "--per-pair-affine applies only to"),
        (["--method", "intra", "--initial", "zero"], "--initial applies only to --method static"),
        (
            ["--method", "rotation", "--rotating-robot", "a", "--static-node", "3", *MAX_STD],
            "--max-std applies only to --method static or --method intra",
        ),
        (
            ["--method", "rotation", "--rotating-robot", "a", "--static-node", "3", "SECOND"],
            "--method rotation takes one recording, got 2",
        ),
        (["--fix-offsets", "--initial", "zero"], "with --fix-offsets the offsets are not"),
    ],
)
def test_solve_refuses_flags_it_would_ignore(
    recordings: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    recs = [str(recordings["abc"])] * (2 if "SECOND" in extra else 1)
    extra = [v for v in extra if v != "SECOND"]
    rc, _, err = _run(capsys, "calibrate", "solve", *recs, "--out", str(tmp_path / "cal"), *extra)
    assert rc == 2
    assert message in err
    assert not (tmp_path / "cal").exists()


# 6: pair corrections name configured robots and appear in both files


def _with_pair(robot: str, ids: tuple[int, ...], peer: str):
    pair = PairAffine(robot, peer, 0.01, -0.02, 0.001, 0.002, 300, 2.0, 0.1, 0.08)
    return dataclasses.replace(_cal(ids=ids, robot=robot), pair_affine=(pair,))


FLEET = """
robots:
  - {id: r1, body_height_m: 0.3, calibration: r1.yaml, nodes: [{id: 1}, {id: 7}]}
  - {id: r2, body_height_m: 0.3, calibration: r2.yaml, nodes: [{id: 3}]}
"""


def test_pair_correction_for_an_unknown_robot_is_refused(tmp_path: Path) -> None:
    fleet = parse_fleet_config(FLEET, str(tmp_path / "fleet.yaml"))
    save_calibration(_with_pair("r1", (1, 7), "r3"), tmp_path / "r1.yaml")
    save_calibration(_with_pair("r2", (3,), "r1"), tmp_path / "r2.yaml")
    text = (tmp_path / "r1.yaml").read_text().splitlines()
    line = next(k for k, s in enumerate(text, 1) if "robot_peer: r3" in s)
    with pytest.raises(CalibrationError) as info:
        resolve_calibrations(fleet)
    assert str(info.value) == (
        f"{tmp_path / 'r1.yaml'}:{line}: pair_affine_corrections[0].robot_peer: unknown robot "
        "'r3' (known: r1, r2)"
    )


def test_pair_correction_missing_from_the_peer_file_is_refused(tmp_path: Path) -> None:
    fleet = parse_fleet_config(FLEET, str(tmp_path / "fleet.yaml"))
    save_calibration(_with_pair("r1", (1, 7), "r2"), tmp_path / "r1.yaml")
    save_calibration(_cal(ids=(3,), robot="r2"), tmp_path / "r2.yaml")
    with pytest.raises(CalibrationError) as info:
        resolve_calibrations(fleet)
    assert str(info.value).startswith(f"{tmp_path / 'r1.yaml'}:")
    assert (
        f"pair_affine_corrections[0].robot_peer: robot pair r1-r2 is missing from "
        f"{tmp_path / 'r2.yaml'}" in str(info.value)
    )


def _abc_calibrations(root: Path) -> dict[str, Path]:
    """Files for the segment recording's robots a, b, c (nodes 0-8)."""
    root.mkdir()
    out = {}
    for r, rid in enumerate("abc"):
        out[rid] = root / f"{rid}.yaml"
        save_calibration(_cal(ids=tuple(range(3 * r, 3 * r + 3)), robot=rid), out[rid])
    return out


def test_check_refuses_a_pair_correction_for_an_unknown_robot(
    recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = _abc_calibrations(tmp_path / "cal")
    save_calibration(_with_pair("a", (0, 1, 2), "z"), files["a"])
    paths = [str(p) for p in files.values()]
    rc, _, err = _run(capsys, "calibrate", "check", str(recordings["abc"]), "--calibration", *paths)
    assert rc == 2
    assert f"{files['a']}:" in err and "robot_peer: unknown robot 'z' (known: a, b, c)" in err


# 10: one calibration file per robot in calibrate check


def test_check_refuses_two_files_for_one_robot(
    recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = _abc_calibrations(tmp_path / "cal")
    again = tmp_path / "a-again.yaml"
    save_calibration(_cal(ids=(0, 1, 2), robot="a"), again)
    paths = [str(files["a"]), str(files["b"]), str(again)]
    rc, _, err = _run(capsys, "calibrate", "check", str(recordings["abc"]), "--calibration", *paths)
    assert rc == 2
    assert f"{again}:" in err and f"robot 'a' is also calibrated by {files['a']}" in err


# 8: a non-UTF-8 facing prior is a located error


def test_non_utf8_facing_prior_is_a_located_error(tmp_path: Path) -> None:
    path = tmp_path / "prior.yaml"
    data = b"schema: relpose.facing-prior/v1\nsource: caf\xe9\npairs: []\n"
    path.write_bytes(data)
    with pytest.raises(FacingPriorError) as info:
        load_facing_prior(path)
    assert str(info.value) == f"{path}:2: <file>: not UTF-8 text at byte {data.index(0xE9)}"


def test_a_pair_correction_reaches_a_peer_without_a_calibration_file(tmp_path: Path) -> None:
    """r1's file corrects the r1-r2 pair; r2 has no calibration file (offsets in the config).
    The runtime's bias model knew only the calibrated robots' nodes, so ranges to r2's node
    were silently left uncorrected (found in review)."""
    from runtime.session import Session

    fleet_yaml = """
robots:
  - {id: r1, body_height_m: 0.3, calibration: r1.yaml, nodes: [{id: 1}, {id: 7}]}
  - {id: r2, body_height_m: 0.3, nodes: [{id: 3, offset_m: [0.1, 0.0, 0.0]}]}
"""
    (tmp_path / "fleet.yaml").write_text(fleet_yaml)
    pair = PairAffine("r1", "r2", 0.0, 0.5, 0.001, 0.002, 300, 2.0, 0.1, 0.08)
    save_calibration(
        dataclasses.replace(_cal(ids=(1, 7)), pair_affine=(pair,)), tmp_path / "r1.yaml"
    )
    session = Session(parse_fleet_config(fleet_yaml, str(tmp_path / "fleet.yaml")))
    bias = session.pipeline.bias
    assert bias.affine.correction([1], [3], [3.0]) == pytest.approx([0.5])  # was 0: skipped
    assert bias.correct([1], [3], [3.0]) == pytest.approx([3.0 - 0.01 - 0.5])  # node 1's bias too


def test_config_offsets_replaced_by_a_calibration_are_warned_about(caplog) -> None:
    """A node's offset_m in the config that its calibration replaces is not dropped silently."""
    from calibration.files import apply_calibration
    from runtime.config import NodeConfig, RobotConfig

    cal = _cal(ids=(1, 7))  # offsets (0.1, -0.2, 0.05) and (0.7, -0.2, 0.05)
    same = RobotConfig("r1", 0.3, (NodeConfig(1, (0.1, -0.2, 0.05)), NodeConfig(7, None)))
    other = RobotConfig("r1", 0.3, (NodeConfig(1, (0.1, -0.2, 0.05)), NodeConfig(7, (0, 0, 0))))
    with caplog.at_level("WARNING"):
        apply_calibration(same, cal)
        assert not caplog.records
        applied = apply_calibration(other, cal)
    assert [r.getMessage() for r in caplog.records] == [
        "robot 'r1': the calibration's node offsets replace the config's offset_m of nodes [7]"
    ]
    assert applied.nodes[1].offset_m == pytest.approx((0.7, -0.2, 0.05))


# review (stop 23): a robot whose offsets come from its calibration keeps its node heights


def test_calibrate_takes_node_offsets_from_the_recorded_or_named_calibration(
    tmp_path: Path,
) -> None:
    from runtime.commands.calibrate import _config

    cal = _cal(ids=(0, 1, 2), robot="a")  # offsets (0.1·n, −0.2, 0.05)
    fleet = _fleet_yaml(("a", "b")).replace(
        "{id: 'a', body_height_m: 0.3, nodes: [",
        "{id: 'a', body_height_m: 0.3, calibration: /nonexistent/a.yaml, nodes: [",
    )
    fleet = fleet.replace(
        f"{{id: 0, offset_m: [{LAYOUT[0, 0]}, {LAYOUT[0, 1]}, 0]}}", "{id: 0}"
    ).replace(f"{{id: 1, offset_m: [{LAYOUT[1, 0]}, {LAYOUT[1, 1]}, 0]}}", "{id: 1}")
    save_calibration(cal, tmp_path / "a.yaml")
    rec = tmp_path / "r.mcap"
    with RecordingWriter(
        rec, config_yaml=fleet, calibrations={"a": (tmp_path / "a.yaml").read_text()}
    ) as w:
        w.add_device("uwb-a", driver="linktrack", robot="a", port="/dev/null")
    # the embedded config: the calibration the recording carries (the named file is gone)
    nodes = _config(RecordingReader(rec), None).robots["a"].nodes
    assert [n.offset_m for n in nodes] == [pytest.approx((0.1 * k, -0.2, 0.05)) for k in range(3)]
    # --config: the file it names
    (tmp_path / "fleet.yaml").write_text(fleet.replace("/nonexistent/a.yaml", "a.yaml"))
    nodes = _config(RecordingReader(rec), str(tmp_path / "fleet.yaml")).robots["a"].nodes
    assert nodes[2].offset_m == pytest.approx((0.2, -0.2, 0.05))
    # a named file that cannot be read is a located error, not z = 0
    (tmp_path / "fleet.yaml").write_text(fleet)
    with pytest.raises(CalibrationError, match=r"/nonexistent/a\.yaml"):
        _config(RecordingReader(rec), str(tmp_path / "fleet.yaml"))


# review (stop 23): an exact fit is refused, not reported with ±0.001 m


def test_a_static_session_with_no_redundancy_is_refused() -> None:
    from calibration.solve import (
        IdentifiabilityError,
        StaticProblem,
        concat_observations,
        solve_static_session,
    )
    from runtime.geometry import between

    # three single-node robots at one static pose: 3 distances (each ranged both ways) for 3
    # biases. The fit is exact whatever the errors (0.10 m NLOS on one pair here), and its
    # residual scale said ±0.0008 m.
    poses = {0: (0.0, 0.0, 0.0), 1: (3.0, 0.0, 0.0), 2: (0.0, 4.0, 0.0)}
    parts = []
    for a in poses:
        for b in poses:
            if a != b:
                t = between(poses[a], poses[b])
                nlos = 0.10 if {a, b} == {0, 1} else 0.0
                parts.append(make_observations(a, b, [np.hypot(t[0], t[1]) + 0.2 + nlos], t))
    problem = StaticProblem(
        nodes=(0, 1, 2), initial_xy_m={k: (0.0, 0.0) for k in range(3)}, estimate_offsets=False
    )
    with pytest.raises(IdentifiabilityError, match=r"3 distinct geometries .* for 3 unknowns"):
        solve_static_session(concat_observations(parts), problem)
    # a second pose of robot 2 gives redundancy: solved
    poses2 = {0: (0.0, 0.0, 0.0), 1: (3.0, 0.0, 0.0), 2: (2.0, -3.0, 1.0)}
    for a in poses2:
        for b in poses2:
            if a != b and 2 in (a, b):
                t = between(poses2[a], poses2[b])
                parts.append(make_observations(a, b, [np.hypot(t[0], t[1]) + 0.2], t))
    result = solve_static_session(concat_observations(parts), problem)
    assert result.bias_m[2] == pytest.approx(0.1, abs=0.06)


def test_a_pair_facing_each_other_counts_as_one_geometry_both_ways() -> None:
    from calibration.solve import geometry_index
    from runtime.geometry import between

    a = np.array([0.0, 0.0, 0.0])
    for heading in (np.pi, -np.pi, np.pi / 2, 0.3):
        b = np.array([3.0, 0.5, heading])
        obs = make_observations(
            [0, 10], [10, 0], [3.0, 3.0], np.array([between(a, b), between(b, a)]), 0.0, 0
        )
        assert list(geometry_index(obs)) == [0, 0], heading


# second calibration review


SINGLE_BIAS_M = (0.10, -0.05, 0.02, 0.07)


def _single_node_session(rng: np.random.Generator, rows_per_pose, *, both_ways: bool = False):
    """Four single-node robots (node k on robot k, at its body origin) at static poses, with
    ``rows_per_pose[g]`` rows per node pair at pose g: each geometry has its own error
    (multipath, 1 cm) repeated in its rows, plus 2 mm noise per row. ``both_ways``: each row
    also as the peer's range at the inverse pose."""
    parts = []
    for g, rows in enumerate(rows_per_pose):
        world = np.column_stack([rng.uniform(-3, 3, (4, 2)), rng.uniform(-np.pi, np.pi, 4)])
        for a in range(4):
            for b in range(a + 1, 4):
                t = between(world[a], world[b])
                d = np.hypot(t[0], t[1]) + SINGLE_BIAS_M[a] + SINGLE_BIAS_M[b]
                r = d + rng.normal(0, 0.01) + rng.normal(0, 0.002, rows)
                parts.append(make_observations(a, b, r, t, 0.0, g))
                if both_ways:
                    parts.append(make_observations(b, a, r, between(world[b], world[a]), 0.0, g))
    return concat_observations(parts)


def _biases_only():
    return StaticProblem(
        nodes=(0, 1, 2, 3), initial_xy_m={k: (0.0, 0.0) for k in range(4)}, estimate_offsets=False
    )


@pytest.mark.parametrize("rows", [[60, 10, 10, 10, 10], [20] * 5], ids=["unequal", "equal"])
def test_the_reported_std_is_the_spread_of_the_estimates(rows: list[int]) -> None:
    """Monte Carlo over sessions with ``rows`` rows per pose: the fit weights every row, but
    the covariance counted each geometry once and took the MAD of all rows as the scale; with
    one long segment the std came out 0.6 times the estimates' spread."""
    est, std = [], []
    for seed in range(200):
        obs = _single_node_session(np.random.default_rng(seed), rows)
        res = solve_static_session(obs, _biases_only(), max_std_m=None)
        est.append([res.bias_m[k] for k in range(4)])
        std.append([res.bias_std_m[k] for k in range(4)])
    ratio = np.mean(std, axis=0) / np.std(est, axis=0)
    assert np.all((ratio > 0.8) & (ratio < 1.25)), ratio


def test_a_range_and_the_reverse_range_of_one_geometry_count_once() -> None:
    """A→B and B→A at the inverse pose are one geometry in the redundancy count but were two
    in the covariance: every std came out √2 too small."""
    one = solve_static_session(
        _single_node_session(np.random.default_rng(3), [5] * 5), _biases_only()
    )
    both = solve_static_session(
        _single_node_session(np.random.default_rng(3), [5] * 5, both_ways=True), _biases_only()
    )
    for k in range(4):
        assert both.bias_m[k] == pytest.approx(one.bias_m[k], abs=1e-9)
        assert both.bias_std_m[k] == pytest.approx(one.bias_std_m[k], rel=1e-6)


@pytest.mark.parametrize("action", ["solve", "check"])
def test_a_facing_prior_for_a_robot_the_config_lacks_is_refused(
    recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], action: str
) -> None:
    """The prior's pair a-z applied to no range, and solve said "facing term from the prior"."""
    prior = tmp_path / "prior.yaml"
    prior.write_text(
        "schema: relpose.facing-prior/v1\npairs:\n"
        "  - {robot_local: a, robot_peer: b, mean_cos_m: 0.05, product_cos_m: 0.0}\n"
        "  - {robot_local: a, robot_peer: z, mean_cos_m: 0.05, product_cos_m: 0.0}\n"
    )
    rec = str(recordings["abc"])
    if action == "solve":
        argv = ["solve", rec, "--out", str(tmp_path / "cal"), "--facing-prior", str(prior)]
    else:
        files = [str(p) for p in _abc_calibrations(tmp_path / "cal").values()]
        argv = ["check", rec, "--calibration", *files, "--facing-prior", str(prior)]
    rc, _, err = _run(capsys, "calibrate", *argv)
    assert rc == 2
    assert f"{prior}:4: pairs[1].robot_peer: unknown robot 'z' (known: a, b, c)" in err


def test_facing_free_pairs_of_robot_ids_holding_a_dash() -> None:
    """``r-1-r-2`` was split at the first '-' into 'r' and '1-r-2' and refused."""
    from runtime.commands.calibrate import _facing_pairs

    robots = ["r-1", "r-2", "base"]
    assert _facing_pairs("r-1-r-2, base-r-1", robots) == [("r-1", "r-2"), ("base", "r-1")]
    with pytest.raises(ValueError, match=r"'r-1-r-3' is not a pair A-B of two calibrated"):
        _facing_pairs("r-1-r-3", robots)
    with pytest.raises(ValueError, match=r"'a-b-c' is ambiguous \(robots 'a' and 'b-c', or 'a-b'"):
        _facing_pairs("a-b-c", ["a", "b-c", "a-b", "c"])


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [
        ("--max-std", "nan", "must be finite"),
        ("--max-std", "0", "must be > 0"),
        ("--affine-min-span", "nan", "must be finite"),
        ("--f-scale", "-0.05", "must be > 0"),
        ("--f-scale", "inf", "must be finite"),
        ("--bearing-deg", "nan", "must be finite"),
    ],
)
def test_solve_numbers_that_would_disable_a_check_are_usage_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, value: str, message: str
) -> None:
    """``--max-std nan`` passed every std (nan > limit is false) and wrote the files."""
    with pytest.raises(SystemExit) as info:
        main(["calibrate", "solve", "x.mcap", "--out", str(tmp_path / "cal"), flag, value])
    assert info.value.code == 2
    assert f"argument {flag}: {message}" in capsys.readouterr().err


def test_a_solve_removes_the_outputs_of_an_earlier_solve_it_does_not_write(
    recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An earlier --facing-free solve's facing.yaml (or a static solve's residuals.csv under a
    rotation or intra solve) stayed next to the new calibration."""
    from runtime.commands.calibrate import _write_outputs

    out = tmp_path / "cal"
    out.mkdir()
    (out / "facing.yaml").write_text("stale")
    rc, _, err = _run(capsys, "calibrate", "solve", str(recordings["abc"]), "--out", str(out))
    assert rc == 0, err
    assert not (out / "facing.yaml").exists()
    assert (out / "residuals.csv").read_text().startswith("local_node,")
    _write_outputs(out, {})  # what a rotation or intra solve writes besides <robot>.yaml
    assert not (out / "residuals.csv").exists()


# second review


@pytest.mark.parametrize(
    "argv",
    [
        ["solve", "{bad}"],
        ["solve", "{bad}", "--method", "intra"],
        ["solve", "{bad}", "--method", "rotation", "--rotating-robot", "a",
         "--static-node", "0", "--bearing-deg", "0"],
        ["solve", "{good}", "--per-pair-offset", "--affine-from", "{bad}"],
        ["check", "{bad}"],
    ],
)  # fmt: skip
def test_an_unreadable_recording_is_an_error_message(
    recordings: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list
) -> None:
    """A recording path that is a folder (or unreadable) ended calibrate in a traceback."""
    bad = tmp_path / "folder.mcap"
    bad.mkdir()
    out = tmp_path / "cal"
    args = [a.format(bad=bad, good=recordings["abc"]) for a in argv]
    args += ["--out", str(out)] if args[0] == "solve" else []
    rc, _, err = _run(capsys, "calibrate", *args)
    assert rc == 2 and f"error: {bad}" in err, err
    assert not out.exists()
