"""Shared test helpers: a small two-robot fleet and LinkTrack bytes for it."""

from __future__ import annotations

import numpy as np

from drivers.linktrack import encode_node_frame3
from runtime.config import parse_fleet_config
from runtime.geometry import between, node_ranges

SQUARE = [(0.25, 0.25), (-0.25, 0.25), (-0.25, -0.25), (0.25, -0.25)]


def fleet_yaml(urls: dict[int, str] | None = None, extra: str = "") -> str:
    """Robots "a" (nodes 0-3) and "b" (nodes 10-13), one LinkTrack device per node."""
    lines = ["robots:"]
    for robot, first in (("a", 0), ("b", 10)):
        lines += [f"  - id: {robot}", "    body_height_m: 0.3", "    nodes:"]
        lines += [
            f"      - {{id: {first + k}, offset_m: [{x}, {y}, 0.0]}}"
            for k, (x, y) in enumerate(SQUARE)
        ]
    lines.append("devices:")
    for robot, first in (("a", 0), ("b", 10)):
        for k in range(4):
            node = first + k
            url = (urls or {}).get(node, f"loop://{node}")
            lines += [
                f"  - {{name: uwb{node}, driver: linktrack, url: '{url}', robot: {robot},"
                f" node_id: {node}}}"
            ]
    return "\n".join(lines) + "\n" + extra


def fleet_config(urls: dict[int, str] | None = None, extra: str = ""):
    return parse_fleet_config(fleet_yaml(urls, extra), "<test fleet>")


def circle_path(n: int, period_s: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """World poses of "a" (static at the origin) and "b" (driving a circle), one per epoch."""
    a = np.zeros((n, 3))
    ang = 0.2 * period_s * np.arange(n)  # 0.2 rad/s
    b = np.c_[3 + 1.5 * np.cos(ang), 1 + 1.5 * np.sin(ang), ang + np.pi / 2]
    return a, b


def linktrack_chunks(config, a: np.ndarray, b: np.ndarray, rng, sigma_m=0.03, period_ns=20_000_000):
    """``(device, host_time_ns, bytes)``: every node reports its ranges once per epoch."""
    ids_a, pos_a = config.node_positions("a")
    ids_b, pos_b = config.node_positions("b")
    chunks = []
    for k in range(len(a)):
        rel = between(a[k], b[k])
        ia, ib = (g.ravel() for g in np.meshgrid(range(4), range(4), indexing="ij"))
        r = node_ranges(rel, pos_a, pos_b, ia, ib).reshape(4, 4)
        r = r + rng.normal(0, sigma_m, r.shape)
        t0 = k * period_ns + 1_000_000
        for n in range(4):  # nodes of a: row n
            peers = [(ids_b[m], float(r[n, m]), -80.0, -78.0) for m in range(4)]
            frame = encode_node_frame3(ids_a[n], peers, local_time_ms=k * 20, system_time_ms=k * 20)
            chunks.append((f"uwb{ids_a[n]}", t0 + n * 1000, frame))
        for m in range(4):  # nodes of b: column m
            peers = [(ids_a[n], float(r[n, m]), -80.0, -78.0) for n in range(4)]
            frame = encode_node_frame3(ids_b[m], peers, local_time_ms=k * 20, system_time_ms=k * 20)
            chunks.append((f"uwb{ids_b[m]}", t0 + 10_000 + m * 1000, frame))
    return chunks
