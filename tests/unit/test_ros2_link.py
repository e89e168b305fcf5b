"""ROS 2 messages and keys of the ros2 link: CDR bytes against a hand-computed Twist, rejects, key forms."""

from __future__ import annotations

import math
import struct

import pytest

from robot_bridge import ros2

# geometry_msgs/msg/Twist{linear: {x: 0.5}, angular: {z: -1.0}} by hand: the encapsulation header
# 00 01 00 00 (CDR, little-endian), then six float64 little-endian with no padding (the first double
# sits at offset 0 after the header): 0.5 = 0x3FE0000000000000, -1.0 = 0xBFF0000000000000.
TWIST_HALF_LEFT = bytes.fromhex(
    "00010000"
    "000000000000E03F" "0000000000000000" "0000000000000000"   # linear x y z
    "0000000000000000" "0000000000000000" "000000000000F0BF"   # angular x y z
)


def test_twist_cdr_matches_the_hand_computed_bytes():
    assert len(TWIST_HALF_LEFT) == ros2.TWIST_SIZE == 52
    assert ros2.encode_twist(0.5, -1.0) == TWIST_HALF_LEFT
    assert ros2.decode_twist(TWIST_HALF_LEFT) == (0.5, -1.0)


@pytest.mark.parametrize("data,reason", [
    (TWIST_HALF_LEFT[:51], "truncated"),
    (TWIST_HALF_LEFT[:2], "truncated"),
    (TWIST_HALF_LEFT + b"\0\0\0\0", "bad_length"),
    (b"\x00\x06\x00\x00" + TWIST_HALF_LEFT[4:], "bad_header"),  # not plain CDR
    (TWIST_HALF_LEFT[:4] + struct.pack("<6d", math.nan, 0, 0, 0, 0, 0), "non_finite"),
])
def test_bad_twist_samples_are_refused_with_a_reason(data, reason):
    with pytest.raises(ros2.CdrError) as ei:
        ros2.decode_twist(data)
    assert ei.value.reason == reason


def test_odometry_roundtrip_and_truncated_samples():
    data = ros2.encode_odometry(1_700_000_000.25, 1.5, -2.0, 2.5, 0.3, -0.4, frame_id="odom")
    assert data[:4] == ros2.CDR_LE
    o = ros2.decode_odometry(data)
    assert (o.x, o.y, o.theta, o.v, o.w) == pytest.approx((1.5, -2.0, 2.5, 0.3, -0.4))
    assert o.stamp == pytest.approx(1_700_000_000.25, abs=1e-6)
    for n in (0, 3, 20, len(data) // 2, len(data) - 1):
        with pytest.raises(ros2.CdrError) as ei:
            ros2.decode_odometry(data[:n])
        assert ei.value.reason == "truncated", n


def test_bridge_keys_follow_zenoh_bridge_ros2dds():
    # ros2_name_to_key_expr: the ROS name without its leading '/', under the namespace
    assert ros2.topic_key("", "cmd_vel", "bridge") == "cmd_vel"
    assert ros2.topic_key("/bot1", "cmd_vel", "bridge") == "bot1/cmd_vel"
    assert ros2.topic_key("bot1", "/cmd_vel", "bridge") == "bot1/cmd_vel"
    assert ros2.topic_key("/lab/bot1", "odom", "bridge", ros2.ODOMETRY) == "lab/bot1/odom"


def test_rmw_zenoh_keys_follow_its_design_doc():
    # <domain_id>/<fully_qualified_name>/<type_name>/<type_hash>
    assert ros2.topic_key("/robot1", "cmd_vel", "rmw_zenoh") == (
        "0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a")
    assert ros2.topic_key("", "odom", "rmw_zenoh", ros2.ODOMETRY, domain=3, type_hash="*") == (
        "3/odom/nav_msgs::msg::dds_::Odometry_/*")
    with pytest.raises(ValueError):
        ros2.topic_key("", "cmd_vel", "dds")


class _Link:
    """The ros2 fields of ``robots.link``, as the config holds them."""

    def __init__(self, **kw):
        self.namespace, self.topic, self.odom_topic = "/bot1", "cmd_vel", "odom"
        self.key_style, self.domain_id, self.type_hash = "bridge", 0, "rihs01"
        self.__dict__.update(kw)


def test_link_keys_honour_domain_type_hash_and_odom_topic():
    # written from rmw_zenoh's design.md: <domain_id>/<fully_qualified_name>/<type_name>/<type_hash>
    k = ros2.link_keys(_Link(key_style="rmw_zenoh", domain_id=2, type_hash="unsupported",
                             odom_topic="wheel/odom"))
    assert k.cmd == "2/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    assert k.odom == "2/bot1/wheel/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    assert k.odom_any == "2/bot1/wheel/odom/nav_msgs::msg::dds_::Odometry_/*"
    k = ros2.link_keys(_Link(key_style="rmw_zenoh", domain_id=7))
    assert k.cmd == ("7/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
                     "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a")
    assert k.odom == ("7/bot1/odom/nav_msgs::msg::dds_::Odometry_/"
                      "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0")
    # zenoh-bridge-ros2dds keys carry neither domain nor type: only the topics count
    k = ros2.link_keys(_Link(domain_id=2, type_hash="unsupported", odom_topic="wheel_odom"))
    assert k == ("bot1/cmd_vel", "bot1/wheel_odom", "bot1/wheel_odom")
    with pytest.raises(ValueError, match="type_hash"):
        ros2.link_keys(_Link(key_style="rmw_zenoh", type_hash="rihs02"))


def test_rmw_attachment_layout():
    gid = bytes(range(16))
    att = ros2.rmw_attachment(7, 1_700_000_000_123_456_789, gid)
    assert len(att) == 33  # int64 seq, int64 stamp ns, GID length byte, 16-byte GID
    assert att[:8] == (7).to_bytes(8, "little") and att[16] == 16 and att[17:] == gid
    assert ros2.decode_rmw_attachment(att) == (7, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ros2.CdrError):
        ros2.decode_rmw_attachment(att[:32])
