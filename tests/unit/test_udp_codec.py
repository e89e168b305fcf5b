"""The codec's fast paths give the bytes and verdicts of the plain ones: a tag from the key's
precomputed HMAC state is ``hmac.new(key, body, sha256)``'s under every key (bytes or
bytearray, many keys in turn), and the finite check still names the first bad field."""

from __future__ import annotations

import hashlib
import hmac
import math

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
