"""Per-robot-pair affine range correction, fitted on the residuals of the per-node solve.

The issue's optional correction on top of the per-node biases (field practice 4.3):

    corrected_range = measured − b_k − b_l − (a_ij · measured + c_ij)

for every range between a node k of robot i and a node l of robot j, measured by either robot
(one undirected correction per robot pair: the runtime batcher does not keep which node
measured). ``a_ij`` (dimensionless) is a range scale error, ``c_ij`` (m) a constant per robot
pair. The scale is only separable from the layout and the facing-dependent bias when the
distance between the two robots varies: :func:`fit_pair_affine` refuses a scale when the
robot-centre distance spans less than ``min_span_m``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from calibration.solve import IdentifiabilityError, geometry_sandwich, robust_scale
from runtime.estimator.bias import RangeBiasModel

FloatArray = NDArray[np.float64]

# Residuals farther than this from zero are left out of the before/after RMSE (NLOS tails).
RMSE_INLIER_M = 0.5
DEFAULT_MIN_SPAN_M = 1.0
# A fitted |range_scale| at or above this is not a calibration but a broken session.
MAX_ABS_SCALE = 0.5


def pair_key(robot_a: str, robot_b: str) -> tuple[str, str]:
    """The undirected key of a robot pair (sorted ids)."""
    return (robot_a, robot_b) if robot_a <= robot_b else (robot_b, robot_a)


@dataclass(frozen=True, slots=True)
class PairAffine:
    """The affine correction of the ranges between ``robot_local`` and ``robot_peer``.

    ``range_scale`` a and ``range_offset_m`` c with their standard deviations (NaN when not
    estimated: an offset-only fit has a = 0), the rows used, the span (5th-95th percentile)
    of the robot-centre distance, and the RMSE of the residuals within 0.5 m before and after.
    """

    robot_local: str
    robot_peer: str
    range_scale: float
    range_offset_m: float
    range_scale_std: float = math.nan
    range_offset_std_m: float = math.nan
    n_samples: int = 0
    center_distance_span_m: float = math.nan
    rmse_before_m: float = math.nan
    rmse_after_m: float = math.nan

    def seen_from(self, robot: str) -> PairAffine:
        """The same correction keyed with ``robot`` as ``robot_local``."""
        if robot == self.robot_local:
            return self
        if robot != self.robot_peer:
            raise ValueError(f"robot {robot!r} is not in pair {self.robot_local}-{self.robot_peer}")
        return PairAffine(
            robot,
            self.robot_local,
            self.range_scale,
            self.range_offset_m,
            self.range_scale_std,
            self.range_offset_std_m,
            self.n_samples,
            self.center_distance_span_m,
            self.rmse_before_m,
            self.rmse_after_m,
        )


@dataclass(frozen=True)
class AffineTable:
    """Lookup of (a, c) per range from node ids: node id → robot id, robot pair → (a, c)."""

    robot_of_node: Mapping[int, str]
    terms: Mapping[tuple[str, str], tuple[float, float]]

    def lookup(self, local_ids: ArrayLike, peer_ids: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """(scale, offset_m) per range; zero for nodes or robot pairs without a correction."""
        loc = np.asarray(local_ids).ravel().tolist()
        peer = np.asarray(peer_ids).ravel().tolist()
        scale = np.zeros(len(loc))
        offset = np.zeros(len(loc))
        robot = self.robot_of_node
        for m, (k, l_id) in enumerate(zip(loc, peer, strict=True)):
            ra, rb = robot.get(k), robot.get(l_id)
            if ra is None or rb is None:
                continue
            t = self.terms.get(pair_key(ra, rb))
            if t is not None:
                scale[m], offset[m] = t
        return scale, offset

    def correction(
        self, local_ids: ArrayLike, peer_ids: ArrayLike, ranges_m: ArrayLike
    ) -> FloatArray:
        """a · measured + c per range (m), the amount to subtract."""
        scale, offset = self.lookup(local_ids, peer_ids)
        return scale * np.asarray(ranges_m, dtype=float).ravel() + offset


def affine_table(
    corrections: Sequence[PairAffine], robot_of_node: Mapping[int, str]
) -> AffineTable:
    """An :class:`AffineTable`; one entry per undirected pair (later duplicates must agree)."""
    terms: dict[tuple[str, str], tuple[float, float]] = {}
    for p in corrections:
        key = pair_key(p.robot_local, p.robot_peer)
        value = (p.range_scale, p.range_offset_m)
        old = terms.get(key)
        if old is not None and not np.allclose(old, value, rtol=0.0, atol=1e-6):
            raise ValueError(
                f"robot pair {key[0]}-{key[1]}: two different affine corrections {old} and {value}"
            )
        terms[key] = value
    return AffineTable(dict(robot_of_node), terms)


@dataclass(frozen=True)
class AffineBiasModel(RangeBiasModel):
    """:class:`RangeBiasModel` plus the per-robot-pair affine term, applied by :meth:`correct`.

    The estimator's model expresses per-node and per-pair constants only; the affine term
    depends on the measured range, so it lives here: ``correct`` returns
    measured − bias − (a · measured + c). :meth:`bias` and :meth:`constant_bias` stay the
    range-independent part (the pipeline only calls ``correct``).
    """

    affine: AffineTable = field(default_factory=lambda: AffineTable({}, {}))

    def correct(
        self,
        local_ids: ArrayLike,
        peer_ids: ArrayLike,
        ranges_m: ArrayLike,
        pose_guess: ArrayLike | None = None,
        max_range_m: float = math.inf,
    ) -> FloatArray:
        """Corrected ranges: :meth:`RangeBiasModel.correct` (NaN where the measured range is
        invalid) minus a · measured + c."""
        r = np.asarray(ranges_m, dtype=float).ravel()
        base = super().correct(local_ids, peer_ids, r, pose_guess, max_range_m)
        return base - self.affine.correction(local_ids, peer_ids, r)


def _rmse(e: FloatArray) -> float:
    keep = np.abs(e) < RMSE_INLIER_M
    return float(np.sqrt(np.mean(e[keep] ** 2))) if keep.any() else math.nan


def fit_pair_affine(
    residual_m: ArrayLike,
    range_m: ArrayLike,
    robot_local: Sequence[str],
    robot_peer: Sequence[str],
    center_distance_m: ArrayLike,
    *,
    estimate_scale: bool = True,
    min_span_m: float = DEFAULT_MIN_SPAN_M,
    loss: str = "soft_l1",
    f_scale_m: float = 0.05,
    geometry: ArrayLike | None = None,
) -> dict[tuple[str, str], PairAffine]:
    """Robust fit of residual ≈ a · measured + c per undirected robot pair (module docstring).

    ``residual_m`` = measured − predicted by the per-node model (offsets and b_k + b_l),
    ``center_distance_m`` the horizontal robot-centre distance of each row (from the known
    poses). The fit regresses the residual on the predicted range q (residual = s·q + o,
    then a = s/(1+s), c = o/(1+s)): the measured range carries the residual's own noise,
    which as the regressor would read as a scale (errors in variables). ``geometry`` numbers
    each row's geometry (:func:`calibration.solve.geometry_index`; None: every row its own):
    rows of one geometry share its error, so the standard deviations are the sandwich over
    geometries, as the static solve's, not over rows (a static pose recorded at 1 Hz had
    made them about 5× too small with 20 rows per geometry). Raises
    :class:`IdentifiabilityError` naming the pair when it has fewer than 3 rows, or when
    ``estimate_scale`` and the centre distance spans less than ``min_span_m``.
    Returns one :class:`PairAffine` per pair, keyed and oriented by :func:`pair_key`.
    """
    e = np.asarray(residual_m, dtype=float).ravel()
    r = np.asarray(range_m, dtype=float).ravel()
    dist = np.asarray(center_distance_m, dtype=float).ravel()
    keys = [pair_key(a, b) for a, b in zip(robot_local, robot_peer, strict=True)]
    if not (e.size == r.size == dist.size == len(keys)):
        raise ValueError("fit_pair_affine: input lengths differ")
    finite = np.isfinite(e) & np.isfinite(r)
    geo = np.arange(e.size) if geometry is None else np.asarray(geometry, dtype=np.intp).ravel()
    if geo.size != e.size:
        raise ValueError("fit_pair_affine: geometry has another length than the residuals")
    out: dict[tuple[str, str], PairAffine] = {}
    key_arr = np.array([f"{a}\x00{b}" for a, b in keys]) if keys else np.zeros(0, dtype=str)
    for key in sorted(set(keys)):
        if key[0] == key[1]:
            continue
        m = (key_arr == f"{key[0]}\x00{key[1]}") & finite
        ek, rk = e[m], r[m]
        qk = rk - ek  # the predicted range, free of the range noise
        name = f"robot pair {key[0]}-{key[1]}"
        if ek.size < 3:
            raise IdentifiabilityError(
                f"{name}: only {ek.size} ranges; the affine correction needs at least 3"
            )
        lo, hi = np.percentile(dist[m], [5.0, 95.0])
        span = float(hi - lo)
        if estimate_scale and span < min_span_m:
            raise IdentifiabilityError(
                f"{name}: the robot-centre distance spans only {span:.2f} m (5th-95th "
                f"percentile; need >= {min_span_m} m): a range scale is not separable from "
                "the layout and the facing-dependent bias at a fixed distance. Record the pair "
                "over a range of distances (e.g. one robot driving in and out) or fit the "
                "offset only"
            )
        cols = [qk, np.ones_like(qk)] if estimate_scale else [np.ones_like(qk)]
        a = np.stack(cols, axis=1)
        x0 = np.linalg.lstsq(a, ek, rcond=None)[0]
        sol = least_squares(
            lambda p, a=a, ek=ek: a @ p - ek,
            x0,
            jac=lambda p, a=a: a,
            loss=loss,
            f_scale=f_scale_m,
        )
        res = ek - a @ sol.x
        inl = np.abs(res) <= 3.0 * max(robust_scale(res), 1e-4)
        keep = inl if inl.sum() > a.shape[1] else np.ones_like(inl)
        n_geometries = np.unique(geo[m][keep]).size
        if n_geometries <= a.shape[1]:  # as the static solve refuses it
            raise IdentifiabilityError(
                f"{name}: its ranges come from {n_geometries} distinct geometries (node pair "
                f"and relative pose) for {a.shape[1]} unknowns: the fit is exact, so nothing "
                "is left to tell its uncertainty from; record more poses"
            )
        group = np.unique(geo[m][keep], return_inverse=True)[1].ravel()
        a_inv = np.linalg.pinv(a[keep].T @ a[keep])
        cov = geometry_sandwich(a[keep], res[keep], group, lambda a_g, a_inv=a_inv: a_g @ a_inv)
        if estimate_scale:  # (s, o) -> (a, c) = (s, o)/(1 + s), covariance by its Jacobian
            s_, o_ = sol.x
            g = np.array([[1.0, 0.0], [-o_, 1.0 + s_]]) / (1.0 + s_) ** 2
            cov = g @ cov @ g.T
            scale, offset = float(s_ / (1.0 + s_)), float(o_ / (1.0 + s_))
        else:
            scale, offset = 0.0, float(sol.x[0])
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
        if abs(scale) >= MAX_ABS_SCALE:
            raise IdentifiabilityError(
                f"{name}: fitted range scale {scale:+.3f} is not a plausible calibration "
                f"(|a| must stay below {MAX_ABS_SCALE}); check the poses and node ids"
            )
        out[key] = PairAffine(
            robot_local=key[0],
            robot_peer=key[1],
            range_scale=scale,
            range_offset_m=offset,
            range_scale_std=float(std[0]) if estimate_scale else math.nan,
            range_offset_std_m=float(std[-1]),
            n_samples=int(ek.size),
            center_distance_span_m=span,
            rmse_before_m=_rmse(ek),
            rmse_after_m=_rmse(ek - (scale * rk + offset)),
        )
    return out
