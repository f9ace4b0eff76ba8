"""Bad input at the pipeline's entry: odometry glitches, malformed increments, time that does
not advance, ranges beyond the maximum. Each is counted, flagged where it touches an output,
and leaves the later epochs as good as without it."""

import math
from dataclasses import replace

import numpy as np
import pytest

from runtime.estimator.pipeline import Pipeline, PipelineOptions
from runtime.geometry import between
from tests.test_pipeline import make_epochs, static_and_circling

ALL = ("ranging", "window", "tight", "pf", "range_pf", "odometry")
FUSED = ("window", "tight", "pf", "range_pf", "odometry")
K = 30  # the epoch that carries the bad item
# What every stage tracks to on this case (tests/test_pipeline.py), m
LIMITS = {"odometry": 0.5, "ranging": 0.3, "window": 0.2, "tight": 0.3, "range_pf": 0.5, "pf": 0.4}


@pytest.fixture(scope="module")
def case():
    return static_and_circling(100)


def run(robots, epochs, **options):
    pipe = Pipeline(robots, PipelineOptions(stages=ALL, particles=200, **options), seed=3)
    return pipe, [pipe.process(ep) for ep in epochs]


def final_errors(outs, paths, last=20):
    """Mean position error of every stage over the last ``last`` epochs (epoch k at
    (k + 1) · 0.1 s, as make_epochs stamps them)."""
    errors: dict[str, list[float]] = {}
    for out in outs[-last:]:
        for e in out:
            k = round(e.t_ns / 1e8) - 1
            true = between(paths["a"][k], paths["b"][k])
            errors.setdefault(e.stage, []).append(math.hypot(e.x_m - true[0], e.y_m - true[1]))
    return {stage: float(np.mean(v)) for stage, v in errors.items()}


def with_odometry(epochs, k, **changes):
    """The epochs with robot b's increment at epoch k changed."""
    out = list(epochs)
    odometry = dict(out[k].odometry)
    odometry["b"] = replace(odometry["b"], **changes)
    out[k] = replace(out[k], odometry=odometry)
    return out


def all_finite(outs):
    return all(
        all(map(math.isfinite, (e.x_m, e.y_m, e.theta_rad, *e.covariance)))
        for out in outs
        for e in out
    )


def assert_tracking(outs, paths, stages=ALL):
    errors = final_errors(outs, paths)
    assert set(errors) == set(ALL)
    assert all(errors[s] < LIMITS[s] for s in stages), errors


@pytest.mark.parametrize("jump_m", [1e3, 1e6])
def test_an_odometry_jump_is_rejected_flagged_and_forgotten(case, jump_m):
    robots, paths, epochs = case
    bad = with_odometry(epochs, K, delta=np.array([jump_m, 0.0, 0.0]))
    pipe, outs = run(robots, bad)
    assert pipe.counters["odometry_implausible"] == 1
    flagged = {e.stage for e in outs[K] if "odometry_rejected" in e.quality}
    assert flagged == set(FUSED)
    assert not any("odometry_rejected" in e.quality for e in outs[K + 1])
    assert pipe.counters["odometry_restarts"] == 1  # the dead reckoning restarts at its fix
    assert pipe.diagnostics().get("window.solver_failures", 0) == 0
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_a_fast_but_plausible_increment_is_kept(case):
    robots, _, epochs = case
    bad = with_odometry(epochs, K, delta=np.array([1.9, 0.0, 0.0]))  # 19 m/s over 0.1 s
    pipe, outs = run(robots, bad)
    assert pipe.counters["odometry_implausible"] == 0
    assert not any("odometry_rejected" in e.quality for e in outs[K])
    strict, _ = run(robots, bad, odometry_max_speed=(5.0, 20.0))
    assert strict.counters["odometry_implausible"] == 1


