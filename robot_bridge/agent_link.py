"""The robot end of the UDP link: verify frames, drive the wheels, reply, self-stop.

The same code runs in ``robot-bridge agent`` on a robot's onboard computer
and in the sim robot (:mod:`sim_robot.node`).

:class:`Agent` is the link logic without sockets: :meth:`Agent.handle`
verifies a datagram (tag, robot id, replay window) and returns the accepted
command and its reply frame, counting rejects by reason.  :meth:`Agent.watchdog`
decides the self-stop.  :func:`serve` is the UDP loop around it.

The base's state (for the reply's odometry) is any object with the fields
``odom_x``, ``odom_y`` (m), ``odom_theta``, ``pos_left``, ``pos_right``
(rad): a :class:`sim_robot.base.BaseState`, or the Kobuki's
:class:`robot_bridge.kobuki_driver.KobukiOdometry`.

Latency: for every accepted command frame that is not a keepalive and has
``pose_time > 0``, ``arrival wall time - pose_time`` (ms) is recorded: the
system's pose-capture-to-command-arrival latency.
"""

from __future__ import annotations

import random
import socket
import threading
import time
from collections import Counter
from typing import Callable, NamedTuple

import numpy as np

from .link import Command, LinkError, ReplayGuard, Reply, decode_command, encode_reply

__all__ = ["LatencyStats", "Accepted", "Agent", "bind_link_socket", "serve"]


class LatencyStats:
    """Percentiles of a stream of values: exact count and max, a uniform reservoir sample for p50/p99.

    Exact while fewer than ``capacity`` values were added (16 minutes at
    100 Hz with the default), a uniform random sample of all of them after.

    Parameters
    ----------
    capacity : int
        Reservoir size.
    seed : int
        Seed of the reservoir's replacement choices.
    """

    def __init__(self, capacity: int = 100_000, seed: int = 0):
        self.capacity = capacity
        self.n = 0
        self.max: float | None = None
        self._sample: list[float] = []
        self._rng = random.Random(seed)

    def add(self, value: float) -> None:
        """Add one value."""
        self.n += 1
        self.max = value if self.max is None else max(self.max, value)
        if len(self._sample) < self.capacity:
            self._sample.append(value)
        else:
            j = self._rng.randrange(self.n)
            if j < self.capacity:
                self._sample[j] = value

    def summary(self) -> dict:
        """``{"p50", "p99", "max", "n", "p25", "p75"}``; all but n are None before any value."""
        if not self._sample:
            return {"p50": None, "p99": None, "max": None, "n": 0, "p25": None, "p75": None}
        a = np.asarray(self._sample)
        p25, p50, p75, p99 = (round(float(x), 4) for x in np.percentile(a, [25, 50, 75, 99]))
        return {"p50": p50, "p99": p99, "max": round(float(self.max), 4), "n": self.n, "p25": p25, "p75": p75}


class Accepted(NamedTuple):
    """An accepted command and the reply frame to send back."""

    command: Command
    reply: bytes


