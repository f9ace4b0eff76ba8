"""``relpose bench fleet``: N robots publishing measurements to a hub over Zenoh on loopback.

Each robot is its own Zenoh session (peer mode, multicast scouting off, its own TCP endpoint
on 127.0.0.1, connected to the hub's) and sends, every epoch, one signed ranges message per
UWB node (the ranges of that node to every node of the other robots, as a LinkTrack frame
carries) and one odometry message. The hub verifies (HMAC, replay check) and decodes each
message. Reported: messages sent and received, sustained rates, loss, and the added latency
from sealing on the robot to decoded on the hub (p50, p99, max). Before the stream each robot
probes (uncounted) until the hub hears it; after it, what has not arrived within ``wait_s``
is lost. Everything runs in one Python process, so publishers and hub share one interpreter:
the figures are an upper bound on the link's own cost.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from typing import Any

import numpy as np

from drivers.records import OdometrySample, RangeSample
from runtime.commands.argtypes import positive_float, positive_int
from runtime.fleet.auth import Opened
from runtime.fleet.codec import decode_odometry, decode_ranges, encode_odometry, encode_ranges
from runtime.fleet.link import FleetLink, free_ports, measurement_key

FLEET = "bench"
_KEY = bytes(range(32))


def bench_fleet(
    robots: int = 10,
    rate_hz: float = 50.0,
    seconds: float = 5.0,
    nodes: int = 4,
    *,
    wait_s: float = 30.0,
) -> dict[str, Any]:
    """Run the benchmark; return the figures (see the module docstring). ``wait_s`` bounds
    each wait outside the timed stream: for the peers, for the hub's subscription to reach
    every robot, and for the last messages to arrive (only a failing run waits that long)."""
    if robots < 1 or rate_hz <= 0 or seconds <= 0 or nodes < 1:
        raise ValueError("robots, rate, seconds and nodes must be positive")
    ports = free_ports(robots + 1)
    hub_ep = f"tcp/127.0.0.1:{ports[0]}"
    hub = FleetLink(FLEET, "hub", _KEY, listen=[hub_ep])
    latencies_ns: list[int] = []
    received = {"ranges": 0, "odometry": 0, "records": 0, "bytes": 0}
    probed: set[str] = set()  # robots whose probe reached the hub
    lock = threading.Lock()

    def on_message(key_expr: str, opened: Opened, _received_ns: int) -> None:
        kind = key_expr.rsplit("/", 1)[1]
        if kind == "health":  # a probe (below), not counted
            with lock:
                probed.add(opened.publisher)
            return
        decode = decode_ranges if kind == "ranges" else decode_odometry
        _, records = decode(opened.payload)
        done_ns = time.time_ns()
        with lock:
            latencies_ns.append(done_ns - opened.timestamp_ns)
            received[kind] += 1
            received["records"] += len(records)
            received["bytes"] += len(opened.payload)

    hub.subscribe(f"relpose/{FLEET}/*/*", on_message)
    members = [
        FleetLink(FLEET, f"r{k}", _KEY, listen=[f"tcp/127.0.0.1:{ports[k + 1]}"], connect=[hub_ep])
        for k in range(robots)
    ]
    try:
        deadline = time.monotonic() + wait_s
        while hub.peers() < robots and time.monotonic() < deadline:
            time.sleep(0.05)
        peers = hub.peers()
        # Connected is not subscribed: the hub's subscription reaches each robot a while later
        # (a fixed sleep is too short on a slow host, and a message put before is lost).
        # Every robot probes (on its health key, the same subscription) until it is heard.
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            with lock:
                waiting = [link for link in members if link.member not in probed]
            if not waiting:
                break
            for link in waiting:
                link.put(measurement_key(FLEET, link.member, "health"), b"probe")
            time.sleep(0.05)
        period_s = 1.0 / rate_hz
        epochs = round(seconds * rate_hz)
        sent, late_ticks = 0, 0
        t_start = time.monotonic()
        for k in range(epochs):
            due = t_start + k * period_s
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period_s:
                late_ticks += 1
            now_ns = time.time_ns()
            for r, link in enumerate(members):
                for n in range(nodes):
                    node = r * nodes + n
                    ranges = [
                        RangeSample(node, peer, 3.0 + 0.001 * peer, -80.0, -78.0, k * 20, k * 20,
                                    now_ns)
                        for peer in range(robots * nodes)
                        if peer // nodes != r
                    ]  # fmt: skip
                    link.put(measurement_key(FLEET, link.member, "ranges"),
                             encode_ranges(f"uwb{node}", ranges))  # fmt: skip
                odo = OdometrySample(k * period_s, 0.01 * k, 0.0, 0.0, 0.01, 0.0, 0.0, None,
                                     False, now_ns)  # fmt: skip
                link.put(measurement_key(FLEET, link.member, "odometry"),
                         encode_odometry(f"odom{r}", [odo]))  # fmt: skip
                sent += nodes + 1
        wall_s = time.monotonic() - t_start
        # drain: until everything sent has arrived (a deadline, not a fixed sleep: a slow
        # host may take longer, and what is still missing after it is lost)
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            with lock:
                if received["ranges"] + received["odometry"] >= sent:
                    break
            time.sleep(0.02)
    finally:
        for link in members:
            link.close()
        hub.close()
    with lock:
        lat_ms = np.array(latencies_ns, dtype=float) / 1e6
        got = received["ranges"] + received["odometry"]
        stats = dict(received)
    p50, p99 = np.percentile(lat_ms, [50, 99]) if len(lat_ms) else (float("nan"),) * 2
    return {
        "robots": robots,
        "rate_hz": rate_hz,
        "nodes_per_robot": nodes,
        "messages_per_robot_epoch": nodes + 1,
        "seconds": round(wall_s, 3),
        "peers_connected": peers,
        "robots_heard_before_stream": len(probed),  # fewer: the hub's subscription was late
        "sent": sent,
        "received": got,
        "lost": sent - got,
        "rejected": sum(v for k, v in hub.verifier.counters.items() if k != "accepted"),
        "offered_msg_per_s": round(robots * rate_hz * (nodes + 1), 1),
        "sustained_msg_per_s": round(got / wall_s, 1),
        "records_per_s": round(stats["records"] / wall_s, 1),
        "payload_bytes_per_s": round(stats["bytes"] / wall_s, 1),
        "publisher_late_ticks": late_ticks,
        "latency_ms": {"p50": round(float(p50), 3), "p99": round(float(p99), 3),
                       "max": round(float(lat_ms.max()), 3) if len(lat_ms) else None},
    }  # fmt: skip


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose bench fleet``."""
    p = bench_subparsers.add_parser(
        "fleet", help="N robots publishing signed measurements to a hub over Zenoh: rate, p99"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--robots", type=positive_int, default=10, help="robots (default 10)")
    p.add_argument(
        "--rate-hz", type=positive_float, default=50.0, help="epochs per second per robot"
    )
    p.add_argument(
        "--seconds", type=positive_float, default=5.0, help="stream duration (default 5)"
    )
    p.add_argument("--nodes", type=positive_int, default=4, help="UWB nodes per robot (default 4)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    result = bench_fleet(args.robots, args.rate_hz, args.seconds, args.nodes)
    if args.json:
        print(json.dumps(result))
    else:
        lat = result["latency_ms"]
        print(
            f"{result['robots']} robots at {result['rate_hz']:g} Hz: sent {result['sent']}, "
            f"received {result['received']}, lost {result['lost']}; "
            f"{result['sustained_msg_per_s']:.0f} msg/s of {result['offered_msg_per_s']:.0f} "
            f"offered; added latency p50 {lat['p50']:.2f} ms p99 {lat['p99']:.2f} ms"
        )
    return 0
