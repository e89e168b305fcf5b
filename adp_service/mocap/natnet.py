"""The NatNet wire format (OptiTrack Motive), as far as rigid bodies need it: parse and build.

Every NatNet datagram starts with ``uint16 message_id, uint16 nDataBytes``,
little-endian, followed by ``nDataBytes`` of payload (``sPacket`` in the
SDK's ``NatNetTypes.h``).  This module reads and writes the four messages
a rigid-body client needs:

``NAT_SERVERINFO`` (1), the answer to ``NAT_CONNECT`` (0)
    ``sSender_Server``: ``char szName[256]``, ``uint8 Version[4]``,
    ``uint8 NatNetVersion[4]``, then (NatNet 3.0+ servers)
    ``uint64 HighResClockFrequency``, ``uint16 DataPort``,
    ``bool IsMulticast``, ``uint8 MulticastGroupAddress[4]``, packed.
``NAT_MODELDEF`` (5), the answer to ``NAT_REQUEST_MODELDEF`` (4)
    ``int32 count``, then per dataset ``int32 type`` (0 marker set,
    1 rigid body, 2 skeleton, 3 force plate, 4 device, 5 camera, 6 asset),
    ``int32 size`` (NatNet 4.1+), the description.  A rigid body
    description starts with its name (NUL-terminated) and ``int32 ID``,
    the streaming ID its frames carry; that is all we keep.
``NAT_FRAMEOFDATA`` (7)
    ``int32 frame``; marker sets; legacy "other" markers; rigid bodies
    (``int32 ID, float x y z, float qx qy qz qw, float MeanError,
    int16 params`` with bit 0 "tracking valid"); skeletons; assets (4.1+);
    labeled markers; force plates; devices; each section an ``int32 count``
    followed, from NatNet 4.1, by an ``int32`` byte size.  The suffix:
    ``uint32 Timecode, TimecodeSubframe``, ``double fTimestamp`` (seconds
    since the software started), ``uint64 CameraMidExposureTimestamp,
    CameraDataReceivedTimestamp, TransmitTimestamp`` (host ticks),
    ``uint32 PrecisionTimestampSecs, PrecisionTimestampFractionalSecs``
    (NatNet 4.1+; zero unless PTP/eSync provides them) and ``int16 params``
    (bit 1: the tracked-model list changed).

The layout follows the SDK's direct-depacketization samples
(``Samples/PacketClient/PacketClient.cpp`` and
``Samples/PythonClient/NatNetClient.py`` of NatNet SDK 4.x) and
``NatNetTypes.h`` (NatNet 3.0); docs/mocap.md cites them.  The precision
timestamps are there from NatNet 4.1 (PacketClient.cpp, and the comments
of both Python samples); for 4.0 the sources disagree (the 4.0-era Python
sample reads them for every 4.x), so there the frame length decides: the
suffix is 50 bytes with them and 42 without.  A frame of a version newer
than 4.1 may carry more suffix bytes; they are ignored.

Supported: NatNet 3.0 to 4.x (Motive 2.x sends 3.x, Motive 3.x sends 4.x).
Older streams carry no per-body tracking flag in every version and are
refused (``version``).  A packet that does not parse is refused with a
:class:`NatNetError` whose ``reason`` is ``truncated`` (runs past its end),
``size`` (the header's byte count exceeds the datagram, a section's size
field disagrees with its contents, or bytes are left over), ``count``
(a count beyond the SDK's limits, ``MAX_RIGIDBODIES`` and friends) or
``version``; the detail names the section and the byte offset.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

__all__ = [
    "NAT_CONNECT",
    "NAT_SERVERINFO",
    "NAT_REQUEST",
    "NAT_RESPONSE",
    "NAT_REQUEST_MODELDEF",
    "NAT_MODELDEF",
    "NAT_REQUEST_FRAMEOFDATA",
    "NAT_FRAMEOFDATA",
    "NAT_MESSAGESTRING",
    "NAT_DISCONNECT",
    "NAT_KEEPALIVE",
    "NAT_UNRECOGNIZED_REQUEST",
    "Version",
    "NatNetError",
    "ServerInfo",
    "RigidBody",
    "Frame",
    "ModelDefs",
    "split_packet",
    "parse_server_info",
    "parse_model_defs",
    "parse_frame",
    "check_version",
    "encode_packet",
    "encode_connect",
    "encode_server_info",
    "encode_model_defs",
    "encode_frame",
    "LATEST_KNOWN",
]

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_UNRECOGNIZED_REQUEST = 100

Version = tuple[int, int]
"""(major, minor) of the NatNet bitstream."""

LATEST_KNOWN: Version = (4, 1)
"""Newest layout this module knows; newer 4.x frames may carry extra suffix bytes, which are
ignored."""

# Limits from NatNetTypes.h: a count beyond them is a corrupt packet.
MAX_MODELS = 200
MAX_RIGIDBODIES = 1000
MAX_NAMELENGTH = 256
MAX_MARKERS = 200
MAX_SKELETONS = 100
MAX_SKELRIGIDBODIES = 200
MAX_LABELED_MARKERS = 1000
MAX_UNLABELED_MARKERS = 1000
MAX_FORCEPLATES = 8
MAX_DEVICES = 32
MAX_ANALOG_CHANNELS = 32
MAX_ANALOG_SUBFRAMES = 30
MAX_ASSETS = 100  # not in NatNetTypes 3.0; a generous bound

_HDR = struct.Struct("<HH")
_I16 = struct.Struct("<h")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_RB = struct.Struct("<i3f4f")  # ID, x y z, qx qy qz qw
_RB_TAIL = struct.Struct("<fh")  # MeanError, params
_SUFFIX = struct.Struct(
    "<IIdQQQ"
)  # timecode, subframe, fTimestamp, mid-exposure, data received, transmit
_PREC = struct.Struct("<II")
_SENDER = struct.Struct("<256s4B4B")
_SERVER_EXTRA = struct.Struct("<QHB4B")

_SUFFIX_LEN = _SUFFIX.size + _I16.size  # 42
_SUFFIX_PREC_LEN = _SUFFIX_LEN + _PREC.size  # 50


class NatNetError(ValueError):
    """A NatNet packet that cannot be used; ``reason`` is a short category for the counters."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class ServerInfo:
    """What ``NAT_SERVERINFO`` says about the server.

    ``clock_hz`` (host ticks per second), ``data_port``, ``multicast`` and
    ``multicast_group`` are None when the server predates NatNet 3.0.
    """

    app: str
    app_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None

    @property
    def version(self) -> Version:
        return (self.natnet_version[0], self.natnet_version[1])


