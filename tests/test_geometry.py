import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from runtime.geometry import between, compose, inverse, transform_points, wrap_angle

coord = st.floats(-50, 50, allow_nan=False)
angle = st.floats(-10, 10, allow_nan=False)
pose = st.tuples(coord, coord, angle).map(np.array)


def test_wrap_angle_range():
    a = wrap_angle(np.linspace(-20, 20, 1001))
    assert np.all(a >= -np.pi) and np.all(a < np.pi)
    assert wrap_angle(np.pi) == -np.pi


@given(pose, pose)
def test_between_inverts_compose(a, b):
    np.testing.assert_allclose(between(a, compose(a, b))[:2], b[:2], atol=1e-9)
    assert abs(wrap_angle(between(a, compose(a, b))[2] - b[2])) < 1e-9


@given(pose)
def test_inverse(a):
    np.testing.assert_allclose(compose(a, inverse(a)), [0, 0, 0], atol=1e-9)


def test_quarter_turn_ccw():
    # Robot at origin facing +y (θ = π/2): a point 1 m ahead is at world (0, 1);
    # a point 1 m to the left is at world (-1, 0).
    p = transform_points([0, 0, np.pi / 2], [[1, 0, 0.3], [0, 1, 0.3]])
    np.testing.assert_allclose(p, [[0, 1, 0.3], [-1, 0, 0.3]], atol=1e-12)


def test_stacked():
    a = np.array([[1, 2, 0.3], [0, -1, -2.0]])
    b = np.array([[0.5, 0, 1.0], [2, 2, 3.0]])
    np.testing.assert_allclose(compose(a, b)[1], compose(a[1], b[1]))


def test_node_ranges_and_jacobian_match_finite_differences():
    from runtime.geometry import node_ranges, node_ranges_jacobian

    rng = np.random.default_rng(3)
    nodes_i = np.c_[rng.uniform(-0.4, 0.4, (4, 2)), np.full(4, 0.5)]
    nodes_j = np.c_[rng.uniform(-0.4, 0.4, (6, 2)), np.full(6, 1.75)]
    idx_i, idx_j = np.meshgrid(np.arange(4), np.arange(6), indexing="ij")
    idx_i, idx_j = idx_i.ravel(), idx_j.ravel()
    x = np.array([3.0, -1.5, 0.7])
    r, jac = node_ranges_jacobian(x, nodes_i, nodes_j, idx_i, idx_j)
    np.testing.assert_allclose(r, node_ranges(x, nodes_i, nodes_j, idx_i, idx_j))
    # Brute force: node positions in frame i.
    pj = transform_points(x, nodes_j)
    brute = np.linalg.norm(pj[idx_j] - nodes_i[idx_i], axis=1)
    np.testing.assert_allclose(r, brute, atol=1e-12)
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        num = (
            node_ranges(x + d, nodes_i, nodes_j, idx_i, idx_j)
            - node_ranges(x - d, nodes_i, nodes_j, idx_i, idx_j)
        ) / (2 * eps)
        np.testing.assert_allclose(jac[:, k], num, atol=1e-7)
    # Stacked poses (particles) give one row per pose.
    stack = np.stack([x, x + 0.1])
    assert node_ranges(stack, nodes_i, nodes_j, idx_i, idx_j).shape == (2, idx_i.size)
