"""ROS 2 messages on Zenoh: Twist and Odometry in CDR, and the keys ROS 2 bridges put them on.

Pure: no sessions.  Serialisation is the ``rosbags`` package's
(``rosbags.typesys``: ``get_typestore(Stores.ROS2_HUMBLE)``,
``serialize_cdr``/``deserialize_cdr``), which writes the 4-byte CDR
encapsulation header (``00 01 00 00``: CDR, little-endian) that a DDS
writer puts first and that zenoh-bridge-ros2dds and rmw_zenoh pass through
unchanged.  ``geometry_msgs/msg/Twist`` is then 52 bytes: the header and six
float64 (linear x y z, angular x y z), no padding.

Keys, for a ROS 2 topic ``<namespace>/<topic>``:

* ``bridge`` (zenoh-bridge-ros2dds): the topic's name without its leading
  ``/``, under the bridge's own namespace if one is configured:
  ``cmd_vel``, ``bot1/cmd_vel`` [zenoh-plugin-ros2dds ``ros2_utils.rs``
  ``ros2_name_to_key_expr``].  Plain payload, no attachment.
* ``rmw_zenoh`` (ROS 2 nodes running ``rmw_zenoh_cpp``):
  ``<domain_id>/<fully qualified name>/<DDS type name>/<type hash>``, e.g.
  ``0/bot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45...`` [ros2/rmw_zenoh
  ``docs/design.md``, "Topic and Service name mapping"].  Every sample needs
  the attachment of :func:`rmw_attachment` (rmw_zenoh drops samples without
  one: "Unable to obtain attachment").  The hashes here are the REP-2011
  hashes of Jazzy and later (as ``ros2 topic info -v`` prints them); Humble's
  rmw_zenoh uses ``TypeHashNotSupported`` instead.
"""

from __future__ import annotations

import functools
import math
import struct
from typing import NamedTuple

__all__ = [
    "CDR_LE",
    "TWIST",
    "ODOMETRY",
    "POSE_STAMPED",
    "TWIST_SIZE",
    "DOMAIN_ID",
    "ODOM_TOPIC",
    "CdrError",
    "Odometry",
    "encode_twist",
    "decode_twist",
    "encode_odometry",
    "decode_odometry",
    "ros_name",
    "topic_key",
    "type_hash_chunk",
    "LinkKeys",
    "link_keys",
    "rmw_attachment",
    "decode_rmw_attachment",
    "GRAPH_PREFIX",
    "NODE",
    "PUBLISHER",
    "SUBSCRIPTION",
    "QOS_DEFAULT",
    "QOS_BEST_EFFORT",
    "mangle",
    "node_name",
    "node_token",
    "entity_token",
]

CDR_LE = b"\x00\x01\x00\x00"
"""Encapsulation header of plain CDR, little-endian (options 0)."""
TWIST_SIZE = 52
"""Serialised size of a Twist: the 4-byte header and six float64."""
DOMAIN_ID = 0
"""ROS_DOMAIN_ID used in rmw_zenoh keys (its default)."""
ODOM_TOPIC = "odom"
"""The odometry topic read next to the command topic (the ROS base drivers' convention)."""


class _Type(NamedTuple):
    name: str  # ROS 2 type name
    dds: str  # DDS type name, as in rmw_zenoh keys
    rihs: str  # REP-2011 type hash (Jazzy and later)


TWIST = _Type(
    "geometry_msgs/msg/Twist",
    "geometry_msgs::msg::dds_::Twist_",
    "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
)
ODOMETRY = _Type(
    "nav_msgs/msg/Odometry",
    "nav_msgs::msg::dds_::Odometry_",
    "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
)
POSE_STAMPED = _Type(
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs::msg::dds_::PoseStamped_",
    "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
)
"""What a motion-capture driver (vrpn_mocap) publishes; read by the ``ros2`` mocap source."""

_ATTACHMENT = struct.Struct("<qqB16s")