@pytest.mark.parametrize(
    "changes",
    [
        {"delta": np.array([np.nan, 0.0, 0.0])},
        {"covariance": np.full((3, 3), np.inf)},
        {"covariance": -np.eye(3)},
        {"duration_s": math.nan},
        {"covariance": np.array([[1e-4, 5e-5, 0], [0, 1e-4, 0], [0, 0, 1e-4]])},
    ],
    ids=["nan-delta", "inf-covariance", "negative-covariance", "nan-duration", "asymmetric"],
)
def test_a_malformed_increment_is_rejected_and_no_stage_goes_non_finite(case, changes):
    robots, paths, epochs = case
    pipe, outs = run(robots, with_odometry(epochs, K, **changes))
    assert pipe.counters["odometry_invalid"] == 1
    assert {e.stage for e in outs[K] if "odometry_rejected" in e.quality} == set(FUSED)
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_an_increment_with_an_absurd_covariance_is_rejected_as_implausible(case):
    """A positive definite but absurd covariance (σ of 1e153 m) says less than the speed bound:
    rejected and flagged, instead of throwing the window's solver and the particles (drawn
    from it) off by 1e151 m (found in review)."""
    robots, paths, epochs = case
    pipe, outs = run(robots, with_odometry(epochs, K, covariance=np.diag([1e306, 0.1, 0.1])))
    assert pipe.counters["odometry_implausible"] == 1
    assert {e.stage for e in outs[K] if "odometry_rejected" in e.quality} == set(FUSED)
    assert pipe.diagnostics().get("window.solver_failures", 0) == 0
    assert all_finite(outs)
    assert_tracking(outs, paths)


@pytest.mark.parametrize("source", ["driver", "config"])
def test_near_exact_odometry_does_not_make_the_window_indeterminate(case, source):
    """Odometry claiming far more certainty than the window's constraints (a driver's 1e-12
    variance, a configured σ of 0) made iSAM2's Cholesky fail and the window restart every
    other epoch; each increment's variance is floored instead (found in review)."""
    robots, paths, epochs = case
    if source == "driver":
        tiny = np.eye(3) * 1e-12

        def exact(inc):
            return None if inc is None else replace(inc, covariance=tiny)

        epochs = [
            replace(ep, odometry={r: exact(inc) for r, inc in ep.odometry.items()}) for ep in epochs
        ]
        pipe, outs = run(robots, epochs)
        assert pipe.counters["odometry_variance_floored"] > 0
    else:
        pipe, outs = run(robots, epochs, odometry_sigma_per_sqrt_s=(0.0, 0.0, 0.0))
    assert pipe.diagnostics().get("window.solver_failures", 0) == 0
    assert all(any(e.stage == "window" for e in out) for out in outs[1:])
    assert_tracking(outs, paths, stages=("ranging", "window", "pf"))


def test_an_epoch_stamped_far_in_the_future_does_not_stop_every_later_one(case):
    """An epoch a day ahead, then the run's own times again: those are back by more than a
    minute, a new timeline, so every stage restarts without a prior (``time_resets``) instead
    of skipping every later epoch as not advancing (found in review)."""
    robots, paths, epochs = case
    bad = list(epochs)
    bad.insert(K, replace(bad[K], t_ns=bad[K].t_ns + 86_400 * 10**9))
    pipe, outs = run(robots, bad)
    assert pipe.counters["time_resets"] == 1
    assert pipe.counters.get("epochs_time_not_advancing", 0) == 0
    back = {e.stage: e.quality for e in outs[K + 1]}
    assert "no_prior_init" in back["ranging"]
    # each fused stage restarts: its first estimate of the new timeline says so
    for stage in ("window", "tight", "pf", "range_pf", "odometry"):
        first = next(e for out in outs[K + 1 :] for e in out if e.stage == stage)
        assert "reinitialized" in first.quality, (stage, first)
    del outs[K]
    assert all_finite(outs)
    assert_tracking(outs, paths, stages=("ranging", "window", "pf"))