class Agent:
    """Link state of one robot's end of the UDP link.  Thread-safe.

    Parameters
    ----------
    robot_id : str
        The id this robot answers to.
    key : bytes
        Its link key.
    cmd_timeout : float
        Without a valid frame for this long (s) the robot stops itself.
    window : float, optional
        Replay window: largest |send time - robot clock| of an accepted
        frame, s; ``cmd_timeout`` when None.  It may not exceed
        ``cmd_timeout``: a frame held back longer than the watchdog (by a
        relay on the path) would restart the wheels the watchdog stopped.

    Raises
    ------
    ValueError
        ``window`` exceeds ``cmd_timeout``.
    """

    def __init__(self, robot_id: str, key: bytes, cmd_timeout: float, window: float | None = None):
        window = cmd_timeout if window is None else window
        if window > cmd_timeout:
            raise ValueError(f"robot {robot_id}: frame window {window:g} s exceeds the watchdog's "
                             f"cmd_timeout {cmd_timeout:g} s")
        self.id = robot_id
        self._key = key
        self.cmd_timeout = cmd_timeout
        self.guard = ReplayGuard(window)
        self.lock = threading.Lock()
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.latency = LatencyStats()
        self.last_valid_mono: float | None = None  # monotonic arrival of the last accepted frame, s
        self.last_valid_time: float | None = None  # the same, Unix s
        self.last_command_time: float | None = None  # last accepted non-keepalive frame, Unix s
        self.self_stopped = True  # stopped by the watchdog (or never commanded)
        self.stopped = True  # the last accepted frame had the stop flag
        self.watchdog_stops = 0

    def handle(self, data: bytes, state, now: float, mono: float) -> Accepted | LinkError:
        """Verify one datagram received at ``now`` (Unix s) / ``mono`` (monotonic s).

        ``state`` is the base's state for the reply's odometry (see the module
        docstring).  Returns the accepted command with its reply, or the
        LinkError (already counted).
        """
        try:
            cmd = decode_command(data, self._key, self.id, self.guard, now)
        except LinkError as e:
            with self.lock:
                self.rejected[e.reason] += 1
            return e
        with self.lock:
            self.accepted += 1
            self.last_valid_mono, self.last_valid_time = mono, now
            if not cmd.keepalive:
                self.last_command_time = now
                if cmd.pose_time > 0.0:
                    self.latency.add((now - cmd.pose_time) * 1e3)
            self.self_stopped = False
            self.stopped = cmd.stop
        rep = Reply(self.id, cmd.seq, time.time(), state.odom_x, state.odom_y, state.odom_theta,
                    state.pos_left, state.pos_right, watchdog=False, stopped=cmd.stop)
        return Accepted(cmd, encode_reply(rep, self._key))

    def watchdog(self, mono: float) -> bool:
        """True once when no valid frame arrived within ``cmd_timeout`` at monotonic ``mono`` (s).

        The caller then zeroes the wheels.  A robot never commanded is
        stopped already and this does not count as a watchdog stop.
        """
        with self.lock:
            if self.self_stopped or self.last_valid_mono is None:
                return False
            if mono - self.last_valid_mono <= self.cmd_timeout:
                return False
            self.self_stopped = True
            self.watchdog_stops += 1
            return True

    def watchdog_since(self, mono: float, last_valid: float | None) -> bool:
        """:meth:`watchdog` judged on ``last_valid`` (monotonic s), the last valid arrival as seen earlier.

        For a process that was stalled: frames read after the stall must not
        make up for the time it could not read them.  Trips (once) when
        ``mono - last_valid > cmd_timeout``, whatever arrived since.
        """
        with self.lock:
            if self.self_stopped or last_valid is None or mono - last_valid <= self.cmd_timeout:
                return False
            self.self_stopped = True
            self.watchdog_stops += 1
            return True

    def summary(self) -> dict:
        """Counts, latency and times, JSON-ready."""
        with self.lock:
            return {
                "frames_accepted": self.accepted,
                "frames_rejected": sum(self.rejected.values()),
                "rejected_by_reason": dict(self.rejected),
                "watchdog_stops": self.watchdog_stops,
                "latency_ms": self.latency.summary(),
                "last_valid_time": self.last_valid_time,
                "last_command_time": self.last_command_time,
                "self_stopped": self.self_stopped,
            }


def bind_link_socket(robot_id: str, host: str, port: int) -> socket.socket:
    """A UDP socket bound to the robot's link address, with a 0.1 s receive timeout.

    Raises
    ------
    OSError
        One line naming the robot and the address.
    """
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)[0]
        sock = socket.socket(family, kind, proto)
    except OSError as e:
        raise OSError(f"robot {robot_id}: cannot bind UDP {host}:{port}: {e.strerror or e}") from None
    try:
        sock.bind(addr)
    except OSError as e:
        sock.close()
        raise OSError(f"robot {robot_id}: cannot bind UDP {host}:{port}: {e.strerror or e}") from None
    sock.settimeout(0.1)
    return sock


def serve(agent: Agent, sock: socket.socket, read_state: Callable[[], object],
          apply: Callable[[Command], None], stop: threading.Event,
          on_reject: Callable[[LinkError, tuple], None] | None = None) -> None:
    """Thread body: receive frames on ``sock`` until ``stop``; apply accepted ones and reply.

    Parameters
    ----------
    agent : Agent
        Verifies and counts.
    sock : socket.socket
        From :func:`bind_link_socket`.
    read_state : callable
        Returns the base's current state (for the reply's odometry).
    apply : callable
        Called with each accepted command, before the reply is sent.
    stop : threading.Event
        Ends the loop (within the socket's 0.1 s timeout).
    on_reject : callable, optional
        Called with the LinkError and the sender's address.
    """
    while not stop.is_set():
        try:
            data, addr = sock.recvfrom(2048)
        except (TimeoutError, socket.timeout):
            continue
        except OSError:
            if stop.is_set():
                return
            time.sleep(0.01)  # a transient socket error: do not spin
            continue
        now, mono = time.time(), time.monotonic()
        res = agent.handle(data, read_state(), now, mono)
        if isinstance(res, LinkError):
            if on_reject is not None:
                on_reject(res, addr)
            continue
        apply(res.command)
        try:
            sock.sendto(res.reply, addr)
        except OSError:
            pass  # the bridge's socket is gone; its next frame gets the next reply
