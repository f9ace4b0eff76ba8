"""Intra-robot (MDS) and rotation-in-place calibration on synthetic sessions."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.methods import (
    align_to_reference,
    classical_mds_2d,
    solve_intra_robot,
    solve_rotation,
)
from calibration.solve import IdentifiabilityError
from runtime.geometry import wrap_angle

# a hexagon-like layout with antenna 0 and 5 at +x, slightly irregular, centroid at 0
ANG = np.radians([30, 88, 152, 208, 272, 330])
RAD = np.array([0.32, 0.30, 0.33, 0.31, 0.29, 0.32])
LAYOUT = np.c_[RAD * np.cos(ANG), RAD * np.sin(ANG)]
LAYOUT -= LAYOUT.mean(axis=0)
ref = LAYOUT[[0, 5]].mean(axis=0)
_a = -np.arctan2(ref[1], ref[0])
LAYOUT = LAYOUT @ np.array([[np.cos(_a), np.sin(_a)], [-np.sin(_a), np.cos(_a)]])
IDS = (10, 11, 12, 13, 14, 15)
BIAS = np.array([0.05, -0.02, 0.08, 0.0, 0.03, -0.04])


def _octagon() -> tuple[np.ndarray, tuple[int, ...], np.ndarray, dict[int, float]]:
    """8 nodes on an irregular ring (nodes 20 and 27 symmetric about +x), biases, z."""
    ang = np.radians([22, 70, 112, 160, 200, 248, 290, 338])
    rad = np.array([0.40, 0.37, 0.41, 0.38, 0.39, 0.42, 0.36, 0.40])
    xy = np.c_[rad * np.cos(ang), rad * np.sin(ang)]
    xy -= xy.mean(axis=0)
    ref = xy[[0, 7]].mean(axis=0)
    a = -np.arctan2(ref[1], ref[0])
    xy = xy @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    ids = tuple(range(20, 28))
    bias = np.array([0.05, -0.02, 0.08, 0.0, 0.03, -0.04, 0.06, 0.01])
    z = dict(zip(ids, [0.0, 0.02, 0.0, 0.04, 0.0, 0.01, 0.03, 0.0], strict=True))
    return xy, ids, bias, z


def _intra_session(rng, xy, ids, bias, z, n_rep=40, noise_m=0.003):
    loc, peer, r = [], [], []
    for i in range(len(ids)):
        for j in range(len(ids)):
            if i == j:
                continue
            d = np.sqrt(np.sum((xy[i] - xy[j]) ** 2) + (z[ids[i]] - z[ids[j]]) ** 2)
            vals = d + bias[i] + bias[j] + rng.normal(0, noise_m, n_rep)
            vals[rng.random(n_rep) < 0.03] += 0.8  # multipath
            loc += [ids[i]] * n_rep
            peer += [ids[j]] * n_rep
            r += list(vals)
    return np.array(loc), np.array(peer), np.array(r)


def test_mds_recovers_distances_and_reference_fixes_frame() -> None:
    d = np.linalg.norm(LAYOUT[:, None] - LAYOUT[None], axis=-1)
    xy = classical_mds_2d(d)
    np.testing.assert_allclose(np.linalg.norm(xy[:, None] - xy[None], axis=-1), d, atol=1e-9)
    mirrored = xy * [1, -1]
    for cand in (xy, mirrored):
        np.testing.assert_allclose(align_to_reference(cand, [0, 5], 1), LAYOUT, atol=1e-9)


def test_intra_robot_layout_and_biases_within_1cm() -> None:
    xy, ids, bias, z = _octagon()
    loc, peer, r = _intra_session(np.random.default_rng(3), xy, ids, bias, z)
    res = solve_intra_robot(ids, loc, peer, r, x_axis_nodes=(20, 27), left_node=21, z_offset_m=z)
    for k, n in enumerate(ids):
        assert np.hypot(*np.subtract(res.offsets_xy_m[n], xy[k])) < 0.01
        assert abs(res.bias_m[n] - bias[k]) < 0.01


def test_intra_robot_refuses_a_left_node_on_the_x_axis() -> None:
    """With the only x-axis node as the left node its aligned y is rounding noise (1e-17 m),
    and that noise picked the mirror image."""
    xy, ids, bias, z = _octagon()
    loc, peer, r = _intra_session(np.random.default_rng(3), xy, ids, bias, z)
    with pytest.raises(ValueError, match=r"left node 20 lies 0\.000 m from the x axis") as info:
        solve_intra_robot(ids, loc, peer, r, x_axis_nodes=(20,), left_node=20, z_offset_m=z)
    assert not isinstance(info.value, IdentifiabilityError)


def test_intra_robot_needs_redundancy_and_every_pair() -> None:
    z = dict.fromkeys(IDS, 0.0)
    loc, peer, r = _intra_session(np.random.default_rng(4), LAYOUT, IDS, BIAS, z)
    with pytest.raises(IdentifiabilityError, match="need at least 7 nodes"):
        solve_intra_robot(IDS, loc, peer, r, x_axis_nodes=(10, 15), left_node=11)
    # without biases six nodes are plenty: the layout alone
    res = solve_intra_robot(
        IDS, loc, peer, r - 0.0, x_axis_nodes=(10, 15), left_node=11, estimate_bias=False
    )
    assert res.n_samples == loc.size
    xy, ids, bias, zo = _octagon()
    loc, peer, r = _intra_session(np.random.default_rng(5), xy, ids, bias, zo)
    gap = ~(((loc == 20) & (peer == 23)) | ((loc == 23) & (peer == 20)))
    with pytest.raises(IdentifiabilityError, match=r"pairs \[\(20, 23\)\]"):
        solve_intra_robot(ids, loc[gap], peer[gap], r[gap], x_axis_nodes=(20,), left_node=21)


def _rotation_session(rng, span_rad=2 * np.pi, n=200, beta=0.4, dist=4.0, dz=1.2):
    th = np.linspace(0, span_rad, n)
    p = dist * np.array([np.cos(beta), np.sin(beta)])
    heads, nodes, ranges = [], [], []
    for k in range(6):
        c, s = np.cos(th), np.sin(th)
        x = c * LAYOUT[k, 0] - s * LAYOUT[k, 1]
        y = s * LAYOUT[k, 0] + c * LAYOUT[k, 1]
        r = np.sqrt((p[0] - x) ** 2 + (p[1] - y) ** 2 + dz * dz) + rng.normal(0, 0.005, n)
        heads.append(wrap_angle(th))
        nodes.append(np.full(n, k))
        ranges.append(r)
    return np.concatenate(heads), np.concatenate(nodes), np.concatenate(ranges)


def test_rotation_recovers_radius_and_angle() -> None:
    th, nid, r = _rotation_session(np.random.default_rng(5))
    res = solve_rotation(th, nid, r, dz_m=1.2, bearing_rad=0.4)
    np.testing.assert_allclose(res.offsets_xy_m, LAYOUT, atol=0.01)
    assert res.distance_m == pytest.approx(4.0, abs=0.01)
    # without the bearing only angle differences between nodes are determined
    rel = solve_rotation(th, nid, r, dz_m=1.2)
    np.testing.assert_allclose(rel.radius_m, np.hypot(*LAYOUT.T), atol=0.01)
    d_ang = wrap_angle(rel.angle_rad - rel.angle_rad[0])
    np.testing.assert_allclose(d_ang, wrap_angle(ANG_TRUE - ANG_TRUE[0]), atol=0.03)


ANG_TRUE = np.arctan2(LAYOUT[:, 1], LAYOUT[:, 0])


def test_rotation_too_small_is_reported() -> None:
    th, nid, r = _rotation_session(np.random.default_rng(6), span_rad=np.radians(40))
    with pytest.raises(IdentifiabilityError, match=r"headings span 40°.*need at least 90°"):
        solve_rotation(th, nid, r)


def test_a_turn_across_heading_zero_counts_its_whole_span() -> None:
    # 120° from −60° to +60° (a clockwise turn from the odometry's heading 0 looks like this):
    # the span was read as −2° and the session refused
    th, nid, r = _rotation_session(np.random.default_rng(7), span_rad=np.radians(120))
    th = wrap_angle(th - np.radians(60))
    res = solve_rotation(th, nid, r, dz_m=1.2, bearing_rad=0.4 - np.radians(60))
    np.testing.assert_allclose(res.offsets_xy_m, LAYOUT, atol=0.02)
    with pytest.raises(IdentifiabilityError, match=r"headings span 40°"):
        th, nid, r = _rotation_session(np.random.default_rng(6), span_rad=np.radians(40))
        solve_rotation(wrap_angle(th - np.radians(20)), nid, r)


def test_intra_robot_applies_the_std_limit_it_is_given() -> None:
    """``max_std_m`` reaches the intra solve (``calibrate solve --method intra --max-std``
    had been ignored: the 0.02 m default applied whatever was asked)."""
    xy, ids, bias, z = _octagon()
    loc, peer, r = _intra_session(np.random.default_rng(3), xy, ids, bias, z)
    kw = {"x_axis_nodes": (20, 27), "left_node": 21, "z_offset_m": z}
    with pytest.raises(IdentifiabilityError, match="limit 1e-06 m"):
        solve_intra_robot(ids, loc, peer, r, max_std_m=1e-6, **kw)
    assert solve_intra_robot(ids, loc, peer, r, max_std_m=None, **kw).n_samples == loc.size