@dataclass(frozen=True)
class RigidBody:
    """One rigid body of a frame: streaming ID, position (m), orientation quaternion, tracking flag.

    ``mean_error``: mean marker-to-solve distance, m.
    """

    id: int
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float
    tracked: bool = True
    mean_error: float = 0.0


@dataclass(frozen=True)
class Frame:
    """A parsed ``NAT_FRAMEOFDATA``: the rigid bodies and the frame's times.

    ``timestamp``: software time, s since the server started.
    ``mid_exposure``, ``data_received``, ``transmit``: host ticks (0 when
    the server does not measure them).  ``precision_s``,
    ``precision_frac``: the optional precision (PTP) timestamp, NatNet 4.1+.
    ``params``: bit 0 recording, bit 1 tracked models changed.
    """

    frame: int
    bodies: tuple[RigidBody, ...]
    timestamp: float
    mid_exposure: int = 0
    data_received: int = 0
    transmit: int = 0
    timecode: int = 0
    timecode_sub: int = 0
    precision_s: int = 0
    precision_frac: int = 0
    params: int = 0

    @property
    def models_changed(self) -> bool:
        """The server's tracked-model list changed: the model definitions should be fetched
        again."""
        return bool(self.params & 0x02)


@dataclass(frozen=True)
class ModelDefs:
    """The rigid bodies of ``NAT_MODELDEF``: streaming ID -> name.

    ``complete`` is False when parsing stopped at a dataset type it cannot
    skip (only possible before NatNet 4.1, which has no dataset sizes).
    """

    bodies: dict[int, str] = field(default_factory=dict)
    complete: bool = True

    def ids_by_name(self) -> dict[str, int]:
        return {name: i for i, name in self.bodies.items()}


