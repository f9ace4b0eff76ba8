"""relpose calibrate solve|check|record end to end: real recordings, subprocesses and ptys."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from calibration.files import load_calibration
from calibration.record import record_session
from calibration.sessions import SEGMENT_TOPIC, session_observations
from drivers.fake import FakeSerialDevice
from drivers.linktrack import encode_node_frame2
from drivers.recording import RecordingReader
from runtime.config import parse_fleet_config
from tests.cli import relpose
from tests.test_murp import synthetic  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def murp_recording(synthetic, tmp_path: Path) -> Path:  # noqa: F811
    root, _ = synthetic
    out = tmp_path / "rec"
    proc = relpose("dataset", "murp", str(root), "--trial", "7", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    return out / "recording.mcap"


def test_solve_biases_then_check(murp_recording: Path, tmp_path: Path) -> None:
    # the synthetic trial reads every range 0.1 m long: per-node biases of 0.05 m each
    cal_dir = tmp_path / "cal"
    proc = relpose(
        "calibrate", "solve", str(murp_recording), "--fix-offsets", "--out", str(cal_dir)
    )
    assert proc.returncode == 0, proc.stderr
    for rid in ("1", "2", "3"):
        cal = load_calibration(cal_dir / f"{rid}.yaml")
        assert cal.robot_id == rid and len(cal.nodes) == 6
        for n in cal.nodes:
            assert n.range_bias_m == pytest.approx(0.05, abs=0.002)
        assert len(cal.source_sha256) == 64
    assert (cal_dir / "residuals.csv").read_text().startswith("local_node,peer_node,n,")
    proc = relpose(
        "calibrate",
        "check",
        str(murp_recording),
        "--json",
        "--per-pair",
        "--calibration",
        *(str(cal_dir / f"{r}.yaml") for r in "123"),
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["before"]["rmse_m"] == pytest.approx(0.1, abs=0.002)
    assert out["after"]["rmse_m"] < 0.003
    assert set(out["per_node"]) == {str(n) for n in range(18)}
    assert out["per_pair"]["0->6"]["n"] == 5


def test_two_robots_cannot_separate_biases(murp_recording: Path, tmp_path: Path) -> None:
    proc = relpose(
        "calibrate",
        "solve",
        str(murp_recording),
        "--robots",
        "2,3",
        "--fix-offsets",
        "--out",
        str(tmp_path / "c"),
    )
    assert proc.returncode == 3
    assert "odd cycle" in proc.stderr and "need at least 3 robots" in proc.stderr


def test_check_refuses_mismatched_calibration(murp_recording: Path, tmp_path: Path) -> None:
    cal_dir = tmp_path / "cal"
    assert (
        relpose(
            "calibrate", "solve", str(murp_recording), "--fix-offsets", "--out", str(cal_dir)
        ).returncode
        == 0
    )
    text = (cal_dir / "2.yaml").read_text().replace("- id: 11", "- id: 99")
    (cal_dir / "2.yaml").write_text(text)
    proc = relpose(
        "calibrate", "check", str(murp_recording), "--calibration", str(cal_dir / "2.yaml")
    )
    assert proc.returncode == 2
    assert "missing [11], unexpected [99]" in proc.stderr


def test_record_segments_over_a_pty(tmp_path: Path) -> None:
    with FakeSerialDevice() as dev_a:
        fleet = parse_fleet_config(
            f"""
robots:
  - {{id: a, body_height_m: 0.3, nodes: [{{id: 0, offset_m: [0, 0, 0]}}]}}
  - {{id: b, body_height_m: 0.3, nodes: [{{id: 1, offset_m: [0, 0, 0]}}]}}
devices:
  - {{name: uwb0, driver: linktrack, url: {dev_a.path}, robot: a, node_id: 0}}
