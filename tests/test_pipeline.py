"""The pipeline on synthetic epochs: two and three robots, noisy ranges and odometry."""

import itertools

import numpy as np
import pytest

from runtime.batching import Epoch, OdometryIncrement, RangeBatch
from runtime.estimator.pipeline import (
    Pipeline,
    PipelineOptions,
    RobotNodes,
    spanning_pairs,
    window_measurements,
)
from runtime.estimator.window import RelativeEstimate
from runtime.geometry import between, node_ranges, wrap_angle

SQUARE = np.array([[0.25, 0.25], [-0.25, 0.25], [-0.25, -0.25], [0.25, -0.25]])


def robot(first_id, height=0.3):
    return RobotNodes(tuple(range(first_id, first_id + 4)), np.c_[SQUARE, np.full(4, height)])


def make_epochs(robots, paths, rng, sigma_r=0.05, drop_pair_after=None):
    """Epochs from world paths {robot: (T, 3)}, all node pairs ranged once per epoch."""
    ids = sorted(robots)
    n = len(next(iter(paths.values())))
    epochs = []
    for k in range(n):
        ranges = {}
        for ai, a in enumerate(ids):
            for b in ids[ai + 1 :]:
                if drop_pair_after is not None and k >= drop_pair_after:
                    continue
                rel = between(paths[a][k], paths[b][k])
                ia, ib = np.meshgrid(np.arange(4), np.arange(4), indexing="ij")
                ia, ib = ia.ravel(), ib.ravel()
                r = node_ranges(rel, robots[a].positions, robots[b].positions, ia, ib)
                r = r + rng.normal(0, sigma_r, r.size)
                ranges[(a, b)] = RangeBatch(
                    np.array(robots[a].ids)[ia],
                    np.array(robots[b].ids)[ib],
                    r,
                    np.ones(r.size, bool),
                    np.zeros(r.size, np.int64),
                )
        odometry = {}
        for r_id in ids:
            if k == 0:
                odometry[r_id] = None
                continue
            delta = between(paths[r_id][k - 1], paths[r_id][k])
            noisy = delta + rng.normal(0, [0.002, 0.002, 0.001])
            odometry[r_id] = OdometryIncrement(noisy, np.diag([4e-6, 4e-6, 1e-6]), False, 0.1)
        epochs.append(Epoch(k, int((k + 1) * 1e8), ranges, odometry))
    return epochs


def circle(n, centre, radius, phase=0.0, speed=0.02):
    a = phase + speed * np.arange(n)
    return np.c_[centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), a + np.pi / 2]


def errors(out, paths, stage, pair):
    a, b = pair
    tr, rot = [], []
    for e in out:
        if e.stage == stage and (e.robot_i, e.robot_j) == pair:
            k = round(e.t_ns / 1e8) - 1
            true = between(paths[a][k], paths[b][k])
            tr.append(np.hypot(e.x_m - true[0], e.y_m - true[1]))
            rot.append(abs(wrap_angle(e.theta_rad - true[2])))
    return np.array(tr), np.array(rot)


def static_and_circling(n: int):
    """Robot a static at the origin, b on a 2 m circle around (4, 1): robots, paths, epochs."""
    rng = np.random.default_rng(7)
    robots = {"a": robot(0), "b": robot(10)}
    paths = {"a": np.zeros((n, 3)), "b": circle(n, (4.0, 1.0), 2.0)}
    return robots, paths, make_epochs(robots, paths, rng)


@pytest.fixture
def two_robot_case():
    return static_and_circling(200)


def test_window_improves_on_ranging(two_robot_case):
    robots, paths, epochs = two_robot_case
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window"), range_sigma_m=0.05))
    out = [e for ep in epochs for e in pipe.process(ep)]
    tr_r, rot_r = errors(out, paths, "ranging", ("a", "b"))
    tr_w, rot_w = errors(out, paths, "window", ("a", "b"))
    assert tr_r.size == 200 and tr_w.size == 200
    assert tr_r.mean() < 0.3
    assert tr_w[30:].mean() < 0.8 * tr_r[30:].mean()
    assert rot_w[30:].mean() < 0.8 * rot_r[30:].mean()


