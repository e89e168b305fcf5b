"""The frame codecs of adp_service.frames: the CommandFrame decoder refuses exactly what
decode_as(CommandFrame) and check_frame refuse, and the PoseFrame encoder writes msgspec's bytes."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from adp_service import messages
from adp_service.frames import CommandFrameDecoder, encode_pose_frame
from adp_service.messages import CommandFrame, MessageRejected, PoseFrame

T = 1.7e9


def _raw(ids=("a", "b"), wl=(0.0, 1.0), wr=(0.0, 1.0), v=(0.0, 0.1), w=(0.0, -0.2), **kw):
    stop = kw.pop("stop", (False, True))
    head = {"schema": 1, "robot": "bridge", "seq": 3, "stamp": T, "pose_frame": 3}
    head["pose_time"] = T
    head.update({k: kw.pop(k) for k in list(kw) if k in head})
    tail = [kw.pop("owner")] if "owner" in kw else []
    tail += [kw.pop("epoch")] if "epoch" in kw else []
    assert not kw
    cols = [c if isinstance(c, float) else list(c) for c in (ids, wl, wr, v, w, stop)]
    return msgspec.msgpack.encode(["cmd_frame", *head.values(), *cols, *tail])


def _n(n, speed=0.5):
    return _raw(
        ids=[f"bot{i:04d}" for i in range(n)],
        wl=[speed] * n,
        wr=[-speed] * n,
        v=[0.1] * n,
        w=[0.2] * n,
        stop=[i % 3 == 0 for i in range(n)],
    )


CASES = [
    _raw(),
    _n(50),
    _n(1000),
    _raw(owner="ctl-a", epoch=4),
    _raw(owner="x" * 33),
    _raw(owner="a", epoch=-1),
    msgspec.msgpack.encode(["cmd_frame", 1, "b", 3, T, 3, T, ["a"], [0.0], [0.0], [0.0], [0.0]]),
    msgspec.msgpack.encode(
        ["cmd_frame", 1, "b", 3, T, 3, T, ["a"], [0.0], [0.0], [0.0], [0.0], [True], "o", 1, 2]
    ),
    b"\x00\xff garbage",
    _raw()[:-3],
    _raw(wl=(math.nan, 0.0)),
    _raw(wr=(0.0, math.inf)),
    _raw(v=(1e3 + 1, 0.0)),
    _raw(w=(-1e3, 1e3)),
    _raw(v=(0, 1)),  # integers are numbers too
    _raw(w=("a", 1.0)),
    _raw(wl=5.0),
    _raw(schema=2),
    _raw(schema=2, v=(math.nan, 0.0)),  # the value first, as msgspec does
    _raw(ids=("a", "b c")),
    _raw(robot="b r"),
    _raw(ids=("a", "x" * 33)),
    _raw(stamp=-1.0),
    _raw(ids=("a", "")),
    _raw(pose_frame=-1),
    _raw(ids=("a", "a")),
    _raw(stop=(True,)),
    _raw(ids=("a",)),
    _raw(stop=(1, 0)),
    _raw(ids=("a", "a"), stop=(True,)),
    _n(4097),
    msgspec.msgpack.encode(["pose", 1, "a", 1, T, 0.0, 0.0, 0.0, T]),
]


def _verdict(decode, payload):
    """(None, the message) or (the reason it was refused, None)."""
    try:
        return None, decode(payload)
    except MessageRejected as e:
        return e.reason, None


def _checked(payload):
    msg = messages.decode_as(CommandFrame, payload)
    messages.check_frame(msg)
    return msg


@pytest.mark.parametrize("i", range(len(CASES)))
def test_same_verdict_and_message_as_the_message_decoder(i):
    want = _verdict(_checked, CASES[i])
    dec = CommandFrameDecoder()
    assert [_verdict(dec, CASES[i]) for _ in range(2)] == [want, want]  # then from the cache
    if want[1] is not None:
        c, f = dec.columns(CASES[i]), want[1]
        assert c.v.tolist() == f.v and c.w_left.tolist() == f.w_left and c.head.stop == f.stop


def test_a_bad_id_after_good_frames_is_still_refused():
    dec = CommandFrameDecoder()
    first = dec.columns(_raw()).ids
    assert dec.columns(_raw()).ids is first  # the same list while the ids last
    with pytest.raises(MessageRejected):
        dec(_raw(ids=("a", "b c")))
    with pytest.raises(MessageRejected):
        dec(_raw(ids=("b", "b")))
    assert dec(_raw()).ids == ["a", "b"]


@pytest.mark.parametrize("n", [0, 1, 15, 16, 300, 1000])
def test_pose_frames_are_the_bytes_msgspec_writes(n):
    rng = np.random.default_rng(n)
    x, y, th = (rng.normal(0, 5, n) for _ in range(3))
    if n:
        x[0] = -0.0
    ids = [f"bot{i:04d}" for i in range(n)]
    valid = (rng.random(n) < 0.8).tolist()
    head = {"schema": 1, "robot": "replay", "seq": 7, "stamp": T, "frame": 7}
    cols = {"x": x.tolist(), "y": y.tolist(), "theta": th.tolist()}
    want = messages.encode(PoseFrame(**head, capture_time=T - 0.01, ids=ids, **cols, valid=valid))
    assert encode_pose_frame("replay", 7, T, 7, T - 0.01, ids, x, y, th, valid) == want
