"""One robot's side of the bridge: command intake, limits and timers, over any link adapter.

:class:`RobotChannel` works in three threads:

* the command subscriber's callback validates every WheelCommand as it
  arrives (:meth:`RobotChannel.accept`) and keeps the newest valid one in the
  channel's :class:`Mailbox` (one replaced before it was sent is counted
  ``dropped`` under the command key);
* :meth:`RobotChannel.intake` takes it, waits out the send-rate cap (taking
  any newer command meanwhile) and sends it;
* :meth:`RobotChannel.service` owns time: it sends keepalives, turns a
  silent controller into stop frames after ``bridge.cmd_timeout``, takes
  what the link sends back (replies or feedback), and publishes LinkStats.

Limits applied to every non-stop command, from the robot's config: the
acceleration limits (when configured, against the last frame sent), then
v/w limits, then the wheel limit (both wheels scaled, curvature kept); see
:func:`adp_service.core.plant.saturate`.  Stop frames are never delayed by
the rate cap or the acceleration limits.

The frames go to a :class:`~robot_bridge.links.base.RobotLink`: UDP frames,
Kobuki Base Control packets or ROS 2 Twists.  The keepalive period is the
shorter of ``1 / bridge.keepalive_hz`` and the link's own ``max_silence``.
"""

from __future__ import annotations

import math
import threading
import time
from typing import NamedTuple

from adp_service.config import BridgeConfig, RobotConfig
from adp_service.core.geometry import wrap_angle as wrap_pi
from adp_service.core.plant import saturate
from adp_service.messages import (
    SCHEMA_VERSION,
    LinkStats,
    MessageRejected,
    WheelCommand,
    check_header,
    decode_as,
    encode,
)
from adp_service.runtime import Counters, EventLog, RejectLog

from .fence import Fence
from .links.base import Frame, RobotLink
from .links.udp.host import open_link_socket

__all__ = ["Target", "STOP", "Mailbox", "RobotChannel", "send_stops", "open_link_socket"]

_COORD_MAX = 1e4  # LinkStats coordinate bound, m
_new = tuple.__new__  # a NamedTuple without its generated __new__ (faster, the same object)
_LINK_NOTE_INTERVAL = (
    10.0  # s between link-error events of one kind: a robot switched off must not flood the log
)


class Target(NamedTuple):
    """What the controller asked for: body velocity (m/s, rad/s), or stop; the pose capture time
    (Unix s)."""

    v: float
    w: float
    pose_time: float
    stop: bool


STOP = Target(0.0, 0.0, 0.0, True)


