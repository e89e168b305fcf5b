"""A fleet of simulated robots in one process: bases integrated together, robot ends read by one
thread, one pose frame per capture.

With frames on (:meth:`adp_service.config.Config.use_frames`), the sim robot stands in for
every ``udp`` robot of the config through these pieces rather than one object and one thread
per robot:

* :class:`FleetRobots`: a :class:`~sim_robot.base.FleetBase` (numpy over the robots) under one
  lock, and one thin :class:`RobotView` per robot, the base a
  :class:`~robot_bridge.links.udp.robot.RobotEnd` drives (``state``, ``apply``, ``halt``,
  ``summary``);
* :class:`FleetPhysics`: the physics loop of :class:`~sim_robot.physics.Physics` (absolute
  deadlines, late ticks caught up and counted) stepping every robot in one array step, and the
  robot ends' watchdogs judged on arrays, so the per-robot work is done only for a robot whose
  watchdog may trip;
* :func:`serve_fleet`: one thread for the physics and every robot end: each robot keeps its own
  link address (a UDP port is bound by one socket, and the config gives each robot its own),
  key, replay guard and watchdog; one epoll set waits on all of them until the next physics
  deadline.

The motion capture is :func:`sim_robot.mocap.run_frame_capture` over every body.
"""

from __future__ import annotations

import ctypes
import os
import select
import socket
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from adp_service.config import Config, RobotConfig
from robot_bridge.links.udp.codec import LinkError

from .base import BaseParams, FleetBase, final_summary
from .physics import PhysicsClock, log_stalled

__all__ = ["FleetRobots", "RobotView", "FleetPhysics", "serve_fleet"]


