"""The two calibration methods that need no known relative poses.

- :func:`solve_intra_robot`: nodes of one robot ranging each other. Classical MDS on the
  horizontal distances gives the layout up to a rigid motion and a reflection; the operator
  reference (origin at the node centroid, the node(s) whose mean lies on +x, one node on the
  left) fixes it to the body frame; robust least squares then refines the offsets jointly with
  the per-node biases (:func:`calibration.solve.solve_static_session` at the identity pose).
- :func:`solve_rotation`: a robot rotating in place next to a static peer node. The range to
  an on-board node at radius r oscillates with about 2r peak to peak; its phase against the
  heading gives the node's angle relative to the bearing of the peer (field practice 4.5).
  The full non-linear range model is fitted, not the small-offset approximation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from calibration.solve import (
    DEFAULT_F_SCALE_M,
    DEFAULT_LOSS,
    DEFAULT_MAX_STD_M,
    CalibrationResult,
    Gauge,
    IdentifiabilityError,
    StaticProblem,
    make_observations,
    solve_static_session,
)

FloatArray = NDArray[np.float64]

# A rotation session must turn the robot through at least this angle (rad).
MIN_ROTATION_SPAN_RAD = np.pi / 2
# The left node must lie this far off the x axis (m) to tell a layout from its mirror image.
MIN_LEFT_NODE_Y_M = 0.01


def classical_mds_2d(dist_m: ArrayLike) -> FloatArray:
    """Planar coordinates (K, 2) whose distances best match ``dist_m`` (K, K) (classical MDS:
    double-centred squared distances, top two eigenvectors)."""
    d = np.asarray(dist_m, dtype=float)
    k = d.shape[0]
    j = np.eye(k) - np.full((k, k), 1.0 / k)
    b = -0.5 * j @ (d * d) @ j
    w, v = np.linalg.eigh(b)
    top = np.argsort(w)[::-1][:2]
    return v[:, top] * np.sqrt(np.maximum(w[top], 0.0))


def align_to_reference(xy: ArrayLike, x_axis: Sequence[int], left: int | None) -> FloatArray:
    """Move a layout (K, 2) to the body frame of the operator reference: centroid at the
    origin, the mean of rows ``x_axis`` on +x, row ``left`` at y > 0 (mirror otherwise)."""
    p = np.asarray(xy, dtype=float) - np.mean(xy, axis=0)
    ref = np.mean(p[list(x_axis)], axis=0)
    ang = np.arctan2(ref[1], ref[0])
    c, s = np.cos(-ang), np.sin(-ang)
    p = p @ np.array([[c, s], [-s, c]])
    if left is not None and p[left, 1] < 0:
        p[:, 1] = -p[:, 1]
    return p


def solve_intra_robot(
    node_ids: Sequence[int],
    local_node: ArrayLike,
    peer_node: ArrayLike,
    range_m: ArrayLike,
    *,
    x_axis_nodes: Sequence[int],
    left_node: int | None,
    z_offset_m: Mapping[int, float] | None = None,
    estimate_bias: bool = True,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
    max_std_m: float | None = DEFAULT_MAX_STD_M,
) -> CalibrationResult:
    """Layout and per-node biases of one robot from the ranges among its own nodes.

    The body origin is taken at the node centroid (intra-robot ranges cannot place the
    odometry origin); ``x_axis_nodes`` (ids) lie, on average, on +x and ``left_node`` at
    y > 0. Needs every node pair ranged; with biases, at least 7 nodes (3K - 3 unknowns
    against K(K-1)/2 pairs). Raises :class:`IdentifiabilityError` otherwise, and ValueError
    when ``left_node`` lies within :data:`MIN_LEFT_NODE_Y_M` of the x axis.
    """
    ids = [int(n) for n in node_ids]
    col = {n: k for k, n in enumerate(ids)}
    z = dict(z_offset_m or {})
    loc = np.asarray(local_node, dtype=np.int64).ravel()
    peer = np.asarray(peer_node, dtype=np.int64).ravel()
    r = np.asarray(range_m, dtype=float).ravel()
    k = len(ids)
    unknowns = 2 * k - 3 + (k if estimate_bias else 0)
    pairs = k * (k - 1) // 2
    if (estimate_bias and pairs <= unknowns) or pairs < unknowns:
        raise IdentifiabilityError(
            f"session lacks redundancy: {k} nodes give {pairs} pairs for {unknowns} unknowns "
            f"(layout up to a rigid motion{' and per-node biases' if estimate_bias else ''}): "
            "need at least 7 nodes (more pairs than unknowns) to estimate biases from "
            "intra-robot ranges, or fix the biases (estimate_bias=False)"
        )
    samples: dict[tuple[int, int], list[float]] = {}
    for a, b, v in zip(loc.tolist(), peer.tolist(), r.tolist(), strict=True):
        if a in col and b in col and a != b and np.isfinite(v):
            key = (a, b) if col[a] < col[b] else (b, a)
            samples.setdefault(key, []).append(v)
    missing = [
        (a, b)
        for i, a in enumerate(ids)
        for b in ids[i + 1 :]
        if (min(a, b), max(a, b)) not in samples
    ]
    if missing:
        raise IdentifiabilityError(
            f"session lacks intra-robot ranges for node pairs {missing}: classical MDS needs "
            "every pair of the robot's nodes"
        )
    dist = np.zeros((k, k))
    for (a, b), vals in samples.items():
        dz = z.get(a, 0.0) - z.get(b, 0.0)
        horizontal = np.sqrt(max(float(np.median(vals)) ** 2 - dz * dz, 0.0))
        dist[col[a], col[b]] = dist[col[b], col[a]] = horizontal
    init = align_to_reference(
        classical_mds_2d(dist),
        [col[n] for n in x_axis_nodes],
        None if left_node is None else col[left_node],
    )
    if left_node is not None and abs(init[col[left_node], 1]) < MIN_LEFT_NODE_Y_M:
        raise ValueError(
            f"left node {left_node} lies {abs(init[col[left_node], 1]):.3f} m from the x axis "
            f"(under {MIN_LEFT_NODE_Y_M} m): it cannot tell the layout from its mirror image; "
            "choose a node off the axis through the x-axis node(s)"
        )
    obs = make_observations(loc, peer, r, np.zeros(3), 0.0, 0)
    problem = StaticProblem(
        nodes=tuple(ids),
        initial_xy_m={n: (float(init[col[n], 0]), float(init[col[n], 1])) for n in ids},
        z_offset_m=z,
        gauges=(Gauge(tuple(ids), origin_at_centroid=True, x_axis_slots=tuple(x_axis_nodes)),),
        estimate_bias=estimate_bias,
    )
    return solve_static_session(obs, problem, loss=loss, f_scale_m=f_scale_m, max_std_m=max_std_m)


@dataclass(frozen=True)
class RotationResult:
    """Offsets of the rotating robot's nodes from a rotation session.

    ``radius_m`` and ``angle_rad`` per node (angle in the body frame, measured from the
    bearing of the static peer at heading zero when that bearing was not given, i.e. then
    only angle differences between nodes are meaningful); ``offsets_xy_m`` the same as
    (x, y); ``distance_m`` and ``bearing_rad`` place the static peer node in the frame of the
    robot at heading zero. ``rmse_m`` of the fit.
    """

    node_ids: tuple[int, ...]
    radius_m: FloatArray
    angle_rad: FloatArray
    offsets_xy_m: FloatArray
    distance_m: float
    bearing_rad: float
    rmse_m: float
    n_samples: int


def solve_rotation(
    heading_rad: ArrayLike,
    node_id: ArrayLike,
    range_m: ArrayLike,
    *,
    dz_m: float | ArrayLike = 0.0,
    bearing_rad: float | None = None,
    loss: str = DEFAULT_LOSS,
    f_scale_m: float = DEFAULT_F_SCALE_M,
) -> RotationResult:
    """Fit r_t = || p - R(θ_t) · C^k || (3-D with height difference ``dz_m``) for a robot
    rotating in place about its body origin; ``heading_rad`` θ_t from odometry, p the static
    peer node at (D cos β, D sin β) in the frame of the robot at heading zero; ``dz_m`` the
    height of the static node above each on-board node (scalar or per row).

    Ranges must be bias-corrected beforehand (a constant bias is confounded with D). Without
    ``bearing_rad`` the bearing is fixed to 0 (only relative node angles are determined).
    Raises :class:`IdentifiabilityError` when the headings span less than 90°.
    """
    th = np.asarray(heading_rad, dtype=float).ravel()
    nid = np.asarray(node_id, dtype=np.int64).ravel()
    r = np.asarray(range_m, dtype=float).ravel()
    dz = np.broadcast_to(np.asarray(dz_m, dtype=float), r.shape)
    ok = np.isfinite(th) & np.isfinite(r)
    th, nid, r, dz = th[ok], nid[ok], r[ok], dz[ok]
    ids = tuple(int(n) for n in np.unique(nid))
    col = np.searchsorted(np.array(ids), nid)
    for k, n in enumerate(ids):
        h = np.sort(np.mod(th[col == k], 2 * np.pi))  # the largest gap, wrap-around included
        gaps = np.diff(np.r_[h, h[0] + 2 * np.pi]) if h.size else np.array([2 * np.pi])
        span = 2 * np.pi - float(np.max(gaps))
        if h.size < 5 or span < MIN_ROTATION_SPAN_RAD:
            raise IdentifiabilityError(
                f"session lacks rotation for node {n}: its headings span {np.degrees(span):.0f}° "
                f"over {h.size} samples; need at least {np.degrees(MIN_ROTATION_SPAN_RAD):.0f}° "
                "and 5 samples (a full turn is best)"
            )
    beta = 0.0 if bearing_rad is None else float(bearing_rad)
    # start: harmonic fit per node, r ≈ a0 + a1 cos θ + a2 sin θ, a1 = -ρ cos(φ-β), a2 = ρ sin(φ-β)
    x0 = [float(np.median(r))]
    for k in range(len(ids)):
        m = col == k
        a = np.c_[np.ones(m.sum()), np.cos(th[m]), np.sin(th[m])]
        coef = np.linalg.lstsq(a, r[m], rcond=None)[0]
        rho = float(np.hypot(coef[1], coef[2]))
        phi = beta + float(np.arctan2(coef[2], -coef[1]))
        x0 += [rho * np.cos(phi), rho * np.sin(phi)]

    def residual(x: FloatArray) -> FloatArray:
        d = x[0]
        px, py = d * np.cos(beta), d * np.sin(beta)
        cx, cy = x[1::2][col], x[2::2][col]
        c, s = np.cos(th), np.sin(th)
        ex = px - (c * cx - s * cy)
        ey = py - (s * cx + c * cy)
        return np.sqrt(ex * ex + ey * ey + dz * dz) - r

    sol = least_squares(residual, np.array(x0), loss=loss, f_scale=f_scale_m)
    xy = np.stack([sol.x[1::2], sol.x[2::2]], axis=1)
    res = sol.fun
    return RotationResult(
        node_ids=ids,
        radius_m=np.hypot(xy[:, 0], xy[:, 1]),
        angle_rad=np.arctan2(xy[:, 1], xy[:, 0]),
        offsets_xy_m=xy,
        distance_m=float(sol.x[0]),
        bearing_rad=beta,
        rmse_m=float(np.sqrt(np.mean(res * res))),
        n_samples=int(r.size),
    )
