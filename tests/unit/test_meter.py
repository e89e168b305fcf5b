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