class FleetRobots:
    """Every simulated ``udp`` robot of a fleet: one :class:`FleetBase` under one lock.

    Parameters
    ----------
    cfg : Config
        ``[sim]`` (slip, disturbance, physics rate) and each robot's start pose
        (:meth:`Config.x0`, its offset included).
    robots : list of RobotConfig
        The robots simulated here, in this order.
    """

    def __init__(self, cfg: Config, robots: list[RobotConfig]):
        self.robots = list(robots)
        self.ids = [r.id for r in robots]
        self.lock = threading.Lock()
        self.base = FleetBase(
            [BaseParams.from_config(r, cfg.sim) for r in robots], [cfg.x0(r) for r in robots]
        )
        self.step_mono = time.monotonic()  # monotonic time the arrays stand for, s
        self._ahead_max = 2.0 / cfg.sim.physics_rate_hz  # s
        self.views = [RobotView(self, i) for i in range(len(robots))]

    def true_poses(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every robot's true pose now (arrays x m, y m, theta rad), extrapolated at most two
        physics periods (see :meth:`sim_robot.physics.SimulatedRobot.true_pose`)."""
        with self.lock:
            dt = min(time.monotonic() - self.step_mono, self._ahead_max)
            return self.base.pose_ahead(dt)

    def halt(self) -> None:
        """Zero every robot's wheels."""
        with self.lock:
            self.base.halt()


class RobotView:
    """Robot ``index`` of a :class:`FleetRobots`, as the base its robot end drives."""

    name = "sim"

    def __init__(self, fleet: FleetRobots, index: int):
        self.fleet = fleet
        self.index = index
        self.id = fleet.ids[index]
        self.cfg = fleet.robots[index]
        self.captured = 0  # set by the node from the mocap model, for the summary
        self.dropped = 0

    def state(self):
        """The base's state (true pose, odometry, wheel angles)."""
        with self.fleet.lock:
            return self.fleet.base.state(self.index)

    def apply(self, cmd) -> None:
        """Set the wheels from an accepted command (zero for a stop)."""
        with self.fleet.lock:
            if cmd.stop:
                self.fleet.base.set_wheels(self.index, 0.0, 0.0)
            else:
                self.fleet.base.set_wheels(self.index, cmd.w_left, cmd.w_right)

    def halt(self) -> None:
        """Zero the wheels."""
        with self.fleet.lock:
            self.fleet.base.set_wheels(self.index, 0.0, 0.0)

    def summary(self) -> dict:
        """Final true pose and odometry, simulated time, poses captured and dropped."""
        with self.fleet.lock:
            out = final_summary(self.fleet.base.state(self.index), self.fleet.base.time)
        out.update(poses_captured=self.captured, poses_dropped=self.dropped)
        return out


class FleetPhysics(PhysicsClock):
    """The physics ticks of a fleet (:meth:`tick`, run by :func:`serve_fleet`), with their timing
    statistics and the robot ends' watchdogs.

    Each tick, as :class:`sim_robot.physics.Physics` does per robot: the watchdogs are checked
    (a robot whose last valid frame is older than its ``cmd_timeout`` is stopped, once), then
    every robot is stepped; after a stall (ticks to catch up) a robot whose watchdog would have
    tripped during it, judged on the last valid frame seen before the stall, is stopped before
    the missed ticks are integrated.  The arrival times are kept in arrays (:meth:`arrived`,
    called for every accepted frame), so a tick costs a few array operations
    and only a robot that may trip is looked at on its own.

    Parameters
    ----------
    fleet : FleetRobots
        The robots.
    rate_hz : float
        Integration rate, Hz.
    ends : list of RobotEnd
        One per robot, in the fleet's order.
    """

    def __init__(self, fleet: FleetRobots, rate_hz: float, ends):
        super().__init__(rate_hz)
        self.fleet = fleet
        self.ends = list(ends)
        if len(self.ends) != len(fleet.ids):
            raise ValueError("FleetPhysics needs one robot end per robot")
        n = len(self.ends)
        self.timeout = np.array([e.gate.cmd_timeout for e in self.ends], dtype=float)
        self.last_valid = np.full(n, -np.inf)  # monotonic arrival of the last valid frame, s
        self.armed = np.zeros(n, dtype=bool)  # commanded since its watchdog last tripped
        self._seen = self.last_valid.copy()  # last_valid as of the previous tick

    def arrived(self, i: int, mono: float) -> None:
        """Robot ``i``'s end accepted a frame at monotonic ``mono`` (s) (after the gate did;
        :meth:`_Answer.handler` writes the same two entries inline)."""
        self.last_valid[i] = mono
        self.armed[i] = True

    def _disarm(self, i: int) -> None:
        gate = self.ends[i].gate
        with gate.lock:  # under the gate's lock: a frame accepted meanwhile re-arms after it
            if gate.self_stopped:
                self.armed[i] = False

    def check_watchdogs(self, now: float, k: int) -> list[int]:
        """Trip the watchdogs due at monotonic ``now`` (s); with ``k`` > 1 ticks to catch up, the
        robots stopped by :meth:`RobotEnd.watchdog`'s rule across a stall.  The indices of the
        robots stalled (to be logged once stepped)."""
        stalled = []
        if k > 1:  # judged on what was seen before the stall: a robot seen then, at least
            seen = np.isfinite(self._seen)
            for i in np.flatnonzero(self.armed & seen & (now - self._seen > self.timeout)):
                if self.ends[i].gate.watchdog_since(now, self._seen[i]):
                    stalled.append(int(i))
                self._disarm(int(i))
        for i in (self.armed & (now - self.last_valid > self.timeout)).nonzero()[0]:
            self.ends[i].watchdog(now)
            self._disarm(int(i))
        return stalled

    def tick(self, now: float) -> None:
        """At monotonic ``now`` (s), on or after the next deadline: the watchdogs checked, then
        every robot stepped over the deadlines passed (:meth:`PhysicsClock.due`)."""
        k, n = self.due(now)
        stalled = self.check_watchdogs(now, k)
        base = self.fleet.base
        with self.fleet.lock:
            for i in stalled:
                base.set_wheels(i, 0.0, 0.0)
            for _ in range(n):
                base.step(self.period)
            self.fleet.step_mono = self.stands_for(k)
        for i in stalled:
            log_stalled(self.ends[i])
        self._seen[:] = self.last_valid
        self.advance(k)

    def summary(self) -> dict:
        """:meth:`PhysicsClock.summary` and ``robots``."""
        return {**super().summary(), "robots": len(self.ends)}


def serve_fleet(ends, socks: list[socket.socket], physics: FleetPhysics, halt) -> None:
    """Thread body: the physics ticks and every robot end's frames, in one thread, until ``halt``.

    One epoll set waits on the robots' sockets and a timer armed at the next physics deadline
    (:class:`_Deadline`; without one, epoll's own timeout, late by up to its millisecond).  Each
    wake-up reads one datagram from every readable socket (a socket with more is readable again
    at the next wake-up: no failing read per socket to find it empty), every datagram judged by
    its robot's end (:meth:`RobotEnd.answer`'s checks and counts: key, replay guard, watchdog
    fed), an accepted one applied to the base and answered at once; a deadline passed meanwhile
    is stepped between two datagrams.  One thread, so the physics never waits for the link's
    turn at the interpreter lock, and the base's arrays are read for the replies without a
    hand-off.
    """
    if hasattr(select, "epoll"):
        ep, ready, scale = select.epoll(), select.EPOLLIN, 1.0  # timeout in s
    else:  # POSIX poll elsewhere
        ep, ready, scale = select.poll(), select.POLLIN, 1e3  # ms
    readers = {}
    fleet = physics.fleet
    answer = _Answer(fleet, physics)
    timer = _Deadline.open()
    try:
        for i, s in enumerate(socks):
            s.setblocking(False)
            ep.register(s.fileno(), ready)
            readers[s.fileno()] = answer.reader(i, ends[i], s)
        if timer is not None:
            ep.register(timer.fd, ready)
        backstop = 0.0 if timer is None else 2.0 * physics.period  # s: the timer decides
        fleet.step_mono = physics.start()
        clock, poll, reader = time.monotonic, ep.poll, readers.get
        armed = None
        while not halt.is_set():
            now = clock()
            next_t = physics.next_t  # moved only by the ticks below
            if now >= next_t:
                physics.tick(now)
                continue
            if timer is not None and armed != next_t:
                armed = next_t
                timer.arm(armed)
            for fd, _ in poll((next_t - now + backstop) * scale):
                read = reader(fd)
                if read is None:  # the timer
                    continue
                read()
                if clock() >= next_t:
                    physics.tick(clock())
                    next_t = physics.next_t
    finally:
        if hasattr(ep, "close"):
            ep.close()
        if timer is not None:
            timer.close()


class _Deadline:
    """A timer file descriptor (Linux ``timerfd``, on ``CLOCK_MONOTONIC``, the clock of
    :func:`time.monotonic`) readable from an absolute deadline on, for an epoll set: it wakes the
    physics within tens of microseconds where epoll's own timeout rounds up to the millisecond.
    Re-arming clears it."""

    class _Spec(ctypes.Structure):  # struct itimerspec: interval, then value (s, ns)
        _fields_ = [(n, ctypes.c_long) for n in ("i_s", "i_ns", "v_s", "v_ns")]

    def __init__(self, libc, fd: int):
        self._libc, self.fd = libc, fd
        self._spec = self._Spec()

    @classmethod
    def open(cls) -> _Deadline | None:
        """A timer, or None where there is none (not Linux, no libc)."""
        if not sys.platform.startswith("linux"):
            return None
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            fd = libc.timerfd_create(1, os.O_NONBLOCK | os.O_CLOEXEC)  # CLOCK_MONOTONIC
        except (OSError, AttributeError):
            return None
        return cls(libc, fd) if fd >= 0 else None

    def arm(self, t: float) -> None:
        """Readable from monotonic ``t`` (s) on."""
        sec = int(t)
        self._spec.v_s, self._spec.v_ns = sec, int((t - sec) * 1e9)
        self._libc.timerfd_settime(self.fd, 1, ctypes.byref(self._spec), None)  # ABSTIME

    def close(self) -> None:
        os.close(self.fd)


class _Answer:
    """:meth:`RobotEnd.answer` for the robots of a fleet, the base's arrays read and written in
    place: the same checks, counts, reply bytes and wheel commands, fewer steps per datagram.

    :meth:`handler` is robot ``i``'s answer, everything it touches bound once; calling the
    object itself (``answer(i, end, sock, data, addr)``) builds one per call, for a test."""

    def __init__(self, fleet: FleetRobots, physics: FleetPhysics):
        self.fleet = fleet
        self.physics = physics

    def __call__(self, i: int, end, sock: socket.socket, data: bytes, addr) -> None:
        self.handler(i, end, sock)(data, addr)

    def handler(self, i: int, end, sock: socket.socket) -> Callable[[bytes, tuple], None]:
        """Robot ``i``'s answer to one datagram ``data`` from ``addr`` read from ``sock`` (its
        link socket): judged by its end's gate (:meth:`CommandGate.verify`: key, replay guard,
        counts, latency), an accepted command applied to the base and answered at once with the
        base's packed odometry (:meth:`FleetBase.odometry_packed`, read before the wheels
        change), the watchdog fed."""
        gate, base, lock = end.gate, self.fleet.base, self.fleet.lock
        handle, handle_state = gate.handle_packed, gate.handle
        set_wheels, packed, state = base.set_wheels, base.odometry_packed, base.state
        ok, key, on_reject = end.counters.ok, end.link_key, end._on_reject
        last_valid, armed = self.physics.last_valid, self.physics.armed  # arrived(), inline
        sendto, monotonic, wall = sock.sendto, time.monotonic, time.time

        def answer(data: bytes, addr) -> None:
            mono = monotonic()
            # The odometry moves only in this thread's ticks: read without the lock (which
            # guards the wheels against the mocap thread's extrapolation).
            odometry = packed(i)
            if odometry is not None:
                got = handle(data, wall(), mono, odometry)
            else:  # not finite: the reply raises as the codec does
                with lock:
                    odometry = state(i)
                got = handle_state(data, odometry, wall(), mono)
            if isinstance(got, LinkError):
                on_reject(got, addr)
                return
            cmd = got[0]
            with lock:
                if cmd.stop:
                    set_wheels(i, 0.0, 0.0)
                else:
                    set_wheels(i, cmd.w_left, cmd.w_right)
            ok(key)
            try:
                sendto(got[1], addr)
            except OSError:
                pass  # the bridge's socket is gone; its next frame gets the next reply
            last_valid[i] = mono
            armed[i] = True

        return answer

    def reader(self, i: int, end, sock: socket.socket) -> Callable[[], None]:
        """Robot ``i``'s socket read once (:func:`~robot_bridge.links.udp.robot.recv_datagram`
        inline: nothing after a socket error, epoll wakes the loop again) and the datagram
        answered (:meth:`handler`)."""
        answer, recvfrom = self.handler(i, end, sock), sock.recvfrom

        def read() -> None:
            try:
                data, addr = recvfrom(2048)
            except OSError:
                return
            answer(data, addr)

        return read