class Mailbox:
    """The newest valid command from a Zenoh subscriber's callback, for one sending thread.
    Thread-safe.

    ``put`` (the subscriber's callback) validates each payload at once
    (``accept``: a bad one is counted rejected there, so every command is
    judged), and keeps the newest valid target; one replaced before it was
    sent is reported to ``on_drop``.  Every command is thus accounted for:
    rejected, sent, or dropped unsent.

    Parameters
    ----------
    accept : callable
        ``accept(payload) -> Target | None`` (None: rejected, already counted).
    on_drop : callable
        Called (without arguments) for each valid target replaced unsent.
    """

    def __init__(self, accept, on_drop):
        self._cond = threading.Condition()
        self._value: Target | None = None
        self._closed = False
        self._accept = accept
        self._on_drop = on_drop

    def put(self, sample) -> None:
        """Subscriber callback: judge ``sample`` and keep it when it is the newest valid command."""
        target = self._accept(sample.payload.to_bytes())
        if target is not None:
            self.offer(target)

    def offer(self, target: Target) -> None:
        """Keep ``target``, a command already judged valid (an entry of a CommandFrame), as the
        newest."""
        with self._cond:
            dropped = self._value is not None
            self._value = target
            self._cond.notify()
        if dropped:
            self._on_drop()

    def get(self) -> Target | None:
        """Block until a target is there and take it; None once closed."""
        with self._cond:
            while self._value is None and not self._closed:
                self._cond.wait()
            v, self._value = self._value, None
            return None if self._closed else v

    def take(self) -> Target | None:
        """Take the target there now, if any (never blocks)."""
        with self._cond:
            v, self._value = self._value, None
            return None if self._closed else v

    def close(self) -> None:
        """Wake the sender: :meth:`get` returns None from now on."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def send_stops(channels, poll, n: int = 3, spacing: float = 0.02, listen: float = 0.1) -> None:
    """``n`` rounds of stop frames to every channel, ``spacing`` s apart, then ``poll(timeout)``
    takes what comes back for ``listen`` s."""
    for i in range(n):
        for ch in channels:
            ch.send(STOP)
        if i < n - 1:
            time.sleep(spacing)
    end = time.monotonic() + listen
    while (left := end - time.monotonic()) > 0:
        poll(left)


class RobotChannel:
    """The bridge's link to one robot.

    Parameters
    ----------
    bridge : BridgeConfig
        Rates and timeouts (s, Hz).
    robot : RobotConfig
        Id, limits and drive geometry.
    link : RobotLink
        The adapter frames go out through; closed by :meth:`close`.
    cmd_key, link_key : str
        Zenoh keys of its WheelCommand and LinkStats.
    log, counters, rejects
        The node's event log, counters and throttled reject log.
    stats_pub
        Zenoh publisher for LinkStats (``put(bytes)``).
    """

    def __init__(
        self,
        bridge: BridgeConfig,
        robot: RobotConfig,
        link: RobotLink,
        cmd_key: str,
        link_key: str,
        log: EventLog,
        counters: Counters,
        rejects: RejectLog,
        stats_pub,
    ):
        self.robot = robot
        self.id = robot.id
        self.link = link
        self.cmd_key = cmd_key
        self.link_key = link_key
        self.log, self.counters, self.rejects = log, counters, rejects
        self.stats_pub = stats_pub
        self.cmd_timeout = bridge.cmd_timeout
        self.min_interval = 1.0 / bridge.send_rate_hz
        keep = 1.0 / bridge.keepalive_hz
        if link.max_silence is not None:
            keep = min(keep, link.max_silence)
        self.keepalive_period = max(keep, self.min_interval)
        self.stats_period = 1.0 / bridge.stats_rate_hz
        self.lock = threading.Lock()
        # state, under lock
        self.active = False  # a valid command arrived within cmd_timeout
        self.cmd_mono: float | None = None  # monotonic arrival of the last valid command, s
        self.last_send = -math.inf  # monotonic time of the last frame sent, s
        self.target = STOP  # what keepalives repeat
        self.sent_vw = (0.0, 0.0)  # body velocity of the last frame sent, m/s, rad/s
        self.sent_wheels = (0.0, 0.0)  # wheel speeds of the last frame sent, rad/s
        self.counts = {
            "commands": 0,
            "clipped": 0,
            "stop_transitions": 0,
            "send_errors": 0,
            "keepalives": 0,
            "stop_frames": 0,
        }
        self._stats_seq = 0
        self.mailbox = Mailbox(self.accept, lambda: counters.drop(cmd_key))
        self.fence = Fence()  # commands from the robot's current owner only (fence.py)

    # command intake --------------------------------------------------------

    def intake(self, mailbox: Mailbox) -> None:
        """Thread body: the newest valid command from ``mailbox`` to the link, until the mailbox
        closes."""
        while True:
            target = mailbox.get()
            if target is None:
                return
            wait = self.last_send + self.min_interval - time.monotonic()
            if wait > 0 and not target.stop:
                time.sleep(wait)
                target = (
                    mailbox.take() or target
                )  # anything newer that arrived meanwhile replaces it
            self.send(target)

    def accept(self, payload: bytes) -> Target | None:
        """Validate a WheelCommand payload; None (counted, logged) when rejected.

        A command for another robot, stamped more than ``cmd_timeout`` ago or
        0.5 s in the future, malformed, or with an out-of-range or NaN field
        is rejected.
        """
        now = time.time()
        try:
            msg = decode_as(WheelCommand, payload)
            check_header(msg, self.id, now, max_age=self.cmd_timeout)
        except MessageRejected as e:
            self.rejects.reject(self.cmd_key, e.reason, e.detail, robot=self.id)
            return None
        if self.fenced(msg.owner, msg.epoch, self.cmd_key, msg.stop, now):
            return None
        self.counters.ok(self.cmd_key)
        return self.admit(self.target_of(msg.w_left, msg.w_right, msg.stop, msg.pose_time))

    def target_of(self, w_left: float, w_right: float, stop: bool, pose_time: float) -> Target:
        """The target of a command for wheel speeds (rad/s) or stop, answering the pose
        captured at ``pose_time`` (Unix s)."""
        if stop:
            return Target(0.0, 0.0, pose_time, True)
        v, w = self.robot.drive.from_wheels(w_left, w_right)
        return Target(v, w, pose_time, False)

    def fenced(
        self, owner: str, epoch: int, key: str, stop: bool = False, now: float | None = None
    ) -> bool:
        """Whether a command from controller ``owner`` in ownership ``epoch``, on ``key``, must
        be refused for this robot (the refusal counted and logged under ``key``).

        The one place where a command, a WheelCommand or an entry of a CommandFrame, is
        judged by who sent it, before :meth:`admit`: the robot's :class:`~.fence.Fence` lets
        through only its current owner at the highest epoch seen. ``stop``: the command is a
        stop; ``now``: when it arrived (Unix s; default now).
        """
        with self.lock:
            refused = self.fence.accept(
                self.id, owner, epoch, time.time() if now is None else now, stop
            )
        if refused:
            self.rejects.reject(key, refused[0], refused[1], robot=self.id)
            return True
        return False

    def admit(
        self, target: Target, mono: float | None = None, resumed: list | None = None
    ) -> Target:
        """Take a valid, unfenced command as arriving now (or at monotonic ``mono``, s): counted,
        the command timer restarted (a resume logged); returns it.  ``resumed``: a resume is
        not logged here but this channel appended to it, for the caller to log
        (:meth:`log_resume`) once the command is on its way."""
        with self.lock:
            self.counts["commands"] += 1
            self.cmd_mono = time.monotonic() if mono is None else mono
            was_idle = not self.active
            self.active = True
        if was_idle:
            if resumed is None:
                self.log_resume()
            else:
                resumed.append(self)
        return target

    def admit_entry(
        self,
        owner: str,
        epoch: int,
        key: str,
        stop: bool,
        now: float,
        mono: float,
        resumed: list,
    ) -> bool:
        """:meth:`fenced` then :meth:`admit` of one entry of a CommandFrame that arrived at
        ``now`` (Unix s) and ``mono`` (monotonic s), in one hold of the lock: whether it was
        admitted (a refusal counted and logged under ``key``, as :meth:`fenced` does; a resume
        appended to ``resumed``, as :meth:`admit` does)."""
        with self.lock:
            refused = self.fence.accept(self.id, owner, epoch, now, stop)
            if refused is None:
                self.counts["commands"] += 1
                self.cmd_mono = mono
                was_idle = not self.active
                self.active = True
        if refused is not None:
            self.rejects.reject(key, refused[0], refused[1], robot=self.id)
            return False
        if was_idle:
            resumed.append(self)
        return True

    def log_resume(self) -> None:
        """The ``resume`` event: commands arrive again for this robot."""
        self.log.log("resume", "commands arriving: forwarding to the robot", robot=self.id)

    # sending ----------------------------------------------------------------

    def send(self, target: Target, keepalive: bool = False, limited: tuple | None = None) -> None:
        """Limit ``target`` and send it as one frame (a keepalive repeats the last wheel speeds).

        ``limited``: the :class:`~adp_service.core.plant.Saturated` fields ``(v, w, w_left,
        w_right, clipped)`` of ``target`` already computed (by the fleet, for many robots at
        once, when no acceleration limit makes them depend on this robot's last frame)."""
        with self.lock:
            now = time.monotonic()
            if target.stop:
                wl = wr = 0.0
                self.sent_vw = (0.0, 0.0)
                self.counts["stop_frames"] += 1
            elif keepalive:
                wl, wr = self.sent_wheels
            elif limited is not None:
                v, w, wl, wr, clipped = limited
                self.sent_vw = (v, w)
                self.counts["clipped"] += clipped
            else:
                dt = now - self.last_send if math.isfinite(self.last_send) else None
                sat = saturate(
                    target.v,
                    target.w,
                    self.robot.limits,
                    self.robot.drive,
                    prev=self.sent_vw,
                    dt=dt,
                )
                wl, wr = sat.w_left, sat.w_right
                self.sent_vw = (sat.v, sat.w)
                self.counts["clipped"] += sat.clipped
            if keepalive:
                self.counts["keepalives"] += 1
            self.sent_wheels = (wl, wr)
            self.target = target
            self.last_send = now
            vw = self.sent_vw
            frame = _new(Frame, (wl, wr, vw[0], vw[1], target.pose_time, target.stop, keepalive))
            try:
                self.link.send(frame)
            except OSError as e:
                self.counts["send_errors"] += 1
                err = e
            else:
                return
        self._send_failed(err)

    def _send_failed(self, err: OSError) -> None:
        self.rejects.note(
            "link_error",
            self.link.key,
            "send",
            f"send failed: {err.strerror or err}",
            self.id,
            interval=_LINK_NOTE_INTERVAL,
        )

    def send_stops(self, n: int = 3, spacing: float = 0.02, listen: float = 0.1) -> None:
        """Send ``n`` stop frames ``spacing`` s apart, then take what comes back for
        ``listen`` s."""
        send_stops([self], self.link.poll, n, spacing, listen)

    # timers and replies -----------------------------------------------------

    def service(self, stopping: threading.Event) -> None:
        """Thread body: keepalives, the command timeout, what comes back and LinkStats, until
        ``stopping``."""
        next_stats = time.monotonic() + self.stats_period
        while not stopping.is_set():
            now = time.monotonic()
            self.tick(now)
            if now >= next_stats:
                self.publish_stats()
                next_stats = max(next_stats + self.stats_period, now)
            due = min(next_stats, self._next_due())
            self.link.poll(min(max(due - time.monotonic(), 0.0), 0.05))

    def tick(self, now: float) -> None:
        """One timer pass at monotonic ``now`` (s): command timeout, keepalive, lost frames."""
        with self.lock:
            timed_out = self.active and now - self.cmd_mono > self.cmd_timeout
            if timed_out:
                self.active = False
                self.counts["stop_transitions"] += 1
                self.fence.watchdog(self.id, time.time())
            keep = now - self.last_send >= self.keepalive_period
            target = self.target if self.active else STOP
        if timed_out:
            self.send(STOP)
            self.log.log(
                "stop",
                f"no valid command for {self.cmd_timeout} s: sending stop frames",
                level="warn",
                robot=self.id,
            )
        elif keep:
            self.send(target, keepalive=True)
        self.link.expire(now)

    def due(self, now: float) -> bool:
        """Whether :meth:`tick` has something to do at monotonic ``now`` (s): a keepalive or the
        command timeout.  Read without the lock, for a caller that ticks many channels often (a
        change it misses is seen on its next pass)."""
        if now - self.last_send >= self.keepalive_period:
            return True
        return self.active and now - self.cmd_mono > self.cmd_timeout

    def due_after(self, now: float) -> float:
        """A monotonic time (s) before which :meth:`due` stays false, seen at ``now``: the
        keepalive's and the command timeout's (a channel idle now: not before ``now`` plus the
        timeout).  Read without the lock, as :meth:`due`: the times it reads only move later
        (a caller rescans when a channel goes active)."""
        due = self.last_send + self.keepalive_period
        timeout = (self.cmd_mono if self.active else now) + self.cmd_timeout
        return due if due < timeout else timeout

    def _next_due(self) -> float:
        with self.lock:
            due = self.last_send + self.keepalive_period
            if self.active:
                due = min(due, self.cmd_mono + self.cmd_timeout)
            return due

    # reporting --------------------------------------------------------------

    def snapshot(self) -> dict:
        """``{"kind", "address", "link": meter, "frames": counts, "active", "odometry"}``,
        JSON-ready."""
        link = self.link.snapshot()
        odom = self.link.odometry()
        with self.lock:
            counts = dict(self.counts)
            active = self.active
            fence = self.fence.snapshot(self.id)
        return {
            "fence": fence,
            "kind": self.link.kind,
            "address": self.link.describe(),
            "link": link,
            "frames": counts,
            "active": active,
            "odometry": odom,
        }

    def stats_message(self) -> LinkStats:
        """The LinkStats to publish now; odometry theta wrapped to (-pi, pi], x and y held within
        10 km."""
        s = self.link.snapshot()  # what snapshot() holds of it, without the fence's and counts
        o = self.link.odometry() or {"x": 0.0, "y": 0.0, "theta": 0.0}

        def clamp(a):
            return max(-_COORD_MAX, min(_COORD_MAX, a))

        theta = wrap_pi(o["theta"])
        self._stats_seq += 1
        return LinkStats(
            schema=SCHEMA_VERSION,
            robot=self.id,
            seq=self._stats_seq,
            stamp=time.time(),
            sent=s["sent"],
            acked=s["acked"],
            lost=s["lost"],
            rejected=s["rejected"],
            loss=s["loss"],
            rtt_ms_last=s["rtt_ms_last"] or 0.0,
            rtt_ms_p50=s["rtt_ms_p50"] or 0.0,
            rtt_ms_p99=s["rtt_ms_p99"] or 0.0,
            odom_x=clamp(o["x"]),
            odom_y=clamp(o["y"]),
            odom_theta=theta,
        )

    def publish_stats(self) -> None:
        """Publish one LinkStats on ``link_key``."""
        self.stats_pub.put(encode(self.stats_message()))

    def close(self) -> None:
        """Close the link."""
        self.link.close()
