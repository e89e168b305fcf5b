"""The ``kobuki`` link's codec: packets, Base Control, Basic Sensor Data, encoder odometry.

Pure: no clock, no I/O.  Sources (checked against the stored copies of the
public repositories; see ``docs/robot-links.md``):

* **[spec]** the Kobuki protocol specification, ``kobuki-base/kobuki_documentation``
  ``doc/protocol.rst`` and ``yujinrobot/kobuki``
  ``kobuki_driver/doxygen/english/en_appendix_protocol.dox``: a packet is
  ``0xAA 0x55``, one length byte (the payload's size), the payload (one or
  more sub-payloads ``id, length, data``), and a checksum byte, the XOR of
  the length byte and every payload byte.  Multi-byte fields are
  little-endian.  The base streams its feedback at 50 Hz.
* **[driver]** the official C++ driver, ``kobuki-base/kobuki_core``:
  ``src/driver/command.cpp`` (Base Control serialisation: id 1, length 4,
  speed then radius, int16 each), ``src/driver/diff_drive.cpp``
  (``velocityCommands``: how (v, w) become speed and radius; ``bound``;
  ``tick_to_rad``; wheel-base 0.23 m, wheel radius 0.035 m; the uint16
  encoder difference taken as a signed short), ``src/driver/core_sensors.cpp``
  (the field order of Basic Sensor Data) and ``src/driver/kobuki.cpp``
  (checksum check; the driver declares the base dead after 0.1 s without
  bytes, and sends one Base Control per received feedback packet).

The spec documents no firmware command timeout (firmware 1.1.2's changelog
even reads "Disabling firmware safety controller"): the official stack stops
a silent base on the host (``kobuki_ros``: ``cmd_vel_timeout_sec: 0.6``).
The host must therefore send zero speed itself; see
:class:`robot_bridge.links.kobuki.driver.KobukiDriver`.
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

from adp_service.core.plant import unicycle_step

__all__ = [
    "HEADER",
    "BAUD",
    "BASE_CONTROL",
    "BASIC_SENSOR_DATA",
    "BASIC_SENSOR_DATA_LEN",
    "FEEDBACK_HZ",
    "TICK_TO_RAD",
    "TICKS_PER_REV",
    "BIAS",
    "WHEEL_RADIUS",
    "V_MAX",
    "W_MAX",
    "REJECT_REASONS",
    "checksum",
    "encode_packet",
    "subpayload",
    "base_control",
    "base_control_packet",
    "speed_radius",
    "velocity_of",
    "SubPayload",
    "Packet",
    "FrameReject",
    "PacketParser",
    "BasicSensorData",
    "decode_basic_sensor_data",
    "EncoderOdometry",
    "encoder_ticks",
]

HEADER = b"\xaa\x55"
"""Header 0 and header 1 of every packet, both directions [spec]."""
BAUD = 115200
"""The base's serial line: 115200 baud, 8 data bits, no parity, 1 stop bit [driver kobuki.cpp]."""
BASE_CONTROL = 1
"""Command sub-payload id of Base Control (data: speed mm/s, radius mm; int16 each) [spec]."""
BASE_CONTROL_LEN = 4
BASIC_SENSOR_DATA = 1
"""Feedback sub-payload id of Basic Sensor Data [spec]."""
BASIC_SENSOR_DATA_LEN = 15
FEEDBACK_HZ = 50.0
"""Rate of the base's feedback stream, Hz ("periodically in 50 Hz") [spec]."""
TICK_TO_RAD = 0.002436916871363930187454
"""Wheel angle per encoder tick, rad (``DiffDrive::tick_to_rad``) [driver diff_drive.cpp]."""
TICKS_PER_REV = 2.0 * math.pi / TICK_TO_RAD
"""Encoder ticks per wheel revolution, about 2578.33."""
BIAS = 0.23
"""Wheel base (wheel to wheel), m (``DiffDrive::bias``) [driver diff_drive.cpp]."""
WHEEL_RADIUS = 0.035
"""Wheel radius, m [driver diff_drive.cpp]."""
V_MAX = 0.7
"""Largest linear speed of the base, m/s (the Kobuki's 70 cm/s; ``Limits.v_max``'s default)."""
W_MAX = math.pi
"""Largest turn rate of the base, rad/s (about pi; ``Limits.w_max``'s default)."""

REJECT_REASONS = ("bad_checksum", "bad_length", "malformed")
"""Why a packet from the base is rejected: the checksum does not verify; the
length byte is below the spec's minimum of 3; a sub-payload runs past the end
of the payload or a known sub-payload has the wrong length."""

