"""Typed measurement records shared by every layer.

Units are SI and angles radians. Times: ``host_time_ns`` is the host's monotonic clock (or the
recording's time base in replays) when the bytes arrived; device times are kept alongside in
the device's own unit (LinkTrack: milliseconds).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RangeSample:
    """One directed UWB range: measured by node ``local_node_id`` to node ``peer_node_id``."""

    local_node_id: int
    peer_node_id: int
    range_m: float
    fp_rssi_db: float
    rx_rssi_db: float
    local_time_ms: int | None
    system_time_ms: int | None
    host_time_ns: int


@dataclass(frozen=True, slots=True)
class OdometrySample:
    """Planar odometry of one robot.

    ``x_m, y_m, theta_rad`` is the pose in the odometry frame (x forward, y left, θ CCW);
    ``dx_m, dy_m, dtheta_rad`` is the increment since the previous sample expressed in the
    previous body frame. ``covariance`` is the 3x3 covariance of the increment (row-major,
    9 floats, order dx, dy, dθ) or ``None`` when the source gives none. ``discontinuity`` is
    set when no increment may span the gap to the previous sample (reset, time jump, gap);
    the increment is then zero.
    """

    t_s: float
    x_m: float
    y_m: float
    theta_rad: float
    dx_m: float
    dy_m: float
    dtheta_rad: float
    covariance: tuple[float, ...] | None
    discontinuity: bool
    host_time_ns: int
