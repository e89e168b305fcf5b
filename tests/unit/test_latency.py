"""The one latency stats type: exact while the sample holds, uniform pooling, the summaries'
keys as the nodes write them."""

import numpy as np
import pytest

from adp_service.latency import LatencyStats, pool_summaries


def test_exact_while_the_sample_holds_and_the_controllers_keys():
    s = LatencyStats(capacity=1000, quartiles=False)
    assert s.summary() == {"p50": None, "p99": None, "max": None, "n": 0}
    values = [float(v) for v in range(1, 101)]
    for v in values:
        s.add(v)
    assert s.summary() == {
        "p50": float(np.percentile(values, 50)),
        "p99": float(np.percentile(values, 99)),
        "max": 100.0,
        "n": 100,
    }


def test_pooled_streams_are_exact_while_each_was():
    a, b = LatencyStats(capacity=50), LatencyStats(capacity=50)
    for v in range(10):
        a.add(float(v))
    for v in range(10, 40):
        b.add(float(v))
    p = LatencyStats.pooled([a, b]).summary()
    assert p["n"] == 40 and p["max"] == 39.0
    assert p["p50"] == pytest.approx(np.percentile(np.arange(40.0), 50))
    assert list(p) == ["p50", "p99", "max", "n", "p25", "p75"]


def test_pooling_weighs_a_long_stream_by_all_its_values_not_by_its_sample():
    # 100 000 values near 1 ms and 3 000 of 100 ms, each in a 1 000 sample: the pooled
    # median is the long stream's and the p99 the short one's, as with every value kept
    fast, slow = LatencyStats(capacity=1000), LatencyStats(capacity=1000)
    for i in range(100_000):
        fast.add(1.0 + (i % 7) * 1e-3)
    for _ in range(3000):
        slow.add(100.0)
    p = LatencyStats.pooled([fast, slow]).summary()
    assert p["n"] == 103_000 and p["max"] == 100.0
    assert p["p50"] < 2.0 and p["p99"] == 100.0


def test_no_stats_pool_to_nothing():
    assert LatencyStats.pooled([]).summary()["n"] == 0
    assert pool_summaries([{}, {"n": 0}]) == {"p50": None, "p99": None, "max": None, "n": 0}


def test_summaries_of_other_processes_pool_to_bounds_marked_approx():
    lats = [
        {"p50": 2.0, "p99": 4.0, "max": 5.0, "n": 10},
        {"p50": 3.0, "p99": 9.0, "max": 9.5, "n": 30},
    ]
    assert pool_summaries(lats) == {"p50": 3.0, "p99": 9.0, "max": 9.5, "n": 40, "approx": True}
