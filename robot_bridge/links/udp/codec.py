"""The ``udp`` link's codec: authenticated UDP frames, no sockets, no files.

Two fixed-size frames, big-endian (network order), documented byte by byte
in ``docs/link-protocol.md``:

* a **command** frame (host -> robot, 112 bytes): wheel speeds, a stop and a
  keepalive flag, the sequence number and send time, and the capture time of
  the pose the command answers;
* a **reply** frame (robot -> host, 128 bytes): the echoed sequence number,
  the robot's clock, its wheel odometry and status flags.

Every frame ends in an HMAC-SHA256 tag over all bytes before it, under the
robot's own key.  Decoders raise :class:`LinkError` whose ``reason`` is one
of :data:`REASONS`; they never raise anything else, whatever the bytes.

Replay protection is the receiver's :class:`ReplayGuard`: the sequence
number must exceed the last accepted one and the send time must be within
a window of the receiver's clock.  :class:`SequenceCounter` starts at the
wall clock in nanoseconds, so a restarted bridge continues above every
sequence number its previous run used (see ``docs/link-protocol.md``).

Keys are bytes of at least :data:`MIN_KEY_BYTES`, never put into a message;
the key files are read by :mod:`robot_bridge.links.udp.keys`.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import itertools
import math
import struct
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from ..base import LinkError

try:  # OpenSSL's HMAC object itself: hmac.HMAC wraps it in Python-level copy/update/digest
    from _hashlib import hmac_new as _openssl_hmac
except ImportError:  # pragma: no cover - a Python built without OpenSSL's hashlib
    _openssl_hmac = None

__all__ = [
    "VERSION",
    "COMMAND_MAGIC",
    "REPLY_MAGIC",
    "COMMAND_SIZE",
    "REPLY_SIZE",
    "TAG_SIZE",
    "MIN_KEY_BYTES",
    "FLAG_STOP",
    "FLAG_KEEPALIVE",
    "FLAG_WATCHDOG",
    "FLAG_STOPPED",
    "REASONS",
    "LinkError",
    "Command",
    "Reply",
    "ReplayGuard",
    "SequenceCounter",
    "encode_command",
    "decode_command",
    "encode_reply",
    "decode_reply",
    "HostCodec",
]

VERSION = 1
COMMAND_MAGIC = b"ADPC"
REPLY_MAGIC = b"ADPR"
TAG_SIZE = 32
MIN_KEY_BYTES = 16
ID_SIZE = 32

FLAG_STOP = 0x01
"""Command flag: stop now, whatever the wheel fields say."""
FLAG_KEEPALIVE = 0x02
"""Command flag: a repeat of the last command, sent to keep the robot's watchdog fed."""
FLAG_WATCHDOG = 0x01
"""Reply flag: the robot has stopped itself (no valid frame within its timeout)."""
FLAG_STOPPED = 0x02
"""Reply flag: the robot is stopped on command (the last frame had the stop flag)."""

REASONS = (
    "truncated",
    "bad_length",
    "bad_magic",
    "bad_version",
    "bad_tag",
    "wrong_robot",
    "non_finite",
    "replay",
    "stale_time",
)
"""Every ``LinkError.reason``, in the order the checks run."""

# magic, version, flags, reserved, robot id, seq, send_time, pose_time, w_left, w_right
_CMD = struct.Struct("!4sBBH32sQdddd")
# magic, version, flags, reserved, robot id, seq, robot_time, x, y, theta, pos_left, pos_right
_REPLY = struct.Struct("!4sBBH32sQdddddd")
# a command's body in two: its head (magic to robot id, 40 bytes) and the rest (seq to w_right)
_CMD_HEAD = struct.Struct("!4sBBH32s")
_CMD_TAIL = struct.Struct("!Qdddd")
COMMAND_SIZE = _CMD.size + TAG_SIZE
REPLY_SIZE = _REPLY.size + TAG_SIZE
_U64_MAX = 2**64 - 1


