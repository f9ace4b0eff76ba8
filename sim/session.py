"""A simulated session: truth, sensor models and the exact bytes every device would send.

:func:`simulate` runs a scenario with a seed and returns a :class:`Session` holding the
trajectories, the UWB and odometry simulations and, per device, the chunks of bytes with
their host receive times. :func:`write_session` writes ``recording.mcap`` (through
:class:`drivers.recording.RecordingWriter`: raw chunks per device, ground truth on
``/truth/<robot>``, the simulator's drawn constants on ``/sim/parameters``) and ``fleet.yaml``
(loadable by :func:`runtime.config.load_fleet_config`). Same scenario and seed, same bytes.
"""

from __future__ import annotations

import importlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.mavlink_odometry import MavlinkOdometryEncoder
from drivers.recording import RecordingWriter
from drivers.serial_odometry import encode_pose_sentence, encode_ticks_sentence, wheel_travel
from runtime.config import ConfigError, DeviceConfig, FleetConfig, parse_fleet_config
from sim.odometry_model import OdometryTrack, simulate_odometry
from sim.paths import Trajectory, make_trajectories
from sim.scenario import Scenario
from sim.uwb_model import FleetLayout, NodeRanges, UwbSimulation, simulate_ranges

HOST_BASE_NS = 1_000_000_000  # host receive times start 1 s into the recording's time base
UWB_BAUD = 921600
ODOMETRY_BAUD = 115200
_BITS_PER_BYTE = 10  # 8N1
_MAVLINK_FORMATS = ("odometry", "local_position_ned", "wheel_distance")
# independent random streams, so that changing one model does not reshuffle the others
_STREAM_PATHS, _STREAM_UWB, _STREAM_ODOM, _STREAM_CLOCKS = 1, 2, 3, 4


@dataclass
class DeviceStream:
    """One simulated device: its config entry and its chunks ``(host_time_ns, bytes)``."""

    config: DeviceConfig
    chunks: list[tuple[int, bytes]] = field(default_factory=list)


@dataclass
class Session:
    """Everything one simulation run produced."""

    scenario: Scenario
    seed: int
    trajectories: dict[str, Trajectory]
    uwb: UwbSimulation
    odometry: dict[str, OdometryTrack]
    devices: dict[str, DeviceStream]
    clock_offsets_s: dict[str, float]

    def fleet_config(self, device_dir: str | Path) -> FleetConfig:
        """The fleet config of this session with every device URL under ``device_dir``."""
        return parse_fleet_config(fleet_yaml(self, device_dir), "<sim>")

    def parameters(self) -> dict[str, Any]:
        """The simulator's drawn constants (JSON-ready): biases, scales, phases, offsets."""
        lay = self.uwb.layout
        return {
            "seed": self.seed,
            "scenario": self.scenario.name,
            "duration_s": self.scenario.duration_s,
            "node_bias_m": {
                str(i): float(b) for i, b in zip(lay.node_ids, self.uwb.node_bias_m, strict=True)
            },
            "node_phase_s": {
                str(i): float(p) for i, p in zip(lay.node_ids, self.uwb.phase_s, strict=True)
            },
            "odometry_scale": {r: o.scale for r, o in self.odometry.items()},
            "odometry_heading_drift_rad_per_m": {
                r: o.heading_drift_rad_per_m for r, o in self.odometry.items()
            },
            "clock_offset_s": dict(self.clock_offsets_s),
            "host_base_ns": HOST_BASE_NS,
        }


def uwb_device_name(robot: str, node_id: int) -> str:
    """Device name of a node's port."""
    return f"{robot}-uwb{node_id}"


def odometry_device_name(robot: str) -> str:
    """Device name of a robot's odometry port."""
    return f"{robot}-odom"


def _linktrack_encoder(frame: str) -> Any:
    try:
        linktrack = importlib.import_module("drivers.linktrack")
    except ImportError as exc:
        raise RuntimeError(f"drivers.linktrack is not available: {exc}") from exc
    return getattr(linktrack, f"encode_{frame}")


