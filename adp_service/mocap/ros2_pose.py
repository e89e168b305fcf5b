"""geometry_msgs/msg/PoseStamped in CDR, as zenoh-bridge-ros2dds carries a ROS 2 topic on Zenoh.

The bridge puts each DDS sample on the Zenoh key named after the topic
without its leading slash (``/vrpn_client_node/qbot1/pose`` becomes
``vrpn_client_node/qbot1/pose``); the payload is the serialized sample as
DDS has it: a 4-byte encapsulation header (``00 01 00 00`` for
little-endian CDR, ``00 00 00 00`` big-endian; bytes 2-3 are options) and
the CDR body, aligned from the end of the header:

=======  ==========================  ========================
offset   field                       type
=======  ==========================  ========================
0        header.stamp.sec            int32
4        header.stamp.nanosec        uint32
8        header.frame_id             uint32 length (with NUL), bytes, NUL
...      pad to a multiple of 8
p        pose.position.x, y, z       float64 ×3
p+24     pose.orientation.x y z w    float64 ×4
=======  ==========================  ========================

The (de)serialisation is the ``rosbags`` package's (typestore
``Stores.ROS2_HUMBLE``), imported when first needed.  Before handing the
bytes to it, :func:`decode_pose_stamped` checks the header and the length
the frame_id implies, so a cut sample is refused as ``truncated`` with the
sizes rather than with a deserializer message; anything else rosbags
refuses is ``malformed``; a stamp with ``nanosec >= 10⁹`` or a negative
``sec`` is ``stamp``.  ``header.stamp`` (``sec + nanosec·10⁻⁹``) becomes
the capture time.  That assumes the publisher stamps the capture, and that
its clock is synchronised with this host (chrony or PTP): the ROS 2
``vrpn_mocap`` driver stamps with its own receive time unless its
``use_vrpn_timestamps`` parameter is true, in which case it passes on the
VRPN server's time.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from .frames import Rejected

__all__ = [
    "POSE_STAMPED",
    "PoseStamped",
    "decode_pose_stamped",
    "encode_pose_stamped",
    "RosbagsMissing",
    "cdr_length",
    "require_rosbags",
]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"

_store = None


class RosbagsMissing(RuntimeError):
    """The ``rosbags`` package is not installed."""


def _typestore():
    global _store
    if _store is None:
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise RosbagsMissing(
                "the ros2 mocap source needs the rosbags package: pip install rosbags"
            ) from None
        _store = get_typestore(Stores.ROS2_HUMBLE)
    return _store


def require_rosbags() -> None:
    """Load the rosbags typestore now; RosbagsMissing with the install hint if it is not
    installed."""
    _typestore()


class PoseStamped(NamedTuple):
    """A decoded PoseStamped: ``stamp`` in Unix s, position (m), orientation quaternion (x, y, z,
    w)."""

    stamp: float
    sec: int
    nanosec: int
    frame_id: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


def cdr_length(payload: bytes | memoryview) -> int:
    """Bytes a PoseStamped needs, header included, given the frame_id length it declares.

    Raises
    ------
    Rejected
        ``truncated`` when even the length field is missing; ``encoding``
        for an encapsulation other than plain CDR.
    """
    if len(payload) < 4:
        raise Rejected("truncated", f"{len(payload)} bytes: no 4-byte CDR encapsulation header")
    kind = (payload[0] << 8) | payload[1]
    if kind not in (0x0000, 0x0001):
        raise Rejected(
            "encoding",
            f"encapsulation 0x{kind:04x} is not plain CDR (0x0000 big-, 0x0001 little-endian)",
        )
    if len(payload) < 16:
        raise Rejected(
            "truncated",
            f"{len(payload)} bytes: a PoseStamped needs at least 16 to name its frame_id length",
        )
    (n,) = struct.unpack_from("<I" if kind == 1 else ">I", payload, 12)
    body = 12 + n
    body = (body + 7) & ~7
    return 4 + body + 56


def decode_pose_stamped(payload: bytes | memoryview) -> PoseStamped:
    """Decode one CDR PoseStamped sample (encapsulation header included).

    Raises
    ------
    Rejected
        ``truncated``, ``encoding``, ``malformed`` or ``stamp`` (see the module docstring).
    RosbagsMissing
        rosbags is not installed.
    """
    need = cdr_length(payload)
    if len(payload) < need:
        raise Rejected(
            "truncated", f"{len(payload)} bytes, a PoseStamped with this frame_id needs {need}"
        )
    ts = _typestore()
    try:
        m = ts.deserialize_cdr(bytes(payload), POSE_STAMPED)
    except (
        Exception
    ) as e:  # rosbags raises SerdeError (and, for some inputs, ValueError/UnicodeError)
        raise Rejected("malformed", f"not a CDR PoseStamped: {e}") from None
    sec, nsec = int(m.header.stamp.sec), int(m.header.stamp.nanosec)
    if sec < 0 or not 0 <= nsec < 1_000_000_000:
        raise Rejected("stamp", f"header.stamp sec={sec} nanosec={nsec} is not a valid time")
    p, q = m.pose.position, m.pose.orientation
    return PoseStamped(
        sec + nsec * 1e-9,
        sec,
        nsec,
        m.header.frame_id,
        (float(p.x), float(p.y), float(p.z)),
        (float(q.x), float(q.y), float(q.z), float(q.w)),
    )


def encode_pose_stamped(
    stamp: float,
    position: tuple[float, float, float],
    orientation: tuple[float, float, float, float],
    frame_id: str = "world",
    little_endian: bool = True,
) -> bytes:
    """One CDR PoseStamped sample (with its encapsulation header) stamped ``stamp`` (Unix s)."""
    ts = _typestore()
    T = ts.types
    sec = int(stamp // 1)
    nsec = int(round((stamp - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    msg = T[POSE_STAMPED](
        header=T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
        ),
        pose=T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=position[0], y=position[1], z=position[2]),
            orientation=T["geometry_msgs/msg/Quaternion"](
                x=orientation[0], y=orientation[1], z=orientation[2], w=orientation[3]
            ),
        ),
    )
    return bytes(ts.serialize_cdr(msg, POSE_STAMPED, little_endian=little_endian))