def test_deterministic(two_robot_case):
    robots, _, epochs = two_robot_case
    runs = []
    for _ in range(2):
        pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window")), seed=3)
        runs.append([e for ep in epochs[:60] for e in pipe.process(ep)])
    assert runs[0] == runs[1]


def test_the_final_stage_does_not_depend_on_the_baselines_run_beside_it(two_robot_case):
    """The pf's estimates are the same whether or not the range-weighted PF (which draws
    random numbers too) runs in the same pipeline: the published all-stage figures are those
    of the default pipeline that `relpose replay` and `relpose run` use."""
    robots, _, epochs = two_robot_case
    pf = {}
    for stages in (("ranging", "window", "pf"), ("ranging", "window", "range_pf", "pf")):
        pipe = Pipeline(robots, PipelineOptions(stages=stages, particles=200), seed=3)
        pf[stages] = [e for ep in epochs[:80] for e in pipe.process(ep) if e.stage == "pf"]
    default, with_range_pf = pf.values()
    assert len(default) == 80 and default == with_range_pf


def test_stages_are_yielded_before_the_next_stage_runs(two_robot_case):
    """process_stages hands out each stage's estimates before the next stage computes (the
    service writes T̂ before the PF runs); together they are exactly process()'s output."""
    robots, _, epochs = two_robot_case
    options = PipelineOptions(stages=("ranging", "window", "pf"))
    events = []
    pipe = Pipeline(robots, options, seed=3)
    pf_step = pipe._pf.step

    def step(*args, **kwargs):
        events.append("pf runs")
        return pf_step(*args, **kwargs)

    pipe._pf.step = step
    staged = []
    for ep in epochs[:40]:
        events.clear()
        for batch in pipe.process_stages(ep):
            assert len({e.stage for e in batch}) <= 1  # one stage per batch
            events += [f"{batch[0].stage} out"] if batch else []
            staged += batch
        assert events == ["ranging out", "window out", "pf runs", "pf out"]
    plain = Pipeline(robots, options, seed=3)
    assert staged == [e for ep in epochs[:40] for e in plain.process(ep)]
    assert pipe.counters["epochs"] == 40


def three_robots_circling(n: int):
    """Three robots on circles of their own, robot 2's nodes higher: robots and paths."""
    robots = {"1": robot(0), "2": robot(10, 0.5), "3": robot(20)}
    paths = {
        "1": circle(n, (0, 0), 1.0),
        "2": circle(n, (5, 0), 1.5, phase=1.0),
        "3": circle(n, (0, 5), 1.0, phase=2.0, speed=-0.02),
    }
    return robots, paths


def test_three_robots_all_pairs_and_odometry_only_fallback():
    rng = np.random.default_rng(11)
    robots, paths = three_robots_circling(120)
    epochs = make_epochs(robots, paths, rng, drop_pair_after=90)
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window"), range_sigma_m=0.05))
    out = [e for ep in epochs for e in pipe.process(ep)]
    pairs = {(e.robot_i, e.robot_j) for e in out if e.stage == "window"}
    assert pairs == {("1", "2"), ("1", "3"), ("2", "3")}
    late = [e for e in out if e.stage == "window" and e.t_ns > 95e8]
    assert late and all("no_ranging" in e.quality for e in late)
    # Without ranges the window propagates with odometry: the error stays small and the
    # covariance grows.
    tr, _ = errors(out, paths, "window", ("1", "2"))
    assert tr[-1] < 0.3
    cov = [
        e.covariance[0]
        for e in out
        if e.stage == "window" and e.robot_j == "2" and e.robot_i == "1"
    ]
    assert cov[-1] > cov[89]


