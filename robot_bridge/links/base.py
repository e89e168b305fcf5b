"""What the bridge needs from a robot link, whatever its kind, and the kinds by name.

A :class:`RobotChannel <robot_bridge.channel.RobotChannel>` turns the
controller's WheelCommands into :class:`Frame` s (limited, rate-capped, kept
alive, stopped on silence) and hands each to its link adapter, a
:class:`RobotLink`.  The kinds, each a folder of :mod:`robot_bridge.links`
with its codec, its host side and its robot side:

* ``udp`` (:mod:`robot_bridge.links.udp`): our authenticated frames to
  ``robot-bridge agent`` on the robot, or to the sim robot;
* ``kobuki`` (:mod:`robot_bridge.links.kobuki`): the Kobuki base's own
  serial protocol, over a serial port or a serial-over-TCP bridge;
* ``ros2`` (:mod:`robot_bridge.links.ros2`): geometry_msgs/Twist in CDR on a
  Zenoh key, as zenoh-bridge-ros2dds or rmw_zenoh carry ROS 2 topics.

:func:`open_link` builds the adapter a robot's config asks for, from the
registry :data:`KINDS`: each kind's host module is imported by name when a
robot needs it, so this module imports none of them (they import it).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import NamedTuple

from adp_service.config import BridgeConfig, RobotConfig

__all__ = ["Frame", "RobotLink", "LinkError", "KINDS", "open_link", "odometry_fields"]

KINDS = {
    "udp": "robot_bridge.links.udp.host",
    "kobuki": "robot_bridge.links.kobuki.host",
    "ros2": "robot_bridge.links.ros2.host",
}
"""``robots.link.kind`` -> the module whose ``open_link(robot, bridge, run_dir, rejects, session)``
opens that kind's :class:`RobotLink`."""


class LinkError(ValueError):
    """A frame that cannot be accepted, on any link kind.

    Attributes
    ----------
    reason : str
        A short reason, fit for a counter name (the UDP codec's are its ``REASONS``).
    detail : str
        One line for a person; never contains key material.
    """

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


class Frame(NamedTuple):
    """One command to send: wheel speeds (rad/s) and the body velocity they make (m/s, rad/s).

    ``stop``: stop now (all speeds are 0).  ``keepalive``: a repeat of the
    previous frame, not a new control decision.  ``pose_time``: capture time
    of the pose the command answers (Unix s; 0 for none).
    """

    w_left: float
    w_right: float
    v: float
    w: float
    pose_time: float
    stop: bool
    keepalive: bool


class RobotLink:
    """Base class of the link adapters.  Subclasses are thread-safe.

    Attributes
    ----------
    kind : str
        ``udp``, ``kobuki`` or ``ros2``.
    key : str
        Counter key of what comes back (replies, feedback), e.g. ``udp/host:port``.
    max_silence : float or None
        The link needs a frame at least this often (s); the channel's
        keepalive honours it.  None: the bridge's keepalive rate is enough.
    """

    kind = ""
    key = ""
    max_silence: float | None = None

    def describe(self) -> str:
        """Where the link goes, for a person: ``udp 127.0.0.1:9100``."""
        return self.key

    def send(self, frame: Frame) -> None:
        """Send one frame now; raises ``OSError`` when it cannot go out."""
        raise NotImplementedError

    def poll(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for what the robot sends back and take it (counting rejects)."""
        raise NotImplementedError

    def expire(self, now: float) -> None:
        """Count what should have come back by monotonic ``now`` (s) and did not."""

    def snapshot(self) -> dict:
        """The link's meter: the keys of :meth:`robot_bridge.meter.LinkMeter.snapshot`."""
        raise NotImplementedError

    def odometry(self) -> dict | None:
        """The robot's own odometry as last reported, or None.

        Keys: ``robot_time`` (Unix s), ``x``, ``y`` (m), ``theta`` (rad),
        ``pos_left``, ``pos_right`` (rad, or None when unknown), ``watchdog``,
        ``stopped``; a link may add its own (``sensors``).
        """
        return None

    def close(self) -> None:
        """Release the socket, port or publisher."""


def odometry_fields(state) -> dict:
    """``x``, ``y`` (m), ``theta`` (rad), ``pos_left``, ``pos_right`` (rad), the keys of
    :meth:`RobotLink.odometry`, from a base's odometry state (the fields ``odom_x``, ``odom_y``,
    ``odom_theta``, ``pos_left``, ``pos_right``, as the UDP reply and the Kobuki driver name
    them)."""
    return {
        "x": state.odom_x,
        "y": state.odom_y,
        "theta": state.odom_theta,
        "pos_left": state.pos_left,
        "pos_right": state.pos_right,
    }


def open_link(
    robot: RobotConfig, bridge: BridgeConfig, run_dir: str | Path, rejects, session=None
) -> RobotLink:
    """The adapter for ``robot.link.kind``, opened and ready to send.

    Parameters
    ----------
    robot : RobotConfig
        Id, link table, geometry, limits.
    bridge : BridgeConfig
        ``reply_timeout`` for the UDP link.
    run_dir : str or Path
        Where a UDP link's key is found (``keys/{id}.key``) unless the link names its ``key_file``.
    rejects : RejectLog
        Counts and logs what comes back refused.
    session : zenoh.Session, optional
        Needed by ``ros2`` links only.

    Raises
    ------
    ConfigError
        A UDP link's key is missing or short; a ros2 link without a session.
    OSError
        The socket or serial port cannot be opened (one line, naming the robot and address).
    """
    kind = robot.link.kind
    if kind not in KINDS:
        raise ValueError(f"robot {robot.id}: unknown link kind {kind!r}")
    return importlib.import_module(KINDS[kind]).open_link(robot, bridge, run_dir, rejects, session)