class _Reader:
    """Bounds-checked little-endian reads; offsets in errors count from the start of the
    datagram."""

    __slots__ = ("buf", "pos", "end", "base")

    def __init__(self, buf: memoryview, base: int = 4):
        self.buf = buf
        self.pos = 0
        self.end = len(buf)
        self.base = base

    def _need(self, n: int, what: str) -> None:
        if self.pos + n > self.end:
            raise NatNetError(
                "truncated",
                f"{what} needs {n} bytes at offset {self.base + self.pos}, "
                f"{self.end - self.pos} left",
            )

    def take(self, st: struct.Struct, what: str) -> tuple:
        self._need(st.size, what)
        v = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return v

    def i32(self, what: str) -> int:
        return self.take(_I32, what)[0]

    def count(self, what: str, limit: int) -> int:
        at = self.base + self.pos
        n = self.i32(f"{what} count")
        if n < 0 or n > limit:
            raise NatNetError("count", f"{what} count {n} at offset {at} (limit {limit})")
        return n

    def skip(self, n: int, what: str) -> None:
        if n < 0:
            raise NatNetError("size", f"{what}: negative size {n} at offset {self.base + self.pos}")
        self._need(n, what)
        self.pos += n

    def string(self, what: str) -> str:
        stop = min(self.end, self.pos + MAX_NAMELENGTH)
        i = bytes(self.buf[self.pos : stop]).find(b"\0")
        if i < 0:
            if stop == self.end:
                raise NatNetError(
                    "truncated", f"{what} at offset {self.base + self.pos} runs past the packet"
                )
            raise NatNetError(
                "size",
                f"{what} at offset {self.base + self.pos} longer than {MAX_NAMELENGTH} bytes",
            )
        s = bytes(self.buf[self.pos : self.pos + i]).decode("utf-8", errors="replace")
        self.pos += i + 1
        return s

    @property
    def left(self) -> int:
        return self.end - self.pos


def split_packet(data: bytes | bytearray | memoryview) -> tuple[int, memoryview]:
    """Split a datagram into (message id, payload).

    Bytes after ``nDataBytes`` are ignored; a datagram shorter than its
    header says is refused (``truncated`` or ``size``).
    """
    mv = memoryview(data)
    if len(mv) < 4:
        raise NatNetError("truncated", f"datagram of {len(mv)} bytes has no 4-byte header")
    mid, n = _HDR.unpack_from(mv, 0)
    if n > len(mv) - 4:
        raise NatNetError(
            "size",
            f"header of message {mid} announces {n} payload bytes, the datagram has {len(mv) - 4}",
        )
    return mid, mv[4 : 4 + n]


def check_version(v: Version) -> None:
    """Refuse a NatNet version this module does not parse (``version``)."""
    if not ((3, 0) <= tuple(v) < (5, 0)):
        raise NatNetError(
            "version", f"NatNet {v[0]}.{v[1]} is not supported (3.0 to 4.x: Motive 2.x or 3.x)"
        )


def parse_server_info(payload: memoryview | bytes) -> ServerInfo:
    """Parse a ``NAT_SERVERINFO`` payload (``sSender_Server``)."""
    r = _Reader(memoryview(payload))
    name, *v = r.take(_SENDER, "server info")
    app = name.split(b"\0", 1)[0].decode("utf-8", errors="replace")
    info = dict(app=app, app_version=tuple(v[:4]), natnet_version=tuple(v[4:8]))
    if r.left >= _SERVER_EXTRA.size:
        hz, port, mc, *g = r.take(_SERVER_EXTRA, "server info connection fields")
        info.update(
            clock_hz=hz or None,
            data_port=port,
            multicast=bool(mc),
            multicast_group=".".join(map(str, g)),
        )
    return ServerInfo(**info)