def test_every_stage_tracks_and_can_be_timed(two_robot_case):
    robots, paths, epochs = two_robot_case
    stages = ("odometry", "ranging", "window", "tight", "range_pf", "pf")
    clock_ns = iter(range(0, 10**12, 1000))
    pipe = Pipeline(
        robots,
        PipelineOptions(stages=stages, range_sigma_m=0.05, particles=300),
        seed=1,
        clock=lambda: next(clock_ns),
    )
    out = []
    for ep in epochs:
        out += pipe.process(ep)
        assert set(pipe.stage_ms) == set(stages)
    for stage, limit in (
        ("odometry", 0.5),
        ("ranging", 0.3),
        ("window", 0.2),
        ("tight", 0.3),
        ("range_pf", 0.5),
        ("pf", 0.4),
    ):
        tr, _ = errors(out, paths, stage, ("a", "b"))
        assert tr.size > 150, stage
        assert tr[50:].mean() < limit, (stage, tr[50:].mean())


def test_pf_fed_by_ranging_follows_algorithm_1(two_robot_case):
    robots, paths, epochs = two_robot_case
    opts = PipelineOptions(stages=("pf",), pf_input="ranging", range_sigma_m=0.05, particles=300)
    pipe = Pipeline(robots, opts, seed=2)
    assert pipe._window is None
    out = [e for ep in epochs for e in pipe.process(ep)]
    tr, _ = errors(out, paths, "pf", ("a", "b"))
    assert tr.size > 150 and tr[50:].mean() < 0.4


def test_unknown_option_names_the_key():
    with pytest.raises(KeyError, match=r"estimator\.windw"):
        PipelineOptions.from_mapping({"windw": 3})
    with pytest.raises(KeyError, match=r"unknown stage 'pff'"):
        PipelineOptions.from_mapping({"stages": ["pff"]})
    with pytest.raises(ValueError, match=r"correlated_fraction must be in \[0, 1\)"):
        PipelineOptions.from_mapping({"ranging": {"correlated_fraction": 1.5}})
    with pytest.raises(ValueError, match=r"estimator\.odometry_sigma_per_motion: 2 finite"):
        PipelineOptions.from_mapping({"odometry_sigma_per_motion": [0.05]})
    with pytest.raises(ValueError, match=r"estimator\.odometry_sigma_per_sqrt_s: 3 finite"):
        PipelineOptions.from_mapping({"odometry_sigma_per_sqrt_s": [0.01, -0.01, 0.0]})
    opts = PipelineOptions.from_mapping({"ranging_correlation_s": None})
    assert opts.ranging_correlation_s is None and opts.ranging.correlated_fraction == 0.8


def test_odometry_noise_grows_with_the_motion_where_the_source_gave_none():
    robots = {"a": robot(0), "b": robot(10)}
    opts = PipelineOptions(
        odometry_sigma_per_sqrt_s=(0.02, 0.02, 0.005),
        odometry_sigma_per_motion=(0.05, 0.1),
        epoch_period_s=1.0,
    )
    pipe = Pipeline(robots, opts, seed=0)
    inc = OdometryIncrement(np.array([0.3, 0.4, -0.5]), None, False, 1.0)
    cov = pipe._with_covariance(inc).covariance
    # σ = time part + motion part: 0.02 + 0.05·0.5 m, 0.005 + 0.1·0.5 rad
    np.testing.assert_allclose(np.sqrt(np.diag(cov)), [0.045, 0.045, 0.055], rtol=1e-12)
    still = pipe._with_covariance(OdometryIncrement(np.zeros(3), None, False, 4.0)).covariance
    np.testing.assert_allclose(np.sqrt(np.diag(still)), [0.04, 0.04, 0.01], rtol=1e-12)
    given = OdometryIncrement(np.array([1.0, 0, 0]), np.eye(3) * 1e-4, False, 1.0)
    assert pipe._with_covariance(given) is given  # a source's own covariance is kept


