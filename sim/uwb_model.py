"""UWB distributed-ranging sensor model: which node hears which, and the range errors.

Every node ranges every other node it can hear at ``rate_hz``; frame ``n`` of node ``k`` is
taken at ``t = φ_k + n / rate_hz`` with a random phase φ_k. A measured range (metres) is

    d̃ = d + ε + b_k + b_j + c + m(p_k, p_j) + NLOS + outlier,   quantized to 1 mm,

with ``d`` the true 3-D node distance (the d(x, C_i^k, C_j^l) of Eq. 1), ε ~ N(0, noise_m²)
white per directed sample, b per-node constant biases ~ N(0, node_bias_sigma_m²), c a common
offset, m a smooth random field over the two nodes' world positions (multipath), NLOS an
exponential positive error with mean ``nlos_mean_m`` when the segment between the nodes passes
through a robot body, and rare uniform outliers. Ranges beyond ``max_range_m`` and random
dropouts are not reported. See ``docs/sim.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from runtime.geometry import transform_points
from sim.paths import Trajectory
from sim.scenario import BodyConfig, Scenario, UwbModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_OCCLUSION_MIN_M = 1e-3  # a segment that only touches a body does not count as blocked
_TIME_BLOCK = 2048  # epochs per vectorized block (bounds memory)


@dataclass(frozen=True)
class FleetLayout:
    """All nodes of the fleet in one order: ids, owning robot and body-frame positions."""

    node_ids: tuple[int, ...]
    robot_ids: tuple[str, ...]  # robot of each node
    robot_index: NDArray[np.int64]  # index into ``robots`` for each node
    robots: tuple[str, ...]
    body_points: FloatArray  # (K, 3), z from the floor

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> FleetLayout:
        """Layout of a scenario's robots, in file order."""
        ids: list[int] = []
        owners: list[str] = []
        points: list[tuple[float, float, float]] = []
        robots = tuple(scenario.robots)
        for rid, robot in scenario.robots.items():
            for n in robot.nodes:
                assert n.offset_m is not None
                ids.append(n.id)
                owners.append(rid)
                points.append((n.offset_m[0], n.offset_m[1], n.offset_m[2] + robot.body_height_m))
        index = np.array([robots.index(r) for r in owners], dtype=np.int64)
        return cls(tuple(ids), tuple(owners), index, robots, np.array(points, dtype=float))


def node_world_positions(
    layout: FleetLayout, poses: dict[str, FloatArray] | FloatArray
) -> FloatArray:
    """World positions (N, K, 3) of every node given each robot's poses (N, 3).

    ``poses`` is a mapping robot id -> (N, 3) or an array (R, N, 3) in ``layout.robots`` order.
    """
    stack = (
        np.stack([poses[r] for r in layout.robots])
        if isinstance(poses, dict)
        else np.asarray(poses)
    )
    per_node = np.moveaxis(stack[layout.robot_index], 0, 1)  # (N, K, 3)
    pts = np.broadcast_to(layout.body_points, per_node.shape)
    return transform_points(per_node, pts)


