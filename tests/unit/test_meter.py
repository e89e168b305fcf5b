"""Loss and RTT bookkeeping of the bridge's link meter."""

from __future__ import annotations

import pytest

from robot_bridge.links.udp.codec import LinkError
from robot_bridge.meter import LinkMeter


def test_ack_measures_rtt():
    m = LinkMeter(reply_timeout=0.25)
    m.on_sent(100, 10.0)
    assert m.on_reply(100, 10.004) == pytest.approx(0.004)
    s = m.snapshot()
    assert (s["sent"], s["acked"], s["lost"], s["pending"]) == (1, 1, 0, 0)
    assert s["rtt_ms_last"] == pytest.approx(4.0) and s["rtt_ms_p50"] == pytest.approx(4.0)


def test_unanswered_frames_expire_as_lost_in_order():
    m = LinkMeter(reply_timeout=0.25)
    for i, t in enumerate([0.0, 0.1, 0.2]):
        m.on_sent(i, t)
    assert m.expire(0.24) == 0
    assert m.expire(0.36) == 2  # sent at 0.0 and 0.1
    assert m.on_reply(2, 0.4) == pytest.approx(0.2)
    assert m.lost == 2 and m.acked == 1 and m.loss == pytest.approx(2 / 3)


def test_late_reply_is_counted_not_rejected():
    m = LinkMeter(reply_timeout=0.1)
    m.on_sent(5, 0.0)
    m.on_sent(6, 0.05)
    m.expire(0.5)
    assert m.on_reply(5, 0.6) is None
    assert m.late == 1 and m.rejected == 0


def test_reply_for_a_sequence_never_sent_is_a_replay():
    m = LinkMeter(reply_timeout=0.1)
    with pytest.raises(LinkError) as ei:
        m.on_reply(1, 0.0)
    assert ei.value.reason == "replay"
    m.on_sent(1000, 0.0)
    for seq in (999, 1001):  # an older run's reply, or one from the future
        with pytest.raises(LinkError):
            m.on_reply(seq, 0.1)


def test_empty_snapshot_has_no_rtt():
    s = LinkMeter(0.25).snapshot()
    assert s["loss"] == 0.0 and s["rtt_ms_p50"] is None and s["rtt_ms_max"] is None


def test_rtt_percentiles_are_numpys_to_the_bit():
    """The snapshot's percentiles, without numpy.percentile's overhead, are its floats exactly
    (linear method), at any count, including the ties and the one-reply case."""
    import random

    import numpy as np

    from robot_bridge.meter import _percentile

    rng = random.Random(11)
    for trial in range(3000):
        n = rng.choice([1, 2, 3, rng.randint(1, 1000)])
        scale = rng.choice([1e-4, 1e-3, 1e-2])
        times = [round(rng.expovariate(1.0) * scale, rng.choice([3, 6, 12])) for _ in range(n)]
        r = np.asarray(times) * 1e3
        want = [float(x) for x in np.percentile(r, (50, 99))]
        s = np.sort(r).tolist()
        assert [_percentile(s, 0.5), _percentile(s, 0.99)] == want, (trial, n)
    m = LinkMeter(1.0)
    for k in range(7):
        m.on_sent(k, 0.0)
        m.on_reply(k, 0.001 * (k + 1))
    snap = m.snapshot()
    r = np.arange(1, 8) * 1e-3 * 1e3
    assert snap["rtt_ms_p50"] == round(float(np.percentile(r, 50)), 4)
    assert snap["rtt_ms_p99"] == round(float(np.percentile(r, 99)), 4)
    assert snap["rtt_ms_max"] == 7.0
