"""The ``ros2`` link's host side: geometry_msgs/Twist in CDR on the robot's command topic.

``robots.link``: ``topic`` (``cmd_vel``) under ``namespace``, on the key
``key_style`` asks for (:func:`robot_bridge.links.ros2.codec.topic_key`): ``bridge``
for a robot whose ROS 2 graph is bridged by zenoh-bridge-ros2dds, or
``rmw_zenoh`` for ROS 2 nodes on rmw_zenoh_cpp (each sample then carries
rmw_zenoh's attachment: sequence number, time stamp, this link's random GID,
and the link is in the ROS graph as node ``adp_bridge_<id>`` in the link's
namespace, with a publisher on the command topic and a best-effort
subscription on the odometry topic: :class:`robot_bridge.links.ros2.graph.RmwGraph`).

Each frame is one Twist (``linear.x = v``, ``angular.z = w``, the limited
body velocity; zeros for a stop), put with ``priority=REAL_TIME``,
``express=True`` and ``CongestionControl.DROP`` like the controller's own
commands.  The robot's ROS 2 base driver owns the wheels and its own
``cmd_vel`` timeout; the channel's keepalives repeat the last Twist so that
timeout does not trip while commands flow.

What comes back: ``nav_msgs/msg/Odometry`` on ``link.odom_topic`` (``odom``)
under the same namespace (keys: :func:`~robot_bridge.links.ros2.codec.link_keys`):
``acked`` counts its samples and ``rtt_ms_*`` hold its period (``measure: feedback_period``); a
ROS topic has no sequence numbers, so nothing is counted lost.  A sample
that does not deserialise (truncated, wrong header, NaN) is rejected and
counted under ``ros2/{odom key}``.  ``subscribers`` in the snapshot says
whether anything on Zenoh subscribes to the command key (the ROS base
driver, through the bridge).
"""

from __future__ import annotations

import os
import threading
import time

from adp_service.config import RobotConfig
from adp_service.transport import undeclare_all

from ...meter import FeedbackMeter, MeterUnderLock
from ..base import Frame, RobotLink
from . import codec as ros2
from .graph import RmwGraph

__all__ = ["Ros2Link", "open_link"]


class Ros2Link(MeterUnderLock, RobotLink):
    """The bridge's end of one robot's ROS 2 command topic.

    Parameters
    ----------
    robot : RobotConfig
        Id and ``link``: namespace, topic, odom_topic, key_style, domain_id, type_hash.
    session : zenoh.Session
        The bridge's session (the publisher and subscriber are declared on it).
    rejects : RejectLog
        Counts odometry samples (``ok``) and refused ones under :attr:`key`.
    """

    kind = "ros2"

    def __init__(self, robot: RobotConfig, session, rejects):
        import zenoh

        lk = robot.link
        self.id = robot.id
        self.style = lk.key_style
        keys = ros2.link_keys(lk)
        self.cmd_key = keys.cmd
        self.odom_key = keys.odom_any
        self.key = f"ros2/{self.odom_key}"
        self.rejects = rejects
        self.lock = threading.Lock()
        self.meter = FeedbackMeter(None)
        self.odom: ros2.Odometry | None = None
        self.odom_time: float | None = None  # host wall clock at the last odometry sample, Unix s
        self.stopped = True
        self._gid = os.urandom(16)
        self._seq = 0
        self._arrived = threading.Event()
        ros2.encode_twist(0.0, 0.0)  # load the type store now, not on the first command
        self.pub = session.declare_publisher(
            self.cmd_key,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self.sub = session.declare_subscriber(self.odom_key, self._on_odom)
        self.graph = None
        if self.style == "rmw_zenoh":  # in the ROS graph: node adp_bridge_<id>, MP cmd, MS odom
            self.graph = RmwGraph.for_link(session, lk, "adp_bridge", robot.id)
            self.graph.entity(ros2.PUBLISHER, lk.topic, ros2.TWIST)
            self.graph.entity(ros2.SUBSCRIPTION, lk.odom_topic, ros2.ODOMETRY, ros2.QOS_BEST_EFFORT)

    def describe(self) -> str:
        return f"ros2 {self.cmd_key}"

    def send(self, frame: Frame) -> None:
        payload = ros2.encode_twist(0.0 if frame.stop else frame.v, 0.0 if frame.stop else frame.w)
        with self.lock:
            self._seq += 1
            seq = self._seq
            self.stopped = frame.stop
        try:
            if self.style == "rmw_zenoh":
                self.pub.put(
                    payload, attachment=ros2.rmw_attachment(seq, time.time_ns(), self._gid)
                )
            else:
                self.pub.put(payload)
        except Exception as e:  # zenoh.ZError after the session closed
            raise OSError(f"put on {self.cmd_key} failed: {e}") from None
        with self.lock:
            self.meter.on_sent(time.monotonic())

    def _on_odom(self, sample) -> None:
        now, wall = time.monotonic(), time.time()
        try:
            o = ros2.decode_odometry(sample.payload.to_bytes())
        except ros2.CdrError as e:
            with self.lock:
                self.meter.on_reject(e.reason)
            self.rejects.reject(self.key, e.reason, e.detail, robot=self.id)
            return
        with self.lock:
            self.meter.on_feedback(now)
            self.odom, self.odom_time = o, wall
        self.rejects.counters.ok(self.key)
        self._arrived.set()

    def poll(self, timeout: float) -> None:
        self._arrived.wait(max(0.0, timeout))  # the subscriber's callback takes the samples
        self._arrived.clear()

    def snapshot(self) -> dict:
        out = super().snapshot()
        try:
            out["subscribers"] = bool(self.pub.matching_status.matching)
        except Exception:
            out["subscribers"] = None
        out["cmd_key"] = self.cmd_key
        return out

    def odometry(self) -> dict | None:
        with self.lock:
            o, t, stopped = self.odom, self.odom_time, self.stopped
        if o is None:
            return None
        return {
            "robot_time": t,
            "x": o.x,
            "y": o.y,
            "theta": o.theta,
            "pos_left": None,
            "pos_right": None,
            "watchdog": False,
            "stopped": stopped,
            "stamp": o.stamp,
            "v": o.v,
            "w": o.w,
        }

    def close(self) -> None:
        if self.graph is not None:
            self.graph.close()
        undeclare_all(self.sub, self.pub)


def open_link(robot: RobotConfig, bridge, run_dir, rejects, session=None) -> Ros2Link:
    """The registry's opener (:data:`robot_bridge.links.base.KINDS`); a ros2 link needs the session.

    Raises
    ------
    ConfigError
        No session.
    """
    if session is None:
        from adp_service.config import ConfigError

        raise ConfigError(f"robot {robot.id}: a ros2 link needs the bridge's Zenoh session")
    return Ros2Link(robot, session, rejects)
