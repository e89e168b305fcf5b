"""The fleet's frame decoder refuses exactly what decode_as(PoseFrame) and check_frame refuse."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from adp_service.fleet import CommandFrameEncoder, FrameDecoder, encode_command_frame
from adp_service.messages import (
    CommandFrame,
    MessageRejected,
    PoseFrame,
    check_frame,
    decode_as,
    encode,
)

T = 1.7e9


def _raw(ids=("a", "b"), x=(0.0, 1.0), y=(0.0, 1.0), th=(0.0, 1.0), valid=(True, False), **h):
    head = {"schema": 1, "robot": "sim", "seq": 3, "stamp": T, "frame": 3, "capture_time": T}
    head.update(h)
    return msgspec.msgpack.encode(
        ["pose_frame", *head.values(), list(ids), list(x), list(y), list(th), list(valid)]
    )


def _all_valid(ids, x=0.0, y=0.0, th=0.0):
    """A frame of ``ids``, every robot valid at the same pose."""
    n = len(ids)
    return _raw(ids=ids, x=[x] * n, y=[y] * n, th=[th] * n, valid=[True] * n)


def test_x_not_an_array_is_invalid():
    bad = msgspec.msgpack.encode(
        ["pose_frame", 1, "sim", 3, T, 3, T, ["a"], 5.0, [0.0], [0.0], [True]]
    )
    assert _reference(bad)[0] == "invalid"
    with pytest.raises(MessageRejected) as e:
        FrameDecoder()(bad)
    assert e.value.reason == "invalid"


@pytest.mark.parametrize("n", [0, 1, 15, 16, 300, 1000])
def test_command_frames_are_the_bytes_msgspec_writes(n):
    rng = np.random.default_rng(n)
    cols = [rng.normal(0, 5, n) for _ in range(4)]
    if n:
        cols[2][0] = -0.0
    ids = [f"bot{i:04d}" for i in range(n)]
    stop = (rng.random(n) < 0.2).tolist()
    want = encode(
        CommandFrame(
            schema=1,
            robot="bridge",
            seq=7,
            stamp=T,
            pose_frame=9,
            pose_time=T - 0.01,
            ids=ids,
            w_left=cols[0].tolist(),
            w_right=cols[1].tolist(),
            v=cols[2].tolist(),
            w=cols[3].tolist(),
            stop=stop,
        )
    )
    assert encode_command_frame("bridge", 7, T, 9, T - 0.01, ids, cols, stop) == want


def _want(seq, ids, cols, stop):
    lists = {k: c.tolist() for k, c in zip(("w_left", "w_right", "v", "w"), cols)}
    head = dict(schema=1, robot="b", seq=seq, stamp=T, pose_frame=seq, pose_time=T)
    return encode(CommandFrame(ids=ids, stop=stop, **head, **lists))


def test_the_kept_encoder_gives_msgspecs_bytes_frame_after_frame():
    """Its buffer and its encodings of the lists kept between frames: new columns every frame,
    the same id and stop lists handed again, then other lists and another length."""
    rng = np.random.default_rng(4)
    enc = CommandFrameEncoder()
    ids, stop = [f"bot{i:04d}" for i in range(300)], [False] * 300
    for seq in range(5):
        cols = [rng.normal(0, 5, 300) for _ in range(4)]
        assert enc("b", seq, T, seq, T, ids, cols, stop) == _want(seq, ids, cols, stop)
    stop2 = (rng.random(300) < 0.5).tolist()
    cols = [rng.normal(0, 5, 300) for _ in range(4)]
    assert enc("b", 5, T, 5, T, ids, cols, stop2) == _want(5, ids, cols, stop2)
    few = ids[:7]
    cols = [rng.normal(0, 5, 7) for _ in range(4)]
    assert enc("b", 6, T, 6, T, few, cols, [True] * 7) == _want(6, few, cols, [True] * 7)
    cols = [np.zeros(300) for _ in range(4)]
    assert enc("b", 7, T, 7, T, ids, cols, stop) == _want(7, ids, cols, stop)


CASES = [
    _raw(),
    _all_valid([f"bot{i:03d}" for i in range(50)], 0.1, 0.2, 3.0),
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
    _raw(valid=(1, 0)),  # the flags read as bytes: anything but true/false is refused
    _raw(valid=(True, None)),
    msgspec.msgpack.encode(["pose_frame", 1, "sim", 3, T, 3, T, ["a"], [0.0], [0.0], [0.0], True]),
    _raw(schema=2, valid=(1, 0)),  # the flags' value first, as msgspec does
    _all_valid(["a"] * 4097),
    msgspec.msgpack.encode(["pose", 1, "a", 1, T, 0.0, 0.0, 0.0, T]),
    _raw(x=(0, 1)),  # integers are numbers too
    _raw(x=(0.5, 1), th=(-3, 2.5)),
    _raw(y=("a", 1.0)),
    _raw(schema=2, x=(math.nan, 0.0)),  # the value first, as msgspec does
    _raw(ids=("a",), x=(math.nan,), y=(0.0,), th=(0.0,)),
    _raw(ids=("a", "a"), valid=(True,)),
    _all_valid([f"r{i}" for i in range(20)]),
    _raw(x=(0.5, 1.0, 2.0)),  # columns of other lengths: the joined read does not apply
    _raw(th=(0.5, 1e4 + 1)),  # the last column out of range
    _raw(y=(0.5, -1e4)),  # on the bound: inside
    _raw(
        ids=[f"r{i}" for i in range(16)],
        x=[0.1] * 16,
        y=[0.2] * 16,
        th=[0.3] * 16,
        valid=[True] * 16,
    ),  # 16 entries: the 3-byte array header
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
            assert got.ids == f.ids and got.valid.tolist() == f.valid
            assert [got.x.tolist(), got.y.tolist(), got.theta.tolist()] == [f.x, f.y, f.theta]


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
