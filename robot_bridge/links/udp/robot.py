"""The ``udp`` link's robot side: verify frames, drive the base, reply, self-stop.

The same code runs in ``robot-bridge agent`` on a robot's onboard computer
and in the sim robot (:mod:`sim_robot.node`).  Two layers, named apart:

* :class:`CommandGate`: the link logic without sockets or base.
  :meth:`CommandGate.handle` verifies a datagram (tag, robot id, replay
  window) and returns the accepted command and its reply frame, counting
  rejects by reason; :meth:`CommandGate.watchdog` decides the self-stop.
* :class:`RobotEnd`: one robot's end of the link, a gate in front of a base,
  served on a socket (:meth:`RobotEnd.serve`), with its log and counters;
  :func:`run_watchdog` checks the ends' watchdogs.

The base's state (for the reply's odometry) is any object with the fields
``odom_x``, ``odom_y`` (m), ``odom_theta``, ``pos_left``, ``pos_right``
(rad): a :class:`sim_robot.base.BaseState`, or the Kobuki's
:class:`robot_bridge.links.kobuki.driver.KobukiOdometry`.

Latency: for every accepted command frame that is not a keepalive and has
``pose_time > 0``, ``arrival wall time - pose_time`` (ms) is recorded: the
system's pose-capture-to-command-arrival latency.
"""

from __future__ import annotations

import hmac
import math
import socket
import struct
import threading
import time
from collections import Counter
from typing import NamedTuple

from adp_service.latency import LatencyStats  # the gate's stats type, re-exported
from adp_service.runtime import Counters, EventLog, RejectLog

from .codec import (  # with its layouts, checks and keyed HMAC state (the _ names)
    _CMD,
    _REPLY,
    COMMAND_MAGIC,
    COMMAND_SIZE,
    FLAG_KEEPALIVE,
    FLAG_STOP,
    FLAG_STOPPED,
    REPLY_MAGIC,
    TAG_SIZE,
    VERSION,
    Command,
    LinkError,
    ReplayGuard,
    Reply,
    _check_key,
    _id_bytes,
    _key_pads,
    _pads_tag,
    decode_command,
    encode_reply,
)
from .sockets import udp_socket

__all__ = [
    "LatencyStats",
    "Accepted",
    "CommandGate",
    "RobotEnd",
    "bind_link_socket",
    "recv_datagram",
    "run_watchdog",
]

_WATCHDOG_PERIOD = 0.01  # s between watchdog checks

# The gate's fast path on a well-formed frame packs and unpacks the codec's own layouts
# (docs/link-protocol.md); tests/unit/test_robot_end.py holds its frames byte-equal to the codec's.
_CMD_HEAD = COMMAND_MAGIC + bytes([VERSION])
_isfinite = math.isfinite
_new_tuple = tuple.__new__  # a Command without its generated __new__'s Python frame


_REPLY_TAIL = struct.Struct("!Qd")  # a reply's seq and robot_time, after its 40-byte head
ODOMETRY = struct.Struct("!5d")
"""The packing of a reply's odometry (x, y, theta, pos_left, pos_right) that
:meth:`CommandGate.reply_packed` takes: five big-endian IEEE doubles, 40 bytes."""
_ODOMETRY_SIZE = ODOMETRY.size
_compare_digest = hmac.compare_digest


def _pads(key: bytes) -> tuple | None:
    """HMAC-SHA256 under ``key`` as its two hashed pads (the codec's :func:`_key_pads`, which
    the host end signs with too); None for a key the codec refuses (its frames then take the
    codec's path, which raises as it always did)."""
    try:
        _check_key(key)
    except ValueError:
        return None
    return _key_pads(key)


def _id_raw(robot_id: str) -> bytes | None:
    """The id as the frames carry it (the codec's ``_id_bytes``), or None for an id the codec
    refuses."""
    try:
        return _id_bytes(robot_id)
    except LinkError:
        return None


class Accepted(NamedTuple):
    """An accepted command and the reply frame to send back."""

    command: Command
    reply: bytes