""",
            "fleet.yaml",
        )
        prompts: list[str] = []
        stop = threading.Event()

        def node() -> None:  # the fake node ranges continuously, as a real one does
            k = 0
            while not stop.is_set():
                frame = encode_node_frame2(
                    0, [(1, 2.0 + k * 0.001, -80.0, -78.0)], local_time_ms=k, system_time_ms=k
                )
                dev_a.write(frame)
                k += 1
                time.sleep(0.02)

        def operator(message: str) -> None:
            prompts.append(message)

        streamer = threading.Thread(target=node, daemon=True)
        streamer.start()
        out = tmp_path / "cal.mcap"
        poses = [{"a": [0, 0, 0], "b": [2, 0, 0]}, {"a": [0, 0, 0], "b": [0, 3, 1.0]}]
        try:
            stats = record_session(
                fleet, out, segments=2, segment_s=0.5, operator=operator, poses=poses
            )
        finally:
            stop.set()
            streamer.join()
    assert prompts == [
        "pose 1 of 2: robots at the marked spots, press Enter",
        "pose 2 of 2: robots at the marked spots, press Enter",
    ]
    assert stats["uwb0"]["bytes"] > 0
    reader = RecordingReader(out)
    markers = [m for _, _, m in reader.json_messages(SEGMENT_TOPIC)]
    assert [m["event"] for m in markers] == ["start", "end", "start", "end"]
    obs, st = session_observations(reader, fleet)
    assert st.segments == 2
    # ranges in each segment carry that segment's tape-measured relative pose
    seg0, seg1 = obs.group == 0, obs.group == 1
    assert seg0.any() and seg1.any()
    np.testing.assert_allclose(obs.pose_local_peer[seg0], [[2, 0, 0]] * int(seg0.sum()))
    np.testing.assert_allclose(obs.pose_local_peer[seg1], [[0, 3, 1.0]] * int(seg1.sum()))


LAYOUT_A = np.array([[0.3, 0.0], [0.0, 0.25], [-0.3, 0.05], [0.0, -0.3]])
STATIC_B = 3.0 * np.array([np.cos(np.radians(30)), np.sin(np.radians(30))])


@pytest.fixture(scope="module")
def rotation_recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Robot a (nodes 0-3) turns once in place at the origin next to static node 10 of robot
    b; a's nodes range node 10 and each other; a's odometry reports the heading."""
    from drivers.recording import RecordingWriter
    from drivers.serial_odometry import encode_pose_sentence

    out = tmp_path_factory.mktemp("rot") / "rot.mcap"
    fleet = """
robots:
  - id: a
    body_height_m: 0.3
    nodes: [{id: 0, offset_m: [0, 0, 0]}, {id: 1, offset_m: [0, 0, 0]},
            {id: 2, offset_m: [0, 0, 0]}, {id: 3, offset_m: [0, 0, 0]}]
  - {id: b, body_height_m: 0.3, nodes: [{id: 10, offset_m: [0, 0, 0]}]}
devices:
  - {name: a-uwb, driver: linktrack, url: /dev/null, robot: a}
  - {name: a-odom, driver: serial-odometry, url: /dev/zero, robot: a}
"""
    with RecordingWriter(out, config_yaml=fleet) as w:
        w.add_device("a-uwb", driver="linktrack", robot="a", port="/dev/null")
        w.add_device("a-odom", driver="serial-odometry", robot="a", port="/dev/null")
        for k in range(120):
            th = 2 * np.pi * k / 100
            t_ns = k * 50_000_000
            c, s = np.cos(th), np.sin(th)
            world = LAYOUT_A @ np.array([[c, s], [-s, c]])
            w.write_chunk("a-odom", t_ns, encode_pose_sentence(k * 0.05, 0.0, 0.0, th))
            for i in range(4):
                peers = [(10, float(np.linalg.norm(STATIC_B - world[i])), -80.0, -78.0)]
                peers += [
                    (j, float(np.linalg.norm(LAYOUT_A[i] - LAYOUT_A[j])), -80.0, -78.0)
                    for j in range(4)
                    if j != i
                ]
                frame = encode_node_frame2(i, peers, local_time_ms=k * 50, system_time_ms=k * 50)
                w.write_chunk("a-uwb", t_ns, frame)
    return out