def test_a_fix_that_may_be_the_mirror_image_does_not_seed_the_next_epoch():
    """Two nodes per robot, on one line: every Eq. 1 fix has a mirror image that fits as well
    (MIRROR_AMBIGUOUS). Such a fix is no warm start for the next epoch, which would hold Eq. 1
    in whichever basin it happened to pick: each epoch starts cold."""
    line = np.array([[0.3, 0.0, 0.3], [-0.3, 0.0, 0.3]])
    robots = {"a": RobotNodes((0, 1), line), "b": RobotNodes((10, 11), line)}
    rng = np.random.default_rng(3)
    pipeline = Pipeline(robots, PipelineOptions(stages=("ranging",)), seed=0)
    ia, ib = (g.ravel() for g in np.meshgrid(np.arange(2), np.arange(2), indexing="ij"))
    for k in range(12):
        rel = np.array([3.0 + 0.01 * k, 1.0, 0.4])
        r = node_ranges(rel, line, line, ia, ib) + rng.normal(0.0, 0.01, ia.size)
        batch = RangeBatch(ia, ib + 10, r, np.ones(ia.size, bool), np.zeros(ia.size, np.int64))
        pipeline.process(Epoch(k, (k + 1) * 20_000_000, {("a", "b"): batch}, {}))
    counters = pipeline.counters
    assert counters["ranging_mirror_ambiguous"] == 12
    assert counters["ranging_no_prior_init"] == 12


def test_range_validity_is_judged_on_the_measured_range_before_the_bias():
    """A placeholder range of 0 (or one beyond the maximum) stays invalid whatever the bias
    correction makes of it: counted as dropped, not turned into a range of 0.3 m."""
    from runtime.estimator.bias import RangeBiasModel

    robots, _paths, epochs = static_and_circling(3)
    bad = epochs[2].ranges[("a", "b")]
    bad.range_m[:2] = 0.0
    bias = RangeBiasModel(constant_m=-0.3)  # reads short: corrected = measured + 0.3
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging",)), seed=0, bias=bias)
    out = [e for epoch in epochs for e in pipe.process(epoch)]
    last = [e for e in out if e.t_ns == epochs[2].t_ns and e.stage == "ranging"]
    assert last and "invalid_ranges_dropped" in last[0].quality


@pytest.mark.parametrize(
    ("stages", "extra"),
    [(("ranging", "pf"), {"pf_input": "ranging"}), (("ranging", "tight"), {}),
     (("ranging", "range_pf"), {})],
)  # fmt: skip
def test_a_robot_back_after_minutes_is_reinitialized_without_a_window_stage(stages, extra):
    """Back after 90 s without a fix: every stage re-initializes the robot without a prior
    and says so, with or without the window stage (the window's rule had been the only
    one: the other stages carried the old belief across, unflagged)."""
    from dataclasses import replace

    robots, _paths, epochs = static_and_circling(60)
    k_back, gap_ns = 30, 90_000_000_000
    late = [replace(e, t_ns=e.t_ns + gap_ns) for e in epochs[k_back:]]
    late[0] = replace(late[0], odometry={**late[0].odometry, "b": None})
    pipe = Pipeline(robots, PipelineOptions(stages=stages, particles=200, **extra), seed=3)
    outs = [pipe.process(e) for e in [*epochs[:k_back], *late]]
    fused = [e for e in outs[k_back] if e.stage != "ranging"]
    assert fused and all("reinitialized" in e.quality for e in fused)
    assert pipe.diagnostics()["stale_resets"] == 2


def _pair(x: float) -> RelativeEstimate:
    return RelativeEstimate(np.array([x, 0.0, 0.0]), np.eye(3))