_MIN_LEN = 3  # "Minimum value of this field is 3" [spec]
_INT16 = (-32768, 32767)
_BASE_CONTROL = struct.Struct("<BBhh")
_SENSORS = struct.Struct("<HBBBHHbbBBBB")  # field order [driver core_sensors.cpp]


def checksum(body: bytes) -> int:
    """XOR of every byte of ``body`` (the length byte and the payload) [spec]."""
    cs = 0
    for b in body:
        cs ^= b
    return cs


def encode_packet(payload: bytes) -> bytes:
    """A whole packet: header, length, ``payload``, checksum.

    Raises
    ------
    ValueError
        ``payload`` shorter than 3 or longer than 255 bytes.
    """
    n = len(payload)
    if not _MIN_LEN <= n <= 255:
        raise ValueError(f"Kobuki payload must be 3-255 bytes, got {n}")
    body = bytes((n,)) + bytes(payload)
    return HEADER + body + bytes((checksum(body),))


def subpayload(ident: int, data: bytes) -> bytes:
    """One sub-payload: identifier, length of ``data``, ``data``."""
    if not 0 <= ident <= 255 or len(data) > 255:
        raise ValueError("sub-payload id and length must each fit one byte")
    return bytes((ident, len(data))) + bytes(data)


def base_control(speed: int, radius: int) -> bytes:
    """The Base Control sub-payload: ``01 04``, speed (mm/s) and radius (mm), int16 little-endian.

    Raises
    ------
    ValueError
        A field outside int16.
    """
    for name, v in (("speed", speed), ("radius", radius)):
        if not (isinstance(v, int) and _INT16[0] <= v <= _INT16[1]):
            raise ValueError(f"Base Control {name} must be an int16, got {v!r}")
    return _BASE_CONTROL.pack(BASE_CONTROL, BASE_CONTROL_LEN, speed, radius)


def base_control_packet(speed: int, radius: int) -> bytes:
    """A packet holding one Base Control sub-payload (10 bytes)."""
    return encode_packet(base_control(speed, radius))


def _bound(value: float) -> int:
    """``DiffDrive::bound``: saturate to int16, then C++'s cast (truncation toward zero)."""
    if value > _INT16[1]:
        return _INT16[1]
    if value < _INT16[0]:
        return _INT16[0]
    return int(value)


def speed_radius(v: float, w: float, bias: float = BIAS) -> tuple[int, int]:
    """Base Control fields for body velocities, exactly as the official driver computes them.

    ``DiffDrive::velocityCommands(vx, wz)`` then ``bound`` [driver diff_drive.cpp]:

    * ``|w| < 1e-4``: straight line, radius 0, speed ``1000 v``;
    * else radius ``1000 v / w``; when ``|v| < 1e-4`` or ``|radius| < 2``:
      pure rotation, radius 1, speed ``1000 b w / 2`` (its sign is the turn's);
    * else speed ``(radius + 1000 b / 2) w`` for radius > 0 and
      ``(radius - 1000 b / 2) w`` for radius < 0: the speed of the outer wheel,
      not of the centre.

    One departure from the driver: it takes ``|radius| <= 1`` as pure
    rotation, so a radius between 1 and 2 mm is truncated to 1 (read as
    pure rotation) or to -1, which the protocol does not define (it defines
    radius 1 as pure rotation and arcs only for ``|radius| > 1``).  Here
    every radius that would truncate to 1 or -1 is sent as pure rotation, so
    no packet carries radius -1.

    Parameters
    ----------
    v : float
        Linear velocity, m/s.
    w : float
        Angular velocity, rad/s (counter-clockwise positive).
    bias : float
        Wheel base, m.

    Returns
    -------
    (int, int)
        Speed (mm/s) and radius (mm), each saturated to int16.
    """
    eps = 0.0001
    if abs(w) < eps:
        return _bound(1000.0 * v), 0
    radius = v * 1000.0 / w
    if abs(v) < eps or abs(radius) < 2.0:  # truncated, 1 < |radius| < 2 would be sent as 1 or -1
        return _bound(1000.0 * bias * w / 2.0), 1
    if radius > 0.0:
        speed = (radius + 1000.0 * bias / 2.0) * w
    else:
        speed = (radius - 1000.0 * bias / 2.0) * w
    return _bound(speed), _bound(radius)


