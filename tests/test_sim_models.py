"""Simulator models: occlusion geometry, multipath field, bounded paths, error statistics."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.geometry import between
from sim.odometry_model import simulate_odometry
from sim.paths import Trajectory, make_trajectory
from sim.scenario import BodyConfig, OdometryModel, PathConfig, load_scenario
from sim.session import simulate
from sim.uwb_model import MultipathField, segment_blocked

DISC = BodyConfig(shape="disc", radius_m=0.2, top_m=0.5)
BOX = BodyConfig(shape="box", half_extent_m=(0.3, 0.05), top_m=0.5)


def _blocked(a, b, pose=(0.0, 0.0, 0.0), body=DISC) -> bool:
    return bool(segment_blocked(np.array(a, float), np.array(b, float), np.array(pose), body))


def test_disc_occlusion_cases() -> None:
    assert _blocked([-1, 0, 0.3], [1, 0, 0.3])  # straight through the middle
    assert not _blocked([-1, 0, 0.6], [1, 0, 0.6])  # above the body top
    assert not _blocked([-1, 0.25, 0.3], [1, 0.25, 0.3])  # beside it
    assert not _blocked([-1, 0.2, 0.3], [1, 0.2, 0.3])  # tangent: touches only
    assert _blocked([-1, 0.19, 0.3], [1, 0.19, 0.3])  # a chord of about 0.12 m
    assert not _blocked([-1, 0, 0.3], [-0.5, 0, 0.3])  # ends before the body
    # climbs over: enters the disc column only above the top
    assert not _blocked([-1, 0, 0.45], [1, 0, 1.0])
    # descends into it: blocked
    assert _blocked([-1, 0, 1.0], [1, 0, 0.0])
    # a body elsewhere in the world, at its own pose
    assert _blocked([4, -1, 0.3], [4, 1, 0.3], pose=(4, 0, 1.0))
    assert not _blocked([-1, 0, 0.3], [1, 0, 0.3], pose=(4, 0, 1.0))


def test_box_occlusion_follows_heading() -> None:
    # long thin box along the robot's x: a segment along world y at x = 0.25 crosses it
    # when the robot faces +x, and misses it when the robot faces +y
    a, b = [0.25, -1, 0.3], [0.25, 1, 0.3]
    assert _blocked(a, b, pose=(0, 0, 0.0), body=BOX)
    assert not _blocked(a, b, pose=(0, 0, np.pi / 2), body=BOX)
    assert _blocked([-1, 0.25, 0.3], [1, 0.25, 0.3], pose=(0, 0, np.pi / 2), body=BOX)


@pytest.mark.parametrize("body", [DISC, BOX])
def test_occlusion_matches_dense_sampling(body: BodyConfig) -> None:
    rng = np.random.default_rng(0)
    n = 400
    a = rng.uniform([-1, -1, 0], [1, 1, 1], (n, 3))
    b = rng.uniform([-1, -1, 0], [1, 1, 1], (n, 3))
    pose = np.column_stack([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(-np.pi, np.pi, n)])
    got = segment_blocked(a, b, pose, body)
    s = np.linspace(0, 1, 4001)[:, None, None]
    pts = a + s * (b - a)  # (S, n, 3)
    rel = pts[..., :2] - pose[:, :2]
    c, si = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    lx, ly = c * rel[..., 0] + si * rel[..., 1], -si * rel[..., 0] + c * rel[..., 1]
    if body.shape == "disc":
        inside_xy = lx**2 + ly**2 <= body.radius_m**2
    else:
        inside_xy = (np.abs(lx) <= body.half_extent_m[0]) & (np.abs(ly) <= body.half_extent_m[1])
    inside = inside_xy & (pts[..., 2] >= 0) & (pts[..., 2] <= body.top_m)
    inside_len = inside.mean(axis=0) * np.linalg.norm(b - a, axis=-1)
    assert np.all(got[inside_len > 0.005])
    assert not np.any(got[inside_len == 0.0])
    assert 0 < got.sum() < n


def test_multipath_field_is_smooth_symmetric_and_scaled() -> None:
    field = MultipathField(0.08, 0.7, 64, np.random.default_rng(1))
    rng = np.random.default_rng(2)
    pa = rng.uniform(-10, 10, (20000, 3))
    pb = rng.uniform(-10, 10, (20000, 3))
    m = field(pa, pb)
    np.testing.assert_allclose(m, field(pb, pa))
    assert 0.06 < m.std() < 0.10
    step = rng.normal(size=(20000, 3))
    near = field(pa + 0.05 * step / np.linalg.norm(step, axis=1, keepdims=True), pb)
    far = field(pa + 3.0 * step / np.linalg.norm(step, axis=1, keepdims=True), pb)
    assert np.corrcoef(m, near)[0, 1] > 0.95
    assert abs(np.corrcoef(m, far)[0, 1]) < 0.2
    pts = rng.uniform(-3, 3, (5, 4, 3))
    pw = field.pairwise(pts)
    i, j = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
    np.testing.assert_allclose(pw, field(pts[:, i], pts[:, j]), atol=1e-12)


def test_paths_are_bounded_and_reach_waypoints() -> None:
    path = PathConfig(
        kind="waypoints",
        start=(0.0, 0.0, 0.0),
        waypoints=((7.0, 0.0), (7.0, 6.0), (0.0, 6.0), (0.0, 0.0)),
        max_speed_mps=0.2,
        max_accel_mps2=0.3,
        max_yaw_rate_rad_s=0.6,
        max_yaw_accel_rad_s2=1.5,
    )
    area = ((-1.0, 8.0), (-1.0, 7.0))
    traj = make_trajectory(path, 300.0, 100.0, area, np.random.default_rng(0))
    dt = 0.01
    assert traj.v_mps.max() <= 0.2 + 1e-12 and traj.v_mps.min() >= 0
    assert np.abs(np.diff(traj.v_mps)).max() <= 0.3 * dt + 1e-12
    assert np.abs(traj.omega_rad_s).max() <= 0.6 + 1e-12
    assert np.abs(np.diff(traj.omega_rad_s)).max() <= 1.5 * dt + 1e-12
    # positions change consistently with the commanded speed
    step = np.hypot(*np.diff(traj.pose[:, :2], axis=0).T)
    assert step.max() <= 0.2 * dt + 1e-9
    # one lap of 26 m at <= 0.2 m/s takes >= 130 s; every corner is visited
    for wx, wy in path.waypoints:
        d = np.hypot(traj.pose[:, 0] - wx, traj.pose[:, 1] - wy)
        assert d.min() < 0.1
    xs, ys = traj.pose[:, 0], traj.pose[:, 1]
    assert xs.min() > -1 and xs.max() < 8 and ys.min() > -1 and ys.max() < 7


def test_nlos_and_paper_error_statistics() -> None:
    # default model: blocked lines read long on average by about nlos_mean_m
    s = simulate(load_scenario("random_waypoints").with_duration(20.0), seed=1)
    err_los, err_nlos = [], []
    for node in s.uwb.nodes:
        e = node.measured_m - node.true_m
        err_los.append(e[node.valid & ~node.nlos])
        err_nlos.append(e[node.valid & node.nlos])
    los = np.concatenate(err_los)
    nlos = np.concatenate(err_nlos)
    assert nlos.size > 100 and los.size > 1000
    mean_nlos = s.scenario.uwb.nlos_mean_m
    assert nlos.mean() - np.median(los) == pytest.approx(mean_nlos, rel=0.25)
    # paper preset: common offset 0.2 m, spread sqrt(0.045² + 0.09²) over time and pairs
    p = simulate(load_scenario("paper_tc1_0.5").with_duration(120.0), seed=2)
    node = p.uwb.nodes[0]
    cross = [j for j, r in enumerate(p.uwb.layout.robot_ids) if r != node.robot]
    e = (node.measured_m - node.true_m)[:, cross]
    assert e.mean() == pytest.approx(0.2, abs=0.06)
    assert 0.05 < e.std() < 0.15
    # the multipath part is correlated in time (the robot moves slowly), the white part not
    de = np.diff(e, axis=0)
    assert de.std() == pytest.approx(np.sqrt(2) * p.scenario.uwb.noise_m, rel=0.2)


def test_static_robot_odometry_reports_no_motion() -> None:
    s = simulate(load_scenario("paper_tc1_0.3").with_duration(10.0), seed=0)
    track = s.odometry["robot2"]
    assert np.all(track.increments == 0.0)
    moving = s.odometry["robot1"]
    true_inc = between(moving.true_pose[:-1], moving.true_pose[1:])
    assert np.abs(moving.increments - true_inc).max() < 0.01


@pytest.mark.parametrize("rate_hz", [5.0, 20.0, 80.0])
def test_odometry_white_error_over_a_path_does_not_depend_on_the_rate(rate_hz: float) -> None:
    # a straight 20 s drive at 0.5 m/s; scale and drift off, only the white per-sample error
    t = np.arange(0.0, 21.0, 0.01)
    pose = np.column_stack([0.5 * t, np.zeros_like(t), np.zeros_like(t)])
    traj = Trajectory(t, pose, np.full_like(t, 0.5), np.zeros_like(t))
    model = OdometryModel(rate_hz=rate_hz, scale_sigma=0.0, heading_drift_rad_per_m=0.0)
    end = []
    for seed in range(400):
        track = simulate_odometry("r", traj, model, 20.0, np.random.default_rng(seed))
        moved = track.true_pose[-1, 0] - track.true_pose[0, 0]
        end.append((track.increments[:, 0].sum() - moved, track.pose[-1, 2]))
    err = np.array(end)
    travel_s = track.t_s[-1] - track.t_s[0]
    # white velocity error: variance (fraction x v)^2 / 20 Hz x time, whatever the rate
    want_x = model.noise_frac * 0.5 * np.sqrt(travel_s / 20.0)
    want_th = model.noise_rad_per_m * 0.5 * np.sqrt(travel_s / 20.0)
    assert err[:, 0].std() == pytest.approx(want_x, rel=0.15)
    assert err[:, 1].std() == pytest.approx(want_th, rel=0.15)
