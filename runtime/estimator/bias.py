"""Range-bias models applied to the ranges before the solve of Eq. 1, and their fitting.

bias(k, l) = E[measured − true range] between node k (local) and node l (peer):

    bias = constant + node[k] + node[l] + pair[(k, l)]
           + a · (cos α_k + cos α_l)/2 + b · cos α_k · cos α_l        (facing term)

α_k is the angle between node k's outward direction (its horizontal offset from its robot's
body origin) and the 3-D line of sight to node l; α_l likewise from l towards k. On MURP face
to face (cos = +1, +1) reads ≈ −0.16 m and facing away (−1, −1) ≈ −0.05 m. The facing term
needs a pose guess; :func:`solve_with_bias` re-solves at the estimate (fixed-point
iterations). Corrected range = measured − bias. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Hashable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from runtime.estimator.ranging import (
    DEFAULT_OPTIONS,
    RangingOptions,
    RangingQuality,
    RelativePoseResult,
    solve_relative_pose,
)
from runtime.geometry import transform_points, wrap_angle

FloatArray = NDArray[np.float64]


def facing_cosines(
    pose_i_j: ArrayLike,
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """cos α of each node of every range pair towards the other node, at pose T_i_j.

    A node's outward direction is its horizontal body-frame offset from the body origin
    (cos = 0 for a node at the origin). Returns ``(cos_i, cos_j)``, each of shape (M,).
    """
    a = np.asarray(nodes_i, dtype=float)[np.asarray(idx_i, dtype=np.intp)]
    b = np.asarray(nodes_j, dtype=float)[np.asarray(idx_j, dtype=np.intp)]
    pose = np.asarray(pose_i_j, dtype=float)
    b_in_i = transform_points(pose, b)
    los = b_in_i - a
    los /= np.maximum(np.linalg.norm(los, axis=1), 1e-12)[:, None]

    def outward(xy: FloatArray) -> FloatArray:
        n = np.hypot(xy[:, 0], xy[:, 1])
        return np.divide(xy, n[:, None], out=np.zeros_like(xy), where=n[:, None] > 1e-9)

    out_i = outward(a[:, :2])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    out_j_body = outward(b[:, :2])
    out_j = np.stack(
        [c * out_j_body[:, 0] - s * out_j_body[:, 1], s * out_j_body[:, 0] + c * out_j_body[:, 1]],
        axis=1,
    )
    cos_i = np.sum(out_i * los[:, :2], axis=1)
    cos_j = -np.sum(out_j * los[:, :2], axis=1)
    return cos_i, cos_j


@dataclass(frozen=True, slots=True)
class FacingTerm:
    """Coefficients (m) of the facing-dependent bias: a·(cos_k + cos_l)/2 + b·cos_k·cos_l."""

    mean_cos_m: float = 0.0
    product_cos_m: float = 0.0

    def __call__(self, cos_local: ArrayLike, cos_peer: ArrayLike) -> FloatArray:
        """Facing bias (m) for the given cosines."""
        ck = np.asarray(cos_local, dtype=float)
        cl = np.asarray(cos_peer, dtype=float)
        return self.mean_cos_m * 0.5 * (ck + cl) + self.product_cos_m * ck * cl


@dataclass(frozen=True)
class RangeBiasModel:
    """In-memory range-bias model (see the module docstring for the formula).

    ``pair_m`` is keyed by the directed pair (measuring node id, peer node id); a lookup
    falls back to the reversed pair, so an undirected calibration needs one key per pair.
    ``node_positions_m`` (node id → body-frame (x, y, z), z from the floor) is only needed by
    :meth:`correct` with a pose guess and a facing term.
    """

    constant_m: float = 0.0
    node_m: Mapping[int, float] = field(default_factory=dict)
    pair_m: Mapping[tuple[int, int], float] = field(default_factory=dict)
    facing: FacingTerm | None = None
    node_positions_m: Mapping[int, Sequence[float]] = field(default_factory=dict)

    def constant_bias(self, local_ids: ArrayLike, peer_ids: ArrayLike) -> FloatArray:
        """The pose-independent part of the bias (m) per range."""
        loc = np.asarray(local_ids).ravel().tolist()
        peer = np.asarray(peer_ids).ravel().tolist()
        node = self.node_m
        pair = self.pair_m
        out = np.empty(len(loc))
        for m, (k, l_id) in enumerate(zip(loc, peer, strict=True)):
            p = pair.get((k, l_id))
            if p is None:
                p = pair.get((l_id, k), 0.0)
            out[m] = self.constant_m + node.get(k, 0.0) + node.get(l_id, 0.0) + p
        return out

    def bias(
        self,
        local_ids: ArrayLike,
        peer_ids: ArrayLike,
        cos_local: ArrayLike | None = None,
        cos_peer: ArrayLike | None = None,
    ) -> FloatArray:
        """Bias (m) per range; the facing term is left out when the cosines are not given
        (its mean over uniformly distributed facings is zero)."""
        b = self.constant_bias(local_ids, peer_ids)
        if self.facing is not None and cos_local is not None and cos_peer is not None:
            b = b + self.facing(cos_local, cos_peer)
        return b

    def correct(
        self,
        local_ids: ArrayLike,
        peer_ids: ArrayLike,
        ranges_m: ArrayLike,
        pose_guess: ArrayLike | None = None,
        max_range_m: float = math.inf,
    ) -> FloatArray:
        """Corrected ranges = measured − bias; NaN where the measured range is not a range
        (not finite, ≤ 0 or beyond ``max_range_m``): validity is a property of the reading,
        and a placeholder 0 must not become a range by a negative bias.

        ``local_ids`` are nodes of robot i, ``peer_ids`` of robot j and ``pose_guess`` is
        T_i_j; the facing term is used only with a pose guess and known node positions for
        every id (ranges with an unknown node get the constant part only).
        """
        r = np.asarray(ranges_m, dtype=float).ravel()
        loc = np.asarray(local_ids).ravel()
        peer = np.asarray(peer_ids).ravel()
        if not (loc.size == peer.size == r.size):
            raise ValueError("RangeBiasModel.correct: local_ids, peer_ids, ranges_m lengths differ")
        return _invalid_to_nan(r, self._corrected(loc, peer, r, pose_guess), max_range_m)

    def _corrected(
        self, loc: NDArray, peer: NDArray, r: FloatArray, pose_guess: ArrayLike | None
    ) -> FloatArray:
        if self.facing is None or pose_guess is None or loc.size == 0:
            return r - self.constant_bias(loc, peer)
        pos = self.node_positions_m
        pairs = zip(loc.tolist(), peer.tolist(), strict=True)
        known = np.array([k in pos and p in pos for k, p in pairs], dtype=bool)
        cos_k = np.zeros(r.size)
        cos_l = np.zeros(r.size)
        if known.any():
            a = np.array([pos[k] for k in loc[known].tolist()], dtype=float).reshape(-1, 3)
            b = np.array([pos[p] for p in peer[known].tolist()], dtype=float).reshape(-1, 3)
            idx = np.arange(a.shape[0])
            cos_k[known], cos_l[known] = facing_cosines(pose_guess, a, b, idx, idx)
        return r - self.bias(loc, peer, cos_k, cos_l)


def _invalid_to_nan(measured: FloatArray, corrected: FloatArray, max_range_m: float) -> FloatArray:
    bad = ~(np.isfinite(measured) & (measured > 0.0) & (measured <= max_range_m))
    return np.where(bad, np.nan, corrected) if bad.any() else corrected


def solve_with_bias(
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    ids_i: ArrayLike,
    ids_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
    ranges_m: ArrayLike,
    sigma_m: float | ArrayLike,
    model: RangeBiasModel,
    *,
    initial_guess: ArrayLike | None = None,
    options: RangingOptions = DEFAULT_OPTIONS,
    fixed_point_iterations: int = 2,
    fixed_point_tolerance: tuple[float, float] = (0.02, 0.02),
) -> RelativePoseResult:
    """Eq. 1 on bias-corrected ranges; with a facing term, re-correct at the estimate and
    re-solve warm-started, at most ``fixed_point_iterations`` times.

    The first correction uses ``initial_guess`` for the facing term when given, else the
    constant part only. The iteration stops early when the estimate is within
    ``fixed_point_tolerance`` (m, rad) of the pose the bias was evaluated at: with a good
    warm start one solve suffices (with MURP-sized coefficients, |a| ≈ 0.06 m, the facing
    bias moves by < 1 cm per 0.1 rad). Flags of the first solve (NO_PRIOR_INIT,
    WARM_START_REJECTED, MIRROR_AMBIGUOUS) are kept; iterations are summed. Arguments as
    :func:`runtime.estimator.ranging.solve_relative_pose`, plus the node ids ``ids_i`` (K,),
    ``ids_j`` (L,) that the model is keyed by.
    """
    ni = np.asarray(nodes_i, dtype=float)
    nj = np.asarray(nodes_j, dtype=float)
    ii = np.asarray(idx_i, dtype=np.intp).ravel()
    jj = np.asarray(idx_j, dtype=np.intp).ravel()
    r = np.asarray(ranges_m, dtype=float).ravel()
    good = (ii >= 0) & (ii < ni.shape[0]) & (jj >= 0) & (jj < nj.shape[0])
    loc = np.full(ii.size, -1, dtype=np.int64)
    peer = np.full(jj.size, -1, dtype=np.int64)
    loc[good] = np.asarray(ids_i)[ii[good]]
    peer[good] = np.asarray(ids_j)[jj[good]]

    def corrected(pose: ArrayLike | None) -> FloatArray:  # validity judged before the bias
        if pose is None or model.facing is None:
            return _invalid_to_nan(r, r - model.bias(loc, peer), options.max_range_m)
        ci, cj = np.zeros(r.size), np.zeros(r.size)
        ci[good], cj[good] = facing_cosines(pose, ni, nj, ii[good], jj[good])
        return _invalid_to_nan(r, r - model.bias(loc, peer, ci, cj), options.max_range_m)

    guess = None if initial_guess is None else np.asarray(initial_guess, dtype=float)
    res = solve_relative_pose(
        ni, nj, ii, jj, corrected(guess), sigma_m, initial_guess=guess, options=options
    )
    if model.facing is None:
        return res
    first_flags = res.flags & (
        RangingQuality.NO_PRIOR_INIT
        | RangingQuality.WARM_START_REJECTED
        | RangingQuality.MIRROR_AMBIGUOUS  # found by the cold search only, kept by the re-solve
    )
    iterations = res.iterations
    bias_pose = guess
    tol_m, tol_rad = fixed_point_tolerance
    for _ in range(fixed_point_iterations):
        if res.pose is None:
            break
        if bias_pose is not None:
            d = res.pose - bias_pose
            if math.hypot(d[0], d[1]) < tol_m and abs(float(wrap_angle(d[2]))) < tol_rad:
                break
        bias_pose = res.pose
        res = solve_relative_pose(
            ni, nj, ii, jj, corrected(bias_pose), sigma_m, initial_guess=bias_pose, options=options
        )
        iterations += res.iterations
    return dataclasses.replace(res, iterations=iterations, flags=res.flags | first_flags)


Granularity = Literal["global", "pair", "directed-pair", "node"]


def _inliers(errors: FloatArray, max_abs_error_m: float | None) -> NDArray[np.bool_]:
    ok = np.isfinite(errors)
    if max_abs_error_m is not None and ok.any():
        ok &= np.abs(errors - np.median(errors[ok])) <= max_abs_error_m
    return ok


def fit_constant_bias(
    local_ids: ArrayLike,
    peer_ids: ArrayLike,
    range_error_m: ArrayLike,
    *,
    per: Granularity = "pair",
    max_abs_error_m: float | None = 0.5,
) -> RangeBiasModel:
    """Fit a constant bias model to range errors (measured − true) by least squares.

    ``per="pair"`` gives one mean per unordered node pair, ``"directed-pair"`` per (measuring,
    peer) pair, ``"node"`` one value per node with bias = node[k] + node[l] (minimum-norm
    least squares: between two robots a shift of +c on one robot's nodes and −c on the
    other's is unobservable), ``"global"`` one constant. Errors farther than
    ``max_abs_error_m`` from the median (NLOS outliers) are left out, then the model is fitted
    again without the errors that far from its own prediction: a node or pair whose real
    offset is near that bound had lost the upper tail of its errors to the global median's
    cut (an offset of 0.65 m read 0.53 m).
    """
    loc = np.asarray(local_ids).ravel()
    peer = np.asarray(peer_ids).ravel()
    e = np.asarray(range_error_m, dtype=float).ravel()
    ok = _inliers(e, max_abs_error_m)
    model = _fit_constant_bias(loc[ok], peer[ok], e[ok], per)
    if max_abs_error_m is None or not ok.any():
        return model
    resid = e - model.constant_bias(loc, peer)
    again = np.isfinite(resid) & (np.abs(resid) <= max_abs_error_m)
    if np.array_equal(again, ok):
        return model
    return _fit_constant_bias(loc[again], peer[again], e[again], per)


def _fit_constant_bias(
    loc: NDArray, peer: NDArray, e: FloatArray, per: Granularity
) -> RangeBiasModel:
    if e.size == 0:
        return RangeBiasModel()
    if per == "global":
        return RangeBiasModel(constant_m=float(np.mean(e)))
    if per in ("pair", "directed-pair"):
        sums: dict[tuple[int, int], list[float]] = {}
        for k, p, err in zip(loc.tolist(), peer.tolist(), e.tolist(), strict=True):
            key = (k, p) if per == "directed-pair" else (min(k, p), max(k, p))
            acc = sums.setdefault(key, [0.0, 0.0])
            acc[0] += err
            acc[1] += 1.0
        return RangeBiasModel(pair_m={key: s / n for key, (s, n) in sums.items()})
    if per == "node":
        nodes, inv = np.unique(np.concatenate([loc, peer]), return_inverse=True)
        a = np.zeros((e.size, nodes.size))
        rows = np.arange(e.size)
        np.add.at(a, (rows, inv[: e.size]), 1.0)
        np.add.at(a, (rows, inv[e.size :]), 1.0)
        x = np.linalg.lstsq(a, e, rcond=None)[0]
        return RangeBiasModel(node_m={int(n): float(v) for n, v in zip(nodes, x, strict=True)})
    raise ValueError(f"fit_constant_bias: per must be global, pair, directed-pair or node: {per!r}")


BIAS_GRANULARITIES: tuple[Granularity, ...] = ("global", "node", "pair")


@dataclass(frozen=True)
class BiasSelection:
    """Result of :func:`select_constant_bias`: the chosen granularity, the model refitted on
    all the data, and each candidate's held-out RMS error (m)."""

    per: Granularity
    model: RangeBiasModel
    held_out_rms_m: dict[Granularity, float]


# A finer bias granularity must predict a separate session at least this much better (held-out
# RMS) to be chosen: two sessions' multipath differ by about that much, and a per-node model
# fitted on that difference turns the estimates (paper_tc1_0.3, which has no per-node bias:
# per node 0.4 % better held out, 0.8° worse in rotation in Table I; stop 22).
MIN_GRANULARITY_GAIN = 0.02


def select_constant_bias(
    local_ids: ArrayLike,
    peer_ids: ArrayLike,
    range_error_m: ArrayLike,
    held_out: ArrayLike,
    *,
    candidates: Sequence[Granularity] = BIAS_GRANULARITIES,
    max_abs_error_m: float | None = 0.5,
    min_gain: float | None = None,
) -> BiasSelection:
    """Choose the bias granularity that predicts held-out data best, then fit it on all.

    Each candidate of :func:`fit_constant_bias` is fitted on the rows not ``held_out`` and
    scored by the RMS of the held-out rows' inlier errors after its correction; ``candidates``
    run from coarse to fine, and a finer one replaces the choice only when it lowers that RMS
    by at least ``min_gain`` (a fraction; default :data:`MIN_GRANULARITY_GAIN`). Hold out a
    separate session (another day, another path): range errors correlated along the path
    (multipath) make a per-pair mean of one session a poor predictor of another, and only
    what stays constant between sessions (a node's or the whole system's offset) carries
    over, which a split inside one session would not show.
    """
    loc = np.asarray(local_ids).ravel()
    peer = np.asarray(peer_ids).ravel()
    e = np.asarray(range_error_m, dtype=float).ravel()
    test = np.asarray(held_out, dtype=bool).ravel()
    if not (loc.size == peer.size == e.size == test.size):
        raise ValueError("select_constant_bias: input lengths differ")
    if test.all() or not test.any():
        raise ValueError("select_constant_bias: need rows both to fit and to hold out")
    fit = ~test
    test_ok = _inliers(e[test], max_abs_error_m)
    scores: dict[Granularity, float] = {}
    for per in candidates:
        model = fit_constant_bias(
            loc[fit], peer[fit], e[fit], per=per, max_abs_error_m=max_abs_error_m
        )
        resid = (e[test] - model.constant_bias(loc[test], peer[test]))[test_ok]
        scores[per] = float(np.sqrt(np.mean(resid * resid))) if resid.size else math.inf
    gain = MIN_GRANULARITY_GAIN if min_gain is None else min_gain
    best = candidates[0]
    for per in candidates[1:]:
        if scores[per] < scores[best] * (1.0 - gain):
            best = per
    model = fit_constant_bias(loc, peer, e, per=best, max_abs_error_m=max_abs_error_m)
    return BiasSelection(best, model, scores)


@dataclass(frozen=True, slots=True)
class FacingFit:
    """Result of :func:`fit_facing_bias`: the facing term, one intercept per group (m), and
    the RMS of the inlier errors before and after the model."""

    facing: FacingTerm
    intercepts_m: dict[Hashable, float]
    rms_before_m: float
    rms_after_m: float
    n_used: int


def fit_facing_bias(
    cos_local: ArrayLike,
    cos_peer: ArrayLike,
    range_error_m: ArrayLike,
    *,
    groups: Sequence[Hashable] | None = None,
    product_term: bool = True,
    max_abs_error_m: float | None = 0.5,
) -> FacingFit:
    """Linear least squares of error = intercept[group] + a·(c_k + c_l)/2 (+ b·c_k·c_l).

    ``groups`` (one key per range, e.g. the robot pair) gets its own intercept, the facing
    coefficients are shared; without groups there is a single intercept keyed ``None``. The
    cosines come from :func:`facing_cosines` at the true pose of a calibration run.
    """
    ck = np.asarray(cos_local, dtype=float).ravel()
    cl = np.asarray(cos_peer, dtype=float).ravel()
    e = np.asarray(range_error_m, dtype=float).ravel()
    keys = [None] * e.size if groups is None else list(groups)
    if not (ck.size == cl.size == e.size == len(keys)):
        raise ValueError(
            "fit_facing_bias: cos_local, cos_peer, range_error_m and groups lengths differ"
        )
    ok = _inliers(e, max_abs_error_m) & np.isfinite(ck) & np.isfinite(cl)
    uniq = list(dict.fromkeys(k for k, good in zip(keys, ok, strict=True) if good))
    col = {k: n for n, k in enumerate(uniq)}
    idx = np.array([col[k] for k, good in zip(keys, ok, strict=True) if good], dtype=np.intp)
    ck, cl, e = ck[ok], cl[ok], e[ok]
    n_feat = 2 if product_term else 1
    a = np.zeros((e.size, len(uniq) + n_feat))
    a[np.arange(e.size), idx] = 1.0
    a[:, len(uniq)] = 0.5 * (ck + cl)
    if product_term:
        a[:, len(uniq) + 1] = ck * cl
    if e.size == 0:
        return FacingFit(FacingTerm(), {}, math.nan, math.nan, 0)
    x = np.linalg.lstsq(a, e, rcond=None)[0]
    resid = e - a @ x
    facing = FacingTerm(float(x[len(uniq)]), float(x[len(uniq) + 1]) if product_term else 0.0)
    return FacingFit(
        facing,
        {k: float(x[n]) for k, n in col.items()},
        float(np.sqrt(np.mean(e * e))),
        float(np.sqrt(np.mean(resid * resid))),
        int(e.size),
    )