def test_after_a_time_reset_each_stages_first_estimate_of_a_pair_says_reinitialized(case):
    """The new timeline's first estimate of every fused stage is flagged even when the reset
    epoch itself has no ranges: the stages' first fixes come later, and had said nothing
    (the dead reckoning alone flagged them, by its own history of chains); later estimates
    of the same chain are not flagged."""
    robots, _, epochs = case
    bad = list(epochs)
    bad.insert(K, replace(bad[K], t_ns=bad[K].t_ns + 86_400 * 10**9))
    for k in (K + 1, K + 2):  # the reset epoch and the next have odometry only
        bad[k] = replace(bad[k], ranges={})
    pipe, outs = run(robots, bad)
    assert pipe.counters["time_resets"] == 1
    for stage in FUSED:
        chain = [e for out in outs[K + 1 :] for e in out if e.stage == stage]
        assert "reinitialized" in chain[0].quality, (stage, chain[0])
        assert not any("reinitialized" in e.quality for e in chain[1:20]), stage


def test_an_epoch_stamped_seconds_ahead_does_not_blank_the_output_until_time_catches_up(case):
    """One epoch 50 s ahead, then the run's own times: those were less than a minute behind
    it, so every later epoch was skipped as not advancing until the clock caught up (50 s of
    no output; a glitch past a minute cost only a reset). Back before the jump, the jumped
    epoch is the glitch: a new timeline, as for a day (found in review)."""
    robots, paths, epochs = case
    bad = list(epochs)
    bad.insert(K, replace(bad[K], t_ns=bad[K].t_ns + 50 * 10**9))
    pipe, outs = run(robots, bad)
    assert pipe.counters["time_resets"] == 1
    assert pipe.counters.get("epochs_time_not_advancing", 0) == 0
    assert all(out for out in outs[K + 1 :])
    del outs[K]
    assert all_finite(outs)
    assert_tracking(outs, paths, stages=("ranging", "window", "pf"))


def test_a_long_silence_then_time_going_back_a_little_is_still_skipped(case):
    # A jump ahead followed by later epochs is a silence, not a glitch: an epoch that then
    # repeats an earlier time of the new timeline is skipped, as before.
    robots, _, epochs = case
    later = [replace(e, t_ns=e.t_ns + 30 * 10**9) for e in epochs[K:]]
    bad = [*epochs[:K], *later[:5], replace(later[3], index=-1), *later[5:]]
    pipe, _ = run(robots, bad)
    assert pipe.counters.get("time_resets", 0) == 0
    assert pipe.counters["epochs_time_not_advancing"] == 1
    # nor is the first epoch after the silence, repeated (a review of the rule above)
    bad = [*epochs[:K], later[0], replace(later[0], index=-1), *later[1:]]
    pipe, _ = run(robots, bad)
    assert pipe.counters.get("time_resets", 0) == 0
    assert pipe.counters["epochs_time_not_advancing"] == 1


def test_an_epoch_that_does_not_advance_time_is_counted_and_skipped(case):
    robots, paths, epochs = case
    bad = list(epochs)
    bad[K] = replace(bad[K], t_ns=bad[K - 1].t_ns)  # a repeat of the previous time
    bad.insert(K + 1, replace(bad[K - 5], index=-1))  # and one from the past
    pipe, outs = run(robots, bad)
    assert outs[K] == [] and outs[K + 1] == []
    assert pipe.counters["epochs_time_not_advancing"] == 2
    assert pipe.counters["epochs"] == len(bad) - 2
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_a_range_beyond_the_maximum_reaches_no_stage(case):
    robots, _, epochs = case
    bad = list(epochs)
    batch = bad[K].ranges[("a", "b")]
    huge = batch.range_m.copy()
    huge[0] = 1e6
    bad[K] = replace(bad[K], ranges={("a", "b"): replace(batch, range_m=huge)})
    pipe, outs = run(robots, bad)
    diag = pipe.diagnostics()
    assert diag["ranging_invalid_ranges_dropped"] == 1
    assert diag["tight.ranges_invalid"] == 1 and diag["range_pf.ranges_invalid"] == 1
    _, clean_outs = run(robots, epochs)
    tight = [e for e in outs[-1] if e.stage == "tight"]
    tight_clean = [e for e in clean_outs[-1] if e.stage == "tight"]
    assert tight[0].x_m == pytest.approx(tight_clean[0].x_m, abs=0.01)
    assert tight[0].y_m == pytest.approx(tight_clean[0].y_m, abs=0.01)


