import numpy as np

from runtime.estimator.estimates import PairEstimate
from runtime.evaluation import TruthTrack
from runtime.experiments.consistency import nees


def _estimates(scale, rng):
    """Errors drawn from covariance P, reported with covariance scale·P."""
    p = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.01]])
    chol = np.linalg.cholesky(p)
    out = []
    for k in range(4000):
        t = 0.05 * k
        e = chol @ rng.standard_normal(3)
        out.append(
            PairEstimate(
                int(t * 1e9), "a", "b", "pf", 2 + e[0], 1 + e[1], e[2], tuple((scale * p).ravel())
            )
        )
    return out


def test_nees_of_a_consistent_estimator_is_three_and_flags_bad_covariances():
    t = np.linspace(0, 300, 3001)
    truth = {
        "a": TruthTrack(t, np.zeros((t.size, 3))),
        "b": TruthTrack(t, np.tile([2.0, 1.0, 0.0], (t.size, 1))),
    }
    rng = np.random.default_rng(0)
    good = nees(_estimates(1.0, rng), truth, "pf", skip_s=0.0, decorrelation_s=0.05)
    assert abs(good.mean - 3.0) < 0.2 and good.consistent
    over = nees(_estimates(0.25, rng), truth, "pf", skip_s=0.0, decorrelation_s=0.05)
    assert over.mean > 10 and not over.consistent  # overconfident: P four times too small