class Command(NamedTuple):
    """A wheel command, host -> robot.

    Attributes
    ----------
    robot : str
        Robot id (ASCII, at most 32 bytes).
    seq : int
        Sequence number, uint64, strictly increasing per sender.
    send_time : float
        Sender's wall clock at sending, Unix seconds.
    pose_time : float
        Capture time of the pose the command answers, Unix seconds; 0 if none.
    w_left, w_right : float
        Wheel speeds, rad/s.
    stop : bool
        Stop now; the robot ignores the wheel fields.
    keepalive : bool
        A repeat of the previous command (not a new control decision).
    """

    robot: str
    seq: int
    send_time: float
    pose_time: float
    w_left: float
    w_right: float
    stop: bool = False
    keepalive: bool = False


class Reply(NamedTuple):
    """The robot's answer to an accepted command.

    Attributes
    ----------
    robot : str
        Robot id.
    seq : int
        The sequence number of the command answered.
    robot_time : float
        Robot's wall clock when replying, Unix seconds.
    x, y, theta : float
        Wheel odometry pose: metres, metres, radians (not wrapped).
    pos_left, pos_right : float
        Accumulated wheel angles, radians.
    watchdog : bool
        The robot has stopped itself: no valid frame within its timeout.
    stopped : bool
        The robot is stopped on command.
    """

    robot: str
    seq: int
    robot_time: float
    x: float
    y: float
    theta: float
    pos_left: float
    pos_right: float
    watchdog: bool = False
    stopped: bool = False


@functools.lru_cache(maxsize=4096)  # a fleet's keys, each keyed once
def _keyed(key: bytes):
    """HMAC-SHA256 keyed with ``key`` and nothing fed yet: each tag is a copy of it (the key's
    pads hashed once, not per datagram; the same tag as ``hmac.new(key, body, sha256)``).

    OpenSSL's own HMAC object where there is one: the same ``copy``, ``update`` and ``digest``
    as :class:`hmac.HMAC`, without its Python layer (half a microsecond a datagram on a slow
    host, both ways)."""
    if _openssl_hmac is not None:
        try:
            return _openssl_hmac(key, digestmod="sha256")
        except ValueError:  # pragma: no cover - an OpenSSL without sha256 (FIPS builds have it)
            pass
    return hmac.new(key, digestmod=hashlib.sha256)


_IPAD = bytes(x ^ 0x36 for x in range(256))  # translate tables: each key byte XOR the pad
_OPAD = bytes(x ^ 0x5C for x in range(256))


def _key_pads(key: bytes) -> tuple:
    """HMAC-SHA256 under ``key`` as two hash states, its inner and outer pads hashed once
    (RFC 2104: a key longer than the 64-byte block is hashed first).  A tag is ``outer.copy()``
    fed the digest of ``inner.copy()`` fed the message: :func:`_tag`'s bytes, with two plain
    hash copies a datagram, cheaper than one copy of an HMAC object (OpenSSL's carries both
    digests' contexts and its own)."""
    k = bytes(key)
    if len(k) > 64:
        k = hashlib.sha256(k).digest()
    k = k.ljust(64, b"\0")
    return hashlib.sha256(k.translate(_IPAD)), hashlib.sha256(k.translate(_OPAD))


def _pads_tag(pads: tuple, body) -> bytes:
    """HMAC-SHA256 of ``body`` on a key's two hashed pads (:func:`_key_pads`)."""
    h = pads[0].copy()
    h.update(body)
    o = pads[1].copy()
    o.update(h.digest())
    return o.digest()


def _tag(key: bytes, body: bytes) -> bytes:
    h = _keyed(bytes(key)).copy()
    h.update(body)
    return h.digest()


@functools.lru_cache(maxsize=4096)  # the ids of a fleet, each encoded once
def _id_bytes(robot: str) -> bytes:
    try:
        raw = robot.encode("ascii")
    except UnicodeEncodeError:
        raise LinkError("wrong_robot", "robot id is not ASCII") from None
    if not 0 < len(raw) <= ID_SIZE or b"\0" in raw:
        raise LinkError("wrong_robot", f"robot id must be 1-{ID_SIZE} ASCII bytes")
    return raw.ljust(ID_SIZE, b"\0")


def _check_key(key: bytes) -> None:
    if not isinstance(key, (bytes, bytearray)) or len(key) < MIN_KEY_BYTES:
        raise ValueError(f"link key must be at least {MIN_KEY_BYTES} bytes")


def _check_finite(values, names) -> None:
    if all(map(math.isfinite, values)):
        return
    for name, v in zip(names, values):
        if not math.isfinite(v):
            raise LinkError("non_finite", f"{name} is {v}")