def _skip_markers(r: _Reader, n: int, what: str) -> None:
    r.skip(12 * n, what)


def parse_model_defs(payload: memoryview | bytes, v: Version) -> ModelDefs:
    """Parse a ``NAT_MODELDEF`` payload: the top-level rigid bodies (ID -> name)."""
    check_version(v)
    r = _Reader(memoryview(payload))
    sized = v >= (4, 1)
    bodies: dict[int, str] = {}
    n = r.count("dataset", MAX_MODELS * 4)
    for i in range(n):
        kind = r.i32(f"dataset {i} type")
        if sized:
            size = r.i32(f"dataset {i} size")
            start = r.pos
            if kind == 1:
                name = r.string(f"rigid body description {i} name")
                bodies[r.i32(f"rigid body description {i} ID")] = name
            r.pos = start
            r.skip(size, f"dataset {i} (type {kind})")
            continue
        if kind == 0:  # marker set: name, count, names
            r.string(f"marker set description {i} name")
            for j in range(r.count("marker set description markers", MAX_MARKERS)):
                r.string(f"marker set description {i} marker {j} name")
        elif kind == 1:
            rid, name = _rigid_body_description(r, v, f"rigid body description {i}")
            bodies[rid] = name
        elif kind == 2:  # skeleton: name, ID, bones (rigid body descriptions)
            r.string(f"skeleton description {i} name")
            r.i32(f"skeleton description {i} ID")
            for j in range(r.count("skeleton bones", MAX_SKELRIGIDBODIES)):
                _rigid_body_description(r, v, f"skeleton {i} bone {j}")
        elif kind == 3:
            # force plate: ID, serial, w, l, origin, cal matrix 12x12, corners 4x3, type, channel
            # type, names
            r.i32(f"force plate description {i} ID")
            r.string(f"force plate description {i} serial")
            r.skip(4 * (2 + 3 + 144 + 12) + 8, f"force plate description {i}")
            for j in range(r.count("force plate channels", MAX_ANALOG_CHANNELS)):
                r.string(f"force plate description {i} channel {j} name")
        elif kind == 4:  # device: ID, name, serial, type, channel type, names
            r.i32(f"device description {i} ID")
            r.string(f"device description {i} name")
            r.string(f"device description {i} serial")
            r.skip(8, f"device description {i}")
            for j in range(r.count("device channels", MAX_ANALOG_CHANNELS)):
                r.string(f"device description {i} channel {j} name")
        elif kind == 5:  # camera: name, position, orientation
            r.string(f"camera description {i} name")
            r.skip(28, f"camera description {i}")
        else:  # cannot know its length before 4.1: keep what we have
            return ModelDefs(bodies, complete=False)
    return ModelDefs(bodies)


def _rigid_body_description(r: _Reader, v: Version, what: str) -> tuple[int, str]:
    name = r.string(f"{what} name")
    rid = r.i32(f"{what} ID")
    r.skip(4 + 12, f"{what} parent and offset")
    m = r.count(f"{what} markers", MAX_MARKERS)
    r.skip(16 * m, f"{what} marker offsets and labels")
    if v >= (4, 0):
        for j in range(m):
            r.string(f"{what} marker {j} name")
    return rid, name


def _section(r: _Reader, v: Version, what: str, limit: int) -> tuple[int, int | None]:
    n = r.count(what, limit)
    size = r.i32(f"{what} size") if v >= (4, 1) else None
    if size is not None and (size < 0 or size > r.left):
        raise NatNetError(
            "size", f"{what} size {size} at offset {r.base + r.pos - 4}, {r.left} bytes left"
        )
    return n, size


def _skip_sized(r: _Reader, size: int | None, what: str) -> bool:
    if size is None:
        return False
    r.skip(size, what)
    return True


