"""ROS 2 messages and keys of the ros2 link: CDR bytes against a hand-computed Twist, rejects, key
forms."""

from __future__ import annotations

import math
import struct

import pytest

from robot_bridge.links.ros2 import codec as ros2

# geometry_msgs/msg/Twist{linear: {x: 0.5}, angular: {z: -1.0}} by hand: the encapsulation header
# 00 01 00 00 (CDR, little-endian), then six float64 little-endian with no padding (the first double
# sits at offset 0 after the header): 0.5 = 0x3FE0000000000000, -1.0 = 0xBFF0000000000000.
TWIST_HALF_LEFT = bytes.fromhex(
    "00010000"
    "000000000000E03F"
    "0000000000000000"
    "0000000000000000"  # linear x y z
    "0000000000000000"
    "0000000000000000"
    "000000000000F0BF"  # angular x y z
)


def test_twist_cdr_matches_the_hand_computed_bytes():
    assert len(TWIST_HALF_LEFT) == ros2.TWIST_SIZE == 52
    assert ros2.encode_twist(0.5, -1.0) == TWIST_HALF_LEFT
    assert ros2.decode_twist(TWIST_HALF_LEFT) == (0.5, -1.0)


@pytest.mark.parametrize(
    "data,reason",
    [
        (TWIST_HALF_LEFT[:51], "truncated"),
        (TWIST_HALF_LEFT[:2], "truncated"),
        (TWIST_HALF_LEFT + b"\0\0\0\0", "bad_length"),
        (b"\x00\x06\x00\x00" + TWIST_HALF_LEFT[4:], "bad_header"),  # not plain CDR
        (TWIST_HALF_LEFT[:4] + struct.pack("<6d", math.nan, 0, 0, 0, 0, 0), "non_finite"),
    ],
)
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
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    )
    assert ros2.topic_key("", "odom", "rmw_zenoh", ros2.ODOMETRY, domain=3, type_hash="*") == (
        "3/odom/nav_msgs::msg::dds_::Odometry_/*"
    )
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
    k = ros2.link_keys(
        _Link(key_style="rmw_zenoh", domain_id=2, type_hash="unsupported", odom_topic="wheel/odom")
    )
    assert k.cmd == "2/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    assert k.odom == "2/bot1/wheel/odom/nav_msgs::msg::dds_::Odometry_/TypeHashNotSupported"
    assert k.odom_any == "2/bot1/wheel/odom/nav_msgs::msg::dds_::Odometry_/*"
    k = ros2.link_keys(_Link(key_style="rmw_zenoh", domain_id=7))
    assert k.cmd == (
        "7/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/"
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    )
    assert k.odom == (
        "7/bot1/odom/nav_msgs::msg::dds_::Odometry_/"
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    )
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


# rmw_zenoh graph tokens, written by hand from ros2/rmw_zenoh docs/design.md ("Graph Cache"):
# @ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node name>
#     [/<topic>/<type name>/<type hash>/<qos>], '/' in names written '%', the QoS chunk
# <reliability>:<durability>:<history>,<depth>:<deadline>:<lifespan>:<liveliness>, defaults empty
ZID = "aac3178e146ba6f1fc6e6a4085e77f21"


def test_node_token_follows_rmw_zenohs_design_doc():
    assert ros2.node_token(0, ZID, 0, "", "talker") == f"@ros2_lv/0/{ZID}/0/0/NN/%/%/talker"
    assert ros2.node_token(2, ZID, 5, "/bot1", "adp_bridge_qbot1") == (
        f"@ros2_lv/2/{ZID}/5/5/NN/%/%bot1/adp_bridge_qbot1"
    )
    assert ros2.node_token(0, ZID, 1, "lab/bot1/", "n") == f"@ros2_lv/0/{ZID}/1/1/NN/%/%lab%bot1/n"


