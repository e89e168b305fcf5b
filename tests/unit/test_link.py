"""The link codec: round trips, every reject reason, tampering, replay, key files."""

from __future__ import annotations

import hashlib
import hmac
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adp_service.config import ConfigError, RobotConfig, UdpLinkConfig
from robot_bridge.links.udp import codec as link
from robot_bridge.links.udp.codec import (
    COMMAND_SIZE,
    REASONS,
    REPLY_SIZE,
    Command,
    LinkError,
    ReplayGuard,
    Reply,
    SequenceCounter,
    decode_command,
    decode_reply,
    encode_command,
    encode_reply,
)
from robot_bridge.links.udp.keys import load_key, resolve_key

KEY = bytes(range(32))
OTHER = bytes(range(1, 33))
NOW = 1_700_000_000.0


def cmd(seq=10, t=NOW, **kw):
    base = dict(robot="qbot1", seq=seq, send_time=t, pose_time=t - 0.01, w_left=1.5, w_right=-2.25)
    base.update(kw)
    return Command(**base)


def reason(fn, *args, **kw) -> str:
    with pytest.raises(LinkError) as ei:
        fn(*args, **kw)
    assert ei.value.reason in REASONS
    return ei.value.reason


def signed(body: bytes, key: bytes = KEY) -> bytes:
    return body + hmac.new(key, body, hashlib.sha256).digest()


def test_public_names():
    assert set(link.__all__) >= {
        "Command",
        "Reply",
        "LinkError",
        "ReplayGuard",
        "encode_command",
        "decode_command",
        "encode_reply",
        "decode_reply",
    }


def test_sizes_match_the_documented_layout():
    assert COMMAND_SIZE == 112 and REPLY_SIZE == 128
    assert len(encode_command(cmd(), KEY)) == COMMAND_SIZE


@pytest.mark.parametrize(
    "stop,keepalive", [(False, False), (True, False), (False, True), (True, True)]
)
def test_command_round_trip(stop, keepalive):
    c = cmd(seq=2**64 - 1, stop=stop, keepalive=keepalive)
    assert decode_command(encode_command(c, KEY), KEY, "qbot1", ReplayGuard(), NOW) == c


def test_reply_round_trip():
    r = Reply("qbot1", 12345, NOW, 1.0, -2.0, 7.5, 100.25, -3.0, watchdog=True, stopped=False)
    assert decode_reply(encode_reply(r, KEY), KEY, "qbot1") == r


def test_layout_is_big_endian_at_documented_offsets():
    f = encode_command(cmd(seq=0x0102030405060708, stop=True), KEY)
    assert f[0:4] == b"ADPC" and f[4] == 1 and f[5] == link.FLAG_STOP and f[6:8] == b"\0\0"
    assert f[8:40] == b"qbot1".ljust(32, b"\0")
    assert f[40:48] == bytes([1, 2, 3, 4, 5, 6, 7, 8])
    assert struct.unpack("!dddd", f[48:80]) == (NOW, NOW - 0.01, 1.5, -2.25)
    assert f[80:] == hmac.new(KEY, f[:80], hashlib.sha256).digest()
    r = encode_reply(Reply("qbot1", 9, NOW, 1, 2, 3, 4, 5, stopped=True), KEY)
    assert r[0:4] == b"ADPR" and r[5] == link.FLAG_STOPPED
    assert struct.unpack("!Q6d", r[40:96]) == (9, NOW, 1, 2, 3, 4, 5)


def test_reject_truncated_and_bad_length():
    f = encode_command(cmd(), KEY)
    assert reason(decode_command, f[:-1], KEY, "qbot1") == "truncated"
    assert reason(decode_command, f[:3], KEY, "qbot1") == "truncated"
    assert reason(decode_command, b"", KEY, "qbot1") == "truncated"
    assert reason(decode_command, f + b"\0", KEY, "qbot1") == "bad_length"


def test_reject_bad_magic_and_version():
    f = encode_command(cmd(), KEY)
    assert reason(decode_command, b"XXXX" + f[4:], KEY, "qbot1") == "bad_magic"
    assert reason(decode_command, f[:4] + b"\x02" + f[5:], KEY, "qbot1") == "bad_version"
    rep = encode_reply(Reply("qbot1", 1, NOW, 0, 0, 0, 0, 0), KEY)
    assert reason(decode_command, rep, KEY, "qbot1") == "bad_magic"  # a reply is not a command
    assert reason(decode_reply, f, KEY, "qbot1") == "bad_magic"