def parse_frame(payload: memoryview | bytes, v: Version) -> Frame:
    """Parse a ``NAT_FRAMEOFDATA`` payload sent with NatNet version ``v``."""
    check_version(v)
    r = _Reader(memoryview(payload))
    frame = r.i32("frame number")

    n, size = _section(r, v, "marker sets", MAX_MODELS)
    if not _skip_sized(r, size, "marker sets"):
        for i in range(n):
            r.string(f"marker set {i} name")
            _skip_markers(r, r.count(f"marker set {i} markers", MAX_MARKERS), f"marker set {i}")

    n, size = _section(r, v, "unlabeled markers", MAX_UNLABELED_MARKERS)
    if not _skip_sized(r, size, "unlabeled markers"):
        _skip_markers(r, n, "unlabeled markers")

    n, size = _section(r, v, "rigid bodies", MAX_RIGIDBODIES)
    start = r.pos
    bodies = []
    for i in range(n):
        rid, x, y, z, qx, qy, qz, qw = r.take(_RB, f"rigid body {i}")
        err, params = r.take(_RB_TAIL, f"rigid body {i} error and flags")
        bodies.append(
            RigidBody(rid, x, y, z, qx, qy, qz, qw, tracked=bool(params & 0x01), mean_error=err)
        )
    if size is not None and r.pos - start != size:
        raise NatNetError(
            "size", f"rigid bodies section says {size} bytes, {n} bodies take {r.pos - start}"
        )

    n, size = _section(r, v, "skeletons", MAX_SKELETONS)
    if not _skip_sized(r, size, "skeletons"):
        for i in range(n):
            r.i32(f"skeleton {i} ID")
            k = r.count(f"skeleton {i} bones", MAX_SKELRIGIDBODIES)
            r.skip(k * (_RB.size + _RB_TAIL.size), f"skeleton {i} bones")

    if v >= (4, 1):  # assets exist from 4.1 and always carry a size
        n, size = _section(r, v, "assets", MAX_ASSETS)
        _skip_sized(r, size, "assets")

    n, size = _section(r, v, "labeled markers", MAX_LABELED_MARKERS)
    if not _skip_sized(r, size, "labeled markers"):
        r.skip(26 * n, "labeled markers")  # ID, x y z, size, params int16, residual

    for what, limit in (("force plates", MAX_FORCEPLATES), ("devices", MAX_DEVICES)):
        n, size = _section(r, v, what, limit)
        if not _skip_sized(r, size, what):
            for i in range(n):
                r.i32(f"{what} {i} ID")
                for j in range(r.count(f"{what} {i} channels", MAX_ANALOG_CHANNELS)):
                    r.skip(
                        4 * r.count(f"{what} {i} channel {j} frames", MAX_ANALOG_SUBFRAMES),
                        f"{what} {i} channel {j}",
                    )

    left = r.left
    if v >= (
        4,
        1,
    ):  # PacketClient.cpp: precision timestamps from 4.1; newer versions may append more
        want = (_SUFFIX_PREC_LEN,)
    elif v == (4, 0):  # the sources disagree for 4.0 (see the module docstring): the length decides
        want = (_SUFFIX_LEN, _SUFFIX_PREC_LEN)
    else:
        want = (_SUFFIX_LEN,)
    if left < min(want):
        raise NatNetError(
            "truncated",
            f"frame suffix needs {min(want)} bytes at offset {r.base + r.pos}, {left} left",
        )
    if left not in want and not (v > LATEST_KNOWN and left > max(want)):
        raise NatNetError(
            "size",
            f"{left} bytes for the frame suffix at offset {r.base + r.pos}: the layout does "
            f"not match NatNet {v[0]}.{v[1]} (expected {' or '.join(map(str, want))})",
        )
    tc, sub, ts, mid, rcv, tx = r.take(_SUFFIX, "frame suffix")
    prec = (
        r.take(_PREC, "precision timestamp")
        if left >= _SUFFIX_PREC_LEN and _SUFFIX_PREC_LEN in want
        else (0, 0)
    )
    (params,) = r.take(_I16, "frame params")
    return Frame(frame, tuple(bodies), ts, mid, rcv, tx, tc, sub, prec[0], prec[1], params & 0xFFFF)


# Building packets (the emulator and the tests' cross-checks) ------------------------------