def _check_encodable(key: bytes, seq: int, values, names) -> None:
    """What both encoders refuse: a short key, a sequence number outside uint64, a value that is
    not finite."""
    _check_key(key)
    if not 0 <= seq <= _U64_MAX:
        raise ValueError(f"sequence number {seq} outside uint64")
    _check_finite(values, names)


def _open(data: bytes, magic: bytes, size: int, key: bytes, robot: str, what: str) -> tuple:
    """Common checks, cheapest first, after the key's (a ValueError: the caller's mistake, not
    the frame's); returns the unpacked body fields."""
    _check_key(key)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise LinkError("truncated", f"{what}: not a byte string")
    data = bytes(data)
    if len(data) < 5:
        raise LinkError("truncated", f"{what}: {len(data)} bytes, expected {size}")
    if data[:4] != magic:
        raise LinkError("bad_magic", f"{what}: magic {data[:4]!r}, expected {magic!r}")
    if data[4] != VERSION:
        raise LinkError("bad_version", f"{what}: version {data[4]}, expected {VERSION}")
    if len(data) < size:
        raise LinkError("truncated", f"{what}: {len(data)} bytes, expected {size}")
    if len(data) > size:
        raise LinkError("bad_length", f"{what}: {len(data)} bytes, expected {size}")
    body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
    if not hmac.compare_digest(_tag(key, body), tag):
        raise LinkError("bad_tag", f"{what}: authentication tag does not match")
    fields = (_CMD if magic == COMMAND_MAGIC else _REPLY).unpack(body)
    if fields[4] != _id_bytes(robot):
        got = fields[4].rstrip(b"\0").decode("ascii", "replace")
        raise LinkError("wrong_robot", f"{what} for robot {got!r}, this is {robot!r}")
    return fields


def encode_command(cmd: Command, key: bytes) -> bytes:
    """Encode and sign a command frame.

    Parameters
    ----------
    cmd : Command
        The command; all floats must be finite.
    key : bytes
        The robot's link key (at least 16 bytes).

    Returns
    -------
    bytes
        :data:`COMMAND_SIZE` bytes.

    Raises
    ------
    LinkError
        ``non_finite`` for a NaN or infinite field, ``wrong_robot`` for a bad id.
    ValueError
        For a short key or a sequence number outside uint64.
    """
    _check_encodable(key, cmd.seq, cmd[2:6], Command._fields[2:6])
    flags = (FLAG_STOP if cmd.stop else 0) | (FLAG_KEEPALIVE if cmd.keepalive else 0)
    body = _CMD.pack(
        COMMAND_MAGIC,
        VERSION,
        flags,
        0,
        _id_bytes(cmd.robot),
        cmd.seq,
        cmd.send_time,
        cmd.pose_time,
        cmd.w_left,
        cmd.w_right,
    )
    return body + _tag(key, body)


def decode_command(
    data: bytes, key: bytes, robot: str, guard: ReplayGuard | None = None, now: float | None = None
) -> Command:
    """Verify and decode a command frame for ``robot``.

    Checks, in order: length, magic, version, tag, robot id, finite fields,
    then (with ``guard``) sequence and send time, after which the guard
    records the sequence as accepted.

    Parameters
    ----------
    data : bytes
        The datagram.
    key : bytes
        The robot's link key.
    robot : str
        The id this receiver answers to.
    guard : ReplayGuard, optional
        Replay state of this receiver; without it no replay check is made.
    now : float, optional
        Receiver's wall clock, Unix seconds (default: ``time.time()``).

    Raises
    ------
    LinkError
        With ``reason`` in :data:`REASONS`.
    """
    f = _open(data, COMMAND_MAGIC, COMMAND_SIZE, key, robot, "command")
    _, _, flags, _, _, seq, send_time, pose_time, wl, wr = f
    _check_finite((send_time, pose_time, wl, wr), Command._fields[2:6])
    if guard is not None:
        guard.check(seq, send_time, time.time() if now is None else now)
    return Command(
        robot,
        seq,
        send_time,
        pose_time,
        wl,
        wr,
        bool(flags & FLAG_STOP),
        bool(flags & FLAG_KEEPALIVE),
    )


