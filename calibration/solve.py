"""Calibration math on arrays: node offsets C_i^k and per-node range biases.

The range model is Eq. 1's d(x, C_i^k, C_j^l) plus a per-node constant bias (field practice
4.3): ``r_kl = || C_i^k - T_i_j · C_j^l || + b_k + b_l + e_kl``. Three methods:

- :func:`solve_static_session`: ranges at known relative poses (tape measure, motion capture);
  robust least squares for the planar offsets of every node and the per-node biases.
- :func:`solve_intra_robot`: nodes of one robot ranging each other; classical MDS gives the
  layout up to a rigid motion and a reflection, refined jointly with the biases; the operator
  reference (origin, the node(s) on +x, a node on the left) fixes it to the body frame.
- :func:`solve_rotation`: a robot rotating in place next to a static node; the range
  oscillation gives the offset radius and angle (full non-linear model).

Every solver checks identifiability first and raises :class:`IdentifiabilityError` whose
message says what the session lacks. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import null_space
from scipy.optimize import least_squares

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_LOSS = "soft_l1"
# The robust losses scipy.optimize.least_squares knows (its `loss` argument).
LOSSES = ("linear", "soft_l1", "huber", "cauchy", "arctan")
DEFAULT_F_SCALE_M = 0.05
# Relative singular value below which a parameter direction counts as unobservable.
RANK_TOLERANCE = 1e-6
# A parameter whose standard deviation exceeds this (m) counts as not determined.
DEFAULT_MAX_STD_M = 0.02


class IdentifiabilityError(ValueError):
    """The session does not determine the unknowns; the message says what is missing."""


@dataclass(frozen=True)
class RangeObservations:
    """Directed ranges at known relative poses (one row per range).

    ``local_node`` measured ``range_m`` to ``peer_node``; ``pose_local_peer`` (M, 3) is
    T_i_j, the peer robot's pose in the local robot's frame, and ``dz_m`` (M,) the peer body
    height minus the local body height. For ranges within one robot the pose is the identity
    and ``dz_m`` is zero. ``group`` (M,) labels the static pose (segment) of each row.
    """

    local_node: IntArray
    peer_node: IntArray
    range_m: FloatArray
    pose_local_peer: FloatArray
    dz_m: FloatArray
    group: IntArray

    def __post_init__(self) -> None:
        m = np.asarray(self.range_m).shape[0]
        for name in ("local_node", "peer_node", "dz_m", "group"):
            if np.asarray(getattr(self, name)).shape != (m,):
                raise ValueError(f"RangeObservations.{name}: shape must be ({m},)")
        if np.asarray(self.pose_local_peer).shape != (m, 3):
            raise ValueError(f"RangeObservations.pose_local_peer: shape must be ({m}, 3)")

    @property
    def size(self) -> int:
        """Number of ranges."""
        return int(np.asarray(self.range_m).shape[0])

    def between(self, nodes: ArrayLike) -> RangeObservations:
        """The rows whose both nodes are among ``nodes``."""
        ids = list(nodes)
        return self.select(np.isin(self.local_node, ids) & np.isin(self.peer_node, ids))

    def select(self, mask: ArrayLike) -> RangeObservations:
        """The rows where ``mask`` is true."""
        k = np.asarray(mask, dtype=bool)
        return RangeObservations(
            self.local_node[k],
            self.peer_node[k],
            self.range_m[k],
            self.pose_local_peer[k],
            self.dz_m[k],
            self.group[k],
        )


def make_observations(
    local_node: ArrayLike,
    peer_node: ArrayLike,
    range_m: ArrayLike,
    pose_local_peer: ArrayLike,
    dz_m: ArrayLike | float = 0.0,
    group: ArrayLike | int = 0,
) -> RangeObservations:
    """Build :class:`RangeObservations`, broadcasting scalars and a single pose; rows with a
    non-finite range are dropped."""
    r = np.asarray(range_m, dtype=float).ravel()
    m = r.size
    pose = np.broadcast_to(np.asarray(pose_local_peer, dtype=float), (m, 3))
    obs = RangeObservations(
        np.broadcast_to(np.asarray(local_node, dtype=np.int64), (m,)).copy(),
        np.broadcast_to(np.asarray(peer_node, dtype=np.int64), (m,)).copy(),
        r.copy(),
        pose.copy(),
        np.broadcast_to(np.asarray(dz_m, dtype=float), (m,)).copy(),
        np.broadcast_to(np.asarray(group, dtype=np.int64), (m,)).copy(),
    )
    return obs.select(np.isfinite(r) & np.all(np.isfinite(pose), axis=1))


def concat_observations(parts: Sequence[RangeObservations]) -> RangeObservations:
    """Stack several observation sets."""
    return RangeObservations(
        *(np.concatenate([getattr(p, f) for p in parts]) for f in RangeObservations.__match_args__)
    )


@dataclass(frozen=True)
class Gauge:
    """Operator reference fixing the body frame of one layout group of slots.

    ``origin_at_centroid``: the body origin is the centroid of the slots (e.g. MURP: origin at
    the hexagon centre). ``x_axis_slots``: the mean of these slots lies on the +x axis (MURP:
    antennas 1 and 6). The mirror (which side is left) is not a continuous gauge: with known
    poses the data fix it; for intra-robot layouts :func:`calibration.methods.solve_intra_robot`
    resolves it before the solve.
    """

    slots: tuple[int, ...]
    origin_at_centroid: bool = True
    x_axis_slots: tuple[int, ...] = ()


@dataclass(frozen=True)
class StaticProblem:
    """Unknowns of :func:`solve_static_session`.

    ``nodes``: node ids to calibrate. ``slot_of_node`` maps a node to a layout slot (nodes
    sharing a slot share their planar offset, e.g. the same antenna index on identical
    robots); default one slot per node. ``z_offset_m``: node z offsets (not estimated; z is
    not observable from planar poses). ``initial_xy_m``: starting offsets per slot.
    ``estimate_offsets`` / ``estimate_bias`` switch the two groups of unknowns.
    """

    nodes: tuple[int, ...]
    initial_xy_m: Mapping[int, tuple[float, float]]
    z_offset_m: Mapping[int, float] = field(default_factory=dict)
    slot_of_node: Mapping[int, int] = field(default_factory=dict)
    gauges: tuple[Gauge, ...] = ()
    estimate_offsets: bool = True
    estimate_bias: bool = True

    def slot(self, node: int) -> int:
        """Layout slot of a node."""
        return int(self.slot_of_node.get(node, node))


@dataclass(frozen=True)
class CalibrationResult:
    """Estimated offsets (per node, body frame, m), biases (per node, m), their standard
    deviations, and residual statistics over the inlier ranges."""

    offsets_xy_m: dict[int, tuple[float, float]]
    offsets_xy_std_m: dict[int, tuple[float, float]]
    bias_m: dict[int, float]
    bias_std_m: dict[int, float]
    residuals_m: FloatArray
    rmse_m: float
    median_abs_m: float
    n_samples: int
    n_samples_per_node: dict[int, int]
    singular_values: FloatArray
    terms_m: dict[str, float] = field(default_factory=dict)
    terms_std_m: dict[str, float] = field(default_factory=dict)


def _graph_is_bipartite(nodes: Sequence[int], edges: set[tuple[int, int]]) -> list[list[int]]:
    """Connected components of the pair graph that have no odd cycle (bias not separable)."""
    adj: dict[int, set[int]] = {n: set() for n in nodes}
    for a, b in edges:
        if a in adj and b in adj:
            adj[a].add(b)
            adj[b].add(a)
    colour: dict[int, int] = {}
    bad: list[list[int]] = []
    for start in nodes:
        if start in colour:
            continue
        colour[start] = 0
        stack, comp, odd = [start], [start], False
        while stack:
            u = stack.pop()
            for v in adj[u]:
                if v not in colour:
                    colour[v] = 1 - colour[u]
                    stack.append(v)
                    comp.append(v)
                elif colour[v] == colour[u]:
                    odd = True
        if not odd:
            bad.append(sorted(comp))
    return bad


def check_bias_identifiable(nodes: Sequence[int], local: ArrayLike, peer: ArrayLike) -> None:
    """Per-node biases b_k are separable only if every component of the measured-pair graph
    contains an odd cycle (field practice 4.3); raise :class:`IdentifiabilityError` if not."""
    edges = {
        (int(a), int(b))
        for a, b in zip(np.asarray(local).tolist(), np.asarray(peer).tolist(), strict=True)
        if a != b
    }
    missing = [n for n in nodes if not any(n in e for e in edges)]
    if missing:
        raise IdentifiabilityError(
            f"session lacks ranges for nodes {missing}: need at least one range per node "
            "to estimate its bias"
        )
    bad = _graph_is_bipartite(list(nodes), edges)
    if bad:
        comps = "; ".join(str(c) for c in bad)
        raise IdentifiabilityError(
            "session lacks an odd cycle in the graph of measured node pairs (components "
            f"{comps}): only sums b_k + b_l are observable; need at least 3 robots with "
            "cross-robot ranges, intra-robot ranges (a triangle), or a reference node of known "
            "bias"
        )


def _gauge_matrix(problem: StaticProblem, slots: list[int]) -> FloatArray:
    """Rows of linear constraints C · vec(slot xy) = 0 from the gauges."""
    col = {s: n for n, s in enumerate(slots)}
    rows: list[FloatArray] = []
    for g in problem.gauges:
        members = [col[s] for s in g.slots if s in col]
        if g.origin_at_centroid and members:
            for axis in (0, 1):
                r = np.zeros(2 * len(slots))
                r[[2 * m + axis for m in members]] = 1.0
                rows.append(r)
        refs = [col[s] for s in g.x_axis_slots if s in col]
        if refs:
            r = np.zeros(2 * len(slots))
            r[[2 * m + 1 for m in refs]] = 1.0
            rows.append(r)
    return np.array(rows).reshape(len(rows), 2 * len(slots))


def geometry_index(obs: RangeObservations) -> IntArray:
    """Each row's geometry, numbered from 0: the node pair and the relative pose and height
    difference, binned to 1 cm and 10 mrad (motion-capture jitter of a standing robot stays
    well inside a bin); a pair's two directions are one geometry (node b ranging node a at
    the inverse pose is the same distance)."""
    flip = obs.local_node > obs.peer_node
    pose = obs.pose_local_peer.copy()
    x, y, th = pose[flip, 0], pose[flip, 1], pose[flip, 2]
    c, s = np.cos(th), np.sin(th)
    pose[flip] = np.column_stack([-(c * x + s * y), s * x - c * y, -th])
    key = np.column_stack(
        [
            np.where(flip, obs.peer_node, obs.local_node),
            np.where(flip, obs.local_node, obs.peer_node),
            np.round(pose[:, :2] * 1e2),
            # the heading by its cosine and sine: π and −π (robots facing each other, and
            # the inverse of that pose) are one heading
            np.round(np.cos(pose[:, 2]) * 1e2),
            np.round(np.sin(pose[:, 2]) * 1e2),
            np.round(np.where(flip, -obs.dz_m, obs.dz_m) * 1e2),
        ]
    )
    return np.unique(key, axis=0, return_inverse=True)[1].ravel()


def group_medians(values: FloatArray, group: IntArray) -> FloatArray:
    """The median of ``values`` per group 0, 1, ... (every group non-empty)."""
    count = np.bincount(group)
    start = np.cumsum(count) - count
    v = values[np.lexsort((values, group))]
    return 0.5 * (v[start + (count - 1) // 2] + v[start + count // 2])


def geometry_sandwich(
    jac: FloatArray,
    res: FloatArray,
    geometry: IntArray,
    times_inverse: Callable[[FloatArray], FloatArray],
) -> FloatArray:
    """Covariance of a least-squares fit whose rows of one geometry (numbered 0, 1, ...,
    more of them than unknowns) share one error: the sandwich σ² A⁻¹ (Σ_g J_gᵀ J_g) A⁻¹
    (A = JᵀJ, J_g the sum of geometry g's rows of J, ``times_inverse(M)`` = M A⁻¹), σ the
    robust spread of the geometries' median residuals with their degrees of freedom.
    Singleton geometries give σ² A⁻¹."""
    n_geometries, n_unknowns = int(geometry.max()) + 1, jac.shape[1]
    dof = math.sqrt(n_geometries / (n_geometries - n_unknowns))
    sigma = max(robust_scale(group_medians(res, geometry)), 1e-4) * dof
    jac_g = np.zeros((n_geometries, n_unknowns))
    np.add.at(jac_g, geometry, jac)
    spread = times_inverse(jac_g)  # J_g A⁻¹
    return sigma**2 * spread.T @ spread


def robust_scale(res: FloatArray) -> float:
    """1.4826 × the median absolute deviation: σ of the Gaussian part of ``res``."""
    mad = float(np.median(np.abs(res - np.median(res)))) if res.size else 0.0
    return 1.4826 * mad


def _describe(lead: list[str], obs: RangeObservations) -> str:
    """A message naming what the undetermined parameters ``lead`` need."""
    poses = np.column_stack([np.round(obs.pose_local_peer * 1e2), np.round(obs.dz_m * 1e2)])
    n_poses = int(np.unique(poses, axis=0).shape[0]) if obs.size else 0
    if any(n.startswith("facing") for n in lead):
        return (
            f"the facing terms are confounded with the layout ({', '.join(lead)} not "
            "determined): a common radial offset of the antennas changes every range like a "
            "facing term, so at least one robot pair must have no facing term (e.g. a "
            "coplanar pair) and its ranges must see the antennas at varied facings (a robot "
            "rotating in place), or take the facing terms from a prior"
        )
    if any(n.startswith("offset") for n in lead):
        return (
            f"session lacks pose diversity for the node offsets ({', '.join(lead)} not "
            f"determined; {n_poses} distinct relative pose(s) of robot pairs): need at least 2 "
            "poses with distinct "
            "relative headings per robot pair and non-collinear bearings (e.g. a robot "
            "rotating in place), or fewer unknowns (an operator reference: origin at the "
            "layout centroid and the node on +x; or fixed offsets)"
        )
    return (
        f"session lacks geometry for the biases ({', '.join(lead)} not determined): need "
        "at least 2 static poses at distinct distances, or fewer unknowns (no bias)"
    )


def solve_static_session(
    obs: RangeObservations,
    problem: StaticProblem,
    *,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
    max_std_m: float | None = DEFAULT_MAX_STD_M,
    terms: Mapping[str, ArrayLike] | None = None,
) -> CalibrationResult:
    """Robust least squares for planar node offsets C^k and per-node biases b_k (Eq. 1 range
    model plus b_k + b_l) from ranges at known relative poses.

    ``terms``: extra range-model terms linear in an unknown coefficient, name → regressor per
    row of ``obs`` (e.g. a facing term a_ij·(cos α_k + cos α_l)/2, zero outside pair ij); the
    coefficients are estimated jointly (``terms_m``, in metres per unit regressor).
    Only rows whose both nodes are in ``problem.nodes`` are used. Raises
    :class:`IdentifiabilityError` when the pair graph cannot separate the biases, the
    Jacobian at the solution is rank deficient, or a parameter's standard deviation exceeds
    ``max_std_m`` (ill-conditioned geometry; ``None`` disables that check).
    """
    nodes = list(problem.nodes)
    keep = np.isin(obs.local_node, nodes) & np.isin(obs.peer_node, nodes)  # masks terms too
    obs = obs.select(keep)
    term_names = list(terms or {})
    term_cols = np.zeros((obs.size, len(term_names)))
    for col, name in enumerate(term_names):
        values = np.asarray(terms[name], dtype=float).ravel()  # type: ignore[index]
        if values.shape != keep.shape:
            raise ValueError(f"term {name!r}: {values.size} values for {keep.size} rows")
        term_cols[:, col] = values[keep]
    if obs.size == 0:
        raise IdentifiabilityError("session lacks ranges between the calibrated nodes")
    if problem.estimate_bias:
        check_bias_identifiable(nodes, obs.local_node, obs.peer_node)
    slots = sorted({problem.slot(n) for n in nodes})
    slot_col = {s: k for k, s in enumerate(slots)}
    node_col = {n: k for k, n in enumerate(nodes)}
    sa = np.array([slot_col[problem.slot(int(n))] for n in obs.local_node])
    sb = np.array([slot_col[problem.slot(int(n))] for n in obs.peer_node])
    na = np.array([node_col[int(n)] for n in obs.local_node])
    nb = np.array([node_col[int(n)] for n in obs.peer_node])
    za = np.array([problem.z_offset_m.get(int(n), 0.0) for n in obs.local_node])
    zb = np.array([problem.z_offset_m.get(int(n), 0.0) for n in obs.peer_node])
    dz = obs.dz_m + zb - za
    c, s = np.cos(obs.pose_local_peer[:, 2]), np.sin(obs.pose_local_peer[:, 2])
    tx, ty = obs.pose_local_peer[:, 0], obs.pose_local_peer[:, 1]
    v0 = np.array([problem.initial_xy_m[s_] for s_ in slots], dtype=float).ravel()

    if problem.estimate_offsets:
        # the gauge rows are homogeneous: parameters live in their null space
        cmat = _gauge_matrix(problem, slots)
        basis = null_space(cmat) if cmat.shape[0] else np.eye(v0.size)
        shift = np.zeros_like(v0)
    else:
        basis = np.zeros((v0.size, 0))
        shift = v0
    n_off = basis.shape[1]
    n_bias = len(nodes) if problem.estimate_bias else 0
    n_lin = n_off + n_bias
    rows = np.arange(obs.size)

    def unpack(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        xy = (basis @ p[:n_off] + shift).reshape(-1, 2)
        bias = p[n_off:n_lin] if n_bias else np.zeros(len(nodes))
        return xy, bias

    def geometry(xy: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        bx = tx + c * xy[sb, 0] - s * xy[sb, 1]
        by = ty + s * xy[sb, 0] + c * xy[sb, 1]
        ex, ey = bx - xy[sa, 0], by - xy[sa, 1]
        d = np.sqrt(ex * ex + ey * ey + dz * dz)
        return ex, ey, np.maximum(d, 1e-9)

    def residual(p: FloatArray) -> FloatArray:
        xy, bias = unpack(p)
        _, _, d = geometry(xy)
        return d + bias[na] + bias[nb] + term_cols @ p[n_lin:] - obs.range_m

    def jacobian(p: FloatArray) -> FloatArray:
        xy, _ = unpack(p)
        ex, ey, d = geometry(xy)
        ux, uy = ex / d, ey / d
        jv = np.zeros((obs.size, 2 * len(slots)))
        np.add.at(jv, (rows, 2 * sa), -ux)
        np.add.at(jv, (rows, 2 * sa + 1), -uy)
        np.add.at(jv, (rows, 2 * sb), ux * c + uy * s)
        np.add.at(jv, (rows, 2 * sb + 1), -ux * s + uy * c)
        jac = np.zeros((obs.size, n_lin + len(term_names)))
        jac[:, :n_off] = jv @ basis
        if n_bias:
            np.add.at(jac, (rows, n_off + na), 1.0)
            np.add.at(jac, (rows, n_off + nb), 1.0)
        jac[:, n_lin:] = term_cols
        return jac

    p0 = np.concatenate([basis.T @ v0, np.zeros(n_bias + len(term_names))])
    if p0.size == 0:
        raise IdentifiabilityError("nothing to estimate: offsets and biases are both fixed")
    sol = least_squares(residual, p0, jac=jacobian, loss=loss, f_scale=f_scale_m, x_scale="jac")
    jac = jacobian(sol.x)
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    if sv.size < p0.size or sv[-1] <= RANK_TOLERANCE * sv[0]:
        null = vt[-1]
        full = np.concatenate([basis @ null[:n_off], null[n_off:n_lin]])
        names = [f"offset[slot {slots[i // 2]}].{'xy'[i % 2]}" for i in range(2 * len(slots))]
        full = np.concatenate([full, null[n_lin:]])
        names += [f"bias[node {n}]" for n in nodes[:n_bias]] + term_names
        lead = [names[i] for i in np.argsort(-np.abs(full))[:4]]
        raise IdentifiabilityError(_describe(lead, obs))
    res = residual(sol.x)
    inl = np.abs(res) <= 3.0 * max(robust_scale(res), 1e-4)
    # Repeated rows of one geometry (a static pose recorded at 1 Hz) carry its systematic
    # error again, not new information: a geometry's rows share one error. The fit weights
    # every row, so its covariance is the sandwich A⁻¹ (Σ_g J_gᵀ J_g) A⁻¹ (A = JᵀJ, J_g the
    # sum of geometry g's rows of J), scaled by the spread of the geometries' median residuals;
    # the redundancy counts geometries.
    geo = geometry_index(obs)
    n_geometries = int(geo.max()) + 1
    if n_geometries <= p0.size:
        raise IdentifiabilityError(
            f"the session has {n_geometries} distinct geometries (node pair and relative pose) "
            f"for {p0.size} unknowns: the fit is exact, so nothing is left to tell its "
            "uncertainty or an outlier from; record more poses"
        )
    cov = geometry_sandwich(jac, res, geo, lambda jac_g: jac_g @ (vt.T / sv**2) @ vt)
    xy, bias = unpack(sol.x)
    cov_v = basis @ cov[:n_off, :n_off] @ basis.T if n_off else np.zeros((v0.size, v0.size))
    std_v = np.sqrt(np.maximum(np.diag(cov_v), 0.0)).reshape(-1, 2)
    std_b = np.sqrt(np.maximum(np.diag(cov)[n_off:n_lin], 0.0)) if n_bias else np.zeros(len(nodes))
    std_t = np.sqrt(np.maximum(np.diag(cov)[n_lin:], 0.0))
    counts = dict.fromkeys(nodes, 0)
    for a, b in zip(obs.local_node.tolist(), obs.peer_node.tolist(), strict=True):
        counts[a] += 1
        counts[b] += 1
    r_in = res[inl]
    if max_std_m is not None:
        stds = np.concatenate([std_v.ravel() if n_off else np.zeros(0), std_b[:n_bias], std_t])
        if stds.size and np.max(stds) > max_std_m:
            names = [f"offset[slot {slots[i // 2]}].{'xy'[i % 2]}" for i in range(2 * len(slots))]
            names = (names if n_off else []) + [f"bias[node {n}]" for n in nodes[:n_bias]]
            names += term_names
            worst = int(np.argmax(stds))
            raise IdentifiabilityError(
                f"{names[worst]} is determined only to ±{stds[worst]:.3g} m (limit "
                f"{max_std_m} m); the " + _describe([names[worst]], obs)
            )
    node_slot = {n: slot_col[problem.slot(n)] for n in nodes}
    return CalibrationResult(
        offsets_xy_m={n: (float(xy[k, 0]), float(xy[k, 1])) for n, k in node_slot.items()},
        offsets_xy_std_m={
            n: (float(std_v[k, 0]), float(std_v[k, 1])) for n, k in node_slot.items()
        },
        bias_m={n: float(bias[k]) for k, n in enumerate(nodes)},
        bias_std_m={n: float(std_b[k]) for k, n in enumerate(nodes)},
        residuals_m=res,
        rmse_m=float(np.sqrt(np.mean(r_in**2))) if r_in.size else float("nan"),
        median_abs_m=float(np.median(np.abs(res))),
        n_samples=int(obs.size),
        n_samples_per_node=counts,
        singular_values=sv,
        terms_m={name: float(v) for name, v in zip(term_names, sol.x[n_lin:], strict=True)},
        terms_std_m={name: float(v) for name, v in zip(term_names, std_t, strict=True)},
    )