def test_spanning_pairs_take_one_pair_per_robot_from_the_reference():
    order = ["1", "2", "3", "4"]
    every = {(a, b): _pair(k) for k, (a, b) in enumerate(itertools.combinations(order, 2))}
    assert list(spanning_pairs(every, "1", order)) == [("1", "2"), ("1", "3"), ("1", "4")]
    # the reference moved to robot 3 (the PF's frame): the star is around it
    assert list(spanning_pairs(every, "3", order)) == [("1", "3"), ("2", "3"), ("3", "4")]
    # no pair (1, 4): robot 4 hangs on the first robot that reaches it
    some = {p: e for p, e in every.items() if p != ("1", "4")}
    assert list(spanning_pairs(some, "1", order)) == [("1", "2"), ("1", "3"), ("2", "4")]
    # a reference in no pair (not in the window yet), and two parts: a tree of each part
    parts = {("2", "3"): every[("2", "3")], ("3", "4"): every[("3", "4")]}
    assert list(spanning_pairs(parts, "1", order)) == [("2", "3"), ("3", "4")]
    apart = {("1", "2"): every[("1", "2")], ("3", "4"): every[("3", "4")]}
    assert list(spanning_pairs(apart, "1", order)) == [("1", "2"), ("3", "4")]
    assert spanning_pairs(every, "1", order)[("1", "3")] is every[("1", "3")]
    assert spanning_pairs({}, "1", order) == {}


def test_the_window_measurements_keep_every_pair_while_the_reference_is_not_in_the_window():
    # The PF's lost rule tells a lost robot from its peer by a second pair: a tree rooted
    # elsewhere (a window restarted without the reference) had redrawn the healthy hub too.
    order = ["1", "2", "3", "4"]
    every = {(a, b): _pair(k) for k, (a, b) in enumerate(itertools.combinations(order, 2))}
    without_1 = {p: e for p, e in every.items() if "1" not in p}
    assert window_measurements(without_1, "1", order, "tree") is without_1
    assert list(window_measurements(every, "1", order, "tree")) == [
        ("1", "2"),
        ("1", "3"),
        ("1", "4"),
    ]
    assert window_measurements(every, "1", order, "all") is every
    assert window_measurements(None, "1", order, "tree") == {}
    with pytest.raises(ValueError, match="pf_window_pairs"):
        PipelineOptions(pf_window_pairs="star")


def test_the_pf_weighs_each_robot_once_with_the_windows_joint_estimate():
    # Every T̂ of the window comes from one joint estimate; weighing robot 2 with T̂_1_2 and
    # T̂_2_3 counted the same information twice, and the PF came out more confident than
    # with one pair per robot.
    robots, paths = three_robots_circling(150)
    epochs = make_epochs(robots, paths, np.random.default_rng(11))
    spread, directions = {}, {}
    for mode in ("tree", "all"):
        opts = PipelineOptions(stages=("window", "pf"), range_sigma_m=0.05, pf_window_pairs=mode)
        pipe = Pipeline(robots, opts, seed=3)
        out = [e for ep in epochs for e in pipe.process(ep)]
        counters = pipe.diagnostics()
        directions[mode] = counters["pf.directions"] / counters["pf.epochs"]
        pf = [e for e in out if e.stage == "pf" and e.t_ns > 50e8]
        assert {(e.robot_i, e.robot_j) for e in pf} == {("1", "2"), ("1", "3"), ("2", "3")}
        spread[mode] = np.mean([np.trace(np.reshape(e.covariance, (3, 3))) for e in pf])
        tr, _ = errors(out, paths, "pf", ("2", "3"))
        assert tr[50:].mean() < 0.15
    # robots 2 and 3 each weighed once (T_2_1, T_3_1) instead of twice (and T_2_3, T_3_2)
    assert directions["tree"] == pytest.approx(2.0, abs=0.05)
    assert directions["all"] == pytest.approx(4.0, abs=0.1)
    assert spread["tree"] > 1.3 * spread["all"]
