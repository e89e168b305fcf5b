"""The codec's fast paths give the bytes and verdicts of the plain ones: a tag from the key's
precomputed HMAC state is ``hmac.new(key, body, sha256)``'s under every key (bytes or
bytearray, many keys in turn), and the finite check still names the first bad field."""

from __future__ import annotations

import hashlib
import hmac
import math
import struct

import pytest

from robot_bridge.links.udp import codec
from robot_bridge.links.udp.codec import Command, LinkError, Reply


def test_tags_are_plain_hmac_under_every_key_in_turn():
    keys = [bytes([k]) * 16 + b"x" * k for k in range(40)]
    bodies = [b"", b"a", bytes(range(80)), b"\xff" * 96]
    for _ in range(2):  # the second round from the cached states
        for key in keys:
            for body in bodies:
                assert codec._tag(key, body) == hmac.new(key, body, hashlib.sha256).digest()
                assert codec._tag(bytearray(key), body) == codec._tag(key, body)
    assert len({codec._tag(k, b"same") for k in keys}) == len(keys)


def test_a_frame_signed_under_one_key_fails_under_the_next():
    a, b = b"a" * 32, b"b" * 32
    cmd = Command("bot001", 5, 1.0e9, 1.0e9 - 0.002, 1.5, -0.5)
    assert codec.decode_command(codec.encode_command(cmd, a), a, "bot001") == cmd
    with pytest.raises(LinkError) as e:
        codec.decode_command(codec.encode_command(cmd, a), b, "bot001")
    assert e.value.reason == "bad_tag"
    rep = Reply("bot001", 5, 1.0e9, 0.1, 0.2, 0.3, 4.0, 5.0, watchdog=True)
    assert codec.decode_reply(codec.encode_reply(rep, b), b, "bot001") == rep


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_the_finite_check_names_the_first_bad_field(bad):
    with pytest.raises(LinkError) as e:
        codec._check_finite((1.0, bad, bad), ("x", "y", "z"))
    assert e.value.reason == "non_finite" and e.value.detail == f"y is {bad}"
    codec._check_finite((1.0, -2.0, 1e308), ("x", "y", "z"))  # finite: nothing raised


def _verdict(f, *a):
    try:
        return f(*a)
    except LinkError as e:
        return ("LinkError", e.reason, e.detail)
    except (ValueError, TypeError) as e:
        return (type(e).__name__, str(e))


KEY = b"q" * 24
CMDS = [
    Command("bot001", 7, 1.7e9, 1.7e9 - 0.003, 2.5, -1.25),
    Command("bot001", 8, 1.7e9, 0.0, 0.0, 0.0, stop=True),
    Command("bot001", 2**64 - 1, 1.7e9, 1.7e9, 1.0, 1.0, keepalive=True),
    Command("bot001", 2**64, 1.7e9, 1.7e9, 1.0, 1.0),  # outside uint64
    Command("bot001", -1, 1.7e9, 1.7e9, 1.0, 1.0),
    Command("bot001", 9, 1.7e9, 1.7e9, math.nan, 1.0),
    Command("bot001", 9, math.inf, 1.7e9, 1.0, 1.0),
]


@pytest.mark.parametrize("cmd", CMDS)
def test_the_host_codec_encodes_as_encode_command(cmd):
    hc = codec.HostCodec(KEY, cmd.robot)
    assert _verdict(hc.command, *cmd[1:]) == _verdict(codec.encode_command, cmd, KEY)


def test_the_host_codec_of_a_bad_id_or_key_says_what_the_plain_functions_say():
    bad = codec.HostCodec(KEY, "é" * 3)  # not ASCII: every frame refused as encode_command does
    cmd = Command("é" * 3, 1, 1.7e9, 1.7e9, 1.0, 1.0)
    assert _verdict(bad.command, *cmd[1:]) == _verdict(codec.encode_command, cmd, KEY)
    assert _verdict(bad.command, *cmd[1:])[:2] == ("LinkError", "wrong_robot")
    with pytest.raises(ValueError, match="at least 16 bytes"):
        codec.HostCodec(b"short", "bot001")


def _replies():
    good = codec.encode_reply(
        Reply("bot001", 5, 1.7e9, 0.1, -0.2, 3.0, 4.5, -5.5, True, False), KEY
    )
    other = codec.encode_reply(Reply("bot002", 5, 1.7e9, 0.1, -0.2, 3.0, 4.5, -5.5), KEY)
    body = bytearray(good[: -codec.TAG_SIZE])
    body[56:64] = bytes.fromhex("7ff8000000000000")  # x NaN, signed
    nan = bytes(body) + codec._tag(KEY, bytes(body))
    out = [good, other, nan, good[:-1], good + b"\0", b"", b"ADP", good[:4], bytes(128)]
    out += [good[:k] + bytes([good[k] ^ 0x40]) + good[k + 1 :] for k in range(len(good))]
    out += [bytearray(good), memoryview(good), "not bytes", None]
    out.append(codec.encode_reply(Reply("bot001", 5, 1.7e9, 0, 0, 0, 0, 0), b"z" * 16))
    return out


