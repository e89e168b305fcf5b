"""The ``udp`` link's host side: authenticated command frames to the robot's agent, replies back.

Frames and replies are :mod:`robot_bridge.links.udp.codec`'s (``docs/link-protocol.md``);
loss and RTT are :class:`~robot_bridge.meter.LinkMeter`'s.  Every frame gets
a fresh sequence number from a :class:`~robot_bridge.links.udp.codec.SequenceCounter`
(wall clock in nanoseconds at start, then +1), so a restarted bridge is
accepted by a robot that remembers the old run's numbers.
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from collections.abc import Callable

from adp_service.config import RobotConfig

from ...meter import LinkMeter, MeterUnderLock
from ..base import Frame, RobotLink
from .codec import HostCodec, LinkError, Reply, SequenceCounter
from .keys import resolve_key
from .sockets import udp_socket

__all__ = ["UdpLink", "SharedSocket", "open_link_socket", "open_link"]

_NOTE_INTERVAL = (
    10.0  # s between link-error events of one kind: a robot switched off must not flood the log
)


def _recv_failed(rejects, key: str, e: OSError, robot: str = "") -> None:
    """A receive error on ``key``, logged throttled."""
    rejects.note(
        "link_error", key, "recv", f"receive failed: {e.strerror or e}", robot, _NOTE_INTERVAL
    )


def open_link_socket(robot: RobotConfig) -> socket.socket:
    """A non-blocking UDP socket connected to the robot's (host, port).

    Raises
    ------
    OSError
        With a one-line message naming the robot and address.
    """
    return udp_socket(robot.id, robot.link.host, robot.link.port, bind=False)


class UdpLink(MeterUnderLock, RobotLink):
    """The bridge's end of one robot's UDP link.

    Parameters
    ----------
    robot : RobotConfig
        Id and ``link.host``/``link.port``.
    key : bytes
        The robot's HMAC key.
    reply_timeout : float
        A frame unanswered this long (s) counts as lost.
    rejects : RejectLog
        Counts valid replies (``ok``) and refused ones under :attr:`key`.
    """

    kind = "udp"

    def __init__(
        self,
        robot: RobotConfig,
        key: bytes,
        reply_timeout: float,
        rejects,
        shared: SharedSocket | None = None,
    ):
        self.id = robot.id
        self.key = f"udp/{robot.link.host}:{robot.link.port}"
        self.codec = HostCodec(key, robot.id)
        self.rejects = rejects
        self.shared = shared
        if shared is None:
            self.sock = open_link_socket(robot)
            self._addr: tuple | None = None  # connected: send()
        else:
            self.sock, self._addr = shared.add(self, robot)
        self._send, self._sendto = self.sock.send, self.sock.sendto
        self.seq = SequenceCounter()
        self.meter = LinkMeter(reply_timeout)
        # bound once: a fleet's sender calls them for every robot of every frame
        self._next_seq, self._command, self._on_sent = (
            self.seq.next,
            self.codec.command,
            self.meter.on_sent,
        )
        self._reply_seq, self._on_reply = self.codec.reply_seq, self.meter.on_reply
        self.lock = threading.Lock()
        self._odom: bytes | None = None  # the newest valid reply, decoded when reported
        self._odom_seq = -1

    def describe(self) -> str:
        return self.key.replace("/", " ", 1)

    def send(self, frame: Frame) -> None:
        with self.lock:
            seq = self._next_seq()
            data = self._command(
                seq,
                time.time(),
                frame.pose_time,
                frame.w_left,
                frame.w_right,
                frame.stop,
                frame.keepalive,
            )
            if self._addr is None:  # OSError to the caller, which counts it
                self._send(data)
            else:
                self._sendto(data, self._addr)
            self._on_sent(seq, time.monotonic())

    def poll(self, timeout: float) -> None:
        if self.shared is not None:
            self.shared.poll(timeout)
        elif select.select([self.sock], [], [], max(0.0, timeout))[0]:
            self.read_replies()

    def read_replies(self) -> None:
        """Read every queued reply: match RTT, keep the newest odometry, count rejects."""
        while True:
            try:
                data = self.sock.recv(2048)
            except BlockingIOError:
                return
            except (
                ConnectionRefusedError
            ):  # ICMP port unreachable: nothing listens on the robot port
                self.rejects.note(
                    "link_error",
                    self.key,
                    "unreachable",
                    "robot port unreachable",
                    self.id,
                    interval=_NOTE_INTERVAL,
                )
                continue
            except OSError as e:
                _recv_failed(self.rejects, self.key, e, self.id)
                return
            self.take_reply(data, time.monotonic())

    def take_reply(self, data: bytes, now: float) -> None:
        """One datagram from the robot, received at monotonic ``now`` (s): match its RTT and
        keep the newest odometry, or count the reject."""
        if self.accept_reply(data, now):
            self.rejects.counters.ok(self.key)

    def accept_reply(self, data: bytes, now: float) -> bool:
        """:meth:`take_reply` but for counting a valid reply (``ok``): whether it was one (a
        caller reading many counts them together)."""
        try:
            seq = self._reply_seq(data)
            with self.lock:
                self._on_reply(seq, now)
                if seq > self._odom_seq:
                    self._odom, self._odom_seq = data, seq
        except LinkError as e:
            with self.lock:
                self.meter.on_reject(e.reason)
            self.rejects.reject(self.key, e.reason, e.detail, robot=self.id)
            return False
        return True

    @property
    def odom(self) -> Reply | None:
        """The newest valid reply (the highest sequence number), or None before any."""
        with self.lock:
            data = self._odom
        return None if data is None else self.codec.reply(data)

    def odometry(self) -> dict | None:
        """The newest reply's fields but its robot and seq, or None before any."""
        o = self.odom
        if o is None:
            return None
        return {k: v for k, v in o._asdict().items() if k not in ("robot", "seq")}

    def close(self) -> None:
        if self.shared is None:
            self.sock.close()


