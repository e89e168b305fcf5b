"""Messages: round trip, and every kind of bad payload is rejected with a reason."""

import math
import time

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adp_service.messages import (
    MessageRejected,
    WheelCommand,
    check_header,
    decode,
    decode_as,
    encode,
)

from .. import samples


def pose(**kw):
    return samples.pose(time.time(), **{"x": 1.0, "y": -2.0, "theta": 0.5, **kw})


def test_round_trip_every_type():
    p = pose()
    assert decode(encode(p)) == p
    c = samples.command(1.0, "r", 2, w_left=1.0, w_right=-1.0, w=0.6, pose_time=0.5)
    assert decode_as(WheelCommand, encode(c)) == c
    s = samples.controller_state(
        1.0, "r", 3, t=2.0, z=(0.1, 0.2, 0.3), u=(0.3, 0.4), W=[0.0] * 6, latency_ms=0.1
    )
    assert decode(encode(s)) == s


def raw(*fields):
    return msgspec.msgpack.encode(list(fields))


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1", "malformed"),
        (encode(pose())[:-3], "malformed"),
        (raw("pose", 1, "qbot1", 1, 1.0, math.nan, 0.0, 0.0, 1.0), "invalid"),
        (raw("pose", 1, "qbot1", 1, 1.0, math.inf, 0.0, 0.0, 1.0), "invalid"),
        (raw("pose", 1, "qbot1", 1, 1.0, 1e308, 0.0, 0.0, 1.0), "invalid"),
        (raw("pose", 2, "qbot1", 1, 1.0, 0.0, 0.0, 0.0, 1.0), "schema"),
        (raw("pose", 1, "bad id!", 1, 1.0, 0.0, 0.0, 0.0, 1.0), "invalid"),
        (raw("nope", 1, "qbot1", 1, 1.0, 0.0, 0.0, 0.0, 1.0), "invalid"),
        (raw("pose", 1, "qbot1", -1, 1.0, 0.0, 0.0, 0.0, 1.0), "invalid"),
        (
            raw("pose", 1, "qbot1", 1, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
            "invalid",
        ),  # an extra trailing field
        (raw("pose", 1, "qbot1", 1, 1.0, 0.0, 0.0, 0.0), "invalid"),  # one missing
    ],
)
def test_bad_payloads_rejected_with_reason(payload, reason):
    with pytest.raises(MessageRejected) as e:
        decode(payload)
    assert e.value.reason == reason


def test_decode_as_rejects_other_type():
    with pytest.raises(MessageRejected):
        decode_as(WheelCommand, encode(pose()))


def test_check_header_robot_and_time_window():
    now = time.time()
    check_header(pose(stamp=now), "qbot1", now, max_age=1.0)
    for p, why in (
        (pose(robot="other"), "robot"),
        (pose(stamp=now + 5), "future"),
        (pose(stamp=now - 5), "stale"),
    ):
        with pytest.raises(MessageRejected) as e:
            check_header(p, "qbot1", now, max_age=1.0)
        assert e.value.reason == why


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_escape_as_other_errors(data):
    try:
        decode(data)
    except MessageRejected:
        pass