def velocity_of(speed: int, radius: int, bias: float = BIAS) -> tuple[float, float]:
    """Body velocities (m/s, rad/s) a base executes for Base Control ``speed`` (mm/s),
    ``radius`` (mm).

    The inverse of :func:`speed_radius`, as the protocol defines the fields
    [spec, "Base Control"]: radius 0 is a straight line at ``speed``; radius
    1 a turn on the spot with ``speed = w b / 2``; any other radius R an arc
    whose outer wheel runs at ``speed``: ``w = speed / (R + sign(R) b / 2)``,
    ``v = R w``.  Radius -1, which the protocol leaves undefined, is read by
    the arc formula too (a tight arc turning the way its sign says), so a
    sender that relies on it being pure rotation is caught.
    """
    s = speed / 1000.0
    if radius == 0:
        return s, 0.0
    if radius == 1:
        return 0.0, 2.0 * s / bias
    r = radius / 1000.0
    w = s / (r + math.copysign(bias / 2.0, r))
    return r * w, w


class SubPayload(NamedTuple):
    """One sub-payload of a packet: identifier and data bytes."""

    ident: int
    data: bytes


class Packet(NamedTuple):
    """A packet whose checksum verified: its sub-payloads, in order."""

    subpayloads: tuple[SubPayload, ...]

    def find(self, ident: int) -> SubPayload | None:
        """The first sub-payload with identifier ``ident``, or None."""
        return next((s for s in self.subpayloads if s.ident == ident), None)


class FrameReject(NamedTuple):
    """A packet the parser refused: ``reason`` in :data:`REJECT_REASONS` and one line for a
    person."""

    reason: str
    detail: str


class PacketParser:
    """Find packets in a byte stream; count what is refused.  Not thread-safe.

    Bytes before a header are skipped (counted in ``skipped``, not rejects:
    a stream opened mid-packet starts that way).  A packet whose checksum
    fails is rejected and the search resumes one byte after its header, so
    a header inside a corrupted packet is not lost.

    Attributes
    ----------
    skipped : int
        Bytes discarded while looking for a header.
    """

    def __init__(self):
        self._buf = bytearray()
        self.skipped = 0

    def feed(self, data: bytes) -> list[Packet | FrameReject]:
        """Add received bytes; return the packets and rejects they complete, in stream order."""
        self._buf += data
        out: list[Packet | FrameReject] = []
        buf = self._buf
        while True:
            i = buf.find(HEADER)
            if i < 0:
                keep = 1 if buf[-1:] == HEADER[:1] else 0  # a header may straddle two reads
                self.skipped += len(buf) - keep
                del buf[: len(buf) - keep]
                break
            if i:
                self.skipped += i
                del buf[:i]
            if len(buf) < 3:
                break
            n = buf[2]
            if n < _MIN_LEN:
                out.append(FrameReject("bad_length", f"length byte {n}, the minimum is {_MIN_LEN}"))
                del buf[:2]
                continue
            if len(buf) < 4 + n:
                break
            body = bytes(buf[2 : 3 + n])
            cs = buf[3 + n]
            if checksum(body) != cs:
                out.append(
                    FrameReject(
                        "bad_checksum",
                        f"checksum {cs:#04x}, computed {checksum(body):#04x} ({n}-byte payload)",
                    )
                )
                del buf[:2]  # resync: search again from the byte after this header
                continue
            del buf[: 4 + n]
            out.append(_split(body[1:]))
        return out


def _split(payload: bytes) -> Packet | FrameReject:
    subs = []
    i = 0
    while i < len(payload):
        if i + 2 > len(payload):
            return FrameReject("malformed", f"sub-payload header cut at byte {i} of {len(payload)}")
        ident, n = payload[i], payload[i + 1]
        if i + 2 + n > len(payload):
            return FrameReject(
                "malformed", f"sub-payload {ident} claims {n} bytes, {len(payload) - i - 2} remain"
            )
        subs.append(SubPayload(ident, bytes(payload[i + 2 : i + 2 + n])))
        i += 2 + n
    return Packet(tuple(subs))


