"""A Kobuki base emulator speaking the real serial protocol, over TCP or a pseudo-terminal.

For the tests (and a bench without a robot): :class:`KobukiEmulator` reads
Base Control packets, integrates the motion they command on the simulated
base of :mod:`sim_robot.base`, and streams feedback packets at 50 Hz, each
holding Basic Sensor Data (timestamp, encoders, PWM, battery ...), Inertial
Sensor and Current sub-payloads, as the firmware does [Kobuki protocol
specification, "Feedback Packets"].  Both directions use the codec of
:mod:`robot_bridge.links.kobuki.codec`, so a packet the bridge would refuse, the
emulator refuses too (counted by reason).

How the emulator reads Base Control: :func:`robot_bridge.links.kobuki.codec.velocity_of`
(radius 0 straight, radius 1 on the spot, every other radius, -1 included,
an arc by the protocol's formula, its outer wheel at ``speed``).  The wheels
are clipped to the robot's ``wheel_max``.

Watchdog: the real firmware documents none (the base keeps its last
command), and so by default the emulator has none either.  ``watchdog=S``
emulates a firmware that zeroes the wheels after S seconds without a Base
Control packet, to test that the host keeps sending while active.

Transports: :class:`TcpPort` (a serial-over-TCP bridge such as ser2net: one
client at a time, later ones are refused while it is connected) and
:class:`PtyPort` (``os.openpty``: open the slave path with pyserial as you
would ``/dev/ttyUSB0``).

Command line (poses published only with ``--config``)::

    python -m sim_robot.kobuki_emulator --tcp 127.0.0.1:PORT [--config FILE] [--robot ID]
    python -m sim_robot.kobuki_emulator --pty  # prints the device path

With ``--config`` it also publishes the true pose as Pose messages on
``{prefix}/robots/{id}/pose`` at ``sim.mocap_rate_hz`` (with the sim's
noise, latency and dropout), as the sim robot's motion capture does, from
the Zenoh endpoint of the ``sim`` node.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import select
import socket
import sys
import threading
import time
import tty
from collections import Counter

from robot_bridge.links.base import odometry_fields
from robot_bridge.links.kobuki.codec import (
    BASE_CONTROL,
    BASE_CONTROL_LEN,
    FEEDBACK_HZ,
    BasicSensorData,
    FrameReject,
    PacketParser,
    encode_packet,
    encoder_ticks,
    subpayload,
    velocity_of,
)

from ._standin import add_standin_args, standin_robot
from .base import BaseParams, SimBase, advance_to

__all__ = ["KobukiEmulator", "TcpPort", "PtyPort", "serve", "main"]

_INERTIA = (
    4  # Inertial Sensor sub-payload id: angle, angle rate (0.01 deg, 0.01 deg/s), 3 unused bytes
)
_CURRENT = 6  # Current sub-payload id: left, right motor current (10 mA units)
_COMMAND_IDS = {1, 3, 4, 9, 10, 11, 12, 13, 14}  # command sub-payloads the firmware knows [spec]


class KobukiEmulator:
    """A simulated Kobuki base behind its serial protocol.  Thread-safe.

    Parameters
    ----------
    params : BaseParams
        Geometry (``drive.track_width`` is also the base's bias), wheel limit, slip.
    x0 : (float, float, float)
        Start pose, m, m, rad.
    watchdog : float, optional
        Zero the wheels after this long (s) without a Base Control packet; None: never.
    feedback_hz : float
        Rate of the feedback stream, Hz.
    corrupt_every : int
        Fault injection: flip one bit of every ``corrupt_every``-th feedback
        packet (its checksum then fails); 0 for none.
    """

    def __init__(
        self,
        params: BaseParams,
        x0=(0.0, 0.0, 0.0),
        watchdog: float | None = None,
        feedback_hz: float = FEEDBACK_HZ,
        corrupt_every: int = 0,
    ):
        self.params = params
        self.base = SimBase(params, x0)
        self.watchdog = watchdog
        self.period = 1.0 / feedback_hz
        self.lock = threading.Lock()
        self.parser = PacketParser()
        self.t0 = time.monotonic()
        self.step_mono = self.t0  # monotonic time the base state stands for, s
        self.command = (0, 0)  # the last Base Control: speed mm/s, radius mm
        self.last_command_mono: float | None = None
        self.commands = 0
        self.other_commands = 0
        self.rejected: Counter[str] = Counter()
        self.watchdog_stops = 0
        self.feedback_sent = 0
        self.corrupt_every = corrupt_every
        self.corrupted = 0

    # input --------------------------------------------------------------------

    def receive(self, data: bytes, mono: float | None = None) -> None:
        """Take bytes from the host; apply every valid Base Control, count the rest."""
        mono = time.monotonic() if mono is None else mono
        with self.lock:
            self._advance(mono)
            for item in self.parser.feed(data):
                if isinstance(item, FrameReject):
                    self.rejected[item.reason] += 1
                    continue
                for sub in item.subpayloads:
                    if sub.ident == BASE_CONTROL:
                        if len(sub.data) != BASE_CONTROL_LEN:
                            self.rejected["malformed"] += 1
                            continue
                        speed = int.from_bytes(sub.data[0:2], "little", signed=True)
                        radius = int.from_bytes(sub.data[2:4], "little", signed=True)
                        self._set(speed, radius, mono)
                    elif sub.ident in _COMMAND_IDS:
                        self.other_commands += 1
                    else:
                        self.rejected["unknown_command"] += 1

    def _set(self, speed: int, radius: int, mono: float) -> None:
        self.command = (speed, radius)
        self.commands += 1
        self.last_command_mono = mono
        v, w = velocity_of(speed, radius, self.params.drive.track_width)
        self.base.set_wheels(*self.params.drive.to_wheels(v, w))

    # time ---------------------------------------------------------------------

    def _advance(self, mono: float) -> None:
        self.step_mono, stopped = advance_to(
            self.base, self.step_mono, mono, self.last_command_mono, self.watchdog
        )
        if stopped:
            self.command = (0, 0)
            self.watchdog_stops += 1

    def advance(self, mono: float | None = None) -> None:
        """Integrate the motion up to monotonic ``mono`` (s) and run the watchdog."""
        with self.lock:
            self._advance(time.monotonic() if mono is None else mono)

    def feedback(self, mono: float | None = None) -> bytes:
        """The feedback packet at monotonic ``mono``: Basic Sensor Data, Inertial Sensor,
        Current."""
        mono = time.monotonic() if mono is None else mono
        with self.lock:
            self._advance(mono)
            s = self.base.state
            wl, wr = self.base.wheels
            self.feedback_sent += 1
        wmax = self.params.wheel_max or 20.0

        def pwm(w):
            return max(-100, min(100, round(100.0 * w / wmax)))

        bsd = BasicSensorData(
            timestamp=int((mono - self.t0) * 1000.0) & 0xFFFF,
            left_encoder=encoder_ticks(s.pos_left),
            right_encoder=encoder_ticks(s.pos_right),
            left_pwm=pwm(wl),
            right_pwm=pwm(wr),
            battery=167,
        )
        heading = round(math.degrees(math.remainder(s.theta, math.tau)) * 100.0)
        _, wz = self.params.drive.from_wheels(wl, wr)
        rate = max(-32768, min(32767, round(math.degrees(wz) * 100.0)))
        inertia = subpayload(
            _INERTIA,
            heading.to_bytes(2, "little", signed=True)
            + rate.to_bytes(2, "little", signed=True)
            + b"\0\0\0",
        )
        current = subpayload(_CURRENT, bytes((min(255, round(abs(wl))), min(255, round(abs(wr))))))
        packet = encode_packet(bsd.encode() + inertia + current)
        if self.corrupt_every and self.feedback_sent % self.corrupt_every == 0:
            self.corrupted += 1
            bad = bytearray(packet)
            bad[10] ^= 0x10  # a bit of the left encoder: only the checksum can tell
            return bytes(bad)
        return packet

    def halt(self) -> None:
        """Zero the wheels (the emulator's shutdown; a real base would keep its command)."""
        with self.lock:
            self._advance(time.monotonic())
            self.base.set_wheels(0.0, 0.0)
            self.command = (0, 0)

    # reporting ----------------------------------------------------------------

    def true_pose(self) -> tuple[float, float, float]:
        """The true pose now (m, m, rad), the wheels held since the last step."""
        with self.lock:
            return self.base.pose_ahead(time.monotonic() - self.step_mono)

    def summary(self) -> dict:
        """Counts, the last command and the final pose, JSON-ready."""
        with self.lock:
            s = self.base.state
            return {
                "commands": self.commands,
                "other_commands": self.other_commands,
                "rejected": sum(self.rejected.values()),
                "rejected_by_reason": dict(self.rejected),
                "watchdog_stops": self.watchdog_stops,
                "feedback_sent": self.feedback_sent,
                "corrupted": self.corrupted,
                "last_command": {"speed_mm_s": self.command[0], "radius_mm": self.command[1]},
                "skipped_bytes": self.parser.skipped,
                "final_pose": {"x": s.x, "y": s.y, "theta": s.theta},
                "final_odometry": odometry_fields(s),
                "sim_time": self.base.time,
            }


class TcpPort:
    """A serial-over-TCP endpoint: listens on (host, port), serves one client at a time.

    A second client connecting while one is served is closed at once
    (``refused`` counts them), as a serial port has one user.
    """

    def __init__(self, host: str, port: int):
        self.listener = socket.create_server((host, port), reuse_port=False)
        self.listener.setblocking(False)
        self.address = self.listener.getsockname()[:2]
        self.client: socket.socket | None = None
        self.clients = 0
        self.refused = 0

    def fds(self) -> list:
        return [self.listener] + ([self.client] if self.client is not None else [])

    def read(self, ready) -> bytes:
        if self.listener in ready:
            try:
                conn, _ = self.listener.accept()
            except BlockingIOError:
                conn = None
            if conn is not None:
                if self.client is None:
                    conn.setblocking(False)
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    self.client = conn
                    self.clients += 1
                else:
                    self.refused += 1
                    conn.close()
        if self.client is not None and self.client in ready:
            try:
                data = self.client.recv(4096)
            except BlockingIOError:
                return b""
            except OSError:
                data = b""
            if not data:
                self.client.close()
                self.client = None
            return data
        return b""

    def write(self, data: bytes) -> None:
        if self.client is None:
            return
        try:
            self.client.send(data)
        except BlockingIOError:
            pass  # the host is not reading: the byte stream drops, as a UART's would
        except OSError:
            self.client.close()
            self.client = None

    @property
    def connected(self) -> bool:
        return self.client is not None

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        self.listener.close()


class PtyPort:
    """A pseudo-terminal: the emulator holds the master, a driver opens :attr:`path` (the slave).

    The slave is put in raw mode and kept open here, so the line discipline
    neither echoes nor translates bytes and the master never reads EIO.
    """

    def __init__(self):
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.connected = True

    def fds(self) -> list:
        return [self.master]

    def read(self, ready) -> bytes:
        if self.master not in ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as e:
            if e.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> None:
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):
            pass  # nobody reads the slave: drop, as a UART does

    def close(self) -> None:
        for fd in (self.master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass


def serve(emu: KobukiEmulator, port, stop: threading.Event) -> None:
    """Thread body: pass bytes from ``port`` to ``emu`` and send feedback every period, until
    ``stop``.

    Feedback goes out on absolute deadlines (a late loop skips rather than
    bunches), and only while a host is connected.
    """
    next_fb = time.monotonic()
    while not stop.is_set():
        timeout = max(0.0, min(next_fb - time.monotonic(), 0.05))
        try:
            ready = select.select(port.fds(), [], [], timeout)[0]
        except (OSError, ValueError):
            ready = []
        data = port.read(ready) if ready else b""
        if data:
            emu.receive(data)
        mono = time.monotonic()
        if mono >= next_fb:
            packet = emu.feedback(mono)
            if port.connected:
                port.write(packet)
            next_fb += emu.period
            if next_fb <= mono:
                next_fb = mono + emu.period
        else:
            emu.advance(mono)


def main(argv: list[str] | None = None) -> int:
    """Run the emulator until SIGINT/SIGTERM; returns the exit code (2 for a bad address or
    config)."""
    p = argparse.ArgumentParser(
        prog="python -m sim_robot.kobuki_emulator", description=__doc__.split("\n\n")[0]
    )
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--tcp", metavar="HOST:PORT", help="listen as a serial-over-TCP bridge")
    where.add_argument(
        "--pty", action="store_true", help="open a pseudo-terminal and print its device path"
    )
    add_standin_args(
        p,
        "kobuki",
        "lab config: the robot's geometry, limits, start pose, "
        "[sim] noise; with it the true pose is published on the pose key",
    )
    p.add_argument(
        "--x0", nargs=3, type=float, metavar=("X", "Y", "THETA"), help="start pose, m m rad"
    )
    p.add_argument(
        "--watchdog",
        type=float,
        metavar="S",
        default=0.0,
        help="zero the wheels after S s without a Base Control packet (default 0: no watchdog, "
        "as the real firmware documents none)",
    )
    p.add_argument(
        "--corrupt-every",
        type=int,
        default=0,
        metavar="N",
        help="fault injection: flip a bit in every N-th feedback packet (default 0: never)",
    )
    p.add_argument(
        "--stats", metavar="FILE", help="write the emulator's counts and final pose here on exit"
    )
    a = p.parse_args(argv)

    from adp_service.config import ConfigError, load_config
    from adp_service.runtime import stop_on_signals, write_json_atomic

    cfg = robot = None
    if a.config:
        try:
            cfg = load_config(a.config)
            robot = standin_robot(cfg, a.robot, "kobuki", any_kind=True)
        except ConfigError as e:
            print(f"kobuki-emulator: error: {e}", file=sys.stderr)
            return 2
    params = (
        BaseParams.from_config(robot, cfg.sim) if robot is not None else BaseParams(wheel_max=20.0)
    )
    x0 = tuple(a.x0) if a.x0 else (cfg.x0(robot) if robot is not None else (0.0, 0.0, 0.0))
    emu = KobukiEmulator(
        params, x0, watchdog=a.watchdog or None, corrupt_every=max(0, a.corrupt_every)
    )
    try:
        if a.tcp:
            host, _, port = a.tcp.rpartition(":")
            sport = TcpPort(host, int(port))
            print(f"kobuki-emulator: listening on tcp {a.tcp}", flush=True)
        else:
            sport = PtyPort()
            print(f"kobuki-emulator: pty {sport.path}", flush=True)
    except (OSError, ValueError) as e:
        print(
            f"kobuki-emulator: error: cannot listen on {a.tcp}: "
            f"{getattr(e, 'strerror', None) or e}",
            file=sys.stderr,
        )
        return 2
    stop = stop_on_signals()
    halt = threading.Event()
    threads = [threading.Thread(target=serve, args=(emu, sport, halt), daemon=True, name="serial")]
    session = None
    try:
        if cfg is not None:
            import zenoh

            from adp_service.transport import TransportError, open_session

            from .mocap import truth_capture

            zenoh.init_log_from_env_or("error")
            try:
                session = open_session(cfg, "sim")
            except TransportError as e:
                print(f"kobuki-emulator: error: {e}", file=sys.stderr)
                return 2
            capture, token = truth_capture(session, cfg, robot.id, emu.true_pose, halt)  # noqa: F841 - token kept until close
            threads.append(capture)
        for t in threads:
            t.start()
        while not stop.wait(0.2):
            pass
    finally:
        halt.set()
        for t in threads:
            if t.is_alive():
                t.join(timeout=2.0)
        sport.close()
        if session is not None:
            session.close()
        if a.stats:
            out = emu.summary()
            out["clients"] = getattr(sport, "clients", None)
            out["refused"] = getattr(sport, "refused", None)
            write_json_atomic(a.stats, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