def test_a_range_from_an_unknown_node_is_counted_and_left_out_of_every_stage(case):
    # A node id no robot has (a foreign tag in range): counted, and every stage's every
    # estimate is the one of the same epochs without that range.
    robots, _, epochs = case
    batch = epochs[K].ranges[("a", "b")]
    node_b = batch.node_b.copy()
    node_b[0] = 999
    bad, without = list(epochs), list(epochs)
    bad[K] = replace(bad[K], ranges={("a", "b"): replace(batch, node_b=node_b)})
    keep = np.arange(batch.range_m.size) != 0
    fields = ("node_a", "node_b", "range_m", "measured_by_a", "host_time_ns")
    dropped = replace(batch, **{f: getattr(batch, f)[keep] for f in fields})
    without[K] = replace(without[K], ranges={("a", "b"): dropped})
    pipe, outs = run(robots, bad)
    assert pipe.diagnostics()["ranges_unmatched"] == 1
    _, ref = run(robots, without)
    # the same estimates, and the pair's Eq. 1 estimate says a range was dropped
    (flagged,) = [e for e in outs[K] if e.stage == "ranging"]
    assert "invalid_ranges_dropped" in flagged.quality
    outs[K] = [replace(e, quality=()) if e is flagged else e for e in outs[K]]
    assert outs == ref
    # ranges under a pair of robots the pipeline does not know are counted
    last = bad[-1]
    stray = replace(last, t_ns=last.t_ns + 10**8, ranges={**last.ranges, ("a", "zz"): batch})
    pipe.process(stray)
    assert pipe.counters["ranges_unknown_pair"] == batch.range_m.size


def test_odometry_max_speed_must_be_positive():
    with pytest.raises(ValueError, match=r"^estimator\.odometry_max_speed: must be > 0"):
        PipelineOptions.from_mapping({"odometry_max_speed": [0.0, 1.0]})
    with pytest.raises(ValueError, match=r"estimator\.odometry_max_speed: 2 finite"):
        PipelineOptions.from_mapping({"odometry_max_speed": [1.0]})


def carried_away(case, metres=3.0):
    """Robot b carried ``metres`` along x at epoch K while its odometry says nothing."""
    robots, paths, _ = case
    moved = {"a": paths["a"], "b": paths["b"].copy()}
    moved["b"][K:, 0] += metres
    epochs = make_epochs(robots, moved, np.random.default_rng(8))
    odometry = dict(epochs[K].odometry)
    odometry["b"] = None
    epochs[K] = replace(epochs[K], odometry=odometry)
    return robots, moved, epochs


def test_a_robot_carried_away_is_found_again(case):
    # Every Eq. 1 fix then says b is 3 m from where the window holds it; the window's robust
    # loss would take each for an outlier (3.5 m off 70 epochs later). After 3 epochs of
    # disagreement the window restarts b's chain at its fix and the filters follow.
    robots, moved, epochs = carried_away(case)
    pipe, outs = run(robots, epochs)
    assert pipe.counters["window_lost_resets"] == 1
    flagged = {
        (k, e.stage) for k, out in enumerate(outs) for e in out if "reinitialized" in e.quality
    }
    k_reset = min(k for k, stage in flagged if stage != "odometry")
    assert K < k_reset <= K + 4 and {(k_reset, "window"), (k_reset, "pf")} <= flagged
    # dead reckoning restarts at the first fix after the missing increment, and says so
    assert min(k for k, stage in flagged if stage == "odometry") == K
    assert_tracking(outs, moved, FUSED)  # (Eq. 1 is not concerned)
    true = between(moved["a"][K + 10], moved["b"][K + 10])
    window = next(e for e in outs[K + 10] if e.stage == "window")
    assert math.hypot(window.x_m - true[0], window.y_m - true[1]) < 0.5


def test_a_small_displacement_is_left_to_the_window(case):
    # 0.3 m: within what Eq. 1 and the window's covariance allow, no restart
    robots, _, epochs = carried_away(case, metres=0.3)
    pipe, outs = run(robots, epochs)
    assert pipe.counters["window_lost_resets"] == 0
    assert not any("reinitialized" in e.quality for out in outs for e in out if e.stage == "window")