def test_the_host_codec_decodes_as_decode_reply_whatever_the_bytes():
    hc = codec.HostCodec(KEY, "bot001")
    seen = set()
    for data in _replies():
        got = _verdict(hc.reply, data)
        assert got == _verdict(codec.decode_reply, data, KEY, "bot001"), data
        seen.add(got[1] if isinstance(got, tuple) and got[0] == "LinkError" else "ok")
    assert {"ok", "bad_tag", "wrong_robot", "non_finite", "truncated", "bad_length"} <= seen
    assert {"bad_magic", "bad_version"} <= seen


_NON_FINITE = (math.nan, math.inf, -math.inf)


@pytest.mark.parametrize("bad", _NON_FINITE)
@pytest.mark.parametrize("field", range(4))
def test_the_host_codec_refuses_a_non_finite_field_as_encode_command(field, bad):
    vals = [1.7e9, 1.7e9 - 0.003, 2.5, -1.25]
    vals[field] = bad
    cmd = Command("bot001", 7, *vals)
    hc = codec.HostCodec(KEY, cmd.robot)
    got = _verdict(hc.command, *cmd[1:])
    assert got == _verdict(codec.encode_command, cmd, KEY) and got[:2] == (
        "LinkError",
        "non_finite",
    )


def _signed_non_finite_replies():
    good = codec.encode_reply(Reply("bot001", 5, 1.7e9, 0.1, -0.2, 3.0, 4.5, -5.5), KEY)
    out = []
    for offset in range(48, 96, 8):  # robot_time, x, y, theta, pos_left, pos_right
        for bad in _NON_FINITE:
            body = bytearray(good[: -codec.TAG_SIZE])
            body[offset : offset + 8] = struct.pack("!d", bad)
            out.append(bytes(body) + codec._tag(KEY, bytes(body)))
    return out


def test_the_host_codec_reply_seq_is_decode_replys_seq_whatever_the_bytes():
    hc = codec.HostCodec(KEY, "bot001")
    for data in _replies() + _signed_non_finite_replies():
        want = _verdict(codec.decode_reply, data, KEY, "bot001")
        assert _verdict(hc.reply_seq, data) == (want.seq if isinstance(want, Reply) else want)
    assert hc.reply_seq(_replies()[0]) == 5


@pytest.mark.parametrize(
    "key", [b"a" * 16, KEY, b"b" * 63, b"c" * 64, b"d" * 65, bytes(range(200))]
)
def test_the_host_codec_signs_and_checks_as_the_plain_functions_for_any_key_length(key):
    """Its precomputed key pads and command heads (one per flag value) against encode_command
    and decode_reply: every flag, keys shorter and longer than SHA-256's 64-byte block."""
    hc = codec.HostCodec(key, "bot001")
    for stop in (False, True):
        for keepalive in (False, True):
            cmd = Command("bot001", 2**40 + 3, 1.7e9, 1.7e9 - 0.003, 2.5, -1.25, stop, keepalive)
            assert hc.command(*cmd[1:]) == codec.encode_command(cmd, key)
    for rep in (
        Reply("bot001", 9, 1.7e9, 0.1, -0.2, 3.0, 4.5, -5.5, True, False),
        Reply("bot001", 10, 1.7e9, 0.0, 0.0, 0.0, 0.0, 0.0, False, True),
    ):
        data = codec.encode_reply(rep, key)
        assert hc.reply_seq(data) == rep.seq and hc.reply(data) == codec.decode_reply(
            data, key, "bot001"
        )
    other = codec.encode_reply(Reply("bot001", 9, 1.7e9, 0, 0, 0, 0, 0), key[:-1] + b"\0")
    assert _verdict(hc.reply_seq, other) == (
        "LinkError",
        "bad_tag",
        _verdict(codec.decode_reply, other, key, "bot001")[2],
    )


def test_the_sequence_counter_hands_each_number_out_once_across_threads():
    import threading

    seq = codec.SequenceCounter(start=1000)
    assert seq.last is None
    got: list[list[int]] = [[] for _ in range(4)]

    def take(out):
        for _ in range(5000):
            out.append(seq.next())

    threads = [threading.Thread(target=take, args=(out,)) for out in got]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    every = sorted(n for out in got for n in out)
    assert every == list(range(1000, 21000)) and seq.last == 20999
    assert all(out == sorted(out) for out in got)  # increasing within each sender
