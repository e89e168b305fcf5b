"""geometry_msgs/msg/PoseStamped in CDR, checked against bytes computed by hand; and the topic
keys."""

from __future__ import annotations

import math
import struct

import pytest

from adp_service.config import ConfigError, RobotConfig
from adp_service.mocap.frames import Rejected, floor_pose
from adp_service.mocap.ros2_pose import cdr_length, decode_pose_stamped, encode_pose_stamped
from adp_service.mocap.ros2_source import topic_keys

pytest.importorskip("rosbags")

Q = (0.0, 0.0, math.sin(0.3), math.cos(0.3))  # 0.6 rad about +z


def by_hand(sec=1_700_000_000, nanosec=250_000_000, frame_id=b"world", le=True) -> bytes:
    """A CDR PoseStamped: encapsulation header, then the body aligned from its own start."""
    e = "<" if le else ">"
    head = (b"\x00\x01" if le else b"\x00\x00") + b"\x00\x00"
    body = struct.pack(e + "iI", sec, nanosec)  # header.stamp        offsets 0-7
    body += (
        struct.pack(e + "I", len(frame_id) + 1) + frame_id + b"\0"
    )  # header.frame_id     offset 8
    body += bytes(-len(body) % 8)  # align the float64s to 8
    body += struct.pack(e + "7d", 1.0, 2.0, 0.1, *Q)  # pose.position, pose.orientation
    return head + body


def test_hand_computed_bytes():
    b = by_hand()
    assert len(b) == 84 and b[:4] == b"\x00\x01\x00\x00"
    # sec 1700000000, nanosec 250000000, length 6, "world\0", 6 bytes of padding to offset 24 of the
    # body
    assert b[4:28].hex() == "00f1536580b2e60e06000000776f726c6400000000000000"
    assert struct.unpack_from("<7d", b, 28) == (1.0, 2.0, 0.1, *Q)
    assert cdr_length(b) == 84


@pytest.mark.parametrize("le", [True, False])
def test_decode(le):
    p = decode_pose_stamped(by_hand(le=le))
    assert (p.sec, p.nanosec, p.frame_id) == (1_700_000_000, 250_000_000, "world")
    assert p.stamp == pytest.approx(1_700_000_000.25, abs=1e-6)
    assert p.position == (1.0, 2.0, 0.1) and p.orientation == pytest.approx(Q)
    fp = floor_pose(p.position, p.orientation, "z")
    assert (fp.x, fp.y, fp.theta) == pytest.approx((1.0, 2.0, 0.6))


def test_encode_gives_the_same_bytes():
    assert encode_pose_stamped(1_700_000_000.25, (1.0, 2.0, 0.1), Q) == by_hand()
    assert encode_pose_stamped(
        1_700_000_000.25, (1.0, 2.0, 0.1), Q, little_endian=False
    ) == by_hand(le=False)
    for fid in (b"", b"map", b"a_longer_frame_name"):
        assert encode_pose_stamped(1_700_000_000.25, (1.0, 2.0, 0.1), Q, fid.decode()) == by_hand(
            frame_id=fid
        )


def test_every_truncation_is_refused_as_truncated():
    b = by_hand()
    for n in range(len(b)):
        with pytest.raises(Rejected) as e:
            decode_pose_stamped(b[:n])
        assert e.value.reason == "truncated", (n, e.value)


def test_alignment_padding_after_the_sample_is_accepted():
    assert decode_pose_stamped(by_hand() + bytes(3)).frame_id == "world"


@pytest.mark.parametrize(
    "data, reason",
    [
        (b"\x00\x07\x00\x00" + by_hand()[4:], "encoding"),  # XCDR2, not plain CDR
        (
            by_hand()[:4] + struct.pack("<iI", 5, 7) + struct.pack("<I", 0xFFFFFFF0) + bytes(80),
            "truncated",
        ),
        (by_hand(frame_id=b"w\xffrld"), "malformed"),  # not UTF-8
        (by_hand().replace(b"world\0", b"worldX"), "malformed"),  # no NUL terminator
        (by_hand(nanosec=1_000_000_000), "stamp"),
        (by_hand(sec=-5), "stamp"),
    ],
)
def test_refused(data, reason):
    with pytest.raises(Rejected) as e:
        decode_pose_stamped(data)
    assert e.value.reason == reason


def test_topic_keys():
    rs = [RobotConfig(id="qbot1"), RobotConfig(id="qbot2", mocap_body="Robot_2")]
    assert topic_keys("vrpn_client_node/{body}/pose", rs) == {
        "qbot1": "vrpn_client_node/qbot1/pose",
        "qbot2": "vrpn_client_node/Robot_2/pose",
    }
    assert topic_keys("/mocap/{body}/pose/", rs[:1]) == {
        "qbot1": "mocap/qbot1/pose"
    }  # ROS topic slashes dropped
    with pytest.raises(ConfigError, match="share the mocap key"):
        topic_keys("mocap/pose", rs)
    for bad in ("mocap//{body}", "mocap/*/pose", "{body}/{other}"):
        with pytest.raises(ConfigError, match="not a plain Zenoh key"):
            topic_keys(bad, rs[:1])
