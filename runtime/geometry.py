"""SE(2) helpers shared by the estimator, the simulator and calibration.

Poses are numpy arrays ``[x, y, theta]`` (metres, radians, θ CCW). ``compose(a, b)`` is
a · b; ``between(a, b)`` is a^-1 · b, so ``T_i_j = between(T_w_i, T_w_j)``. All functions
accept a single pose of shape (3,) or a stack of shape (..., 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle(theta: ArrayLike) -> FloatArray:
    """Wrap angles to [-π, π)."""
    return (np.asarray(theta, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """SE(2) product a · b (b expressed in a's frame)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse(a: ArrayLike) -> FloatArray:
    """SE(2) inverse a^-1."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return np.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """a^-1 · b: the pose of b in a's frame (``T_i_j = between(T_w_i, T_w_j)``)."""
    return compose(inverse(a), b)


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
