"""The fleet's frame decoder refuses exactly what decode_as(PoseFrame) and check_frame refuse."""

from __future__ import annotations

import math

import msgspec
import pytest

from adp_service.fleet import FrameDecoder
from adp_service.messages import MessageRejected, PoseFrame, check_frame, decode_as, encode

T = 1.7e9


def _raw(ids=("a", "b"), x=(0.0, 1.0), y=(0.0, 1.0), th=(0.0, 1.0), valid=(True, False), **h):
    head = {"schema": 1, "robot": "sim", "seq": 3, "stamp": T, "frame": 3, "capture_time": T}
    head.update(h)
    return msgspec.msgpack.encode(
        ["pose_frame", *head.values(), list(ids), list(x), list(y), list(th), list(valid)]
    )


CASES = [
    _raw(),
    _raw(
        ids=[f"bot{i:03d}" for i in range(50)],
        x=[0.1] * 50,
        y=[0.2] * 50,
        th=[3.0] * 50,
        valid=[True] * 50,
    ),
    b"\x00\xff garbage",
    _raw()[:-3],
    _raw(x=(math.nan, 0.0)),
    _raw(y=(0.0, 1e308)),
    _raw(th=(math.inf, 0.0)),
    _raw(x=(1e4 + 1, 0.0)),
    _raw(schema=2),
    _raw(robot="s i m"),
    _raw(stamp=-1.0),
    _raw(ids=("a", "b c")),
    _raw(ids=("a", "x" * 33)),
    _raw(ids=("a", "")),
    _raw(ids=("a", "a")),
    _raw(ids=("a",)),
    _raw(valid=(True,)),
    _raw(ids=["a"] * 4097, x=[0.0] * 4097, y=[0.0] * 4097, th=[0.0] * 4097, valid=[True] * 4097),
    msgspec.msgpack.encode(["pose", 1, "a", 1, T, 0.0, 0.0, 0.0, T]),
]


def _reference(payload):
    try:
        f = decode_as(PoseFrame, payload)
        check_frame(f)
        return None, f
    except MessageRejected as e:
        return e.reason, None


@pytest.mark.parametrize("i", range(len(CASES)))
def test_same_verdict_as_the_message_decoder(i):
    want, f = _reference(CASES[i])
    dec = FrameDecoder()
    for _ in range(2):  # the second time through the ids cache
        try:
            got = dec(CASES[i])
            reason = None
        except MessageRejected as e:
            reason = got = e.reason
        assert reason == want, (i, reason, want)
        if f is not None:
            assert got.ids == f.ids and got.x.tolist() == f.x and got.valid.tolist() == f.valid


def test_a_bad_id_after_good_frames_is_still_refused():
    dec = FrameDecoder()
    dec(_raw())
    dec(_raw())
    with pytest.raises(MessageRejected):
        dec(_raw(ids=("a", "b c")))
    with pytest.raises(MessageRejected):
        dec(_raw(ids=("b", "b")))
    assert dec(_raw()).ids == ["a", "b"]
    good = encode(
        PoseFrame(
            schema=1,
            robot="sim",
            seq=1,
            stamp=T,
            frame=1,
            capture_time=T,
            ids=["q"],
            x=[1.0],
            y=[2.0],
            theta=[3.0],
            valid=[True],
        )
    )
    assert dec(good).theta.tolist() == [3.0]