class CdrError(ValueError):
    """A sample that is not the message it should be; ``reason`` names why, for counters.

    Reasons: ``truncated`` (shorter than the message), ``bad_length``
    (longer than a fixed-size message), ``bad_header`` (not a plain CDR
    encapsulation), ``non_finite`` (NaN or infinity in a field).
    """

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@functools.cache
def _store():
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise ImportError("the ros2 link needs the rosbags package: pip install rosbags") from None
    return get_typestore(Stores.ROS2_HUMBLE)


def _check_header(data: bytes, what: str) -> None:
    if len(data) < 4:
        raise CdrError("truncated", f"{what}: {len(data)} bytes, shorter than the CDR header")
    if data[0] != 0 or data[1] not in (0, 1):
        raise CdrError(
            "bad_header",
            f"{what}: encapsulation {data[:2].hex()}, expected 0000 or 0001 (plain CDR)",
        )


def encode_twist(v: float, w: float) -> bytes:
    """A ``geometry_msgs/msg/Twist`` with ``linear.x = v`` (m/s), ``angular.z = w`` (rad/s), in
    CDR."""
    ts = _store()
    vec = ts.types["geometry_msgs/msg/Vector3"]
    msg = ts.types[TWIST.name](
        linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(w))
    )
    return bytes(ts.serialize_cdr(msg, TWIST.name))


def decode_twist(data: bytes) -> tuple[float, float]:
    """``(linear.x, angular.z)`` of a Twist sample; raises :class:`CdrError`."""
    _check_header(data, "Twist")
    if len(data) < TWIST_SIZE:
        raise CdrError("truncated", f"Twist: {len(data)} bytes, expected {TWIST_SIZE}")
    if len(data) > TWIST_SIZE:
        raise CdrError("bad_length", f"Twist: {len(data)} bytes, expected {TWIST_SIZE}")
    msg = _store().deserialize_cdr(bytes(data), TWIST.name)
    vals = (msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z)
    if not all(math.isfinite(a) for a in vals):
        raise CdrError("non_finite", f"Twist holds {vals}")
    return msg.linear.x, msg.angular.z


class Odometry(NamedTuple):
    """What the bridge reads of a ``nav_msgs/msg/Odometry``.

    ``stamp``: header stamp, s; ``x``, ``y`` (m), ``theta`` (rad, yaw of the
    orientation quaternion) in the odometry frame; ``v`` (m/s), ``w`` (rad/s):
    ``twist.linear.x``, ``twist.angular.z``.
    """

    stamp: float
    x: float
    y: float
    theta: float
    v: float
    w: float


def encode_odometry(
    stamp: float,
    x: float,
    y: float,
    theta: float,
    v: float,
    w: float,
    frame_id: str = "odom",
    child_frame_id: str = "base_footprint",
) -> bytes:
    """A ``nav_msgs/msg/Odometry`` (pose from x m, y m, yaw theta rad; twist v m/s, w rad/s) in
    CDR."""
    ts = _store()
    T = ts.types
    import numpy as np

    sec = math.floor(stamp)
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int((stamp - sec) * 1e9)),
        frame_id=frame_id,
    )
    q = T["geometry_msgs/msg/Quaternion"](
        x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0)
    )
    pose = T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0), orientation=q
    )
    vec = T["geometry_msgs/msg/Vector3"]
    twist = T["geometry_msgs/msg/Twist"](
        linear=vec(x=float(v), y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=float(w))
    )
    cov = np.zeros(36, dtype=np.float64)
    msg = T[ODOMETRY.name](
        header=header,
        child_frame_id=child_frame_id,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov.copy()),
    )
    return bytes(ts.serialize_cdr(msg, ODOMETRY.name))


def decode_odometry(data: bytes) -> Odometry:
    """The pose and velocity of an Odometry sample; raises :class:`CdrError` (``truncated`` when cut
    short)."""
    _check_header(data, "Odometry")
    try:
        msg = _store().deserialize_cdr(bytes(data), ODOMETRY.name)
    except (
        Exception
    ) as e:  # rosbags raises SerdeError (and struct/index errors inside it) on short input
        raise CdrError(
            "truncated",
            f"Odometry of {len(data)} bytes does not deserialise: {str(e).splitlines()[0][:120]}",
        ) from None
    p, q, t = msg.pose.pose.position, msg.pose.pose.orientation, msg.twist.twist
    vals = (p.x, p.y, q.x, q.y, q.z, q.w, t.linear.x, t.angular.z)
    if not all(math.isfinite(a) for a in vals):
        raise CdrError("non_finite", f"Odometry holds {vals}")
    yaw = math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))
    stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    return Odometry(stamp, p.x, p.y, yaw, t.linear.x, t.angular.z)


