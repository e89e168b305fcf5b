"""The host end of a Kobuki base's serial link: velocity commands out, sensor feedback in.

:class:`KobukiDriver` owns one :class:`~robot_bridge.links.kobuki.byte_stream.ByteStream`
(serial port or serial-over-TCP).  It is used by the bridge's ``kobuki``
link (the host drives the base directly) and by ``robot-bridge agent`` (the
robot's own computer drives it).  Two threads meet here, under one lock:

* the commanding thread calls :meth:`KobukiDriver.command` (or
  :meth:`stop`); each call writes one Base Control packet at once;
* the service thread calls :meth:`KobukiDriver.poll`, which reads the 50 Hz
  Basic Sensor Data stream into encoder odometry and the
  :class:`~robot_bridge.meter.FeedbackMeter`, counts refused packets, repeats
  the current command every ``resend_period`` (0.1 s: at least the 5 Hz the
  brief asks for; the official driver sends one per feedback packet), and
  reconnects after a lost connection.

Safety: the base's firmware documents no command timeout, so a base keeps
its last speed until told otherwise.  Whoever owns the driver must call
:meth:`stop` on its own timeout and before exiting; the driver itself only
guarantees that commands keep being repeated while it runs.  Every command
is clipped to the base's limits (0.7 m/s, pi rad/s), scaling v and w
together so the arc is kept.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from adp_service.core.plant import DiffDrive, Limits, saturate

from ...meter import FeedbackMeter, MeterUnderLock
from .byte_stream import ByteStream, describe, open_stream
from .codec import (
    BASIC_SENSOR_DATA,
    BIAS,
    FEEDBACK_HZ,
    V_MAX,
    W_MAX,
    WHEEL_RADIUS,
    BasicSensorData,
    EncoderOdometry,
    FrameReject,
    PacketParser,
    base_control_packet,
    decode_basic_sensor_data,
    speed_radius,
)

__all__ = ["KobukiDriver", "KobukiOdometry", "kobuki_driver_for"]

_RECONNECT_PERIOD = 1.0  # s between reconnection attempts
_SENSOR_NAMES = {"timestamp": "timestamp_ms", "battery": "battery_v"}  # the summary's, with units
ALIVE_TIMEOUT = 0.1
"""No byte from the base for this long (s) and it counts as not alive (the official driver's
0.1 s)."""


class KobukiOdometry(NamedTuple):
    """The base's encoder odometry, named as the reply frame's fields are.

    ``odom_x``, ``odom_y`` (m), ``odom_theta`` (rad, not wrapped) in the
    odometry frame, which starts at the pose of the first feedback packet;
    ``pos_left``, ``pos_right``: accumulated wheel angles (rad).
    """

    odom_x: float
    odom_y: float
    odom_theta: float
    pos_left: float
    pos_right: float


class KobukiDriver(MeterUnderLock):
    """Commands and feedback of one Kobuki base.  Thread-safe.

    Parameters
    ----------
    opener : callable
        Returns a new open :class:`ByteStream` (raises ``OSError``); called
        by :meth:`connect` and again after a lost connection.
    name : str
        The address, for messages (``serial /dev/kobuki``, ``tcp host:port``).
    track_width, wheel_radius : float
        The base's geometry, m (the Kobuki's: 0.23, 0.035).  ``track_width``
        is also the ``bias`` of the speed/radius conversion.
    v_max, w_max : float
        Hard limits applied to every command (m/s, rad/s).
    resend_period : float
        The current command is repeated when none was written for this long (s).
    on_reject : callable, optional
        ``on_reject(reason, detail)`` for every refused packet from the base.
    on_event : callable, optional
        ``on_event(kind, text, level)`` for connection changes.
    """

    def __init__(
        self,
        opener: Callable[[], ByteStream],
        name: str,
        track_width: float = BIAS,
        wheel_radius: float = WHEEL_RADIUS,
        v_max: float = V_MAX,
        w_max: float = W_MAX,
        resend_period: float = 0.1,
        on_reject: Callable | None = None,
        on_event: Callable | None = None,
    ):
        self.opener = opener
        self.name = name
        self.bias = float(track_width)
        self.v_max, self.w_max = float(v_max), float(w_max)
        self.resend_period = float(resend_period)
        self.on_reject = on_reject
        self.on_event = on_event
        self.lock = threading.Lock()
        self._wlock = threading.Lock()
        self.parser = PacketParser()
        self.odometry = EncoderOdometry(track_width, wheel_radius)
        self.meter = FeedbackMeter(1.0 / FEEDBACK_HZ, stamp_modulus=65536, stamp_unit=1e-3)
        self.sensors: BasicSensorData | None = None
        self.sensors_time: float | None = None  # host wall clock of the last feedback, Unix s
        self.target = (0, 0)  # Base Control speed (mm/s), radius (mm) being repeated
        self.stopped = True  # the current command is zero speed
        self.clipped = 0
        self.reconnects = 0
        self._stream: ByteStream | None = None
        self._last_write = -math.inf  # monotonic, s
        self._last_byte = -math.inf  # monotonic, s
        self._next_connect = 0.0

    # connection -------------------------------------------------------------

    def connect(self) -> None:
        """Open the stream now; raises ``OSError`` (one line, naming the address) when it cannot."""
        stream = self.opener()
        with self.lock:
            self._stream = stream
            self.parser = PacketParser()
        self._event("connect", f"{self.name}: connected")

    @property
    def connected(self) -> bool:
        with self.lock:
            return self._stream is not None

    def alive(self, now: float | None = None) -> bool:
        """True when a byte came from the base within :data:`ALIVE_TIMEOUT` of monotonic ``now``."""
        now = time.monotonic() if now is None else now
        with self.lock:
            return now - self._last_byte <= ALIVE_TIMEOUT

    def _drop(self, why: str) -> None:
        with self.lock:
            s, self._stream = self._stream, None
            self._next_connect = time.monotonic() + _RECONNECT_PERIOD
        if s is not None:
            s.close()
            self._event(
                "disconnect",
                f"{self.name}: {why}; reconnecting every {_RECONNECT_PERIOD:g} s",
                "warn",
            )

    def _event(self, kind: str, text: str, level: str = "info") -> None:
        if self.on_event is not None:
            self.on_event(kind, text, level)

    def close(self) -> None:
        """Close the stream (no stop is sent: call :meth:`stop` first)."""
        with self.lock:
            s, self._stream = self._stream, None
        if s is not None:
            s.close()

    # commands ---------------------------------------------------------------

    def command(self, v: float, w: float) -> tuple[int, int]:
        """Drive at ``v`` m/s, ``w`` rad/s from now on: write one Base Control packet at once.

        The command is clipped to the base's limits and kept, and repeated by
        :meth:`poll`.  Returns the (speed mm/s, radius mm) sent.

        Raises
        ------
        OSError
            Not connected, or the write failed (the connection is then
            dropped and re-opened by :meth:`poll`); the command is still kept.
        """
        lim = Limits(v_max=self.v_max, w_max=self.w_max, wheel_max=None)
        v, w, _, _, clipped = saturate(v, w, lim, DiffDrive(), keep_arc=True)
        sr = speed_radius(v, w, self.bias)
        with self.lock:
            self.target = sr
            self.stopped = sr[0] == 0
            self.clipped += clipped
        self._write_target()
        return sr

    def stop(self) -> None:
        """Command zero speed (written at once; raises like :meth:`command`)."""
        self.command(0.0, 0.0)

    def _write_target(self) -> None:
        with self.lock:
            s = self._stream
            packet = base_control_packet(*self.target)
        if s is None:
            raise OSError(f"{self.name}: not connected")
        try:
            with self._wlock:  # one packet at a time on the wire, whichever thread writes
                s.write(packet)
        except OSError as e:
            self._drop(f"write failed: {e}")
            raise
        with self.lock:
            self._last_write = time.monotonic()
            self.meter.on_sent(self._last_write)

    # feedback ---------------------------------------------------------------

    def poll(self, timeout: float) -> int:
        """Wait up to ``timeout`` s for feedback and process it; repeat the command when due.

        Returns the number of feedback packets taken.  Never raises for a
        connection problem: the connection is dropped and retried.
        """
        with self.lock:
            s = self._stream
        if s is None:
            if time.monotonic() >= self._next_connect:
                try:
                    self.connect()
                    self.reconnects += 1
                except OSError as e:
                    with self.lock:
                        self._next_connect = time.monotonic() + _RECONNECT_PERIOD
                    self._event("link_error", f"{self.name}: reconnect failed: {e}", "warn")
            else:
                time.sleep(min(timeout, max(0.0, self._next_connect - time.monotonic())))
            return 0
        n = 0
        with self.lock:
            due = self._last_write + self.resend_period - time.monotonic()
        if s.wait(min(timeout, max(0.0, due))):
            try:
                data = s.read()
            except (EOFError, OSError) as e:
                self._drop(str(e))
                return 0
            if data:
                n = self._take(data)
        if time.monotonic() - self._last_write >= self.resend_period:
            try:
                self._write_target()
            except OSError:
                pass  # dropped; poll reconnects
        return n

    def _take(self, data: bytes) -> int:
        now, wall = time.monotonic(), time.time()
        n = 0
        rejects = []
        with self.lock:
            self._last_byte = now
            for item in self.parser.feed(data):
                if isinstance(item, FrameReject):
                    self.meter.on_reject(item.reason)
                    rejects.append(item)
                    continue
                sub = item.find(BASIC_SENSOR_DATA)
                if sub is None:
                    continue  # a packet of on-request data only (version info, gains)
                bsd = decode_basic_sensor_data(sub)
                if isinstance(bsd, FrameReject):
                    self.meter.on_reject(bsd.reason)
                    rejects.append(bsd)
                    continue
                self.odometry.update(bsd.left_encoder, bsd.right_encoder)
                self.meter.on_feedback(now, bsd.timestamp)
                self.sensors, self.sensors_time = bsd, wall
                n += 1
        if self.on_reject is not None:
            for r in rejects:
                self.on_reject(r.reason, r.detail)
        return n

    # reporting --------------------------------------------------------------

    def state(self) -> KobukiOdometry:
        """The encoder odometry now (zeros before the first feedback)."""
        with self.lock:
            o = self.odometry
            return KobukiOdometry(o.x, o.y, o.theta, o.pos_left, o.pos_right)

    def sensor_summary(self) -> dict | None:
        """The last Basic Sensor Data as plain numbers (battery in V), or None before any."""
        with self.lock:
            s = self.sensors
        if s is None:
            return None
        out = {_SENSOR_NAMES.get(k, k): v for k, v in s._asdict().items()}
        out["battery_v"] = s.battery_v
        return out


def kobuki_driver_for(
    name: str,
    device: str | None,
    tcp: str | None,
    baud: int,
    drive,
    limits=None,
    on_reject=None,
    on_event=None,
) -> KobukiDriver:
    """A connected :class:`KobukiDriver` for a serial ``device`` or a ``tcp`` serial bridge.

    ``drive`` gives the geometry; ``limits`` (optional) lowers the base's
    own 0.7 m/s and pi rad/s.  ``name`` prefixes the error message.

    Raises
    ------
    OSError
        ``{name}: cannot open the Kobuki on {address}: {why}``.
    """
    addr = describe(device, tcp)
    v_max = min(V_MAX, limits.v_max) if limits is not None else V_MAX
    w_max = min(W_MAX, limits.w_max) if limits is not None else W_MAX
    drv = KobukiDriver(
        lambda: open_stream(device=device, tcp=tcp, baud=baud),
        addr,
        drive.track_width,
        drive.wheel_radius,
        v_max,
        w_max,
        on_reject=on_reject,
        on_event=on_event,
    )
    try:
        drv.connect()
    except OSError as e:
        raise OSError(f"{name}: cannot open the Kobuki on {e}") from None
    return drv