def open_link(
    robot: RobotConfig, bridge, run_dir, rejects, session=None, shared: SharedSocket | None = None
) -> UdpLink:
    """The registry's opener (:data:`robot_bridge.links.base.KINDS`): key, then link (on the
    bridge's ``shared`` socket when given)."""
    return UdpLink(robot, resolve_key(robot, run_dir), bridge.reply_timeout, rejects, shared)


_SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29)  # Linux's number where Python has none
_TIMEVAL = struct.Struct("@qq")  # struct timeval: s, us
_unpack_timeval = _TIMEVAL.unpack_from
_SOL_SOCKET = socket.SOL_SOCKET
_CMSG_SIZE = socket.CMSG_SPACE(_TIMEVAL.size)
_SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)


def _big_buffer(sock: socket.socket, size: int = 4 << 20) -> None:
    """A receive buffer for a fleet's replies read in batches (beyond rmem_max when allowed)."""
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_RCVBUFFORCE, size)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)


class SharedSocket:
    """One UDP socket for the links to many robots (one per address family in use): frames go
    out with ``sendto`` to each robot's own address, replies are handed to the link of the
    address they come from.

    Parameters
    ----------
    rejects : RejectLog
        Counts a datagram from an address no link is for (``udp/shared``, ``unknown_sender``)
        and receive errors.
    """

    key = "udp/shared"

    def __init__(self, rejects):
        self.rejects = rejects
        self.socks: dict[int, socket.socket] = {}
        self.links: dict[tuple, UdpLink] = {}

    def add(self, link: UdpLink, robot: RobotConfig) -> tuple[socket.socket, tuple]:
        """Serve ``link`` (robot ``robot``) on this socket: the socket and the robot's address.

        Raises
        ------
        OSError
            One line naming the robot and the address (it cannot be resolved, or the socket
            cannot be opened).
        """
        host, port = robot.link.host, robot.link.port
        try:
            family, kind, proto, _, addr = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)[0]
            sock = self.socks.get(family)
            if sock is None:
                sock = socket.socket(family, kind, proto)
                sock.setblocking(False)
                _big_buffer(sock)
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMP, 1)
                self.socks[family] = sock
        except OSError as e:
            raise OSError(
                f"robot {robot.id}: cannot open UDP link to {host}:{port}: {e.strerror or e}"
            ) from None
        self.links[addr[:2]] = link
        return sock, addr

    def poll(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for replies and hand every queued one to its link; how many
        datagrams were read."""
        ready = select.select(list(self.socks.values()), [], [], max(0.0, timeout))[0]
        return sum(self.read(s) for s in ready)

    def drain(self, go_on: Callable[[], bool] | None = None) -> int:
        """Hand every reply queued now to its link, without waiting; how many were read.
        ``go_on``: asked after each datagram, the drain stops when it says False (what is left
        waits in the socket's buffer for the next drain, its arrival times kept)."""
        return sum(self.read(s, go_on) for s in list(self.socks.values()))

    def read(self, sock: socket.socket, go_on: Callable[[], bool] | None = None) -> int:
        """Read ``sock`` until empty (or ``go_on()`` is False, asked after each datagram).  Each
        reply is matched at its arrival in the kernel (its receive timestamp), not when it is
        read: reading in batches keeps the RTT exact.  The valid replies are counted (``ok``)
        once per link and batch, all links in one call."""
        n = 0
        oks: dict[UdpLink, int] = {}
        try:
            n = self._read(sock, oks, go_on)
        finally:
            if oks:
                self.rejects.counters.ok_each({link.key: k for link, k in oks.items()})
        return n

    def _read(self, sock: socket.socket, oks: dict, go_on: Callable[[], bool] | None) -> int:
        n = 0
        recvmsg, get = sock.recvmsg, self.links.get
        monotonic = time.monotonic
        # monotonic minus wall clock, read once a batch: a kernel stamp (wall clock) is then
        # a monotonic time in one addition; never later than the datagram's read
        offset = monotonic() - time.time()
        while True:
            try:
                data, anc, _, addr = recvmsg(2048, _CMSG_SIZE)
            except BlockingIOError:
                return n
            except ConnectionRefusedError:
                continue  # an ICMP error queued on the socket: the links count their losses
            except OSError as e:
                _recv_failed(self.rejects, self.key, e)
                return n
            n += 1
            link = get(addr) if len(addr) == 2 else get(addr[:2])
            if link is None:
                self.rejects.reject(
                    self.key, "unknown_sender", f"a datagram from {addr[0]}:{addr[1]}"
                )
                continue
            now = monotonic()
            if anc:  # the buffer holds one control message: the receive timestamp
                level, kind, stamp = anc[0]
                if level == _SOL_SOCKET and kind == _SO_TIMESTAMP and len(stamp) >= 16:
                    sec, usec = _unpack_timeval(stamp)
                    at = offset + (sec + usec * 1e-6)
                    if at < now:
                        now = at
            if link.accept_reply(data, now):
                oks[link] = oks.get(link, 0) + 1
            if go_on is not None and not go_on():
                return n

    def close(self) -> None:
        for s in self.socks.values():
            s.close()
        self.socks.clear()
