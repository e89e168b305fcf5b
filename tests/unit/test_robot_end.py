"""The robot end's fast path against the codec: the same commands, the same rejects (reason and
text), the same reply bytes, for well-formed and broken frames alike."""

from __future__ import annotations

import hashlib
import hmac
import math
import struct
import threading

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_bridge.links.udp.codec import (
    Command,
    LinkError,
    ReplayGuard,
    Reply,
    decode_command,
    decode_reply,
    encode_command,
    encode_reply,
)
from robot_bridge.links.udp.robot import ODOMETRY, CommandGate
from sim_robot.base import BaseState

KEY = bytes(range(40, 72))
NOW = 1_700_000_000.0


def frame(seq, t=NOW, key=KEY, robot="bot007", **kw):
    c = dict(robot=robot, seq=seq, send_time=t, pose_time=t - 0.02, w_left=1.25, w_right=-3.5)
    c.update(kw)
    return encode_command(Command(**c), key)


def resign(data: bytes, key: bytes = KEY) -> bytes:
    body = data[:-32]
    return body + hmac.new(key, body, hashlib.sha256).digest()


def outcome(fn):
    try:
        return fn()
    except LinkError as e:
        return ("LinkError", e.reason, e.detail)


def _broken():
    """Frames that fail each check the codec makes, in the order it makes them."""
    good = frame(20)
    nan = bytearray(good)
    struct.pack_into("!d", nan, 64, math.nan)  # w_left
    return {
        "not bytes": "x" * 112,
        "empty": b"",
        "short": good[:4],
        "truncated": good[:60],
        "long": good + b"\0",
        "magic": b"ADPR" + good[4:],
        "version": good[:4] + b"\x02" + good[5:],
        "tag": good[:-1] + bytes([good[-1] ^ 1]),
        "other key": frame(20, key=bytes(32) + b"z"),
        "wrong robot": frame(20, robot="bot008"),
        "nan signed": resign(bytes(nan)),
        "inf send time": resign(good[:48] + struct.pack("!d", math.inf) + good[56:]),
        "stale": frame(20, t=NOW - 2.0),
        "future": frame(20, t=NOW + 2.0),
    }


@pytest.mark.parametrize("name", list(_broken()))
def test_a_broken_frame_is_refused_as_the_codec_refuses_it(name):
    data = _broken()[name]
    gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
    twin = ReplayGuard(0.5)
    want = outcome(lambda: decode_command(data, KEY, "bot007", twin, NOW))
    assert want[0] == "LinkError"
    assert outcome(lambda: gate.decode(data, NOW)) == want
    assert gate.guard.last_seq is None  # a refused frame moves nothing


def test_accepted_frames_and_replays_match_the_codec_in_sequence():
    gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
    twin = ReplayGuard(0.5)
    seqs = [5, 6, 6, 4, 9, 10, 10]
    kinds = [dict(), dict(stop=True), dict(), dict(keepalive=True), dict(pose_time=0.0), {}, {}]
    for k, (seq, kw) in enumerate(zip(seqs, kinds)):
        data = frame(seq, t=NOW + 0.01 * k, **kw)
        now = NOW + 0.01 * k + 0.003
        want = outcome(lambda d=data, n=now: decode_command(d, KEY, "bot007", twin, n))
        got = outcome(lambda d=data, n=now: gate.decode(d, n))
        assert got == want
        assert gate.guard.last_seq == twin.last_seq
    assert gate.guard.last_seq == 10


def test_the_gate_checks_a_frame_under_the_lock_it_counts_under():
    gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
    assert gate.guard._lock is gate.lock  # the packed path's check_locked runs under it
    done = threading.Event()
    with gate.lock:  # the codec's path (decode -> check) waits for it
        t = threading.Thread(target=lambda: (gate.decode(frame(5), NOW), done.set()))
        t.start()
        assert not done.wait(0.2) and gate.guard.last_seq is None
    t.join(5)
    assert done.is_set() and gate.guard.last_seq == 5
    twin = ReplayGuard(0.5)
    for seq, t_send in [(6, NOW), (6, NOW), (7, NOW - 2.0), (8, NOW + 0.1)]:
        want = outcome(lambda s=seq, t=t_send: twin.check(s, t, NOW))
        with gate.lock:
            assert outcome(lambda s=seq, t=t_send: gate.guard.check_locked(s, t, NOW)) == want
        assert gate.guard.last_seq == twin.last_seq


def test_bytearray_and_memoryview_frames_are_decoded_as_the_codec_does():
    for wrap in (bytearray, memoryview):
        gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
        got = gate.decode(wrap(frame(3)), NOW)
        assert got == decode_command(frame(3), KEY, "bot007", None, NOW)


