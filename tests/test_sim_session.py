"""Simulated sessions decode through the real drivers to the simulated ranges and odometry."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from drivers.base import make_decoder
from drivers.recording import RecordingReader, decode_recording
from drivers.records import OdometrySample, RangeSample
from runtime.config import load_fleet_config
from runtime.geometry import between, compose
from sim.scenario import load_scenario, parse_scenario
from sim.session import HOST_BASE_NS, simulate, write_session

SCENARIO = """\
name: small
duration_s: 6
area_m: {x: [-2, 6], y: [-2, 6]}
robots:
  - id: a
    body_height_m: 0.3
    nodes:
      - {id: 1, offset_m: [0.25, 0.25, 0.0]}
      - {id: 2, offset_m: [-0.25, 0.25, 0.1]}
      - {id: 3, offset_m: [0.0, -0.3, 0.0]}
  - id: b
    body_height_m: 0.5
    nodes:
      - {id: 10, offset_m: [0.2, 0.0, 0.0]}
      - {id: 11, offset_m: [-0.2, 0.0, 0.0]}
bodies:
  a: {shape: disc, radius_m: 0.12, top_m: 0.6}
  b: {shape: box, half_extent_m: [0.1, 0.1], top_m: 0.7}
paths:
  a:
    kind: waypoints
    start: [0, 0, 0]
    waypoints: [[3, 0], [3, 3], [0, 3]]
  b: {kind: static, start: [2, 1.5, 1.0]}
uwb:
  noise_m: 0.03
  node_bias_sigma_m: 0.02
  multipath_sigma_m: 0.05
  outlier_rate: 0.01
  dropout_rate: 0.05
  max_range_m: 3.5
  frame: FRAME
odometry:
  format: FORMAT