class BasicSensorData(NamedTuple):
    """The Basic Sensor Data sub-payload (id 1, 15 bytes) [spec; field order: driver
    core_sensors.cpp].

    Attributes
    ----------
    timestamp : int
        Base clock, ms, uint16 (wraps at 65536).
    bumper : int
        Flags: 0x01 right, 0x02 centre, 0x04 left.
    wheel_drop : int
        Flags: 0x01 right, 0x02 left.
    cliff : int
        Flags: 0x01 right, 0x02 centre, 0x04 left.
    left_encoder, right_encoder : int
        Accumulated ticks, uint16 (wrap); increasing is forward.
    left_pwm, right_pwm : int
        Motor PWM, signed (negative is backward).
    buttons : int
        Flags: 0x01 B0, 0x02 B1, 0x04 B2.
    charger : int
        0 discharging, 2 docking charged, 6 docking charging, 18 adapter charged,
        22 adapter charging.
    battery : int
        Battery voltage, 0.1 V units (about 167 when full).
    overcurrent : int
        Flags: 0x01 left wheel, 0x02 right wheel.
    """

    timestamp: int
    bumper: int = 0
    wheel_drop: int = 0
    cliff: int = 0
    left_encoder: int = 0
    right_encoder: int = 0
    left_pwm: int = 0
    right_pwm: int = 0
    buttons: int = 0
    charger: int = 0
    battery: int = 167
    overcurrent: int = 0

    def encode(self) -> bytes:
        """The sub-payload bytes: ``01 0F`` and the 15 data bytes."""
        return bytes((BASIC_SENSOR_DATA, BASIC_SENSOR_DATA_LEN)) + _SENSORS.pack(*self)

    @property
    def battery_v(self) -> float:
        """Battery voltage, V."""
        return self.battery / 10.0


def decode_basic_sensor_data(sub: SubPayload) -> BasicSensorData | FrameReject:
    """Read a Basic Sensor Data sub-payload; a wrong length is ``malformed`` (the driver refuses it
    too)."""
    if sub.ident != BASIC_SENSOR_DATA:
        return FrameReject("malformed", f"sub-payload {sub.ident} is not Basic Sensor Data")
    if len(sub.data) != BASIC_SENSOR_DATA_LEN:
        return FrameReject(
            "malformed",
            f"Basic Sensor Data of {len(sub.data)} bytes, expected {BASIC_SENSOR_DATA_LEN}",
        )
    return BasicSensorData(*_SENSORS.unpack(sub.data))


def encoder_ticks(angle: float) -> int:
    """The uint16 encoder reading of a wheel turned by ``angle`` rad since the count was 0."""
    return math.floor(angle / TICK_TO_RAD) & 0xFFFF


def _tick_diff(cur: int, last: int) -> int:
    """``(short)((cur - last) & 0xffff)`` [driver diff_drive.cpp]: the wrapped difference,
    signed."""
    d = (cur - last) & 0xFFFF
    return d - 0x10000 if d >= 0x8000 else d


class EncoderOdometry:
    """Wheel odometry from the base's uint16 encoders.  Not thread-safe.

    The first reading sets the reference; each later one adds the signed
    wrapped tick difference (so a wheel may turn any distance, as long as it
    turns less than half the counter, 32767 ticks or 12.7 wheel turns,
    between two readings) and integrates the exact arc.

    Parameters
    ----------
    track_width : float
        Wheel base, m.
    wheel_radius : float
        Wheel radius, m.

    Attributes
    ----------
    x, y, theta : float
        Pose in the odometry frame (starting at 0, 0, 0): m, m, rad (not wrapped).
    pos_left, pos_right : float
        Accumulated wheel angles, rad.
    """

    def __init__(self, track_width: float = BIAS, wheel_radius: float = WHEEL_RADIUS):
        self.track_width = float(track_width)
        self.wheel_radius = float(wheel_radius)
        self.x = self.y = self.theta = 0.0
        self.pos_left = self.pos_right = 0.0
        self._last: tuple[int, int] | None = None

    @property
    def started(self) -> bool:
        """True once a reading has been seen."""
        return self._last is not None

    def update(self, left: int, right: int) -> tuple[float, float]:
        """Take one encoder reading (uint16 ticks each); returns the wheel turns since the last one
        (rad)."""
        if self._last is None:
            self._last = (left, right)
            return 0.0, 0.0
        dl = _tick_diff(left, self._last[0]) * TICK_TO_RAD
        dr = _tick_diff(right, self._last[1]) * TICK_TO_RAD
        self._last = (left, right)
        self.pos_left += dl
        self.pos_right += dr
        r = self.wheel_radius
        ds = 0.5 * r * (dl + dr)
        dth = r * (dr - dl) / self.track_width
        self.x, self.y, self.theta = unicycle_step(self.x, self.y, self.theta, ds, dth, 1.0)
        return dl, dr