def encode_reply(reply: Reply, key: bytes) -> bytes:
    """Encode and sign a reply frame (:data:`REPLY_SIZE` bytes); raises like
    :func:`encode_command`."""
    _check_encodable(key, reply.seq, reply[2:8], Reply._fields[2:8])
    flags = (FLAG_WATCHDOG if reply.watchdog else 0) | (FLAG_STOPPED if reply.stopped else 0)
    body = _REPLY.pack(
        REPLY_MAGIC, VERSION, flags, 0, _id_bytes(reply.robot), reply.seq, *reply[2:8]
    )
    return body + _tag(key, body)


def decode_reply(data: bytes, key: bytes, robot: str) -> Reply:
    """Verify and decode a reply frame from ``robot``.

    The same checks as :func:`decode_command` up to finite fields, raising like it.  Whether
    the echoed sequence number answers a frame this sender actually sent
    (and is not a replayed old reply) is for the sender to check: see
    :class:`robot_bridge.meter.LinkMeter`.
    """
    f = _open(data, REPLY_MAGIC, REPLY_SIZE, key, robot, "reply")
    flags, seq, vals = f[2], f[5], f[6:12]
    _check_finite(vals, Reply._fields[2:8])
    return Reply(robot, seq, *vals, bool(flags & FLAG_WATCHDOG), bool(flags & FLAG_STOPPED))


_REPLY_HEAD = REPLY_MAGIC + bytes([VERSION])


class HostCodec:
    """One robot's frames at the host, its key and id checked once: :meth:`command` is
    :func:`encode_command` and :meth:`reply` is :func:`decode_reply`, byte for byte and error
    for error (what the short path does not take, they handle).

    Parameters
    ----------
    key : bytes
        The robot's link key (a short one: ValueError).
    robot : str
        The robot's id.
    """

    def __init__(self, key: bytes, robot: str):
        _check_key(key)
        self.key, self.robot = key, robot
        try:
            self._idb: bytes | None = _id_bytes(robot)
        except LinkError:
            self._idb = None  # every frame through the plain functions, which say why
        self._pads = _key_pads(bytes(key))
        self._inner, self._outer = self._pads
        if self._idb is not None:
            # a command's 40-byte head (magic, version, flags, reserved, id) for each of its
            # four flag values, and the inner hash state fed it: a frame packs and hashes its
            # 40 bytes of seq, times and wheel speeds only
            self._heads = [
                _pack_command_head(COMMAND_MAGIC, VERSION, f, 0, self._idb) for f in range(4)
            ]
            self._inner_heads = []
            for head in self._heads:
                h = self._inner.copy()
                h.update(head)
                self._inner_heads.append(h)

    def command(
        self,
        seq: int,
        send_time: float,
        pose_time: float,
        w_left: float,
        w_right: float,
        stop: bool = False,
        keepalive: bool = False,
    ) -> bytes:
        """:func:`encode_command` of ``Command(robot, seq, ...)`` under the key."""
        if (
            self._idb is None
            or not 0 <= seq <= _U64_MAX
            # all four finite: x - x is 0 for a finite x, NaN for an infinite or NaN one
            or (send_time - send_time)
            + (pose_time - pose_time)
            + (w_left - w_left)
            + (w_right - w_right)
            != 0.0
        ):
            cmd = Command(self.robot, seq, send_time, pose_time, w_left, w_right, stop, keepalive)
            return encode_command(cmd, self.key)
        flags = (FLAG_STOP if stop else 0) | (FLAG_KEEPALIVE if keepalive else 0)
        tail = _pack_command_tail(seq, send_time, pose_time, w_left, w_right)
        h = self._inner_heads[flags].copy()
        h.update(tail)
        o = self._outer.copy()
        o.update(h.digest())
        return self._heads[flags] + tail + o.digest()

    def reply(self, data: bytes) -> Reply:
        """:func:`decode_reply` of ``data`` from the robot."""
        f = self._reply_fields(data)
        if f is None:
            return decode_reply(data, self.key, self.robot)
        flags = f[2]
        return Reply(
            self.robot, f[5], *f[6:12], bool(flags & FLAG_WATCHDOG), bool(flags & FLAG_STOPPED)
        )

    def reply_seq(self, data: bytes) -> int:
        """The sequence number ``data``, a reply from the robot, echoes: :meth:`reply`'s checks
        and errors, without building the :class:`Reply` (a bridge decodes the newest one only,
        when it reports it)."""
        f = self._reply_fields(data)
        if f is None:
            return decode_reply(data, self.key, self.robot).seq
        return f[5]

    def _reply_fields(self, data) -> tuple | None:
        """The unpacked fields of ``data`` when it is a reply of this codec's robot, well
        formed, signed under its key and with its six floats finite; None for anything else
        (:func:`decode_reply` then finds and names what is wrong)."""
        if (
            type(data) is not bytes
            or len(data) != REPLY_SIZE
            or not data.startswith(_REPLY_HEAD)
            or self._idb is None
        ):
            return None
        if not _compare_digest(_pads_tag(self._pads, data[:-TAG_SIZE]), data[-TAG_SIZE:]):
            return None
        f = _unpack_reply(data)
        _, _, _, _, idb, _, a, b, c, d, e, g = f
        if idb != self._idb or (a - a) + (b - b) + (c - c) + (d - d) + (e - e) + (g - g) != 0.0:
            return None  # all six finite: x - x is 0 for a finite x, NaN for inf or NaN
        return f