"""


def _scenario(frame: str = "node_frame3", fmt: str = "odometry", **edits: str):
    text = SCENARIO.replace("FRAME", frame).replace("FORMAT", fmt)
    for old, new in edits.items():
        text = text.replace(old, new)
    return parse_scenario(text, "small.yaml")


@pytest.mark.parametrize("frame", ["node_frame3", "node_frame2", "node_frame5"])
def test_decoded_ranges_equal_simulated(tmp_path: Path, frame: str) -> None:
    session = simulate(_scenario(frame=frame), seed=5)
    rec, fleet = write_session(session, tmp_path)
    reader = RecordingReader(rec)
    got: dict[str, list[RangeSample]] = defaultdict(list)
    decoders = {n: make_decoder(i.driver, i.options) for n, i in reader.devices.items()}
    for device, host_ns, item in decode_recording(reader):
        got[device].extend(decoders[device].measurements(item, host_ns))
    ids = session.uwb.layout.node_ids
    nlos_seen = 0
    for node in session.uwb.nodes:
        name = f"{node.robot}-uwb{node.node_id}"
        samples = got[name]
        # every frame decoded, every reported range equal to the simulated one (1 mm grid)
        want = [
            (n, ids[j], node.measured_m[n, j])
            for n in range(node.t_s.size)
            for j in np.flatnonzero(node.valid[n])
        ]
        assert len(samples) == len(want) > 0
        for s, (_, peer, rng_m) in zip(samples, want, strict=True):
            assert s.local_node_id == node.node_id
            assert s.peer_node_id == peer
            assert s.range_m == pytest.approx(rng_m, abs=5e-4)
        nlos_seen += int(node.nlos.sum())
        # dropouts and the maximum range really remove ranges
        assert not node.valid[node.true_m > 3.5].any()
        # host times strictly increase per device and start after the base
        times = [t for _, t, _ in reader.chunks([name])]
        assert times[0] > HOST_BASE_NS and all(np.diff(times) > 0)
    assert nlos_seen > 0  # the bodies do block some lines
    cfg = load_fleet_config(fleet)
    assert {d.name for d in cfg.devices} == set(reader.devices)
    assert reader.config_yaml == fleet.read_text()
    assert cfg.robot_of_node(10) == "b"


@pytest.mark.parametrize(
    "fmt", ["odometry", "local_position_ned", "wheel_distance", "pose", "ticks"]
)
def test_decoded_odometry_equals_simulated(tmp_path: Path, fmt: str) -> None:
    session = simulate(_scenario(fmt=fmt), seed=2)
    rec, _ = write_session(session, tmp_path)
    reader = RecordingReader(rec)
    name = "a-odom"
    dec = make_decoder(reader.devices[name].driver, reader.devices[name].options)
    samples: list[OdometrySample] = []
    for _, host_ns, data in reader.chunks([name]):
        for item in dec.feed(data, host_ns):
            samples.extend(dec.measurements(item, host_ns))
    track = session.odometry["a"]
    assert len(samples) == track.t_s.size
    inc = np.array([(s.dx_m, s.dy_m, s.dtheta_rad) for s in samples[1:]])
    tol = 2e-3 if fmt == "ticks" else 1e-4  # ticks quantize the wheel travel to 0.1 mm
    np.testing.assert_allclose(inc, track.increments, atol=tol)
    # the integrated decoded increments reproduce the simulated odometry pose
    pose = np.zeros(3)
    for row in inc:
        pose = compose(pose, row)
    np.testing.assert_allclose(pose[:2], track.pose[-1, :2], atol=20 * tol)


def _content_hash(rec: Path) -> str:
    reader = RecordingReader(rec)
    h = hashlib.sha256()
    for device, t_ns, data in reader.chunks():
        h.update(f"{device}:{t_ns}:".encode() + data)
    for topic, t_ns, obj in reader.json_messages("/"):
        h.update(f"{topic}:{t_ns}:{sorted(obj.items())}".encode())
    return h.hexdigest()


def test_same_seed_same_bytes(tmp_path: Path) -> None:
    sc = _scenario()
    a = write_session(simulate(sc, seed=7), tmp_path / "a", device_dir="/dev/x")
    b = write_session(simulate(sc, seed=7), tmp_path / "b", device_dir="/dev/x")
    c = write_session(simulate(sc, seed=8), tmp_path / "c", device_dir="/dev/x")
    assert _content_hash(a[0]) == _content_hash(b[0]) != _content_hash(c[0])
    assert a[1].read_bytes() == b[1].read_bytes()
    assert a[0].read_bytes() == b[0].read_bytes()  # the whole file, byte for byte
    # the raw device bytes are identical chunk by chunk
    sa, sb = simulate(sc, seed=7), simulate(sc, seed=7)
    assert all(sa.devices[n].chunks == sb.devices[n].chunks for n in sa.devices)


def test_a_longer_run_with_the_same_seed_has_the_same_bytes_over_the_shorter_span() -> None:
    # Every robot's odometry and every device's delivery has its own stream, and the UWB noise
    # its own per block of epochs: 30 s and 60 s of the paper's test case 2 are the same
    # robots, the same hardware and the same noise over the first 30 s (before, a robot's
    # odometry scale depended on how many samples the robots before it had drawn).
    sc = load_scenario("paper_tc2")
    short, long = (simulate(sc.with_duration(d), seed=3) for d in (30.0, 60.0))
    assert set(short.devices) == set(long.devices)
    for name, dev in short.devices.items():
        end_ns = dev.chunks[-1][0] - 200_000_000  # the last reads may differ (a split frame)
        head = [c for c in dev.chunks if c[0] < end_ns]
        assert long.devices[name].chunks[: len(head)] == head, name
    for rid in sc.robots:
        a, b = short.odometry[rid], long.odometry[rid]
        n = a.t_s.size
        assert (a.scale, a.heading_drift_rad_per_m) == (b.scale, b.heading_drift_rad_per_m)
        assert np.array_equal(a.t_s, b.t_s[:n]) and np.array_equal(a.pose, b.pose[:n]), rid


def test_a_robots_random_path_does_not_move_when_anothers_changes() -> None:
    # One path stream per robot: with one shared stream, r1's 41st waypoint shifted r2's and
    # r3's whole paths (by up to 6.6 m). The first robot keeps the former shared stream.
    from dataclasses import replace

    from sim.paths import make_trajectories

    sc = load_scenario("random_waypoints").with_duration(20.0)
    more = replace(sc, paths={**sc.paths, "r1": replace(sc.paths["r1"], count=41)})
    before, after = (simulate(s, seed=3).trajectories for s in (sc, more))
    assert not np.array_equal(before["r1"].pose, after["r1"].pose)
    for rid in ("r2", "r3"):
        assert np.array_equal(before[rid].pose, after[rid].pose), rid
    shared = make_trajectories(sc, dict.fromkeys(sc.robots, np.random.default_rng([3, 1])))
    assert np.array_equal(shared["r1"].pose, before["r1"].pose)


def test_read_splits_follow_each_port_kind_own_split_rate() -> None:
    # The odometry ports had taken the UWB model's split_rate: uwb.split_rate 0 left every
    # odometry frame whole only by accident, and 1.0 split every one of them.
    def reads(sc) -> tuple[int, int]:
        session = simulate(sc, seed=2)
        odo = sum(len(d.chunks) for d in session.devices.values() if d.config.driver != "linktrack")
        uwb = sum(len(d.chunks) for d in session.devices.values() if d.config.driver == "linktrack")
        return odo, uwb

    odo_whole, uwb_split = reads(
        _scenario(
            **{
                "  max_range_m: 3.5": "  max_range_m: 3.5\n  split_rate: 1.0",
                "odometry:\n": "odometry:\n  split_rate: 0.0\n",
            }
        )
    )
    odo_split, uwb_whole = reads(
        _scenario(
            **{
                "  max_range_m: 3.5": "  max_range_m: 3.5\n  split_rate: 0.0",
                "odometry:\n": "odometry:\n  split_rate: 1.0\n",
            }
        )
    )
    assert uwb_split > uwb_whole and odo_split > odo_whole
    frames = simulate(_scenario(), seed=2).odometry["a"].t_s.size
    assert odo_whole >= frames  # every odometry frame a read of its own (or more, heartbeats)


def test_odometry_integrates_to_truth_within_configured_error() -> None:
    sc = _scenario(
        **{
            "  format: odometry": "  format: odometry\n  scale_sigma: 0.03\n"
            "  heading_drift_rad_per_m: 0.0\n  noise_frac: 0.0\n"
            "  noise_rad_per_rad: 0.0\n  noise_rad_per_m: 0.0"
        }
    )
    track = simulate(sc, seed=11).odometry["a"]
    true_inc = between(track.true_pose[:-1], track.true_pose[1:])
    # only the scale error: the path length is off by exactly λ, headings are exact
    length_true = np.hypot(true_inc[:, 0], true_inc[:, 1]).sum()
    length_odom = np.hypot(track.increments[:, 0], track.increments[:, 1]).sum()
    assert length_odom / length_true == pytest.approx(track.scale, rel=1e-9)
    assert abs(track.scale - 1.0) > 1e-4
    rel_true = between(track.true_pose[0], track.true_pose[-1])
    np.testing.assert_allclose(track.pose[-1, 2], rel_true[2], atol=1e-9)
    err = np.hypot(*(track.pose[-1, :2] - rel_true[:2]))
    assert err <= abs(track.scale - 1.0) * length_true + 1e-9
    # with the default noise the end-point error stays within a few percent of the path
    noisy = simulate(_scenario(), seed=11).odometry["a"]
    end = between(noisy.true_pose[0], noisy.true_pose[-1])
    assert np.hypot(*(noisy.pose[-1, :2] - end[:2])) < 0.1 * length_true


def test_sim_cli_writes_recording_and_fleet(tmp_path: Path) -> None:
    out = tmp_path / "out"
    cmd = [
        sys.executable,
        "-m",
        "runtime.cli",
        "sim",
        "paper_tc1_0.3",
        "--out",
        str(out),
        "--seed",
        "3",
        "--duration",
        "2",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    reader = RecordingReader(out / "recording.mcap")
    assert set(reader.devices) == {d.name for d in load_fleet_config(out / "fleet.yaml").devices}
    truth = list(reader.json_messages("/truth/robot2"))
    assert truth and truth[0][2] == pytest.approx({"x": 3.5, "y": 3.0, "theta": 0.0})
    bad = tmp_path / "bad.yaml"
    text = SCENARIO.replace("FRAME", "node_frame3").replace("FORMAT", "pose")
    bad.write_text(text.replace("max_range_m: 3.5", "max_range_m: -1"))
    res = subprocess.run(
        [*cmd[:4], str(bad), "--out", str(out)], capture_output=True, text=True, check=False
    )
    assert res.returncode == 2
    assert f"{bad}:31: uwb.max_range_m:" in res.stderr


def test_every_preset_loads_and_runs_briefly() -> None:
    from sim.scenario import preset_names

    names = preset_names()
    assert {
        "paper_tc1_0.3",
        "paper_tc1_0.5",
        "paper_tc1_0.7",
        "paper_tc2",
        "murp_hexagon",
        "random_waypoints",
    } <= set(names)
    for name in names:
        session = simulate(load_scenario(name).with_duration(1.0), seed=0)
        assert all(d.chunks for d in session.devices.values()), name


def test_bench_sim_prints_json() -> None:
    import json

    cmd = [sys.executable, "-m", "runtime.cli", "bench", "sim", "--json", "--duration", "2"]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert (out["robots"], out["nodes"], out["uwb_rate_hz"]) == (3, 12, 50.0)
    assert out["uwb_frames"] == 12 * 100
    assert out["total_s"] >= out["simulate_s"] > 0


def test_a_failed_write_leaves_the_previous_session_as_it_was(tmp_path: Path, monkeypatch):
    # A full disk had left a new fleet.yaml beside a short recording.mcap, which replay
    # accepted with exit 0 (found in review): both are renamed into place when complete.
    import sim.session as sim_session

    sc = _scenario()
    rec, fleet = write_session(simulate(sc, seed=7), tmp_path, device_dir="/dev/x")
    before = rec.read_bytes(), fleet.read_bytes()

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sim_session, "truth_messages", full_disk)
    with pytest.raises(OSError, match="No space left"):
        write_session(simulate(sc, seed=8), tmp_path, device_dir="/dev/y")
    assert (rec.read_bytes(), fleet.read_bytes()) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fleet.yaml", "recording.mcap"]
