"""Residuals of a calibration against ranges at known poses, per node and per pair.

Residual = measured − (d(T_i_j, C_i^k, C_j^l) + b_k + b_l): the Eq. 1 range model with the
calibrated offsets and per-node biases. Pure: arrays in, arrays out.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from calibration.files import Calibration, NodeCalibration
from calibration.solve import CalibrationResult, RangeObservations

FloatArray = NDArray[np.float64]


def range_residuals(
    obs: RangeObservations,
    positions_m: Mapping[int, Sequence[float]],
    bias_m: Mapping[int, float] | None = None,
) -> FloatArray:
    """measured − predicted per row; ``positions_m`` node id → body-frame (x, y, z offset)."""
    bias = bias_m or {}
    a = np.array([positions_m[int(n)] for n in obs.local_node], dtype=float).reshape(-1, 3)
    b = np.array([positions_m[int(n)] for n in obs.peer_node], dtype=float).reshape(-1, 3)
    pose = obs.pose_local_peer
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    ex = pose[:, 0] + c * b[:, 0] - s * b[:, 1] - a[:, 0]
    ey = pose[:, 1] + s * b[:, 0] + c * b[:, 1] - a[:, 1]
    ez = obs.dz_m + b[:, 2] - a[:, 2]
    pred = np.sqrt(ex * ex + ey * ey + ez * ez)
    pred += np.array([bias.get(int(n), 0.0) for n in obs.local_node])
    pred += np.array([bias.get(int(n), 0.0) for n in obs.peer_node])
    return obs.range_m - pred


@dataclass(frozen=True, slots=True)
class ResidualStats:
    """Statistics of a set of residuals (m)."""

    n: int
    mean_m: float
    rmse_m: float
    median_abs_m: float

    @staticmethod
    def of(res: FloatArray) -> ResidualStats:
        """Statistics of ``res``."""
        if res.size == 0:
            return ResidualStats(0, float("nan"), float("nan"), float("nan"))
        return ResidualStats(
            int(res.size),
            float(np.mean(res)),
            float(np.sqrt(np.mean(res * res))),
            float(np.median(np.abs(res))),
        )


@dataclass(frozen=True)
class ResidualReport:
    """Overall, per-node (every range the node takes part in) and per directed pair."""

    overall: ResidualStats
    per_node: dict[int, ResidualStats]
    per_pair: dict[tuple[int, int], ResidualStats]


def residual_report(obs: RangeObservations, residuals: FloatArray) -> ResidualReport:
    """Group residuals by node and by directed pair (local, peer)."""
    per_node: dict[int, ResidualStats] = {}
    for n in np.unique(np.concatenate([obs.local_node, obs.peer_node])).tolist():
        mask = (obs.local_node == n) | (obs.peer_node == n)
        per_node[int(n)] = ResidualStats.of(residuals[mask])
    per_pair: dict[tuple[int, int], ResidualStats] = {}
    keys = np.stack([obs.local_node, obs.peer_node], axis=1)
    uniq, inv = np.unique(keys, axis=0, return_inverse=True)
    for k, (a, b) in enumerate(uniq.tolist()):
        per_pair[(int(a), int(b))] = ResidualStats.of(residuals[inv.ravel() == k])
    return ResidualReport(ResidualStats.of(residuals), per_node, per_pair)


def positions_and_biases(
    calibrations: Sequence[Calibration],
) -> tuple[dict[int, tuple[float, float, float]], dict[int, float]]:
    """Node offsets and biases of several robots' calibrations, keyed by node id."""
    pos: dict[int, tuple[float, float, float]] = {}
    bias: dict[int, float] = {}
    for cal in calibrations:
        for n in cal.nodes:
            pos[n.id] = n.offset_in_body_frame_m
            bias[n.id] = n.range_bias_m
    return pos, bias


def calibrations_from_result(
    result: CalibrationResult,
    robots: Mapping[str, Sequence[int]],
    *,
    z_offset_m: Mapping[int, float],
    method: str,
    source_recording: str,
    source_sha256: str,
    estimated_offsets: bool = True,
    estimated_bias: bool = True,
) -> dict[str, Calibration]:
    """Split a solve into one :class:`Calibration` per robot (``robots``: id → node ids).

    Residual statistics are those of the whole solve; the z offset is the configured one
    (not observable from planar poses), its standard deviation NaN.
    """
    nan = float("nan")
    out: dict[str, Calibration] = {}
    median_abs = float(np.median(np.abs(result.residuals_m)))
    for rid, ids in robots.items():
        nodes = []
        for n in ids:
            x, y = result.offsets_xy_m[n]
            sx, sy = result.offsets_xy_std_m[n] if estimated_offsets else (nan, nan)
            nodes.append(
                NodeCalibration(
                    id=int(n),
                    offset_in_body_frame_m=(x, y, float(z_offset_m.get(n, 0.0))),
                    offset_std_m=(sx, sy, nan),
                    range_bias_m=result.bias_m[n],
                    range_bias_std_m=result.bias_std_m[n] if estimated_bias else nan,
                    n_samples=result.n_samples_per_node[n],
                )
            )
        out[rid] = Calibration(
            robot_id=rid,
            nodes=tuple(nodes),
            method=method,
            residual_rmse_m=result.rmse_m,
            residual_median_abs_m=median_abs,
            n_samples=result.n_samples,
            source_recording=source_recording,
            source_sha256=source_sha256,
        )
    return out
