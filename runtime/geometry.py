"""SE(2) helpers shared by the estimator, the simulator and calibration.

Poses are numpy arrays ``[x, y, theta]`` (metres, radians, θ CCW). ``compose(a, b)`` is
a · b; ``between(a, b)`` is a^-1 · b, so ``T_i_j = between(T_w_i, T_w_j)``. All functions
accept a single pose of shape (3,) or a stack of shape (..., 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


_TWO_PI = 2.0 * np.pi


def wrap_angle(theta: ArrayLike) -> FloatArray:
    """Wrap angles to [-π, π) (floor form: faster than the float modulo on the hot path)."""
    t = np.asarray(theta, dtype=float)
    return t - _TWO_PI * np.floor((t + np.pi) * (1.0 / _TWO_PI))


def compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """SE(2) product a · b (b expressed in a's frame); stacks broadcast against each other."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = wrap_angle(a[..., 2] + b[..., 2])
    return out


def inverse(a: ArrayLike) -> FloatArray:
    """SE(2) inverse a^-1."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(a.shape)
    out[..., 0] = -c * a[..., 0] - s * a[..., 1]
    out[..., 1] = s * a[..., 0] - c * a[..., 1]
    out[..., 2] = wrap_angle(-a[..., 2])
    return out


def between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """a^-1 · b: the pose of b in a's frame (``T_i_j = between(T_w_i, T_w_j)``)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = c * dy - s * dx
    out[..., 2] = wrap_angle(b[..., 2] - a[..., 2])
    return out


def transform_points(pose: ArrayLike, points: ArrayLike) -> FloatArray:
    """Map body-frame points (..., 2) or (..., 3) into the frame in which ``pose`` is given.

    A third coordinate (height) passes through unchanged: poses are planar.
    """
    pose = np.asarray(pose, dtype=float)
    pts = np.asarray(points, dtype=float)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    out = np.array(pts, dtype=float, copy=True)
    out[..., 0] = pose[..., 0] + c * pts[..., 0] - s * pts[..., 1]
    out[..., 1] = pose[..., 1] + s * pts[..., 0] + c * pts[..., 1]
    return out


def node_ranges(
    pose_i_j: ArrayLike,
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
) -> FloatArray:
    """Predicted ranges d(x, C_i^k, C_j^l) of Eq. 1 for node pairs (idx_i[m], idx_j[m]).

    ``pose_i_j`` is T_i_j, shape (3,) or a stack (..., 3) (e.g. particles). ``nodes_i`` (K, 3)
    and ``nodes_j`` (L, 3) are node positions in their robot's body frame with z measured from
    the floor (body height + node z offset), so robots at different heights are handled.
    Returns shape (..., M).
    """
    pose = np.asarray(pose_i_j, dtype=float)
    a = np.asarray(nodes_i, dtype=float)[np.asarray(idx_i)]  # (M, 3) in frame i
    b = np.asarray(nodes_j, dtype=float)[np.asarray(idx_j)]  # (M, 3) in frame j
    c = np.cos(pose[..., 2])[..., None]
    s = np.sin(pose[..., 2])[..., None]
    dx = pose[..., 0, None] + c * b[:, 0] - s * b[:, 1] - a[:, 0]
    dy = pose[..., 1, None] + s * b[:, 0] + c * b[:, 1] - a[:, 1]
    dz = b[:, 2] - a[:, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def node_ranges_jacobian(
    pose_i_j: ArrayLike,
    nodes_i: ArrayLike,
    nodes_j: ArrayLike,
    idx_i: ArrayLike,
    idx_j: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Predicted ranges and their Jacobian with respect to (x, y, θ) of a single T_i_j.

    Returns ``(ranges (M,), jacobian (M, 3))``. Where a predicted range is zero the row is
    zero (the gradient is undefined there).
    """
    pose = np.asarray(pose_i_j, dtype=float)
    a = np.asarray(nodes_i, dtype=float)[np.asarray(idx_i)]
    b = np.asarray(nodes_j, dtype=float)[np.asarray(idx_j)]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rbx = c * b[:, 0] - s * b[:, 1]
    rby = s * b[:, 0] + c * b[:, 1]
    dx = pose[0] + rbx - a[:, 0]
    dy = pose[1] + rby - a[:, 1]
    dz = b[:, 2] - a[:, 2]
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    inv = np.divide(1.0, r, out=np.zeros_like(r), where=r > 0)
    jac = np.empty((r.size, 3))
    jac[:, 0] = dx * inv
    jac[:, 1] = dy * inv
    jac[:, 2] = (-dx * rby + dy * rbx) * inv
    return r, jac