def encode_packet(message_id: int, payload: bytes = b"") -> bytes:
    """A datagram: the 4-byte header and ``payload``."""
    if len(payload) > 0xFFFF:
        raise ValueError(f"payload of {len(payload)} bytes does not fit a NatNet packet")
    return _HDR.pack(message_id, len(payload)) + payload


def encode_connect(
    app: str = "adp-service", requested: tuple[int, int, int, int] = (0, 0, 0, 0)
) -> bytes:
    """``NAT_CONNECT`` as the SDK's PacketClient sends it: an ``sSender`` (name, versions) followed
    by ``sConnectionOptions`` (``bool subscribedDataOnly``, ``uint8 BitstreamVersion[4]``) and 4
    spare bytes.

    ``requested`` (0.0.0.0: the server's own version) is the bitstream version asked for.
    """
    sender = _SENDER.pack(app.encode()[:255], 0, 0, 0, 0, 0, 0, 0, 0)
    return encode_packet(NAT_CONNECT, sender + bytes([0, *requested]) + bytes(4))


def _name(s: str) -> bytes:
    b = s.encode("utf-8")
    if b"\0" in b or len(b) >= MAX_NAMELENGTH:
        raise ValueError(f"name {s!r} must be shorter than {MAX_NAMELENGTH} bytes without NUL")
    return b + b"\0"


def encode_server_info(info: ServerInfo) -> bytes:
    """``NAT_SERVERINFO``: ``sSender_Server`` (with the connection fields when ``clock_hz`` is
    set)."""
    body = _SENDER.pack(info.app.encode()[:255], *info.app_version, *info.natnet_version)
    if info.clock_hz is not None:
        g = [int(p) for p in (info.multicast_group or "0.0.0.0").split(".")]
        body += _SERVER_EXTRA.pack(
            info.clock_hz, info.data_port or 0, int(bool(info.multicast)), *g
        )
    return encode_packet(NAT_SERVERINFO, body)


def encode_model_defs(bodies: list[tuple[int, str]], v: Version) -> bytes:
    """``NAT_MODELDEF`` listing rigid bodies (ID, name) with no markers, laid out for version
    ``v``."""
    check_version(v)
    out = [_I32.pack(len(bodies))]
    for rid, name in bodies:
        desc = _name(name) + _I32.pack(rid) + _I32.pack(-1) + struct.pack("<3f", 0, 0, 0)
        if v >= (4, 2):
            desc += struct.pack("<4f", 0, 0, 0, 1)
        desc += _I32.pack(0)  # markers
        out.append(_I32.pack(1) + (_I32.pack(len(desc)) if v >= (4, 1) else b"") + desc)
    return encode_packet(NAT_MODELDEF, b"".join(out))


def encode_frame(frame: Frame, v: Version) -> bytes:
    """``NAT_FRAMEOFDATA`` holding ``frame.bodies`` (every other section empty), laid out for
    version ``v``."""
    check_version(v)
    sized = v >= (4, 1)

    def section(n: int, data: bytes = b"") -> bytes:
        return _I32.pack(n) + (_I32.pack(len(data)) if sized else b"") + data

    rbs = b"".join(
        _RB.pack(b.id, b.x, b.y, b.z, b.qx, b.qy, b.qz, b.qw)
        + _RB_TAIL.pack(b.mean_error, int(b.tracked))
        for b in frame.bodies
    )
    parts = [
        _I32.pack(frame.frame),
        section(0),
        section(0),
        section(len(frame.bodies), rbs),
        section(0),
    ]
    if sized:
        parts.append(section(0))  # assets
    parts += [section(0), section(0), section(0)]  # labeled markers, force plates, devices
    parts.append(
        _SUFFIX.pack(
            frame.timecode,
            frame.timecode_sub,
            frame.timestamp,
            frame.mid_exposure,
            frame.data_received,
            frame.transmit,
        )
    )
    if v >= (4, 1):
        parts.append(_PREC.pack(frame.precision_s, frame.precision_frac))
    parts.append(_I16.pack(frame.params if frame.params < 0x8000 else frame.params - 0x10000))
    return encode_packet(NAT_FRAMEOFDATA, b"".join(parts))