def ros_name(namespace: str, topic: str) -> str:
    """The fully qualified topic name without its leading ``/``: ``("/bot1", "cmd_vel")`` ->
    ``bot1/cmd_vel``."""
    parts = [p for p in (namespace.strip("/"), topic.strip("/")) if p]
    return "/".join(parts)


def topic_key(
    namespace: str,
    topic: str,
    style: str,
    msg_type: _Type = TWIST,
    domain: int = DOMAIN_ID,
    type_hash: str | None = None,
) -> str:
    """The Zenoh key of a ROS 2 topic.

    Parameters
    ----------
    namespace, topic : str
        ROS 2 namespace (may be empty) and topic name.
    style : str
        ``bridge`` (zenoh-bridge-ros2dds) or ``rmw_zenoh``.
    msg_type
        :data:`TWIST` or :data:`ODOMETRY` (``rmw_zenoh`` only).
    domain : int
        ROS_DOMAIN_ID (``rmw_zenoh`` only).
    type_hash : str, optional
        Replaces the type's hash chunk, e.g. ``*`` for a subscriber that
        accepts any version of the type (``rmw_zenoh`` only).
    """
    name = ros_name(namespace, topic)
    if style == "bridge":
        return name
    if style == "rmw_zenoh":
        return f"{domain}/{name}/{msg_type.dds}/{type_hash or msg_type.rihs}"
    raise ValueError(f"unknown key style {style!r}")


def type_hash_chunk(msg_type: _Type, setting: str) -> str:
    """The type-hash chunk of an rmw_zenoh key for ``robots.link.type_hash``.

    ``rihs01``: the type's REP-2011 hash (Jazzy and later); ``unsupported``:
    ``TypeHashNotSupported`` (Humble's rmw_zenoh).
    """
    if setting == "rihs01":
        return msg_type.rihs
    if setting == "unsupported":
        return "TypeHashNotSupported"
    raise ValueError(f"unknown type_hash setting {setting!r} (rihs01 or unsupported)")


class LinkKeys(NamedTuple):
    """The Zenoh keys of one robot's ``ros2`` link.

    ``cmd``: the Twist key (the host publishes, the base subscribes);
    ``odom``: the Odometry key the base publishes on; ``odom_any``: the
    Odometry key the host subscribes to (any type hash with ``rmw_zenoh``,
    so a base of another ROS 2 release is still heard).
    """

    cmd: str
    odom: str
    odom_any: str


def link_keys(link) -> LinkKeys:
    """The keys of a ``ros2`` link from its config (``robots.link``).

    Reads ``namespace``, ``topic``, ``odom_topic``, ``key_style``,
    ``domain_id`` and ``type_hash``; the bridge's link, the simulated base
    and ``robot-bridge check`` all take their keys from here.
    """

    def key(topic: str, msg_type: _Type, hash_: str) -> str:
        return topic_key(
            link.namespace, topic, link.key_style, msg_type, domain=link.domain_id, type_hash=hash_
        )

    return LinkKeys(
        cmd=key(link.topic, TWIST, type_hash_chunk(TWIST, link.type_hash)),
        odom=key(link.odom_topic, ODOMETRY, type_hash_chunk(ODOMETRY, link.type_hash)),
        odom_any=key(link.odom_topic, ODOMETRY, "*"),
    )


