"""Calibration sessions in recordings: segment markers, ranges and known poses.

A calibration recording holds the raw device chunks (decoded through the same drivers as a
live run), optional ground truth on ``/truth/<robot>`` ({"x", "y", "theta"} in the world
frame, optional body height "z") and optional segment markers on :data:`SEGMENT_TOPIC`
written by ``relpose calibrate record``::

    {"index": 3, "event": "start" | "end", "label": "pose 3 of 6",
     "poses": {"r1": [x, y, theta], ...}}       # optional: tape-measured world poses

Each range sample becomes one row of :class:`calibration.solve.RangeObservations` with the
relative pose T_i_j of its two robots at that time (segment poses when the marker gives them,
else the nearest truth message within ``max_truth_gap_s``).
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.solve import RangeObservations, make_observations
from drivers.base import make_decoder
from drivers.recording import RecordingError, RecordingReader, decode_recording
from drivers.records import OdometrySample, RangeSample
from runtime.config import FleetConfig
from runtime.geometry import between, wrap_angle

SEGMENT_TOPIC = "/calibration/segment"
Pose = tuple[float, float, float]


@dataclass
class SessionStats:
    """What was used and what was skipped while reading a session."""

    ranges: int = 0
    used: int = 0
    skipped: Counter[str] = field(default_factory=Counter)
    segments: int = 0


@dataclass(frozen=True)
class _Segment:
    index: int
    start_ns: int
    end_ns: int
    poses: Mapping[str, tuple[float, float, float]]


def _where(reader: RecordingReader, topic: str, t_ns: int) -> str:
    return f"{reader.files[0]}: topic {topic} at log time {t_ns} ns"


def _finite(v: Any, where: str) -> float:
    """``v`` as a float; anything but a finite number is a :class:`RecordingError`."""
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RecordingError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _number(obj: Mapping[str, Any], key: str, where: str) -> float:
    """``obj[key]`` as a finite float; errors name ``where`` and the key."""
    if key not in obj:
        raise RecordingError(f"{where}: {key}: missing")
    return _finite(obj[key], f"{where}: {key}")


def _marker_poses(obj: Mapping[str, Any], where: str) -> dict[str, Pose]:
    """The optional ``poses`` of a segment marker: robot id → world [x, y, theta]."""
    raw = obj.get("poses")
    if raw is None:
        return {}
    if not isinstance(raw, Mapping):
        raise RecordingError(f"{where}: poses: expected a mapping robot -> [x, y, theta]")
    out: dict[str, Pose] = {}
    for rid, p in raw.items():
        key = f"poses.{rid}"
        if not isinstance(p, list) or len(p) != 3:
            raise RecordingError(f"{where}: {key}: expected [x, y, theta], got {p!r}")
        x, y, th = (_finite(v, f"{where}: {key}[{i}]") for i, v in enumerate(p))
        out[str(rid)] = (x, y, th)
    return out


def _segments(reader: RecordingReader) -> list[_Segment]:
    """The segments between ``start`` and ``end`` markers; a malformed marker is a
    :class:`RecordingError` naming the file, the topic and the log time."""
    open_: dict[int, tuple[int, dict[str, Pose]]] = {}
    out: list[_Segment] = []
    for topic, t_ns, obj in reader.json_messages(SEGMENT_TOPIC):
        where = _where(reader, topic, t_ns)
        idx = obj.get("index", len(out))
        if isinstance(idx, bool) or not isinstance(idx, int) or idx < 0:
            raise RecordingError(f"{where}: index: expected an integer >= 0, got {idx!r}")
        event = obj.get("event")
        if event not in ("start", "end"):
            raise RecordingError(f"{where}: event: expected 'start' or 'end', got {event!r}")
        poses = _marker_poses(obj, where)
        if event == "start":
            open_[idx] = (t_ns, poses)
        elif idx in open_:
            t0, start_poses = open_.pop(idx)
            out.append(_Segment(idx, t0, t_ns, start_poses or poses))
    return out


class _Truth:
    def __init__(self, reader: RecordingReader) -> None:
        self.t: dict[str, list[int]] = {}
        self.pose: dict[str, list[tuple[float, float, float]]] = {}
        self.z: dict[str, list[float | None]] = {}
        for topic, t_ns, obj in reader.json_messages("/truth/"):
            rid = topic[len("/truth/") :]
            where = _where(reader, topic, t_ns)
            pose = tuple(_number(obj, k, where) for k in ("x", "y", "theta"))
            self.t.setdefault(rid, []).append(t_ns)
            self.pose.setdefault(rid, []).append(pose)  # type: ignore[arg-type]
            self.z.setdefault(rid, []).append(_number(obj, "z", where) if "z" in obj else None)

    def at(
        self, rid: str, t_ns: int, gap_ns: int
    ) -> tuple[tuple[float, float, float], float | None] | None:
        times = self.t.get(rid)
        if not times:
            return None
        k = bisect.bisect_left(times, t_ns)
        best = min(
            (c for c in (k - 1, k) if 0 <= c < len(times)), key=lambda c: abs(times[c] - t_ns)
        )
        if abs(times[best] - t_ns) > gap_ns:
            return None
        return self.pose[rid][best], self.z[rid][best]


def session_observations(
    reader: RecordingReader,
    config: FleetConfig,
    *,
    max_truth_gap_s: float = 0.05,
    include_intra_robot: bool = True,
) -> tuple[RangeObservations, SessionStats]:
    """Range rows of a calibration recording at their known relative poses.

    With segment markers only ranges inside a segment are used and ``group`` is the segment
    index; without markers every truth time is its own group. Samples whose nodes are not in
    the config, or with no pose known, are counted in ``stats.skipped`` and left out.
    """
    stats = SessionStats()
    segments = _segments(reader)
    stats.segments = len(segments)
    starts = [s.start_ns for s in segments]
    truth = _Truth(reader)
    gap_ns = int(max_truth_gap_s * 1e9)
    robot_of: dict[int, str] = {}
    for rid, robot in config.robots.items():
        for n in robot.nodes:
            robot_of[n.id] = rid
    height = {rid: r.body_height_m for rid, r in config.robots.items()}
    decoders = {name: make_decoder(i.driver, i.options) for name, i in reader.devices.items()}
    rows: dict[str, list] = {k: [] for k in ("local", "peer", "r", "pose", "dz", "group")}
    for dev, t_ns, item in decode_recording(reader):
        for m in decoders[dev].measurements(item, t_ns):
            if not isinstance(m, RangeSample):
                continue
            stats.ranges += 1
            ra, rb = robot_of.get(m.local_node_id), robot_of.get(m.peer_node_id)
            if ra is None or rb is None:
                stats.skipped["unknown node id"] += 1
                continue
            if ra == rb and not include_intra_robot:
                stats.skipped["intra-robot"] += 1
                continue
            group = int(t_ns // max(gap_ns, 1))
            seg = None
            if segments:
                k = bisect.bisect_right(starts, t_ns) - 1
                if k < 0 or t_ns > segments[k].end_ns:
                    stats.skipped["outside segments"] += 1
                    continue
                seg = segments[k]
                group = seg.index
            if ra == rb:
                pose, dz = (0.0, 0.0, 0.0), 0.0
            elif seg is not None and ra in seg.poses and rb in seg.poses:
                pose = tuple(between(seg.poses[ra], seg.poses[rb]).tolist())
                dz = height[rb] - height[ra]
            else:
                ta, tb = truth.at(ra, t_ns, gap_ns), truth.at(rb, t_ns, gap_ns)
                if ta is None or tb is None:
                    stats.skipped["no known pose"] += 1
                    continue
                pose = tuple(between(ta[0], tb[0]).tolist())
                za = ta[1] if ta[1] is not None else height[ra]
                zb = tb[1] if tb[1] is not None else height[rb]
                dz = zb - za
            rows["local"].append(m.local_node_id)
            rows["peer"].append(m.peer_node_id)
            rows["r"].append(m.range_m)
            rows["pose"].append(pose)
            rows["dz"].append(dz)
            rows["group"].append(group)
    if not rows["r"]:
        obs = make_observations([], [], [], np.zeros((0, 3)), [], [])
    else:
        obs = make_observations(
            rows["local"],
            rows["peer"],
            rows["r"],
            np.array(rows["pose"]),
            rows["dz"],
            rows["group"],
        )
    stats.used = obs.size
    return obs, stats


def circular_median(theta: np.ndarray) -> float:
    """Median of angles (rad) about their circular mean, wrapped to [-pi, pi]: samples
    straddling ±pi give ±pi, not 0."""
    ref = float(np.arctan2(np.mean(np.sin(theta)), np.mean(np.cos(theta))))
    return float(wrap_angle(ref + np.median(wrap_angle(np.asarray(theta) - ref))))


def median_per_group(obs: RangeObservations) -> RangeObservations:
    """One row per (group, directed pair): the median range and pose (field practice 4.3,
    step 2: the median per pair and static pose)."""
    if obs.size == 0:
        return obs
    keys = np.stack([obs.group, obs.local_node, obs.peer_node], axis=1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    bounds = np.searchsorted(inv[order], np.arange(uniq.shape[0] + 1))
    r = np.empty(uniq.shape[0])
    pose = np.empty((uniq.shape[0], 3))
    dz = np.empty(uniq.shape[0])
    for k in range(uniq.shape[0]):
        idx = order[bounds[k] : bounds[k + 1]]
        r[k] = np.median(obs.range_m[idx])
        pose[k, :2] = np.median(obs.pose_local_peer[idx, :2], axis=0)
        pose[k, 2] = circular_median(obs.pose_local_peer[idx, 2])
        dz[k] = np.median(obs.dz_m[idx])
    return make_observations(uniq[:, 1], uniq[:, 2], r, pose, dz, uniq[:, 0])


@dataclass(frozen=True)
class RotationRows:
    """Ranges between a rotating robot's nodes and one static node, with the rotating
    robot's heading (odometry) at each range and the static node's height above each
    on-board node."""

    heading_rad: np.ndarray
    node_id: np.ndarray
    range_m: np.ndarray
    dz_m: np.ndarray


def rotation_rows(
    reader: RecordingReader,
    config: FleetConfig,
    robot: str,
    static_node: int,
    *,
    max_gap_s: float = 0.5,
) -> tuple[RotationRows, SessionStats]:
    """Rows for :func:`calibration.methods.solve_rotation` from a recording: every range
    between ``robot``'s nodes and ``static_node`` (either direction), with the heading of the
    nearest odometry sample of ``robot`` within ``max_gap_s``."""
    stats = SessionStats()
    robot_of = {n.id: rid for rid, r in config.robots.items() for n in r.nodes}
    if static_node not in robot_of:
        raise ValueError(f"static node {static_node} belongs to no robot of the config")
    static_robot = robot_of[static_node]
    if static_robot == robot:
        raise ValueError(f"static node {static_node} is on the rotating robot {robot!r}")
    z_of = {
        n.id: r.body_height_m + (n.offset_m[2] if n.offset_m else 0.0)
        for r in config.robots.values()
        for n in r.nodes
    }
    decoders = {name: make_decoder(i.driver, i.options) for name, i in reader.devices.items()}
    odo_t: list[int] = []
    odo_th: list[float] = []
    ranges: list[tuple[int, int, float]] = []
    for dev, t_ns, item in decode_recording(reader):
        for m in decoders[dev].measurements(item, t_ns):
            if isinstance(m, OdometrySample):
                if reader.devices[dev].robot == robot:
                    odo_t.append(t_ns)
                    odo_th.append(m.theta_rad)
            elif isinstance(m, RangeSample):
                stats.ranges += 1
                pair = {m.local_node_id, m.peer_node_id}
                if static_node not in pair:
                    continue
                other = (pair - {static_node}).pop() if len(pair) == 2 else None
                if other is None or robot_of.get(other) != robot:
                    continue
                ranges.append((t_ns, other, m.range_m))
    gap_ns = int(max_gap_s * 1e9)
    rows: list[tuple[float, int, float, float]] = []
    for t_ns, node, r in ranges:
        k = bisect.bisect_left(odo_t, t_ns)
        near = [c for c in (k - 1, k) if 0 <= c < len(odo_t)]
        if not near:
            stats.skipped["no odometry"] += 1
            continue
        best = min(near, key=lambda c: abs(odo_t[c] - t_ns))
        if abs(odo_t[best] - t_ns) > gap_ns:
            stats.skipped["no odometry"] += 1
            continue
        rows.append((odo_th[best], node, r, z_of[static_node] - z_of[node]))
    stats.used = len(rows)
    arr = np.array(rows, dtype=float).reshape(-1, 4)
    return RotationRows(arr[:, 0], arr[:, 1].astype(np.int64), arr[:, 2], arr[:, 3]), stats