def test_publisher_and_subscription_tokens_follow_rmw_zenohs_design_doc():
    twist = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    assert ros2.entity_token(
        0, ZID, 0, 10, "MP", "/bot1", "adp_bridge_qbot1", "cmd_vel", ros2.TWIST, twist
    ) == (
        f"@ros2_lv/0/{ZID}/0/10/MP/%/%bot1/adp_bridge_qbot1/%bot1%cmd_vel/"
        f"geometry_msgs::msg::dds_::Twist_/{twist}/::,10:,:,:,,"
    )
    assert ros2.entity_token(
        2,
        ZID,
        3,
        4,
        "MS",
        "",
        "adp_bridge_r2",
        "odom",
        ros2.ODOMETRY,
        "TypeHashNotSupported",
        ros2.QOS_BEST_EFFORT,
    ) == (
        f"@ros2_lv/2/{ZID}/3/4/MS/%/%/adp_bridge_r2/%odom/nav_msgs::msg::dds_::Odometry_/"
        "TypeHashNotSupported/2::,10:,:,:,,"
    )
    # an absolute topic ignores the node's namespace, as ROS resolves names
    assert "/%tf/" in ros2.entity_token(0, ZID, 0, 1, "MS", "/bot1", "n", "/tf", ros2.TWIST, "h")
    with pytest.raises(ValueError, match="entity kind"):
        ros2.entity_token(0, ZID, 0, 1, "NN", "", "n", "odom", ros2.ODOMETRY, "h")
    assert ros2.node_name("adp_bridge", "bot-1") == "adp_bridge_bot_1"  # no '-' in ROS names


def _rihs01(name: str, types: dict) -> str:
    """REP-2011's RIHS01: SHA-256 of the type description (itself, its references sorted by name)
    as compact JSON with ', ' and ': ' separators and no default values
    (rosidl_generator_type_description ``calculate_type_hash``)."""
    import hashlib
    import json

    def refs(n, out):
        for f in types[n]:
            if f["type"]["nested_type_name"] and f["type"]["nested_type_name"] not in out:
                out.add(f["type"]["nested_type_name"])
                refs(f["type"]["nested_type_name"], out)
        return out

    d = {
        "type_description": {"type_name": name, "fields": types[name]},
        "referenced_type_descriptions": [
            {"type_name": r, "fields": types[r]} for r in sorted(refs(name, set()))
        ],
    }
    text = json.dumps(d, ensure_ascii=True, allow_nan=False, separators=(", ", ": "))
    return "RIHS01_" + hashlib.sha256(text.encode()).hexdigest()


def test_type_hashes_are_rep_2011s_of_the_message_definitions():
    # FieldType ids: NESTED_TYPE 1, INT32 6, UINT32 7, FLOAT64 11, STRING 17, a fixed array + 48
    def f(name, tid, nested="", cap=0):
        return {
            "name": name,
            "type": {
                "type_id": tid,
                "capacity": cap,
                "string_capacity": 0,
                "nested_type_name": nested,
            },
        }

    xyz = [f("x", 11), f("y", 11), f("z", 11)]
    types = {
        "builtin_interfaces/msg/Time": [f("sec", 6), f("nanosec", 7)],
        "std_msgs/msg/Header": [f("stamp", 1, "builtin_interfaces/msg/Time"), f("frame_id", 17)],
        "geometry_msgs/msg/Vector3": xyz,
        "geometry_msgs/msg/Point": xyz,
        "geometry_msgs/msg/Quaternion": xyz + [f("w", 11)],
        "geometry_msgs/msg/Pose": [
            f("position", 1, "geometry_msgs/msg/Point"),
            f("orientation", 1, "geometry_msgs/msg/Quaternion"),
        ],
        "geometry_msgs/msg/PoseStamped": [
            f("header", 1, "std_msgs/msg/Header"),
            f("pose", 1, "geometry_msgs/msg/Pose"),
        ],
        "geometry_msgs/msg/Twist": [
            f("linear", 1, "geometry_msgs/msg/Vector3"),
            f("angular", 1, "geometry_msgs/msg/Vector3"),
        ],
        "geometry_msgs/msg/PoseWithCovariance": [
            f("pose", 1, "geometry_msgs/msg/Pose"),
            f("covariance", 11 + 48, cap=36),
        ],
        "geometry_msgs/msg/TwistWithCovariance": [
            f("twist", 1, "geometry_msgs/msg/Twist"),
            f("covariance", 11 + 48, cap=36),
        ],
        "nav_msgs/msg/Odometry": [
            f("header", 1, "std_msgs/msg/Header"),
            f("child_frame_id", 17),
            f("pose", 1, "geometry_msgs/msg/PoseWithCovariance"),
            f("twist", 1, "geometry_msgs/msg/TwistWithCovariance"),
        ],
    }
    for t in (ros2.TWIST, ros2.ODOMETRY, ros2.POSE_STAMPED):
        assert ros2.type_hash_chunk(t, "rihs01") == _rihs01(t.name, types), t.name
    assert ros2.POSE_STAMPED.dds == "geometry_msgs::msg::dds_::PoseStamped_"