def test_an_epoch_without_a_robots_increment_is_flagged_odometry_missing(case):
    """The batcher gives None for a robot with odometry whose source fell silent: the fused
    estimates of its pairs say so; Eq. 1's do not (it takes no odometry)."""
    robots, paths, epochs = case
    bad = list(epochs)
    for k in range(K, K + 3):
        bad[k] = replace(bad[k], odometry={**bad[k].odometry, "b": None})
    _, outs = run(robots, bad)
    for k in range(K, K + 3):
        assert {e.stage for e in outs[k] if "odometry_missing" in e.quality} == set(FUSED)
        assert not any("odometry_missing" in e.quality for e in outs[k] if e.stage == "ranging")
    assert not any("odometry_missing" in e.quality for out in outs[K + 3 :] for e in out)
    assert all_finite(outs)
    assert_tracking(outs, paths)


def test_a_robot_back_after_minutes_is_reinitialized_without_a_prior(case):
    """Nothing from robot b for 90 s (epochs K.. shifted by 90 s, b's first increment after
    the gap missing): it comes back somewhere else on its circle. Every stage starts it again
    without a prior: Eq. 1 cold (``no_prior_init``), the window and the PF re-initialize it
    (``reinitialized``; the PF used to keep its old belief), and all stages track it again."""
    robots, paths, epochs = case
    gap_ns = 90_000_000_000
    bad = list(epochs[:K])
    for k in range(K, len(epochs)):
        ep = replace(epochs[k], t_ns=epochs[k].t_ns + gap_ns)
        if k == K:
            ep = replace(ep, odometry={**ep.odometry, "b": None})
        bad.append(ep)
    pipe, outs = run(robots, bad)
    assert pipe.diagnostics()["window.stale_resets"] == 2  # a lost its only peer as long
    back = {e.stage: e.quality for e in outs[K]}
    assert "no_prior_init" in back["ranging"]
    assert all("reinitialized" in back[s] for s in ("window", "tight", "pf", "range_pf")), back
    assert not any("reinitialized" in e.quality for e in outs[K + 1])
    assert all_finite(outs)
    errors: dict[str, list[float]] = {}
    for k in range(len(outs) - 20, len(outs)):  # epoch k is at paths[k] (shifted in time)
        true = between(paths["a"][k], paths["b"][k])
        for e in outs[k]:
            errors.setdefault(e.stage, []).append(math.hypot(e.x_m - true[0], e.y_m - true[1]))
    mean = {stage: float(np.mean(v)) for stage, v in errors.items()}
    # restarted from one fix whose error its decorrelated constraints then average out over
    # many epochs (0.37 m at the restart, 0.19 m 70 epochs later here), the window and the
    # PF are held to Eq. 1's limit, not to their own in a run without the gap
    assert all(mean[s] < LIMITS["ranging"] for s in ("ranging", "window", "pf")), mean


@pytest.mark.parametrize("where", ["_solve", "_joint_tangent_cov"])
def test_a_gtsam_failure_in_the_window_restarts_it_and_the_pf_goes_on(case, where, monkeypatch):
    """gtsam raising at epoch K, in the update or in the marginals (which used to escape the
    pipeline): counted, the window restarts and has no estimate that epoch, the particle
    filter goes on (its last T̂ is not refreshed), and the later epochs track again."""
    from runtime.estimator.window import SlidingWindowEstimator

    robots, paths, epochs = case
    original = getattr(SlidingWindowEstimator, where)
    calls = {"n": 0}

    def failing_once(self, *args):
        if type(self) is not SlidingWindowEstimator:  # the tight window derives from it
            return original(self, *args)
        calls["n"] += 1
        if calls["n"] == K + 1:
            raise RuntimeError("Indeterminant linear system detected")
        return original(self, *args)

    monkeypatch.setattr(SlidingWindowEstimator, where, failing_once)
    pipe, outs = run(robots, epochs)
    assert pipe.diagnostics()["window.solver_failures"] == 1
    stages_at_k = {e.stage for e in outs[K]}
    assert "window" not in stages_at_k and "pf" in stages_at_k
    assert all_finite(outs)
    assert_tracking(outs, paths, stages=("ranging", "window", "pf"))
