"""``relpose bench mavlink-udp``: many robots streaming MAVLink odometry over UDP loopback.

Each robot is a :class:`drivers.fake_odometry.UdpFakeAutopilot` (its own system id and thread)
sending to its own ``udpin:127.0.0.1:PORT`` device, read by the real
:class:`drivers.ports.PortReader` and decoded by :class:`drivers.mavlink_odometry.
MavlinkOdometryDecoder`, as the service does. Reported: epochs sent, samples received, lost,
discontinuities, message rate, decoder CPU time per message and the arrival latency (host
receive time minus the epoch's due time at the sender).
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import threading
import time

from drivers.fake_odometry import SquarePath, UdpFakeAutopilot
from drivers.mavlink_odometry import MESSAGE_SETS, MavlinkOdometryDecoder
from drivers.ports import PortReader
from runtime.commands.argtypes import positive_float, positive_int


class _Robot:
    """One receiving device: decoder, arrival times and decoder time, fed by a PortReader."""

    def __init__(self, system_id: int, message_set: str) -> None:
        self.decoder = MavlinkOdometryDecoder(message_set, system_id=system_id, wheel_base_m=0.3)
        self.lock = threading.Lock()
        self.samples: list[tuple[float, int]] = []  # (t_s, host_time_ns)
        self.decode_s = 0.0

    def on_chunk(self, data: bytes, host_time_ns: int) -> None:
        t0 = time.perf_counter()
        items = self.decoder.feed(data, host_time_ns)
        dt = time.perf_counter() - t0
        with self.lock:
            self.decode_s += dt
            self.samples.extend((it.sample.t_s, it.sample.host_time_ns) for it in items)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(args: argparse.Namespace) -> int:
    path = SquarePath(side_m=2.0, speed_mps=0.5, turn_rate_radps=1.0, laps=100)
    robots, readers, senders = [], [], []
    for i in range(args.robots):
        port = _free_port()
        robot = _Robot(i + 1, args.message_set)
        reader = PortReader(f"udpin:127.0.0.1:{port}", robot.on_chunk, name=f"robot{i + 1}")
        reader.start()
        robots.append(robot)
        readers.append(reader)
        senders.append(
            UdpFakeAutopilot(
                path,
                args.seconds,
                ("127.0.0.1", port),
                message_set=args.message_set,
                rate_hz=args.rate_hz,
                system_id=i + 1,
                wheel_base_m=0.3,
            )
        )
    deadline = time.monotonic() + 5.0
    while not all(r.stats()["connected"] for r in readers):
        if time.monotonic() > deadline:
            print("bench mavlink-udp: udpin sockets did not open", flush=True)
            return 2
        time.sleep(0.01)
    wall0 = time.monotonic()
    for s in senders:
        s.start()
    for s in senders:
        s.join()
    wall_s = time.monotonic() - wall0
    sent = sum(s.epochs_sent for s in senders)
    drain_end = time.monotonic() + 5.0  # the readers work off what the socket buffers hold
    while sum(len(r.samples) for r in robots) < sent and time.monotonic() < drain_end:
        time.sleep(0.01)
    for r in readers:
        r.stop()
    datagrams = sum(s.datagrams_sent for s in senders)
    received = sum(len(r.samples) for r in robots)
    messages = sum(r.decoder.counters()["messages"] for r in robots)
    latencies_ms = []
    for robot, sender in zip(robots, senders, strict=True):
        assert sender.start_monotonic_s is not None
        for t_s, host_ns in robot.samples:
            latencies_ms.append((host_ns / 1e9 - (sender.start_monotonic_s + t_s)) * 1e3)
    latencies_ms.sort()
    decode_s = sum(r.decode_s for r in robots)
    result = {
        "target": "mavlink-udp",
        "robots": args.robots,
        "rate_hz": args.rate_hz,
        "message_set": args.message_set,
        "seconds": args.seconds,
        "epochs_sent": sent,
        "samples_received": received,
        "lost": sent - received,
        "loss_fraction": round((sent - received) / sent, 6) if sent else 0.0,
        "discontinuities": sum(r.decoder.counters()["discontinuities"] for r in robots),
        "datagrams_sent": datagrams,
        "messages_decoded": messages,
        "messages_per_s": round(messages / wall_s, 1),
        "samples_per_s": round(received / wall_s, 1),
        "late_epochs_at_sender": sum(s.late_epochs for s in senders),
        "decode_us_per_message": round(decode_s / messages * 1e6, 2) if messages else None,
        "latency_ms_median": round(statistics.median(latencies_ms), 3) if latencies_ms else None,
        "latency_ms_p99": (
            round(latencies_ms[int(0.99 * (len(latencies_ms) - 1))], 3) if latencies_ms else None
        ),
        "wall_s": round(wall_s, 3),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0 if result["lost"] == 0 else 1


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add ``relpose bench mavlink-udp``."""
    p = bench_subparsers.add_parser(
        "mavlink-udp", help="N robots streaming MAVLink odometry over UDP loopback: loss, rate"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--robots", type=positive_int, default=10, help="robots (default 10)")
    p.add_argument(
        "--rate-hz", type=positive_float, default=50.0, help="epochs per second per robot"
    )
    p.add_argument(
        "--seconds", type=positive_float, default=10.0, help="stream duration (default 10)"
    )
    p.add_argument(
        "--message-set", choices=MESSAGE_SETS, default="odometry", help="MAVLink message set"
    )
    p.set_defaults(func=_run)
