"""Choosing the range-bias granularity by how well it predicts a held-out session."""

import numpy as np
import pytest

from runtime.estimator.bias import select_constant_bias

NODES_A = np.arange(4)
NODES_B = np.arange(10, 14)


def session(rng, node_bias, pair_bias, common_m, n=400):
    """Range errors of every node pair of two robots: constants plus white noise."""
    loc, peer, err = [], [], []
    for k in NODES_A:
        for l_id in NODES_B:
            e = common_m + node_bias[k] + node_bias[l_id] + pair_bias[(k, l_id)]
            loc.append(np.full(n, k))
            peer.append(np.full(n, l_id))
            err.append(e + rng.normal(0.0, 0.05, n))
    return np.concatenate(loc), np.concatenate(peer), np.concatenate(err)


def pairs(rng, sigma):
    return {(k, l_id): rng.normal(0.0, sigma) for k in NODES_A for l_id in NODES_B}


def two_sessions(rng, node_bias, pair_of_session):
    a = session(rng, node_bias, pair_of_session(), 0.2)
    b = session(rng, node_bias, pair_of_session(), 0.2)
    held = np.r_[np.zeros(a[0].size, bool), np.ones(b[0].size, bool)]
    return [np.r_[x, y] for x, y in zip(a, b, strict=True)] + [held]


def test_session_specific_pair_offsets_select_the_constant():
    rng = np.random.default_rng(0)
    zero = dict.fromkeys([*NODES_A, *NODES_B], 0.0)
    # a new per-pair offset in every session (multipath of another path): does not carry over
    sel = select_constant_bias(*two_sessions(rng, zero, lambda: pairs(rng, 0.05)))
    assert sel.per == "global"
    assert sel.model.constant_m == pytest.approx(0.2, abs=0.02)


def test_node_biases_that_persist_are_selected():
    rng = np.random.default_rng(1)
    node = {n: rng.normal(0.0, 0.05) for n in [*NODES_A, *NODES_B]}
    sel = select_constant_bias(*two_sessions(rng, node, lambda: pairs(rng, 0.005)))
    assert sel.per == "node"
    assert sel.held_out_rms_m["node"] < sel.held_out_rms_m["global"]


def test_pair_offsets_that_persist_are_selected():
    rng = np.random.default_rng(2)
    zero = dict.fromkeys([*NODES_A, *NODES_B], 0.0)
    fixed = pairs(rng, 0.05)
    sel = select_constant_bias(*two_sessions(rng, zero, lambda: fixed))
    assert sel.per == "pair"
    k, l_id = 1, 12
    assert sel.model.constant_bias([k], [l_id])[0] == pytest.approx(
        0.2 + fixed[(k, l_id)], abs=0.01
    )


def test_needs_rows_to_fit_and_to_hold_out():
    with pytest.raises(ValueError, match="both to fit and to hold out"):
        select_constant_bias([0], [10], [0.1], [True])


def test_a_finer_granularity_needs_a_clear_gain():
    # tiny node biases (3 mm): the per-node model predicts the other session a little better,
    # by less than MIN_GRANULARITY_GAIN, so the constant is kept; asked for any gain, node wins
    rng = np.random.default_rng(3)
    node = {n: rng.normal(0.0, 0.003) for n in [*NODES_A, *NODES_B]}
    data = two_sessions(rng, node, lambda: pairs(rng, 0.0))
    sel = select_constant_bias(*data)
    scores = sel.held_out_rms_m
    assert scores["node"] < scores["global"] < scores["node"] / (1 - 0.02)
    assert sel.per == "global"
    assert select_constant_bias(*data, min_gain=0.0).per == "node"