def _slab(a: FloatArray, d: FloatArray, lo: float, hi: float) -> tuple[FloatArray, FloatArray]:
    """Parameter interval of a + t·d inside [lo, hi] along one axis (empty: t0 > t1)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (lo - a) / d
        t_hi = (hi - a) / d
    t0 = np.minimum(t_lo, t_hi)
    t1 = np.maximum(t_lo, t_hi)
    flat = np.abs(d) < 1e-12
    inside = (a >= lo) & (a <= hi)
    t0 = np.where(flat, np.where(inside, -np.inf, np.inf), t0)
    t1 = np.where(flat, np.where(inside, np.inf, -np.inf), t1)
    return t0, t1


def segment_blocked(
    a: FloatArray, b: FloatArray, body_pose: FloatArray, body: BodyConfig
) -> BoolArray:
    """Whether segments a→b (…, 3) pass through a body at planar pose (…, 3).

    The body is a vertical prism from the floor to ``body.top_m``: a disc of ``radius_m`` or a
    box of ``half_extent_m`` aligned with the robot's heading. A segment is blocked when more
    than 1 mm of it lies inside the prism (so a node mounted on the surface is not blocked by
    its own body just by touching it).
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    pose = np.asarray(body_pose, dtype=float)
    d = b - a
    tz0, tz1 = _slab(a[..., 2], d[..., 2], 0.0, body.top_m)
    fx = a[..., 0] - pose[..., 0]
    fy = a[..., 1] - pose[..., 1]
    if body.shape == "disc":
        qa = d[..., 0] ** 2 + d[..., 1] ** 2
        qb = 2.0 * (fx * d[..., 0] + fy * d[..., 1])
        qc = fx * fx + fy * fy - body.radius_m**2
        disc = qb * qb - 4.0 * qa * qc
        root = np.sqrt(np.maximum(disc, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            th0 = (-qb - root) / (2.0 * qa)
            th1 = (-qb + root) / (2.0 * qa)
        vertical = qa < 1e-18
        th0 = np.where(
            vertical, np.where(qc <= 0, -np.inf, np.inf), np.where(disc < 0, np.inf, th0)
        )
        th1 = np.where(
            vertical, np.where(qc <= 0, np.inf, -np.inf), np.where(disc < 0, -np.inf, th1)
        )
    else:
        c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
        lx, ly = c * fx + s * fy, -s * fx + c * fy
        ldx, ldy = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
        hx, hy = body.half_extent_m
        x0, x1 = _slab(lx, ldx, -hx, hx)
        y0, y1 = _slab(ly, ldy, -hy, hy)
        th0, th1 = np.maximum(x0, y0), np.minimum(x1, y1)
    t0 = np.maximum(np.maximum(th0, tz0), 0.0)
    t1 = np.minimum(np.minimum(th1, tz1), 1.0)
    length = np.linalg.norm(d, axis=-1)
    inside = np.where(t1 > t0, t1 - t0, 0.0)
    return inside * length > _OCCLUSION_MIN_M


class MultipathField:
    """A smooth, seeded random field m(p_a, p_b) over two node positions (metres).

    Random Fourier features of a squared-exponential kernel with length scale ``length_m`` over
    the 6-D pair (p_a, p_b), symmetrized so that m(p_a, p_b) = m(p_b, p_a) (both directions of
    a pair see the same multipath). Its standard deviation is ``sigma_m`` when the two nodes
    are farther apart than the length scale.
    """

    def __init__(
        self, sigma_m: float, length_m: float, n_features: int, rng: np.random.Generator
    ) -> None:
        self.sigma_m = float(sigma_m)
        w = rng.normal(0.0, 1.0 / length_m, size=(n_features, 6))
        self._w1, self._w2 = w[:, :3], w[:, 3:]
        self._phase = rng.uniform(0.0, 2.0 * np.pi, size=n_features)
        self._scale = self.sigma_m * np.sqrt(2.0 / n_features) / np.sqrt(2.0)

    def __call__(self, pa: FloatArray, pb: FloatArray) -> FloatArray:
        """m at pairs of positions (…, 3), (…, 3)."""
        pa = np.asarray(pa, dtype=float)
        pb = np.asarray(pb, dtype=float)
        f_ab = np.cos(pa @ self._w1.T + pb @ self._w2.T + self._phase).sum(-1)
        f_ba = np.cos(pb @ self._w1.T + pa @ self._w2.T + self._phase).sum(-1)
        return self._scale * (f_ab + f_ba)

    def pairwise(self, points: FloatArray) -> FloatArray:
        """m between all nodes at each epoch: points (N, K, 3) -> (N, K, K), symmetric."""
        u = points @ self._w1.T + self._phase  # (N, K, F)
        v = points @ self._w2.T
        cu, su, cv, sv = np.cos(u), np.sin(u), np.cos(v), np.sin(v)
        h = cu @ np.swapaxes(cv, 1, 2) - su @ np.swapaxes(sv, 1, 2)  # f(p_a, p_b), (N, K, K)
        return self._scale * (h + np.swapaxes(h, 1, 2))


@dataclass(frozen=True)
class NodeRanges:
    """Everything one node reports: frame times and its directed ranges to every node."""

    node_id: int
    robot: str
    t_s: FloatArray  # (N,) true sampling time of each frame
    true_m: FloatArray  # (N, K) true distances to every node of the layout
    measured_m: FloatArray  # (N, K) reported ranges, mm-quantized (NaN where not reported)
    valid: BoolArray  # (N, K) reported
    nlos: BoolArray  # (N, K) segment blocked by a body
    fp_rssi_db: FloatArray  # (N, K), 0.5 dB steps
    rx_rssi_db: FloatArray  # (N, K)


@dataclass(frozen=True)
class UwbSimulation:
    """The simulated ranging of all nodes plus the per-node constants that produced it."""

    layout: FleetLayout
    nodes: tuple[NodeRanges, ...]
    node_bias_m: FloatArray  # (K,)
    phase_s: FloatArray  # (K,)


def _rssi(range_m: FloatArray, nlos: BoolArray) -> tuple[FloatArray, FloatArray]:
    """A simple log-distance RSSI model, quantized to the frames' 0.5 dB step."""
    rx = -45.0 - 20.0 * np.log10(np.maximum(range_m, 0.1))
    fp = rx - np.where(nlos, 10.0, 2.0)
    return np.round(np.clip(rx, -127.5, 0.0) * 2) / 2, np.round(np.clip(fp, -127.5, 0.0) * 2) / 2


def simulate_ranges(
    scenario: Scenario,
    trajectories: dict[str, Trajectory],
    rng: np.random.Generator,
) -> UwbSimulation:
    """Simulate every node's ranging over the scenario's duration (vectorized over time)."""
    model: UwbModel = scenario.uwb
    layout = FleetLayout.from_scenario(scenario)
    k_nodes = len(layout.node_ids)
    period = 1.0 / model.rate_hz
    phase = rng.uniform(0.0, period, size=k_nodes)
    bias = rng.normal(0.0, model.node_bias_sigma_m, size=k_nodes)
    field = (
        MultipathField(
            model.multipath_sigma_m, model.multipath_length_m, model.multipath_features, rng
        )
        if model.multipath_sigma_m > 0
        else None
    )
    n_frames = int(np.floor(scenario.duration_s / period + 1e-9))
    # The noise of each block of epochs comes from its own stream, drawn in whole-block arrays:
    # a longer simulation with the same seed has the same ranges over the shorter's span.
    block_seed = int(rng.integers(2**63))
    bodies = [(r, scenario.bodies[r]) for r in layout.robots if r in scenario.bodies]
    body_index = {r: i for i, r in enumerate(layout.robots)}
    same_robot = layout.robot_index[:, None] == layout.robot_index[None, :]
    hears = ~np.eye(k_nodes, dtype=bool) & (model.intra_robot | ~same_robot)
    out: list[dict[str, list[FloatArray]]] = [
        {k: [] for k in ("true", "meas", "valid", "nlos")} for _ in range(k_nodes)
    ]
    full = (_TIME_BLOCK, k_nodes)
    for start in range(0, n_frames, _TIME_BLOCK):
        n = np.arange(start, min(start + _TIME_BLOCK, n_frames))
        m = n.size
        brng = np.random.default_rng([block_seed, start // _TIME_BLOCK])
        t_epoch = n * period
        robot_poses = np.stack([trajectories[r].at(t_epoch) for r in layout.robots])
        mp = field.pairwise(node_world_positions(layout, robot_poses)) if field else None
        for k in range(k_nodes):
            t_k = t_epoch + phase[k]
            poses_k = np.stack([trajectories[r].at(t_k) for r in layout.robots])  # (R, N, 3)
            pos = node_world_positions(layout, poses_k)  # (N, K, 3)
            a = np.broadcast_to(pos[:, k : k + 1, :], pos.shape)
            true = np.linalg.norm(pos - a, axis=-1)
            blocked = np.zeros(true.shape, dtype=bool)
            for rid, body in bodies:
                bp = poses_k[body_index[rid]][:, None, :]
                blocked |= segment_blocked(a, pos, np.broadcast_to(bp, pos.shape), body)
            err = brng.normal(0.0, model.noise_m, full)[:m] if model.noise_m > 0 else 0.0
            err = err + bias[k] + bias[None, :] + model.common_offset_m
            if mp is not None:
                err = err + mp[:, k, :]
            if model.nlos_mean_m > 0:
                excess = brng.exponential(model.nlos_mean_m, full)[:m]
                err = err + np.where(blocked, excess, 0.0)
            if model.outlier_rate > 0:
                hit = brng.random(full)[:m] < model.outlier_rate
                jump = brng.uniform(-0.3, model.outlier_max_m, full)[:m]
                err = err + np.where(hit, jump, 0.0)
            valid = hears[k][None, :] & (true <= model.max_range_m)
            if model.dropout_rate > 0:
                valid &= brng.random(full)[:m] >= model.dropout_rate
            meas = np.round(np.maximum(true + err, 0.0) * 1000.0) / 1000.0
            out[k]["true"].append(true)
            out[k]["meas"].append(np.where(valid, meas, np.nan))
            out[k]["valid"].append(valid)
            out[k]["nlos"].append(blocked)
    nodes = []
    for k in range(k_nodes):
        cat = {key: np.concatenate(v) if v else np.zeros((0, k_nodes)) for key, v in out[k].items()}
        rx, fp = _rssi(cat["true"], cat["nlos"].astype(bool))
        nodes.append(
            NodeRanges(
                node_id=layout.node_ids[k],
                robot=layout.robot_ids[k],
                t_s=np.arange(n_frames) * period + phase[k],
                true_m=cat["true"],
                measured_m=cat["meas"],
                valid=cat["valid"].astype(bool),
                nlos=cat["nlos"].astype(bool),
                fp_rssi_db=fp,
                rx_rssi_db=rx,
            )
        )
    return UwbSimulation(layout, tuple(nodes), bias, phase)