def _host_times(
    t_s: np.ndarray,
    sizes: np.ndarray,
    baud: int,
    latency_s: float,
    jitter_s: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Host receive times (ns) of frames sampled at ``t_s``: transmission + latency + jitter,
    kept strictly increasing (a serial port delivers in order)."""
    tx = sizes * _BITS_PER_BYTE / baud
    jitter = np.abs(rng.normal(0.0, jitter_s, t_s.shape)) if jitter_s > 0 else 0.0
    host = HOST_BASE_NS + np.round((t_s + tx + latency_s + jitter) * 1e9).astype(np.int64)
    # strictly increasing: a later frame cannot arrive before an earlier one
    host = np.maximum.accumulate(host - np.arange(host.size)) + np.arange(host.size)
    return host


def _chunked(
    frames: list[bytes],
    host_ns: np.ndarray,
    baud: int,
    split_rate: float,
    rng: np.random.Generator,
) -> list[tuple[int, bytes]]:
    """Frames as serial reads deliver them: usually whole, sometimes split in two reads."""
    n = len(frames)
    u = rng.random((n, 2))  # one draw per frame: prefixes of the stream stay the same
    split = u[:, 0] < split_rate
    cut_u = u[:, 1]
    out: list[tuple[int, bytes]] = []
    prev = -1
    byte_ns = _BITS_PER_BYTE * 1e9 / baud
    for k, (data, h) in enumerate(zip(frames, host_ns.tolist(), strict=True)):
        if split[k] and len(data) > 1:
            cut = 1 + int(cut_u[k] * (len(data) - 1))
            h1 = max(prev + 1, h - int((len(data) - cut) * byte_ns))
            out.append((h1, data[:cut]))
            out.append((max(h, h1 + 1), data[cut:]))
            prev = max(h, h1 + 1)
        else:
            h = max(h, prev + 1)
            out.append((h, data))
            prev = h
    return out


def _uwb_frames(
    node: NodeRanges, node_ids: tuple[int, ...], frame: str, local_off_s: float, sys_off_s: float
) -> list[bytes]:
    encode = _linktrack_encoder(frame)
    local_ms = (np.round((node.t_s + local_off_s) * 1000).astype(np.int64) & 0xFFFFFFFF).tolist()
    system_ms = (np.round((node.t_s + sys_off_s) * 1000).astype(np.int64) & 0xFFFFFFFF).tolist()
    meas = node.measured_m.tolist()
    fp = node.fp_rssi_db.tolist()
    rx = node.rx_rssi_db.tolist()
    valid = node.valid
    frames = []
    for n in range(len(local_ms)):
        cols = np.flatnonzero(valid[n]).tolist()
        mrow, frow, rrow = meas[n], fp[n], rx[n]
        peers = [(node_ids[j], mrow[j], frow[j], rrow[j]) for j in cols]
        frames.append(
            encode(node.node_id, peers, local_time_ms=local_ms[n], system_time_ms=system_ms[n])
        )
    return frames


def _odometry_frames(track: OdometryTrack, scenario: Scenario, clock_off_s: float) -> list[bytes]:
    model = scenario.odometry
    t_dev = (track.t_s + clock_off_s).tolist()
    pose = track.pose.tolist()
    fmt = model.format
    if fmt in _MAVLINK_FORMATS:
        enc = MavlinkOdometryEncoder(
            fmt, wheel_base_m=model.wheel_base_m if fmt == "wheel_distance" else None
        )
        frames = []
        next_hb = -math.inf
        for t, (x, y, th) in zip(t_dev, pose, strict=True):
            data = enc.encode(t, x, y, th)
            if t >= next_hb:  # 1 Hz heartbeat, as autopilots send
                data = enc.heartbeat() + data
                next_hb = t + 1.0
            frames.append(data)
        return frames
    if fmt == "pose":
        dt = np.diff(track.t_s)
        v = np.concatenate([[0.0], np.hypot(track.increments[:, 0], track.increments[:, 1]) / dt])
        w = np.concatenate([[0.0], track.increments[:, 2] / dt]).tolist()
        return [
            encode_pose_sentence(t, x, y, th, v=vi, omega=wi)
            for t, (x, y, th), vi, wi in zip(t_dev, pose, v.tolist(), w, strict=True)
        ]
    travel = np.array(
        [wheel_travel(dx, dy, dth, model.wheel_base_m) for dx, dy, dth in track.increments]
    ).reshape(-1, 2)
    cum = np.vstack([[0.0, 0.0], np.cumsum(travel, axis=0)])
    ticks = np.round(cum * model.ticks_per_m).astype(np.int64).tolist()
    return [
        encode_ticks_sentence(t, left, right) for t, (left, right) in zip(t_dev, ticks, strict=True)
    ]


def _odometry_device(robot: str, scenario: Scenario, url: str) -> DeviceConfig:
    model = scenario.odometry
    fmt = model.format
    if fmt in _MAVLINK_FORMATS:
        options: dict[str, Any] = {"message_set": fmt}
        if fmt == "wheel_distance":
            options["wheel_base_m"] = model.wheel_base_m
        driver = "mavlink"
    elif fmt == "pose":
        driver, options = "serial-odometry", {"source": "pose"}
    else:
        driver = "serial-odometry"
        options = {
            "source": "ticks",
            "ticks_per_m": model.ticks_per_m,
            "wheel_base_m": model.wheel_base_m,
        }
    return DeviceConfig(
        odometry_device_name(robot), driver, url, ODOMETRY_BAUD, robot, options, None
    )


def _check_link(scenario: Scenario, section: str, what: str, bytes_per_s: float, baud: int) -> None:
    """ConfigError at the section's rate when the port cannot carry the stream: a real serial
    link delivers at most baud / 10 bytes per second (8N1), so more would arrive impossibly."""
    capacity = baud / _BITS_PER_BYTE
    if bytes_per_s > capacity:
        rate = getattr(scenario, section).rate_hz
        raise ConfigError(
            scenario.source,
            scenario.line_of(f"{section}.rate_hz"),
            f"{section}.rate_hz",
            f"{what} at {rate:g} Hz need {bytes_per_s * _BITS_PER_BYTE:.0f} bit/s, more than "
            f"the {baud} baud port carries; at most {rate * capacity / bytes_per_s:.0f} Hz",
        )


def _check_uwb_link(scenario: Scenario) -> None:
    """The largest frame a node can send (every node it may hear) must fit the UWB port."""
    layout = FleetLayout.from_scenario(scenario)
    same = layout.robot_index[:, None] == layout.robot_index[None, :]
    hears = ~np.eye(len(layout.node_ids), dtype=bool) & (scenario.uwb.intra_robot | ~same)
    peers = int(hears.sum(axis=1).max())
    frame = _linktrack_encoder(scenario.uwb.frame)(
        0, [(1, 0.0, 0.0, 0.0)] * peers, local_time_ms=0, system_time_ms=0
    )
    what = f"{scenario.uwb.frame} frames of {len(frame)} bytes ({peers} peers)"
    _check_link(scenario, "uwb", what, len(frame) * scenario.uwb.rate_hz, UWB_BAUD)


def _delivery_streams(seed: int, device: int) -> tuple[np.random.Generator, np.random.Generator]:
    """A device's own streams for its arrival jitter and its read splits."""
    jitter, split = (np.random.default_rng([seed, _STREAM_CLOCKS, device, k]) for k in (0, 1))
    return jitter, split


def simulate(
    scenario: Scenario, seed: int = 0, device_dir: str | Path = "/dev/relpose-sim"
) -> Session:
    """Run a scenario: truth, UWB ranging, odometry and every device's byte chunks.

    ConfigError (at the sensor's rate in the scenario file) when a device's stream would need
    more than its serial port's baud rate."""
    _check_uwb_link(scenario)
    # One stream per robot (paths, odometry) and per device (delivery): a robot's path and
    # odometry constants and a device's timing do not depend on the others' paths or on how
    # long they ran, so a longer simulation with the same seed has the same bytes over the
    # shorter's span (the first robot's path stream is the former shared one: numpy seeds
    # [s, 1] and [s, 1, 0] alike).
    paths_rng = {
        rid: np.random.default_rng([seed, _STREAM_PATHS, k])
        for k, rid in enumerate(scenario.robots)
    }
    trajectories = make_trajectories(scenario, paths_rng)
    uwb = simulate_ranges(scenario, trajectories, np.random.default_rng([seed, _STREAM_UWB]))
    odometry = {
        rid: simulate_odometry(
            rid, trajectories[rid], scenario.odometry, scenario.duration_s,
            np.random.default_rng([seed, _STREAM_ODOM, k]),
        )
        for k, rid in enumerate(scenario.robots)
    }  # fmt: skip
    clk = np.random.default_rng([seed, _STREAM_CLOCKS])  # the clock offsets, all first
    device_dir = Path(device_dir)
    um, om = scenario.uwb, scenario.odometry
    sys_off = float(clk.uniform(0.0, um.clock_offset_max_s))
    node_offs = clk.uniform(0.0, um.clock_offset_max_s, len(uwb.nodes)).tolist()
    odom_offs = clk.uniform(0.0, om.clock_offset_max_s, len(odometry)).tolist()
    devices: dict[str, DeviceStream] = {}
    offsets: dict[str, float] = {"uwb_system_time": sys_off}
    for i, (node, off) in enumerate(zip(uwb.nodes, node_offs, strict=True)):
        name = uwb_device_name(node.robot, node.node_id)
        offsets[name] = off
        frames = _uwb_frames(node, uwb.layout.node_ids, um.frame, off, sys_off)
        sizes = np.array([len(f) for f in frames], dtype=float)
        jitter, split = _delivery_streams(seed, 1 + i)
        host = _host_times(node.t_s, sizes, UWB_BAUD, um.latency_s, um.jitter_s, jitter)
        cfg = DeviceConfig(
            name, "linktrack", str(device_dir / name), UWB_BAUD, node.robot, {}, node.node_id
        )
        devices[name] = DeviceStream(cfg, _chunked(frames, host, UWB_BAUD, um.split_rate, split))
    for i, ((rid, track), off) in enumerate(zip(odometry.items(), odom_offs, strict=True)):
        name = odometry_device_name(rid)
        offsets[name] = off
        frames = _odometry_frames(track, scenario, off)
        sizes = np.array([len(f) for f in frames], dtype=float)
        span_s = track.t_s[-1] - track.t_s[0] + 1.0 / om.rate_hz
        what = f"{om.format} messages of {sizes.mean():.0f} bytes on average"
        _check_link(scenario, "odometry", what, sizes.sum() / span_s, ODOMETRY_BAUD)
        jitter, split = _delivery_streams(seed, 1 + len(uwb.nodes) + i)
        host = _host_times(track.t_s, sizes, ODOMETRY_BAUD, om.latency_s, om.jitter_s, jitter)
        cfg = _odometry_device(rid, scenario, str(device_dir / name))
        devices[name] = DeviceStream(
            cfg, _chunked(frames, host, ODOMETRY_BAUD, om.split_rate, split)
        )
    return Session(scenario, seed, trajectories, uwb, odometry, devices, offsets)


def fleet_yaml(session: Session, device_dir: str | Path) -> str:
    """Fleet config YAML of a session (robots, nodes, devices under ``device_dir``)."""
    device_dir = Path(device_dir)
    devices = tuple(
        DeviceConfig(
            d.config.name,
            d.config.driver,
            str(device_dir / d.config.name),
            d.config.baudrate,
            d.config.robot,
            dict(d.config.options),
            d.config.node_id,
        )
        for d in session.devices.values()
    )
    cfg = FleetConfig(
        robots=dict(session.scenario.robots),
        devices=devices,
        estimator={"epoch_period_s": 1.0 / session.scenario.uwb.rate_hz},
        outputs={},
        recording={},
    )
    header = (
        f"# relpose fleet config written by `relpose sim` for scenario "
        f"{session.scenario.name!r}, seed {session.seed}\n"
    )
    return header + cfg.to_yaml()


def truth_messages(session: Session) -> list[tuple[int, str, dict[str, float]]]:
    """Ground truth ``(time_ns, topic, {"x", "y", "theta"})`` at the truth rate."""
    out = []
    end = session.scenario.duration_s + 1e-9
    for rid, traj in session.trajectories.items():
        keep = traj.t_s <= end
        times = (HOST_BASE_NS + np.round(traj.t_s[keep] * 1e9)).astype(np.int64).tolist()
        for t_ns, (x, y, th) in zip(times, traj.pose[keep].tolist(), strict=True):
            out.append((t_ns, f"/truth/{rid}", {"x": x, "y": y, "theta": th}))
    return out


def write_session(
    session: Session, out_dir: str | Path, device_dir: str | Path | None = None
) -> tuple[Path, Path]:
    """Write ``out_dir/recording.mcap`` and ``out_dir/fleet.yaml``; returns both paths.

    Device URLs in the fleet config point at ``device_dir`` (default ``out_dir/dev``), where
    :mod:`sim.live` creates the fake devices.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device_dir = Path(device_dir) if device_dir is not None else (out_dir / "dev").absolute()
    text = fleet_yaml(session, device_dir)
    fleet_path = out_dir / "fleet.yaml"
    rec_path = out_dir / "recording.mcap"
    # under temporary names, renamed when complete: a failed write (a full disk) leaves the
    # previous session as it was, not a short recording that replays and scores
    part = out_dir / ".recording.part.mcap"
    try:
        _write_recording(session, part, text, device_dir)
    except BaseException:
        part.unlink(missing_ok=True)
        raise
    fleet_part = out_dir / ".fleet.yaml.part"
    fleet_part.write_text(text, encoding="utf-8")
    os.replace(part, rec_path)
    os.replace(fleet_part, fleet_path)
    return rec_path, fleet_path


def _write_recording(session: Session, path: Path, text: str, device_dir: Path) -> None:
    """The session's recording: every device's chunks and the truth, in log-time order."""
    metadata = {
        "generator": "relpose sim",
        "scenario": session.scenario.name,
        "seed": str(session.seed),
        "duration_s": repr(session.scenario.duration_s),
    }
    names = list(session.devices)
    times: list[int] = []
    kinds: list[int] = []
    index: list[int] = []
    for di, name in enumerate(names):
        for ci, (t_ns, _) in enumerate(session.devices[name].chunks):
            times.append(t_ns)
            kinds.append(di)
            index.append(ci)
    truth = truth_messages(session)
    for ti, (t_ns, _, _) in enumerate(truth):
        times.append(t_ns)
        kinds.append(-1)
        index.append(ti)
    order = np.lexsort((np.array(index), np.array(kinds), np.array(times, dtype=np.int64)))
    with RecordingWriter(
        path,
        metadata=metadata,
        config_yaml=text,
        flush_interval_s=math.inf,
        attachment_time_ns=HOST_BASE_NS,
    ) as writer:
        for name in names:
            c = session.devices[name].config
            writer.add_device(
                name,
                driver=c.driver,
                robot=c.robot,
                port=str(device_dir / name),
                baudrate=c.baudrate,
                options=c.options,
            )
        writer.write_json("/sim/parameters", HOST_BASE_NS, session.parameters())
        chunk_lists = [session.devices[n].chunks for n in names]
        for k in order.tolist():
            kind = kinds[k]
            if kind < 0:
                t_ns, topic, obj = truth[index[k]]
                writer.write_json(topic, t_ns, obj)
            else:
                t_ns, data = chunk_lists[kind][index[k]]
                writer.write_chunk(names[kind], t_ns, data)