def test_reject_bad_tag_under_another_key():
    assert reason(decode_command, encode_command(cmd(), OTHER), KEY, "qbot1") == "bad_tag"
    assert (
        reason(
            decode_reply, encode_reply(Reply("qbot1", 1, NOW, 0, 0, 0, 0, 0), OTHER), KEY, "qbot1"
        )
        == "bad_tag"
    )


def test_reject_wrong_robot():
    assert (
        reason(decode_command, encode_command(cmd(robot="qbot2"), KEY), KEY, "qbot1")
        == "wrong_robot"
    )
    assert (
        reason(decode_reply, encode_reply(Reply("qbot2", 1, NOW, 0, 0, 0, 0, 0), KEY), KEY, "qbot1")
        == "wrong_robot"
    )


@pytest.mark.parametrize("field", range(4))
def test_reject_non_finite_even_when_signed(field):
    vals = [NOW, NOW, 1.0, 1.0]
    vals[field] = [math.nan, math.inf, -math.inf, math.nan][field]
    body = struct.pack("!4sBBH32sQdddd", b"ADPC", 1, 0, 0, b"qbot1".ljust(32, b"\0"), 5, *vals)
    assert reason(decode_command, signed(body), KEY, "qbot1") == "non_finite"


def test_reply_non_finite_even_when_signed():
    body = struct.pack(
        "!4sBBH32sQdddddd",
        b"ADPR",
        1,
        0,
        0,
        b"qbot1".ljust(32, b"\0"),
        5,
        NOW,
        0.0,
        math.nan,
        0.0,
        0.0,
        0.0,
    )
    assert reason(decode_reply, signed(body), KEY, "qbot1") == "non_finite"


def test_encoders_refuse_non_finite_and_bad_input():
    assert reason(encode_command, cmd(w_left=math.nan), KEY) == "non_finite"
    assert reason(encode_reply, Reply("qbot1", 1, NOW, math.inf, 0, 0, 0, 0), KEY) == "non_finite"
    assert reason(encode_command, cmd(robot="x" * 33), KEY) == "wrong_robot"
    with pytest.raises(ValueError, match="uint64"):
        encode_command(cmd(seq=2**64), KEY)
    with pytest.raises(ValueError, match="at least 16"):
        encode_command(cmd(), b"short")


def test_replayed_frame_is_rejected():
    g = ReplayGuard()
    f = encode_command(cmd(seq=100), KEY)
    decode_command(f, KEY, "qbot1", g, NOW)
    assert reason(decode_command, f, KEY, "qbot1", g, NOW) == "replay"
    assert (
        reason(decode_command, encode_command(cmd(seq=99), KEY), KEY, "qbot1", g, NOW) == "replay"
    )
    assert decode_command(encode_command(cmd(seq=101), KEY), KEY, "qbot1", g, NOW).seq == 101


def test_stale_and_future_send_time():
    g = ReplayGuard(window=1.0)
    assert (
        reason(decode_command, encode_command(cmd(seq=1, t=NOW - 1.01), KEY), KEY, "qbot1", g, NOW)
        == "stale_time"
    )
    assert (
        reason(decode_command, encode_command(cmd(seq=2, t=NOW + 1.01), KEY), KEY, "qbot1", g, NOW)
        == "stale_time"
    )
    assert g.last_seq is None  # rejected frames do not move the guard
    decode_command(encode_command(cmd(seq=1, t=NOW - 0.99), KEY), KEY, "qbot1", g, NOW)
    assert g.last_seq == 1


def test_replay_window_is_configurable():
    g = ReplayGuard(window=0.05)
    assert (
        reason(decode_command, encode_command(cmd(t=NOW - 0.06), KEY), KEY, "qbot1", g, NOW)
        == "stale_time"
    )
    with pytest.raises(ValueError):
        ReplayGuard(window=0.0)


