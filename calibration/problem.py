"""The unknowns of a calibration from a fleet config and the operator reference."""

from __future__ import annotations

from collections.abc import Sequence

from calibration.solve import Gauge, StaticProblem
from runtime.config import FleetConfig


def config_problem(
    config: FleetConfig,
    robots: Sequence[str],
    *,
    shared_layout: bool = False,
    origin_at_centroid: bool = False,
    x_axis_positions: Sequence[int] = (),
    initial: str = "config",
    estimate_offsets: bool = True,
    estimate_bias: bool = True,
) -> StaticProblem:
    """A :class:`StaticProblem` for the nodes of ``robots``.

    ``shared_layout``: the k-th node of every robot shares one planar offset (identical
    robots, e.g. MURP). ``origin_at_centroid`` / ``x_axis_positions`` (1-based positions in
    each robot's node list whose mean lies on +x) are the operator reference. ``initial``:
    ``"config"`` starts from the configured offsets, ``"zero"`` from the body origin.
    z offsets are the configured ones (not estimated).
    """
    if initial not in ("config", "zero"):
        raise ValueError(f"initial must be 'config' or 'zero', got {initial!r}")
    lists = {rid: config.robots[rid].nodes for rid in robots}
    if shared_layout and len({len(v) for v in lists.values()}) != 1:
        counts = {rid: len(v) for rid, v in lists.items()}
        raise ValueError(f"shared layout needs the same node count on every robot: {counts}")
    nodes: list[int] = []
    z: dict[int, float] = {}
    slot_of: dict[int, int] = {}
    init: dict[int, tuple[float, float]] = {}
    gauges: list[Gauge] = []
    for rid, nlist in lists.items():
        slots = []
        for k, n in enumerate(nlist):
            off = n.offset_m or (0.0, 0.0, 0.0)
            if initial == "config" and n.offset_m is None:
                raise ValueError(f"robot {rid!r} node {n.id}: no configured offset to start from")
            nodes.append(n.id)
            z[n.id] = float(off[2])
            slot = k if shared_layout else n.id
            slot_of[n.id] = slot
            slots.append(slot)
            xy = (float(off[0]), float(off[1])) if initial == "config" else (0.0, 0.0)
            init.setdefault(slot, xy)
        for p in x_axis_positions:
            if not 1 <= p <= len(nlist):
                raise ValueError(f"x-axis node position {p} outside 1..{len(nlist)}")
        ref = tuple(slots[p - 1] for p in x_axis_positions)
        if (origin_at_centroid or ref) and not (shared_layout and gauges):
            gauges.append(Gauge(tuple(slots), origin_at_centroid, ref))
    return StaticProblem(
        nodes=tuple(nodes),
        initial_xy_m=init,
        z_offset_m=z,
        slot_of_node=slot_of,
        gauges=tuple(gauges),
        estimate_offsets=estimate_offsets,
        estimate_bias=estimate_bias,
    )
