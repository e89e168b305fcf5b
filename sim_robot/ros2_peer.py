"""A ROS-2-like robot on Zenoh: Twist in, the base moves, Odometry out; for the ``ros2`` link's
tests.

:class:`Ros2Peer` stands where a ROS 2 base driver sits behind
zenoh-bridge-ros2dds (``key_style = "bridge"``) or rmw_zenoh: it subscribes
to the robot's command key, decodes each ``geometry_msgs/msg/Twist`` from
CDR with :mod:`robot_bridge.links.ros2.codec` (a truncated or malformed sample is
rejected and counted, never applied), drives the simulated base of
:mod:`sim_robot.base` at (``linear.x``, ``angular.z``), and publishes
``nav_msgs/msg/Odometry`` in CDR on the ``odom_topic`` key at 50 Hz (with
rmw_zenoh's attachment under ``rmw_zenoh`` keys).  The keys honour every
setting of the link (namespace, topics, key style, ``domain_id``,
``type_hash``), so the peer sits where a base configured like the link would.  Like a ROS 2
base driver (kobuki_ros: ``cmd_vel_timeout_sec: 0.6``; ros2_controllers'
diff_drive_controller: ``cmd_vel_timeout``) it stops the base when no
Twist came for ``cmd_timeout`` seconds.  With ``rmw_zenoh`` keys, Twists
without rmw_zenoh's attachment are dropped, as rmw_zenoh_cpp drops them, and
the peer is in the ROS graph as node ``adp_sim_base_<id>`` (its subscription
and publisher declared by liveliness tokens).

Command line (true poses published as Pose on ``{prefix}/robots/{id}/pose``
at ``sim.mocap_rate_hz``, from the ``sim`` node's Zenoh endpoint)::

    python -m sim_robot.ros2_peer --config FILE [--robot ID] [--stats FILE]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from collections import Counter

from adp_service.transport import undeclare_all
from robot_bridge.links.ros2 import codec as ros2
from robot_bridge.links.ros2.graph import RmwGraph

from ._standin import add_standin_args, standin_robot
from .base import BaseParams, SimBase, advance_to

__all__ = ["Ros2Peer", "main"]


class Ros2Peer:
    """The ROS 2 side of one robot.  Thread-safe.

    Parameters
    ----------
    robot : RobotConfig
        ``link.namespace``, ``link.topic``, ``link.odom_topic``,
        ``link.key_style``, ``link.domain_id``, ``link.type_hash`` (the keys
        of :func:`robot_bridge.links.ros2.codec.link_keys`); geometry.
    params : BaseParams
        The simulated base (geometry, wheel limit, slip).
    x0 : (float, float, float)
        Start pose, m, m, rad.
    session : zenoh.Session
        Where the subscriber and publisher are declared.
    log : EventLog, optional
        Where rejects are noted (at most one per reason per second).
    cmd_timeout : float
        Stop the base after this long (s) without a valid Twist.
    odom_hz : float
        Odometry publication rate, Hz.
    """

    def __init__(
        self,
        robot,
        params: BaseParams,
        x0,
        session,
        log=None,
        cmd_timeout: float = 0.5,
        odom_hz: float = 50.0,
    ):
        lk = robot.link
        self.id = robot.id
        self.params = params
        self.style = lk.key_style
        keys = ros2.link_keys(lk)
        self.cmd_key = keys.cmd
        self.odom_key = keys.odom
        self.log = log
        self.cmd_timeout = cmd_timeout
        self.period = 1.0 / odom_hz
        self.lock = threading.Lock()
        self.base = SimBase(params, x0)
        self.x0 = tuple(x0)
        self.step_mono = time.monotonic()
        self.last_cmd_mono: float | None = None
        self.twists = 0
        self.rejected: Counter[str] = Counter()
        self.timeouts = 0
        self.odom_sent = 0
        self._gid = os.urandom(16)
        self._last_note: dict[str, float] = {}
        ros2.encode_twist(0.0, 0.0)  # load the type store before the first sample
        self.pub = session.declare_publisher(self.odom_key)
        self.sub = session.declare_subscriber(self.cmd_key, self._on_twist)
        self.graph = None
        if self.style == "rmw_zenoh":  # in the ROS graph as a base driver is: MS on cmd, MP on odom
            self.graph = RmwGraph.for_link(session, lk, "adp_sim_base", robot.id)
            self.graph.entity(ros2.SUBSCRIPTION, lk.topic, ros2.TWIST)
            self.graph.entity(ros2.PUBLISHER, lk.odom_topic, ros2.ODOMETRY)

    def _reject(self, reason: str, detail: str) -> None:
        with self.lock:
            self.rejected[reason] += 1
        now = time.monotonic()
        if self.log is not None and now - self._last_note.get(reason, -1e9) >= 1.0:
            self._last_note[reason] = now
            self.log.log(
                "reject", f"{self.cmd_key}: {detail}", level="warn", robot=self.id, reason=reason
            )

    def _on_twist(self, sample) -> None:
        if self.style == "rmw_zenoh":
            att = sample.attachment
            if att is None:
                self._reject("no_attachment", "Twist without rmw_zenoh's attachment: dropped")
                return
            try:
                ros2.decode_rmw_attachment(att.to_bytes())
            except ros2.CdrError as e:
                self._reject(e.reason, e.detail)
                return
        try:
            v, w = ros2.decode_twist(sample.payload.to_bytes())
        except ros2.CdrError as e:
            self._reject(e.reason, e.detail)
            return
        mono = time.monotonic()
        with self.lock:
            self._advance(mono)
            self.base.set_wheels(*self.params.drive.to_wheels(v, w))
            self.last_cmd_mono = mono
            self.twists += 1

    def _advance(self, mono: float) -> None:
        self.step_mono, stopped = advance_to(
            self.base, self.step_mono, mono, self.last_cmd_mono, self.cmd_timeout
        )
        if stopped:
            self.timeouts += 1

    def run(self, halt: threading.Event) -> None:
        """Thread body: integrate, enforce the command timeout, publish Odometry at its rate, until
        ``halt``."""
        next_t = time.monotonic()
        while not halt.is_set():
            mono = time.monotonic()
            with self.lock:
                self._advance(mono)
                s = self.base.state
                v, w = self.params.drive.from_wheels(*self.base.wheels)
            # the odometry frame starts at the start pose, as a base driver's does
            x, y, th = self._odom_frame(s.odom_x, s.odom_y, s.odom_theta)
            stamp_ns = time.time_ns()
            odom = ros2.encode_odometry(stamp_ns * 1e-9, x, y, th, v, w)
            self.odom_sent += 1
            if self.style == "rmw_zenoh":  # as an rmw_zenoh publisher sends every sample
                att = ros2.rmw_attachment(self.odom_sent, stamp_ns, self._gid)
                self.pub.put(odom, attachment=att)
            else:
                self.pub.put(odom)
            next_t += self.period
            if next_t <= mono:
                next_t = mono + self.period
            halt.wait(max(0.0, next_t - time.monotonic()))

    def _odom_frame(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """A world-frame odometry pose in the frame of the start pose (m, m, rad)."""
        x0, y0, th0 = self.x0
        c, s = math.cos(th0), math.sin(th0)
        dx, dy = x - x0, y - y0
        return c * dx + s * dy, -s * dx + c * dy, theta - th0

    def true_pose(self) -> tuple[float, float, float]:
        """The true pose now (m, m, rad)."""
        with self.lock:
            return self.base.pose_ahead(time.monotonic() - self.step_mono)

    def halt(self) -> None:
        """Zero the wheels."""
        with self.lock:
            self._advance(time.monotonic())
            self.base.set_wheels(0.0, 0.0)

    def summary(self) -> dict:
        """Counts and the final pose, JSON-ready."""
        with self.lock:
            s = self.base.state
            return {
                "twists": self.twists,
                "rejected": sum(self.rejected.values()),
                "rejected_by_reason": dict(self.rejected),
                "cmd_timeouts": self.timeouts,
                "odom_sent": self.odom_sent,
                "cmd_key": self.cmd_key,
                "odom_key": self.odom_key,
                "final_pose": {"x": s.x, "y": s.y, "theta": s.theta},
                "sim_time": self.base.time,
            }

    def close(self) -> None:
        """Undeclare the subscriber, the publisher and the graph tokens."""
        if self.graph is not None:
            self.graph.close()
        undeclare_all(self.sub, self.pub)


def main(argv: list[str] | None = None) -> int:
    """Run the peer for one robot of the config until SIGINT/SIGTERM; 2 for a bad config or Zenoh
    error."""
    p = argparse.ArgumentParser(
        prog="python -m sim_robot.ros2_peer", description=__doc__.split("\n\n")[0]
    )
    add_standin_args(p, "ros2", "lab config (robot, [sim], Zenoh endpoints)", required=True)
    p.add_argument(
        "--stats", metavar="FILE", help="write the peer's counts and final pose here on exit"
    )
    a = p.parse_args(argv)

    import zenoh

    from adp_service.config import ConfigError, load_config
    from adp_service.runtime import stop_on_signals, write_json_atomic
    from adp_service.transport import TransportError, open_session

    from .mocap import truth_capture

    zenoh.init_log_from_env_or("error")
    try:
        cfg = load_config(a.config)
        robot = standin_robot(cfg, a.robot, "ros2")
    except ConfigError as e:
        print(f"ros2-peer: error: {e}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    halt = threading.Event()
    try:
        session = open_session(cfg, "sim")
    except TransportError as e:
        print(f"ros2-peer: error: {e}", file=sys.stderr)
        return 2
    peer = None
    threads = []
    try:
        peer = Ros2Peer(robot, BaseParams.from_config(robot, cfg.sim), cfg.x0(robot), session)
        capture, token = truth_capture(session, cfg, robot.id, peer.true_pose, halt)  # noqa: F841 - token kept until close
        threads = [
            threading.Thread(target=peer.run, args=(halt,), daemon=True, name="ros2"),
            capture,
        ]
        for t in threads:
            t.start()
        print(f"ros2-peer: {robot.id} on {peer.cmd_key}, odometry on {peer.odom_key}", flush=True)
        while not stop.wait(0.2):
            pass
    finally:
        halt.set()
        for t in threads:
            t.join(timeout=2.0)
        if peer is not None:
            peer.halt()
            if a.stats:
                write_json_atomic(a.stats, peer.summary())
            peer.close()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