def test_solve_rotation_in_place(rotation_recording: Path, tmp_path: Path) -> None:
    proc = relpose(
        "calibrate",
        "solve",
        str(rotation_recording),
        "--method",
        "rotation",
        "--rotating-robot",
        "a",
        "--static-node",
        "10",
        "--bearing-deg",
        "30",
        "--out",
        str(tmp_path),
    )
    assert proc.returncode == 0, proc.stderr
    cal = load_calibration(tmp_path / "a.yaml")
    xy = np.array([n.offset_in_body_frame_m[:2] for n in cal.nodes])
    np.testing.assert_allclose(xy, LAYOUT_A, atol=0.01)
    assert "rotation in place next to node 10" in cal.method


def test_solve_rotation_refuses_to_write_offsets_without_the_bearing(
    rotation_recording: Path, tmp_path: Path
) -> None:
    """Without --bearing-deg the layout is only known up to a rotation: it used to be written
    as body-frame offsets all the same (found in review)."""
    proc = relpose(
        "calibrate", "solve", str(rotation_recording), "--method", "rotation",
        "--rotating-robot", "a", "--static-node", "10", "--out", str(tmp_path),
    )  # fmt: skip
    assert proc.returncode == 2
    assert "--method rotation needs --bearing-deg" in proc.stderr
    assert not (tmp_path / "a.yaml").exists()


def test_solve_intra_robot_layout(rotation_recording: Path, tmp_path: Path) -> None:
    proc = relpose(
        "calibrate",
        "solve",
        str(rotation_recording),
        "--method",
        "intra",
        "--robots",
        "a",
        "--no-bias",
        "--x-axis-nodes",
        "1",
        "--left-node",
        "2",
        "--out",
        str(tmp_path),
    )
    assert proc.returncode == 0, proc.stderr
    cal = load_calibration(tmp_path / "a.yaml")
    xy = np.array([n.offset_in_body_frame_m[:2] for n in cal.nodes])
    np.testing.assert_allclose(xy, LAYOUT_A, atol=0.01)
    # four nodes cannot give per-node biases from their six pairs
    proc = relpose(
        "calibrate",
        "solve",
        str(rotation_recording),
        "--method",
        "intra",
        "--robots",
        "a",
        "--left-node",
        "2",
        "--out",
        str(tmp_path / "b"),
    )
    assert proc.returncode == 3 and "need at least 7 nodes" in proc.stderr


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"poses": [{"a": [0, 0]}]}, r"poses\[0\]\.a: expected \[x, y, theta\], got \[0, 0\]"),
        ({"poses": [{"c": [0, 0, 0]}]}, r"poses\[0\]\.c: unknown robot 'c' \(known: a, b\)"),
        ({"poses": [{"a": [0, 0, float("inf")]}]}, r"poses\[0\]\.a: expected \[x, y, theta\]"),
        ({"poses": [5]}, r"poses\[0\]: expected a mapping"),
        ({"prompt": "pose {idx}"}, r"unknown field \{idx\}"),
    ],
)
def test_record_session_refuses_bad_poses_before_opening_anything(
    tmp_path: Path, kwargs: dict, message: str
) -> None:
    fleet = parse_fleet_config(
        """
robots:
  - {id: a, body_height_m: 0.3, nodes: [{id: 0, offset_m: [0, 0, 0]}]}
  - {id: b, body_height_m: 0.3, nodes: [{id: 1, offset_m: [0, 0, 0]}]}
devices:
  - {name: uwb0, driver: linktrack, url: /dev/relpose-test-absent, robot: a, node_id: 0}
""",
        "fleet.yaml",
    )
    out = tmp_path / "cal.mcap"
    with pytest.raises(ValueError, match=message):
        record_session(fleet, out, segments=1, segment_s=0.1, operator=print, **kwargs)
    assert not out.exists()