def test_tampering_with_any_byte_is_rejected():
    f = encode_command(cmd(), KEY)
    for i in range(len(f)):
        for bit in (0x01, 0x80):
            bad = bytearray(f)
            bad[i] ^= bit
            r = reason(decode_command, bytes(bad), KEY, "qbot1", ReplayGuard(), NOW)
            expected = "bad_magic" if i < 4 else "bad_version" if i == 4 else "bad_tag"
            assert r == expected, (i, bit, r)


def test_tampering_with_any_reply_byte_is_rejected():
    f = encode_reply(Reply("qbot1", 7, NOW, 1, 2, 3, 4, 5), KEY)
    for i in range(5, len(f)):
        bad = bytearray(f)
        bad[i] ^= 0x10
        assert reason(decode_reply, bytes(bad), KEY, "qbot1") == "bad_tag", i


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_raise_link_error(data):
    for fn in (
        lambda: decode_command(data, KEY, "qbot1", ReplayGuard(), NOW),
        lambda: decode_reply(data, KEY, "qbot1"),
    ):
        try:
            fn()
        except LinkError as e:
            assert e.reason in REASONS
        else:  # pragma: no cover - would need a forged HMAC
            pytest.fail("random bytes accepted")


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=COMMAND_SIZE - 5, max_size=COMMAND_SIZE - 5))
def test_random_bodies_behind_a_valid_header_fail_the_tag(rest):
    with pytest.raises(LinkError) as ei:
        decode_command(b"ADPC\x01" + rest, KEY, "qbot1", ReplayGuard(), NOW)
    assert ei.value.reason == "bad_tag"


def test_sequence_counter_increases_across_restarts():
    a = SequenceCounter()
    first = [a.next() for _ in range(1000)]
    assert all(y == x + 1 for x, y in zip(first, first[1:])) and a.last == first[-1]
    b = SequenceCounter()  # a restarted bridge
    assert b.next() > first[-1]
    assert SequenceCounter(start=5).last is None


# key files ----------------------------------------------------------------


def test_load_key_hex_and_raw(tmp_path):
    (tmp_path / "hex.key").write_text(KEY.hex() + "\n")
    assert load_key(tmp_path / "hex.key") == KEY
    (tmp_path / "spaced.key").write_text(" ".join(f"{b:02x}" for b in KEY))
    assert load_key(tmp_path / "spaced.key") == KEY
    raw = bytes([0xFF, 0x00, 0x10]) * 8
    (tmp_path / "raw.key").write_bytes(raw)
    assert load_key(tmp_path / "raw.key") == raw


@pytest.mark.parametrize(
    "content,msg",
    [
        (b"00" * 15, "15 bytes, need at least 16"),
        (b"abc" * 11, "odd number of hex digits"),
        (b"\xff" * 15, "15 bytes"),
        (b"", "0 bytes"),
    ],
)
def test_load_key_refuses_short_or_odd(tmp_path, content, msg):
    p = tmp_path / "bad.key"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=msg) as ei:
        load_key(p)
    if content:
        assert content.decode("latin-1") not in str(ei.value)


def test_load_key_missing(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_key(tmp_path / "nope.key")


def test_resolve_key_default_path_and_key_file(tmp_path):
    robot = RobotConfig(id="qbot1")
    with pytest.raises(ConfigError, match=r"robot qbot1: .*keys/qbot1.key.*key_file"):
        resolve_key(robot, tmp_path)
    (tmp_path / "keys").mkdir()
    (tmp_path / "keys" / "qbot1.key").write_text(KEY.hex())
    assert resolve_key(robot, tmp_path) == KEY
    other = tmp_path / "elsewhere.key"
    other.write_bytes(OTHER)
    robot = RobotConfig(id="qbot1", link=UdpLinkConfig(key_file=str(other)))
    assert resolve_key(robot, tmp_path) == OTHER


def test_key_never_in_error_text(tmp_path):
    secret = "deadbeef" * 3  # 12 bytes: too short
    p = tmp_path / "k.key"
    p.write_text(secret)
    with pytest.raises(ConfigError) as ei:
        resolve_key(RobotConfig(id="qbot1", link=UdpLinkConfig(key_file=str(p))), tmp_path)
    assert secret not in str(ei.value)