def rmw_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh expects on every sample (33 bytes) [rmw_zenoh ``docs/design.md``,
    "Publishers"].

    8 bytes sequence number (int64 LE), 8 bytes source timestamp (ns since
    the Unix epoch, int64 LE), 1 byte GID length (16), 16 bytes publisher GID.
    """
    if len(gid) != 16:
        raise ValueError("the publisher GID is 16 bytes")
    return _ATTACHMENT.pack(seq, stamp_ns, 16, gid)


def decode_rmw_attachment(data: bytes) -> tuple[int, int, bytes]:
    """``(seq, stamp_ns, gid)`` of an rmw_zenoh attachment; raises :class:`CdrError` when
    malformed."""
    if len(data) != _ATTACHMENT.size:
        raise CdrError(
            "bad_length", f"rmw attachment of {len(data)} bytes, expected {_ATTACHMENT.size}"
        )
    seq, stamp, n, gid = _ATTACHMENT.unpack(data)
    if n != 16:
        raise CdrError("bad_header", f"rmw attachment GID length {n}, expected 16")
    return seq, stamp, gid


# rmw_zenoh's graph: liveliness tokens ------------------------------------------------------------
#
# rmw_zenoh learns the ROS graph (``ros2 topic info``, matched-publisher events, QoS adaptation)
# from liveliness tokens, one per node and one per publisher or subscription [ros2/rmw_zenoh
# ``docs/design.md``, "Graph Cache"; ``rmw_zenoh_cpp/src/detail/liveliness_utils.cpp``]:
#
#   @ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node name>
#       [/<topic>/<type name>/<type hash>/<qos>]          (the four last for MP and MS only)
#
# ``/`` inside enclave, namespace and topic is written ``%`` (so ``/`` is ``%``); the QoS chunk is
# ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,
# <lease s>,<ns>``, each policy left empty when it is ROS 2's default and the depth always written.

GRAPH_PREFIX = "@ros2_lv"
"""First chunk of every rmw_zenoh graph token."""
NODE, PUBLISHER, SUBSCRIPTION = "NN", "MP", "MS"
"""Entity kinds of rmw_zenoh graph tokens."""
QOS_DEFAULT = "::,10:,:,:,,"
"""ROS 2's default QoS (reliable, volatile, keep last 10) as a token's QoS chunk."""
QOS_BEST_EFFORT = "2::,10:,:,:,,"
"""The default QoS with best-effort reliability (``RMW_QOS_POLICY_RELIABILITY_BEST_EFFORT`` = 2)."""


def mangle(name: str) -> str:
    """A ROS name as one key chunk: every ``/`` becomes ``%`` (``/bot1/odom`` -> ``%bot1%odom``)."""
    return name.replace("/", "%")


def node_name(prefix: str, robot_id: str) -> str:
    """A valid ROS 2 node name for one robot: ``prefix_<id>`` with ``-`` written ``_``."""
    return f"{prefix}_{robot_id}".replace("-", "_")


def node_token(
    domain: int, zid: str, node_id: int, namespace: str, name: str, enclave: str = "/"
) -> str:
    """The liveliness key announcing a node.

    ``@ros2_lv/<domain>/<zid>/<id>/<id>/NN/<enclave>/<namespace>/<name>``.

    ``namespace`` may be given with or without its leading ``/`` (empty: ``/``).
    """
    return _token(domain, zid, node_id, node_id, NODE, enclave, namespace, name)


def _token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    enclave: str,
    namespace: str,
    name: str,
) -> str:
    ns, enc = mangle("/" + namespace.strip("/")), mangle(enclave)
    return f"{GRAPH_PREFIX}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/{enc}/{ns}/{name}"


def entity_token(
    domain: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: str,
    namespace: str,
    name: str,
    topic: str,
    msg_type: _Type,
    type_hash: str,
    qos: str = QOS_DEFAULT,
    enclave: str = "/",
) -> str:
    """The liveliness key announcing a publisher (``MP``) or subscription (``MS``) of node ``name``.

    ``topic`` is relative to the node's ``namespace`` (or absolute with a
    leading ``/``); ``type_hash`` is the key's hash chunk
    (:func:`type_hash_chunk`); ``qos`` the QoS chunk.
    """
    if kind not in (PUBLISHER, SUBSCRIPTION):
        raise ValueError(f"entity kind {kind!r} is neither {PUBLISHER} nor {SUBSCRIPTION}")
    fqn = "/" + (topic.strip("/") if topic.startswith("/") else ros_name(namespace, topic))
    node = _token(domain, zid, node_id, entity_id, kind, enclave, namespace, name)
    return f"{node}/{mangle(fqn)}/{msg_type.dds}/{type_hash}/{qos}"
