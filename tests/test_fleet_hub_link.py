"""Fleet hub and link in-process: real decoders, real Session, real Zenoh sessions on loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.base import make_decoder
from drivers.records import RangeSample
from runtime.cli import main as cli_main
from runtime.commands.bench_fleet import bench_fleet
from runtime.fleet.codec import DeviceHealth, RobotHealth, encode_health, encode_ranges
from runtime.fleet.hub import Hub
from runtime.fleet.link import (
    FleetLink,
    check_id,
    estimate_key,
    free_ports,
    measurement_key,
    zenoh_config,
)
from runtime.session import Session
from tests.fleet_fixtures import circle_path, fleet_config, linktrack_chunks

KEY = bytes(range(32))


def encoded_messages(config, chunks):
    """What the robots would publish: (publisher, kind, payload) per decoded frame."""
    decoders = {d.name: make_decoder(d.driver, d.options) for d in config.devices}
    robot_of = {d.name: d.robot for d in config.devices}
    out = []
    for device, t, data in chunks:
        for item in decoders[device].feed(data, t):
            records = decoders[device].measurements(item, t)
            if records:
                out.append((robot_of[device], "ranges", encode_ranges(device, records), t))
    return out


def test_hub_matches_a_direct_session_on_the_same_records():
    config = fleet_config(extra="estimator: {latency_s: 0.1}\n")
    a, b = circle_path(150)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(4))
    direct = Session(config).feed_all(chunks)
    hub = Hub(config, latency_s=0.1)
    got = []
    for publisher, kind, payload, t in encoded_messages(config, chunks):
        got += hub.receive(publisher, kind, payload, t)
    got += hub.session.flush()
    assert len(got) == len(direct) > 200
    for e, d in zip(got, direct, strict=True):
        assert e == d  # float64 ranges on the wire: the same records, the same estimates


def test_hub_rejects_foreign_devices_and_bad_payloads_and_marks_silent_robots():
    config = fleet_config()
    hub = Hub(config, device_timeout_s=1.0)
    rng = RangeSample(0, 10, 3.0, -80, -78, 0, 0, 1_000_000_000)
    assert hub.receive("b", "ranges", encode_ranges("uwb0", [rng]), 0) == []  # uwb0 is a's
    assert hub.receive("a", "ranges", b"\x01\x01garbage", 0) == []
    assert hub.receive("a", "ranges", encode_ranges("uwb99", [rng]), 0) == []
    assert hub.receive("a", "status", b"", 0) == []
    health = RobotHealth("a", 3.0, (DeviceHealth("uwb0", True, 5, 0.25),), 7, 0)
    hub.receive("a", "health", encode_health(health), 0)
    hub.receive("b", "health", encode_health(health), 0)  # b claiming to be a
    assert dict(hub.counters) == {
        "foreign_device": 1, "undecodable": 1, "unknown_device": 1, "unknown_kind": 1,
        "foreign_health": 1,
    }  # fmt: skip
    assert hub.health == {"a": health}
    a, b = circle_path(200)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(1))
    messages = encoded_messages(config, chunks)
    out = []
    for publisher, kind, payload, t in messages:
        if publisher == "b" and 1_000_000_000 <= t < 2_500_000_000:
            continue  # b silent for 1.5 s: a keeps ranging to it, b is degraded
        out += [(t, e) for e in hub.receive(publisher, kind, payload, t)]
    silent = [e for t, e in out if 2_050_000_000 <= t < 2_450_000_000]
    assert silent and all(e.degraded for e in silent)
    assert not any(e.degraded for t, e in out if t < 1_950_000_000)
    recovered = [e for t, e in out if t > 2_550_000_000]
    assert recovered and not any(e.degraded for e in recovered)
    assert hub.status(3_900_000_000)["degraded"] == []


def test_a_robot_with_one_node_dead_is_not_degraded_while_the_hub_hears_it():
    # the hub's rule: degraded when none of the robot's devices was heard within its device
    # timeout; the session's own per-device marking (1 s) must not add to it
    config = fleet_config(extra="estimator: {latency_s: 0.1}\n")
    a, b = circle_path(150)
    chunks = [
        c for c in linktrack_chunks(config, a, b, np.random.default_rng(4)) if c[0] != "uwb13"
    ]
    hub = Hub(config, latency_s=0.1, device_timeout_s=5.0)
    got = []
    for publisher, kind, payload, t in encoded_messages(config, chunks):
        got += hub.receive(publisher, kind, payload, t)
    got += hub.flush(chunks[-1][1])
    assert got and not any(e.degraded for e in got)


def test_link_delivers_signed_messages_and_flags_a_skewed_clock():
    p_hub, p_fast, p_ok = free_ports(3)
    hub = FleetLink("t", "hub", KEY, listen=[f"tcp/127.0.0.1:{p_hub}"], clock_limit_s=0.05)
    got, in_flight, probed = [], [], set()

    def handler(k, o, received_ns):
        in_flight.append((hub.in_flight_ns(), received_ns))  # this message's, or older
        if o.payload == b"probe":
            probed.add(o.publisher)
        else:
            got.append((k, o.publisher, o.payload))

    hub.subscribe("relpose/t/*/ranges", handler)
    fast = FleetLink(
        "t", "fast", KEY, listen=[f"tcp/127.0.0.1:{p_fast}"],
        connect=[f"tcp/127.0.0.1:{p_hub}"], clock_ns=lambda: time.time_ns() + 200_000_000,
    )  # fmt: skip
    ok = FleetLink(
        "t", "ok", KEY, listen=[f"tcp/127.0.0.1:{p_ok}"], connect=[f"tcp/127.0.0.1:{p_hub}"]
    )
    try:
        deadline = time.monotonic() + 30
        while hub.peers() < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        # Connected is not subscribed: the hub's subscription reaches the publishers a while
        # later (no fixed sleep is enough on a slow host), and every counted message below
        # must arrive. Probe on the same key until each publisher has been heard.
        deadline = time.monotonic() + 10
        while probed != {"fast", "ok"} and time.monotonic() < deadline:
            for link in (fast, ok):
                link.put(measurement_key("t", link.member, "ranges"), b"probe")
            time.sleep(0.05)
        assert probed == {"fast", "ok"}, "the hub's subscription never reached the publishers"
        for k in range(20):
            fast.put(measurement_key("t", "fast", "ranges"), b"f%d" % k)
            ok.put(measurement_key("t", "ok", "ranges"), b"o%d" % k)
            time.sleep(0.01)
        ok.session.put(measurement_key("t", "ok", "ranges"), b"unsigned")
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (
            len(got) >= 40 and hub.verifier.counters["unauthenticated"] >= 1
        ):
            time.sleep(0.05)
        # the last callback may still be finishing: wait for it (a stamp never cleared keeps
        # this from None and fails below) instead of a fixed sleep
        deadline = time.monotonic() + 10
        while hub.in_flight_ns() is not None and time.monotonic() < deadline:
            time.sleep(0.05)
        idle = hub.in_flight_ns()
    finally:
        for link in (fast, ok, hub):
            link.close()
    # a message being handled is in flight, stamped no later than its receive time
    assert in_flight and all(t is not None and t <= r for t, r in in_flight)
    assert idle is None
    assert sorted({(k, p) for k, p, _ in got}) == [
        ("relpose/t/fast/ranges", "fast"), ("relpose/t/ok/ranges", "ok"),
    ]  # fmt: skip
    assert [p for _, pub, p in got if pub == "ok"] == [b"o%d" % k for k in range(20)]
    assert hub.verifier.counters["unauthenticated"] == 1
    assert hub.clock.flagged() == {"fast"}
    # sent - received = offset - latency: one clock, so the apparent offset is at most the
    # 200 ms skew exactly (0 for "ok"); below it by the smallest latency seen, which a slow
    # host makes tens of ms (the minimum over 20+ messages), hence only a loose lower bound
    assert 0.15 <= hub.clock.offset_s("fast") <= 0.2 + 1e-9
    assert -0.05 <= hub.clock.offset_s("ok") <= 1e-9


def test_key_expressions_and_config_validation():
    assert measurement_key("f", "r1", "odometry") == "relpose/f/r1/odometry"
    assert estimate_key("f", "r1", "r2") == "relpose/f/estimates/r1/r2"
    with pytest.raises(ValueError, match="unknown measurement kind"):
        measurement_key("f", "r1", "raw")
    with pytest.raises(ValueError, match=r"robot id 'a/b'"):
        check_id("a/b", "robot id")
    with pytest.raises(ValueError, match="zenoh endpoint 'localhost'"):
        zenoh_config(["localhost"], [])
    # out-of-range ports: a raw zenoh error without the endpoint (listen), a silent retry for
    # ever (connect)
    with pytest.raises(ValueError, match=r"'tcp/0.0.0.0:99999': port 99999 is not in 0-65535"):
        zenoh_config(["tcp/0.0.0.0:99999"], [])
    with pytest.raises(ValueError, match=r"'tcp/10.0.0.2:74470': port 74470 is not in 1-65535"):
        zenoh_config([], ["tcp/10.0.0.2:74470"])
    with pytest.raises(ValueError, match=r"'tcp/10.0.0.2:0': port 0 is not in 1-65535"):
        zenoh_config([], ["tcp/10.0.0.2:0"])
    zenoh_config(["tcp/127.0.0.1:0"], ["tcp/10.0.0.2:65535"])  # an ephemeral listen port


def test_cli_refuses_an_exposed_key_and_an_unknown_robot(tmp_path, capsys):
    cfg = tmp_path / "fleet.yaml"
    cfg.write_text(
        "robots:\n  - {id: a, body_height_m: 0.3, nodes: [{id: 0, offset_m: [0, 0, 0]}]}\n"
        "devices: []\n"
    )
    key = tmp_path / "fleet.key"
    assert cli_main(["fleet", "keygen", "--out", str(key)]) == 0
    assert key.stat().st_mode & 0o777 == 0o600
    assert cli_main(["fleet", "keygen", "--out", str(key)]) == 2  # never overwrites
    key.chmod(0o644)
    base = ["fleet", "run", "--config", str(cfg), "--key", str(key), "--duration", "0.1"]
    assert cli_main([*base, "--robot", "a"]) == 2
    assert "fleet.key: mode 0644" in capsys.readouterr().err
    key.chmod(0o600)
    assert cli_main([*base, "--robot", "zz"]) == 2
    assert "robot 'zz' is not in the config" in capsys.readouterr().err
    for flag, value, message in (
        ("--window", "0", "--window 0.0: must be a finite number of seconds > 0"),
        ("--device-timeout", "-1", "--device-timeout -1.0: must be a finite number of seconds"),
        ("--clock-limit", "nan", "--clock-limit nan: must be a finite number"),
        ("--latency", "-0.1", "--latency -0.1: must be a finite number of seconds > 0"),
        ("--latency", "0", "--latency 0.0: must be a finite number of seconds > 0"),
        ("--duration", "0", "--duration 0.0: must be > 0"),
    ):
        assert cli_main([*base, "--robot", "a", flag, value]) == 2
        assert message in capsys.readouterr().err


def test_bench_fleet_delivers_everything_at_small_scale():
    result = bench_fleet(robots=2, rate_hz=20.0, seconds=0.5, nodes=2)
    assert result["peers_connected"] == 2
    assert result["sent"] == 2 * 10 * 3
    assert result["received"] == result["sent"] and result["lost"] == 0
    assert result["rejected"] == 0
    assert result["records_per_s"] > 0


def test_a_publisher_stamping_ahead_loses_its_own_records_not_the_fleets():
    """Robot b's clock 0.2 s ahead (inside the 5 s message window): its records, stamped
    further ahead of their arrival than the latency bound, are refused and counted; they
    had closed the hub's epochs early, and every range of robot a arrived late."""
    config = fleet_config()
    a, b = circle_path(300)
    chunks = linktrack_chunks(config, a, b, np.random.default_rng(4))
    robot_of = {d.name: d.robot for d in config.devices}
    decoders = {d.name: make_decoder(d.driver, d.options) for d in config.devices}
    hub = Hub(config, latency_s=0.1)
    for device, t, data in chunks:  # arrival in true time order
        stamp = t + (200_000_000 if robot_of[device] == "b" else 0)
        for item in decoders[device].feed(data, stamp):
            records = decoders[device].measurements(item, stamp)
            if records:
                hub.receive(robot_of[device], "ranges", encode_ranges(device, records), t)
    hub.flush(chunks[-1][1])
    batcher = hub.session.batcher.counters
    assert batcher["late_ranges"] == 0 and batcher["ranges"] == 4800  # all of robot a's
    assert hub.counters["records_ahead"] == 4800  # all of robot b's


def test_a_payload_mixing_nodes_is_refused_not_batched_under_the_other_node():
    """A device's payload whose ranges name two local nodes (only a forged or broken
    publisher sends one) is a node id mismatch; its second node's ranges were batched as
    that node's, whichever robot carries it."""
    config = fleet_config()
    hub = Hub(config, latency_s=0.1)
    ranges = [RangeSample(0, 10, 2.0, 0.0, 0.0, 1, 1, 1_000_000_000),
              RangeSample(11, 0, 2.0, 0.0, 0.0, 1, 1, 1_000_000_000)]  # fmt: skip
    hub.receive("a", "ranges", encode_ranges("uwb0", ranges), 1_000_000_000)
    assert hub.session.counters["node_id_mismatch"] == 1
    assert hub.session.batcher.counters["ranges"] == 0
