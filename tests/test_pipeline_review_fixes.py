"""Pipeline orchestration: defects a review of pipeline.py, tight_window.py and range_pf.py
found, each pinned."""

from __future__ import annotations

from dataclasses import replace

import pytest

from runtime.estimator.pipeline import Pipeline, PipelineOptions
from tests.test_pipeline import static_and_circling

K = 30  # the epoch that carries the item under test


@pytest.fixture(scope="module")
def case():
    return static_and_circling(40)


def test_a_chain_restarted_in_the_tight_window_says_reinitialized(case):
    # A discontinuity in b's odometry: both windows restart b's chain at its next fix; the
    # window's estimates said so, the tightly-coupled window's did not.
    robots, _, epochs = case
    bad = list(epochs)
    odometry = dict(bad[K].odometry)
    odometry["b"] = replace(odometry["b"], discontinuity=True)
    bad[K] = replace(bad[K], odometry=odometry)
    pipe = Pipeline(robots, PipelineOptions(stages=("ranging", "window", "tight")), seed=3)
    outs = [pipe.process(ep) for ep in bad]
    assert pipe.diagnostics()["tight.chains_restarted"] == 1
    for stage in ("window", "tight"):
        flagged = [k for k, out in enumerate(outs) for e in out if e.stage == stage and
                   "reinitialized" in e.quality]  # fmt: skip
        assert flagged == [K], stage