class CommandGate:
    """What one robot's end of the UDP link lets through: verified frames, counted rejects.

    Thread-safe; no socket, no base.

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
            raise ValueError(
                f"robot {robot_id}: frame window {window:g} s exceeds the watchdog's "
                f"cmd_timeout {cmd_timeout:g} s"
            )
        self.id = robot_id
        self._key = key
        self.cmd_timeout = cmd_timeout
        self.lock = threading.Lock()
        self.guard = ReplayGuard(window, self.lock)  # one lock: the fast path checks under it
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.latency = LatencyStats()
        self.last_valid_mono: float | None = None  # monotonic arrival of the last accepted frame, s
        self.last_valid_time: float | None = None  # the same, Unix s
        self.last_command_time: float | None = None  # last accepted non-keepalive frame, Unix s
        self.self_stopped = True  # stopped by the watchdog (or never commanded)
        self.stopped = True  # the last accepted frame had the stop flag
        self.watchdog_stops = 0
        self._raw_id = _id_raw(robot_id)
        self._pads = _pads(key) if self._raw_id is not None else None
        if self._raw_id is not None:  # a reply's first 40 bytes, by its stopped flag
            self._heads = tuple(
                _REPLY.pack(REPLY_MAGIC, VERSION, f, 0, self._raw_id, 0, *[0.0] * 6)[:40]
                for f in (0, FLAG_STOPPED)
            )

    def handle(self, data: bytes, state, now: float, mono: float) -> Accepted | LinkError:
        """Verify one datagram received at ``now`` (Unix s) / ``mono`` (monotonic s).

        ``state`` is the base's state for the reply's odometry (see the module
        docstring).  Returns the accepted command with its reply, or the
        LinkError (already counted).
        """
        cmd = self.verify(data, now, mono)
        if isinstance(cmd, LinkError):
            return cmd
        reply = self.reply(
            cmd.seq,
            cmd.stop,
            state.odom_x,
            state.odom_y,
            state.odom_theta,
            state.pos_left,
            state.pos_right,
        )
        return Accepted(cmd, reply)

    def handle_packed(
        self, data: bytes, now: float, mono: float, odometry: bytes
    ) -> Accepted | LinkError:
        """:meth:`handle` with the reply's odometry packed (:data:`ODOMETRY`, five finite
        values, as :meth:`sim_robot.base.FleetBase.odometry_packed` keeps them): the same
        command, counts, latency and reply bytes, or the same LinkError (counted).

        A well-formed frame (:meth:`_fields`) is counted and answered here in one piece, the
        steps of :meth:`verify` and :meth:`reply_packed` inline (the sim fleet answers some
        12 000 frames a second at N = 100); anything else takes :meth:`verify`'s path.
        """
        fields = self._fields(data) if len(odometry) == _ODOMETRY_SIZE else None
        if fields is not None:
            flags, seq, st, pt, wl, wr = fields
            stop = (flags & FLAG_STOP) != 0
            keepalive = (flags & FLAG_KEEPALIVE) != 0
            with self.lock:
                try:  # raises as the codec's call does
                    self.guard.check_locked(seq, st, now)
                except LinkError as e:
                    self.rejected[e.reason] += 1
                    return e
                self.accepted += 1
                self.last_valid_mono, self.last_valid_time = mono, now
                if not keepalive:
                    self.last_command_time = now
                    if pt > 0.0:
                        self.latency.add((now - pt) * 1e3)
                self.self_stopped = False
                self.stopped = stop
            body = self._heads[1 if stop else 0] + _REPLY_TAIL.pack(seq, time.time()) + odometry
            cmd = _new_tuple(Command, (self.id, seq, st, pt, wl, wr, stop, keepalive))
            return _new_tuple(Accepted, (cmd, body + self._tag(body)))
        got = self.verify(data, now, mono)
        if isinstance(got, LinkError):
            return got
        return Accepted(got, self.reply_packed(got.seq, got.stop, odometry))

    def verify(self, data: bytes, now: float, mono: float) -> Command | LinkError:
        """:meth:`handle` without the reply: the accepted command (counted, the watchdog fed,
        the latency recorded), or the LinkError (counted)."""
        try:
            cmd = self.decode(data, now)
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
        return cmd

    def decode(self, data: bytes, now: float) -> Command:
        """:func:`~robot_bridge.links.udp.codec.decode_command` under this gate's key, id and
        replay guard at ``now`` (Unix s): the same command or the same LinkError.

        A well-formed frame is checked here on the precomputed key pads and id (no per-frame key
        or id checks); anything else goes to the codec, which finds and names what is wrong.
        """
        fields = self._fields(data)
        if fields is not None:
            flags, seq, st, pt, wl, wr = fields
            self.guard.check(seq, st, now)  # raises as the codec's call does
            stop, keepalive = bool(flags & FLAG_STOP), bool(flags & FLAG_KEEPALIVE)
            return _new_tuple(Command, (self.id, seq, st, pt, wl, wr, stop, keepalive))
        return decode_command(data, self._key, self.id, self.guard, now)

    def _fields(self, data) -> tuple | None:
        """(flags, seq, send_time, pose_time, w_left, w_right) of ``data`` when it is a command
        frame of this gate's robot, well formed, signed under its key and with finite values;
        None for anything else (the codec's path then finds and names what is wrong)."""
        if (
            self._pads is None
            or type(data) is not bytes
            or len(data) != COMMAND_SIZE
            or data[:5] != _CMD_HEAD
            or not _compare_digest(self._tag(data[:-TAG_SIZE]), data[-TAG_SIZE:])
        ):
            return None
        _, _, flags, _, rid, seq, st, pt, wl, wr = _CMD.unpack_from(data)
        if rid != self._raw_id or not (
            _isfinite(st) and _isfinite(pt) and _isfinite(wl) and _isfinite(wr)
        ):
            return None
        return flags, seq, st, pt, wl, wr

    def _tag(self, body: bytes) -> bytes:
        """HMAC-SHA256 of ``body`` under this gate's key (its pads: :func:`_pads`)."""
        return _pads_tag(self._pads, body)  # type: ignore[arg-type]

    def reply(
        self,
        seq: int,
        stopped: bool,
        odom_x: float,
        odom_y: float,
        odom_theta: float,
        pos_left: float,
        pos_right: float,
    ) -> bytes:
        """The signed reply frame to command ``seq``, stamped now: byte for byte
        :func:`~robot_bridge.links.udp.codec.encode_reply` of ``Reply(id, seq, time.time(),
        odometry (m, m, rad), wheel angles (rad), watchdog=False, stopped)``, and raising as it
        does (a non-finite value)."""
        t = time.time()
        if (
            self._pads is not None
            and _isfinite(odom_x)
            and _isfinite(odom_y)
            and _isfinite(odom_theta)
            and _isfinite(pos_left)
            and _isfinite(pos_right)
        ):
            odometry = ODOMETRY.pack(odom_x, odom_y, odom_theta, pos_left, pos_right)
            return self._signed_reply(seq, stopped, t, odometry)
        rep = Reply(
            self.id, seq, t, odom_x, odom_y, odom_theta, pos_left, pos_right, False, stopped
        )
        return encode_reply(rep, self._key)

    def reply_packed(self, seq: int, stopped: bool, odometry: bytes) -> bytes:
        """:meth:`reply` with the odometry already packed (:data:`ODOMETRY`, five finite
        values: a base that keeps them packed, as :meth:`sim_robot.base.FleetBase.odometry_packed`
        does, saves their unpacking and packing per frame): the same bytes."""
        if self._pads is None or len(odometry) != ODOMETRY.size:
            return self.reply(seq, stopped, *ODOMETRY.unpack(odometry))
        return self._signed_reply(seq, stopped, time.time(), odometry)

    def _signed_reply(self, seq: int, stopped: bool, t: float, odometry: bytes) -> bytes:
        body = self._heads[1 if stopped else 0] + _REPLY_TAIL.pack(seq, t) + odometry
        return body + self._tag(body)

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
        """:meth:`watchdog` judged on ``last_valid`` (monotonic s), the last valid arrival as seen
        earlier.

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


class RobotEnd:
    """One robot's end of the UDP link: a :class:`CommandGate` in front of a base.

    Parameters
    ----------
    robot_id : str
        The robot this end answers for.
    key : bytes
        Its link key.
    cmd_timeout : float
        The watchdog: no valid frame for this long (s) and the base is halted.
    window : float, optional
        Frames sent further than this (s) from the robot's clock are refused;
        at most ``cmd_timeout``, which it is when None (see :class:`CommandGate`).
    base
        What is driven: ``state()`` (odometry fields, see the module
        docstring), ``apply(Command)``, ``halt()``,
        ``summary() -> dict``.
    link_key : str
        Counter key of the frames received (``udp/{host}:{port}``).
    log, counters, rejects
        The node's event log, counters and throttled reject log.
    """

    def __init__(
        self,
        robot_id: str,
        key: bytes,
        cmd_timeout: float,
        base,
        link_key: str,
        log: EventLog,
        counters: Counters,
        rejects: RejectLog,
        window: float | None = None,
    ):
        self.id = robot_id
        self.gate = CommandGate(robot_id, key, cmd_timeout, window)
        self.base = base
        self.link_key = link_key
        self.log, self.counters, self.rejects = log, counters, rejects

    def _apply(self, cmd: Command) -> None:
        self.counters.ok(self.link_key)
        self.base.apply(cmd)

    def _on_reject(self, e, addr) -> None:
        self.rejects.reject(
            self.link_key, e.reason, f"{e.detail} (from {addr[0]}:{addr[1]})", robot=self.id
        )

    def serve(self, sock: socket.socket, halt: threading.Event) -> None:
        """Thread body: frames from ``sock`` (from :func:`bind_link_socket`) answered
        (:meth:`answer`) until ``halt`` (within the socket's 0.1 s timeout)."""
        while not halt.is_set():
            got = recv_datagram(sock, pause=0.01)
            if got is not None:
                self.answer(sock, *got)

    def answer(self, sock: socket.socket, data: bytes, addr) -> float | None:
        """Judge one datagram from ``addr`` just read from ``sock`` (:meth:`receive`) and send
        an accepted frame's reply back; returns its monotonic arrival (s), None for a reject."""
        mono = time.monotonic()
        reply = self.receive(data, addr, time.time(), mono)
        if reply is None:
            return None
        try:
            sock.sendto(reply, addr)
        except OSError:
            pass  # the bridge's socket is gone; its next frame gets the next reply
        return mono

    def receive(self, data: bytes, addr, now: float, mono: float) -> bytes | None:
        """One datagram from ``addr`` received at ``now`` (Unix s) / ``mono`` (monotonic s): the
        base driven by an accepted command, whose reply frame is returned; None (counted,
        logged) for a reject."""
        res = self.gate.handle(data, self.base.state(), now, mono)
        if isinstance(res, LinkError):
            self._on_reject(res, addr)
            return None
        self._apply(res.command)
        return res.reply

    def watchdog(self, mono: float) -> bool:
        """Halt the base once when no valid frame came within the timeout at monotonic
        ``mono`` (s)."""
        if not self.gate.watchdog(mono):
            return False
        self.base.halt()
        self.log.log(
            "watchdog",
            f"no valid frame for {self.gate.cmd_timeout} s: robot stopped itself",
            level="warn",
            robot=self.id,
        )
        return True

    def last_valid(self) -> float | None:
        """Monotonic arrival of the last accepted frame (s), or None."""
        with self.gate.lock:
            return self.gate.last_valid_mono

    def summary(self) -> dict:
        """The gate's counts and latency with the base's own summary, JSON-ready."""
        out = self.gate.summary()
        out.update(self.base.summary())
        return out


def run_watchdog(
    ends: list[RobotEnd], halt: threading.Event, period: float = _WATCHDOG_PERIOD
) -> None:
    """Thread body: check every end's watchdog each ``period`` s until ``halt``."""
    while not halt.wait(period):
        now = time.monotonic()
        for e in ends:
            e.watchdog(now)


def bind_link_socket(robot_id: str, host: str, port: int) -> socket.socket:
    """A UDP socket bound to the robot's link address, with a 0.1 s receive timeout.

    Raises
    ------
    OSError
        One line naming the robot and the address.
    """
    sock = udp_socket(robot_id, host, port, bind=True)
    sock.settimeout(0.1)
    return sock


def recv_datagram(sock: socket.socket, pause: float = 0.0) -> tuple[bytes, tuple] | None:
    """One datagram from ``sock`` and its sender's address, or None when there is none now:
    the socket's timeout passed, a non-blocking socket is drained, or a socket error (a
    refused earlier reply, a closed socket), after which it first waits ``pause`` s so that a
    caller's loop does not spin on a lasting error."""
    try:
        return sock.recvfrom(2048)
    except (TimeoutError, BlockingIOError):
        return None
    except OSError:
        if pause:
            time.sleep(pause)
        return None