@settings(max_examples=200, deadline=None)
@given(
    seq=st.integers(0, 2**64 - 1),
    stop=st.booleans(),
    vals=st.lists(
        st.floats(allow_nan=False, allow_infinity=False, width=64), min_size=5, max_size=5
    ),
)
def test_the_reply_is_the_codec_reply_byte_for_byte(seq, stop, vals):
    gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
    got = gate.reply(seq, stop, *vals)
    robot_time = decode_reply(got, KEY, "bot007").robot_time
    want = encode_reply(Reply("bot007", seq, robot_time, *vals, False, stop), KEY)
    assert got == want


def test_a_non_finite_odometry_raises_as_the_codec_does():
    gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
    with pytest.raises(LinkError) as ei:
        gate.reply(3, False, 0.0, math.nan, 0.0, 0.0, 0.0)
    assert ei.value.reason == "non_finite" and "y" in ei.value.detail


def test_a_gate_with_a_short_key_or_a_bad_id_still_fails_as_the_codec_does():
    short = CommandGate("bot007", b"short", cmd_timeout=0.5)
    with pytest.raises(ValueError, match="at least 16 bytes"):
        short.decode(frame(1), NOW)
    with pytest.raises(ValueError, match="at least 16 bytes"):
        short.reply(1, False, 0.0, 0.0, 0.0, 0.0, 0.0)
    long_id = "r" * 33
    bad = CommandGate(long_id, KEY, cmd_timeout=0.5)
    want = outcome(lambda: decode_command(frame(1), KEY, long_id, None, NOW))
    assert outcome(lambda: bad.decode(frame(1), NOW)) == want


def test_a_well_formed_frame_and_its_reply_take_the_fast_path(monkeypatch):
    import robot_bridge.links.udp.robot as robot

    def codec(*a, **kw):
        raise AssertionError("the codec was called")

    gate = CommandGate("bot007", KEY, cmd_timeout=0.5)
    monkeypatch.setattr(robot, "decode_command", codec)
    monkeypatch.setattr(robot, "encode_reply", codec)
    state = BaseState(0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0)
    got = gate.handle(frame(4), state, NOW, 1.0)
    assert not isinstance(got, LinkError) and got.command.seq == 4
    rep = decode_reply(got.reply, KEY, "bot007")
    assert (rep.seq, rep.x, rep.y, rep.theta, rep.pos_left, rep.pos_right) == (4, 1, 2, 3, 4, 5)


@pytest.mark.parametrize("key", [KEY, bytes(range(16)), bytes(range(64)), bytes(range(100))])
def test_the_key_pads_sign_as_the_codec_for_any_key_length(key):
    gate = CommandGate("bot007", key, cmd_timeout=0.5)
    assert gate.decode(frame(3, key=key), NOW).seq == 3  # the codec's tag verified
    vals = (1.0, -2.0, 3.0, 4.0, -0.0)
    for got in (gate.reply(3, True, *vals), gate.reply_packed(3, True, ODOMETRY.pack(*vals))):
        robot_time = decode_reply(got, key, "bot007").robot_time
        assert got == encode_reply(Reply("bot007", 3, robot_time, *vals, False, True), key)


def test_handle_packed_is_handle_frame_for_frame(monkeypatch):
    import robot_bridge.links.udp.robot as robot

    monkeypatch.setattr(robot.time, "time", lambda: NOW + 0.5)  # the replies' stamp
    odo = (1.5, -2.25, 0.125, 40.0, -41.0)
    state = BaseState(0.0, 0.0, 0.0, *odo)
    plain, packed = (CommandGate("bot007", KEY, cmd_timeout=0.5) for _ in range(2))
    frames = [frame(5), frame(6, stop=True), frame(6), frame(4, keepalive=True)]
    frames += [frame(9, pose_time=0.0), frame(10, keepalive=True), frame(11, t=NOW - 0.6)]
    frames += list(_broken().values()) + [frame(30, t=NOW + 0.4)]
    for k, data in enumerate(frames):
        a = plain.handle(data, state, NOW, 100.0 + k)
        b = packed.handle_packed(data, NOW, 100.0 + k, ODOMETRY.pack(*odo))
        if isinstance(a, LinkError):
            assert isinstance(b, LinkError) and (a.reason, a.detail) == (b.reason, b.detail)
        else:
            assert tuple(b) == tuple(a) and type(b.command) is Command
    assert packed.summary() == plain.summary() and packed.accepted == 5
    assert packed.latency.summary() == plain.latency.summary()
    assert (packed.last_valid_mono, packed.stopped) == (plain.last_valid_mono, plain.stopped)
    short = CommandGate("bot007", b"short", cmd_timeout=0.5)  # a refused key: the codec's error
    with pytest.raises(ValueError, match="at least 16 bytes"):
        short.handle_packed(frame(1), NOW, 1.0, ODOMETRY.pack(*odo))