_compare_digest = hmac.compare_digest
_pack_command_head = _CMD_HEAD.pack
_pack_command_tail = _CMD_TAIL.pack
_unpack_reply = _REPLY.unpack_from


class ReplayGuard:
    """The receiver's replay state: last accepted sequence and a clock window.

    A frame is accepted when its sequence number exceeds the last accepted
    one and ``|send_time - now| <= window``.  The sequence check runs first,
    so a replayed frame is reported as ``replay`` even when it is also old.
    Only accepted frames move the state.  Thread-safe.

    Parameters
    ----------
    window : float
        Largest allowed difference between send time and receiver clock, s.
    lock : threading.Lock, optional
        The lock :meth:`check` takes (its own when None): a holder of a shared one (the robot
        end's gate, which counts under it) calls :meth:`check_locked` with it held.
    """

    def __init__(self, window: float = 1.0, lock=None):
        if not (math.isfinite(window) and window > 0.0):
            raise ValueError(f"replay window must be a positive number of seconds, got {window}")
        self.window = float(window)
        self.last_seq: int | None = None
        self._lock = threading.Lock() if lock is None else lock

    def check(self, seq: int, send_time: float, now: float) -> None:
        """Accept ``seq`` sent at ``send_time`` (Unix s) seen at ``now`` (Unix s), or raise
        LinkError."""
        with self._lock:
            self.check_locked(seq, send_time, now)

    def check_locked(self, seq: int, send_time: float, now: float) -> None:
        """:meth:`check` for a caller that holds the guard's lock."""
        if self.last_seq is not None and seq <= self.last_seq:
            raise LinkError("replay", f"sequence {seq} not above the last accepted {self.last_seq}")
        skew = send_time - now
        if abs(skew) > self.window:
            raise LinkError(
                "stale_time",
                f"sent {skew:+.3f} s from the receiver's clock (window {self.window} s)",
            )
        self.last_seq = seq


class SequenceCounter:
    """Strictly increasing uint64 sequence numbers for one sender; thread-safe.

    The first number is the wall clock in nanoseconds at construction, then
    each call adds one.  A restarted sender therefore starts above every
    number its previous run used as long as that run averaged fewer than
    10^9 frames per second, and as long as the wall clock did not step
    backwards between the runs (keep it slewed, e.g. by NTP).

    Parameters
    ----------
    start : int, optional
        First number (default ``time.time_ns()``), for tests.
    """

    def __init__(self, start: int | None = None):
        self.start = time.time_ns() if start is None else int(start)
        if not 0 <= self.start <= _U64_MAX:
            raise ValueError(f"sequence start {self.start} outside uint64")
        self._count = itertools.count(self.start)
        self.next: Callable[[], int] = self._count.__next__
        """The next sequence number (itertools.count's own step: one C call, atomic under the
        GIL, no lock to take for every frame)."""

    @property
    def last(self) -> int | None:
        """The last number handed out, or None before the first."""
        n = int(repr(self._count)[6:-1])  # "count(N)": N, the next number, not consumed
        return n - 1 if n > self.start else None
