"""A NatNet server emulator: Motive's streaming as far as rigid bodies go, on UDP.

:class:`NatNetEmulator` listens on a command port and answers the way the
SDK's samples expect Motive to: ``NAT_CONNECT`` with ``NAT_SERVERINFO``
(application name and version, NatNet version, host clock frequency,
data port, multicast flag and group), ``NAT_REQUEST_MODELDEF`` with
``NAT_MODELDEF`` (the rigid bodies' names and streaming IDs),
``NAT_KEEPALIVE`` by keeping the unicast client alive, ``NAT_REQUEST`` with
``NAT_RESPONSE`` 0, anything else with ``NAT_UNRECOGNIZED_REQUEST``.
:meth:`~NatNetEmulator.send_frame` sends a ``NAT_FRAMEOFDATA`` in the
configured NatNet version: in multicast to ``group:data_port`` through the
interface ``host``, in unicast from the command port to every client heard
from in the last ``client_timeout`` seconds (as Motive does; the SDK's
PacketClient reads frames on its command socket in unicast).

Its host clock runs at ``clock_hz`` ticks per second from an arbitrary
origin, like ``QueryPerformanceCounter`` on the Motive PC: a frame's
``CameraMidExposureTimestamp`` is the capture time given to
:meth:`~NatNetEmulator.send_frame` on that clock, ``CameraDataReceivedTimestamp``
1 ms later (or at transmission if sooner), ``TransmitTimestamp`` the moment
it is sent, and ``fTimestamp`` the mid-exposure time in seconds since the
emulator started.

Run as ``python -m sim_robot.natnet_emulator --config F`` it binds
``mocap.server:command_port`` (so the server must be a local address),
streams the config's robots as rigid bodies (``robots.mocap_body``:
digits are the streaming ID, anything else the name) moving on circles,
or with ``--follow PREFIX`` the poses published under ``PREFIX`` (a sim
robot run with another prefix; with frames on in the config, one NatNet frame
per PoseFrame of a simulated fleet), until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import socket
import sys
import threading
import time
from collections.abc import Sequence

from adp_service.mocap import natnet as nn

__all__ = ["NatNetEmulator", "main"]

_APP_VERSION = {
    3: (2, 3, 0, 0),
    4: (3, 1, 0, 0),
}  # the Motive release that streams each NatNet major


class NatNetEmulator:
    """A NatNet server on loopback (or any local address); threads: one command listener.

    Parameters
    ----------
    bodies : sequence of (int, str)
        The rigid bodies' streaming IDs and names, for the model definitions.
    host : str
        Local address to bind the command port on, and the multicast interface.
    command_port : int
        Command port (0: any free port; read :attr:`command_address`).
    data_port : int
        Data port the frames go to in multicast.
    multicast : str or None
        Multicast group, or None for unicast.
    version : (int, int)
        NatNet bitstream version of every packet (3.0 to 4.x).
    clock_hz : int
        Host clock frequency reported in the server info, ticks per second.
    ttl : int
        Multicast time-to-live (1: this LAN).
    client_timeout : float
        Unicast clients not heard from for this long get no more frames, s.
    """

    def __init__(
        self,
        bodies: Sequence[tuple[int, str]],
        *,
        host: str = "127.0.0.1",
        command_port: int = 0,
        data_port: int = 1511,
        multicast: str | None = None,
        version: nn.Version = (4, 1),
        clock_hz: int = 10_000_000,
        ttl: int = 1,
        client_timeout: float = 5.0,
        app: str = "adp-service NatNet emulator",
    ):
        nn.check_version(version)
        self.bodies = [(int(i), str(n)) for i, n in bodies]
        self.host = host
        self.multicast = multicast
        self.data_port = data_port
        self.version = tuple(version)
        self.clock_hz = int(clock_hz)
        self.ttl = ttl
        self.client_timeout = client_timeout
        self.info = nn.ServerInfo(
            app=app,
            app_version=_APP_VERSION.get(version[0], (0, 0, 0, 0)),
            natnet_version=(version[0], version[1], 0, 0),
            clock_hz=self.clock_hz,
            data_port=data_port,
            multicast=multicast is not None,
            multicast_group=multicast or "0.0.0.0",
        )
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
        try:
            self._cmd.bind((host, command_port))
        except OSError as e:
            self._cmd.close()
            raise OSError(
                e.errno,
                f"cannot bind the emulator's command port {host}:{command_port}: {e.strerror}",
            ) from None
        self._cmd.settimeout(0.1)
        self._mc: socket.socket | None = None
        if multicast is not None:
            self._mc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            self._mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(host))
            self._mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, ttl)
            self._mc.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
        self._clients: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unix0 = time.time()
        self._host0 = 1000.0  # host clock reads 1000 s when the emulator starts
        self._frame = 0
        self.stats = {
            "connects": 0,
            "keepalives": 0,
            "modeldef_requests": 0,
            "requests": 0,
            "unrecognized": 0,
            "frames_sent": 0,
            "datagrams_sent": 0,
        }

    @property
    def command_address(self) -> tuple[str, int]:
        return self._cmd.getsockname()

    def start(self) -> NatNetEmulator:
        self._thread = threading.Thread(target=self._serve, name="natnet-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._cmd.close()
        if self._mc is not None:
            self._mc.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    # the host clock ------------------------------------------------------------------------

    def host_seconds(self, unix_time: float) -> float:
        """The emulated host clock (s) at Unix time ``unix_time``."""
        return self._host0 + (unix_time - self._unix0)

    def ticks(self, unix_time: float) -> int:
        """The emulated host clock in ticks at Unix time ``unix_time``."""
        return int(round(self.host_seconds(unix_time) * self.clock_hz))

    # the command channel -------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._cmd.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                mid, _payload = nn.split_packet(data)
            except nn.NatNetError:
                continue
            if mid == nn.NAT_CONNECT:
                self.stats["connects"] += 1
                self._touch(addr)
                self._reply(nn.encode_server_info(self.info), addr)
            elif mid == nn.NAT_KEEPALIVE:
                self.stats["keepalives"] += 1
                self._touch(addr)
            elif mid == nn.NAT_REQUEST_MODELDEF:
                self.stats["modeldef_requests"] += 1
                self._reply(nn.encode_model_defs(self.bodies, self.version), addr)
            elif mid == nn.NAT_REQUEST:
                self.stats["requests"] += 1
                self._reply(nn.encode_packet(nn.NAT_RESPONSE, (0).to_bytes(4, "little")), addr)
            elif mid == nn.NAT_DISCONNECT:
                with self._lock:
                    self._clients.pop(addr, None)
            else:
                self.stats["unrecognized"] += 1
                self._reply(nn.encode_packet(nn.NAT_UNRECOGNIZED_REQUEST), addr)

    def _touch(self, addr) -> None:
        if self.multicast is None:
            with self._lock:
                self._clients[addr] = time.monotonic()

    def _reply(self, data: bytes, addr) -> None:
        try:
            self._cmd.sendto(data, addr)
        except OSError:
            pass

    @property
    def clients(self) -> list[tuple[str, int]]:
        """Unicast clients that still get frames."""
        now = time.monotonic()
        with self._lock:
            return [a for a, t in self._clients.items() if now - t <= self.client_timeout]

    # the data channel ----------------------------------------------------------------------

    def send_raw(self, datagram: bytes) -> int:
        """Send any datagram where frames go (the multicast group, or every unicast client); returns
        the count."""
        n = 0
        try:
            if self._mc is not None:
                self._mc.sendto(datagram, (self.multicast, self.data_port))
                n = 1
            else:
                for a in self.clients:
                    self._cmd.sendto(datagram, a)
                    n += 1
        except OSError:
            pass
        self.stats["datagrams_sent"] += n
        return n

    def send_frame(
        self, bodies: Sequence[nn.RigidBody], capture_time: float | None = None, params: int = 0
    ) -> int:
        """Send one frame of data holding ``bodies``, captured at ``capture_time`` (Unix s, default
        now).

        Returns the number of datagrams sent (0 in unicast with no client yet).
        """
        now = time.time()
        cap = now if capture_time is None else min(capture_time, now)
        mid = self.ticks(cap)
        tx = self.ticks(time.time())
        rcv = min(mid + self.clock_hz // 1000, tx)
        self._frame += 1
        frame = nn.Frame(
            frame=self._frame,
            bodies=tuple(bodies),
            timestamp=self.host_seconds(cap) - self._host0,
            mid_exposure=mid,
            data_received=rcv,
            transmit=tx,
            params=params,
        )
        n = self.send_raw(nn.encode_frame(frame, self.version))
        self.stats["frames_sent"] += 1
        return n


def _parse(argv):
    from ._mocap_feed import add_motion_args

    p = argparse.ArgumentParser(
        prog="natnet-emulator",
        description=(
            "Stand in for an OptiTrack Motive server: answer NatNet connect and model-definition "
            "requests on mocap.server:command_port and stream the config's robots as rigid bodies "
            "(multicast to mocap.multicast:data_port, or unicast when mocap.multicast is empty) "
            "until SIGINT/SIGTERM."
        ),
    )
    add_motion_args(p, "y")
    p.add_argument(
        "--natnet-version",
        default="4.1",
        metavar="M.N",
        help="NatNet version to stream (default 4.1)",
    )
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the emulator from the command line; returns the exit code."""
    args = _parse(argv)
    from adp_service.config import ConfigError, load_config
    from adp_service.mocap.frames import body_quaternion, world_position
    from adp_service.runtime import stop_on_signals
    from adp_service.transport import TransportError, open_session

    from ._mocap_feed import emulator_bodies, follow, follow_frames, run_synthetic

    try:
        try:
            major, minor = (int(x) for x in args.natnet_version.split("."))
            version = (major, minor)
            nn.check_version(version)
        except (ValueError, nn.NatNetError) as e:
            raise ConfigError(f"--natnet-version {args.natnet_version!r}: {e}") from None
        if not 0 < args.rate <= 1000:
            raise ConfigError(f"--rate must be in (0, 1000] Hz, got {args.rate:g}")
        cfg = load_config(args.config)
        m = cfg.mocap
        table = emulator_bodies(cfg.robots)
        ids = {rid: sid for rid, sid, _ in table}
        up = args.up_axis
        stop = stop_on_signals()
        with NatNetEmulator(
            [(sid, name) for _, sid, name in table],
            host=m.server,
            command_port=m.command_port,
            data_port=m.data_port,
            multicast=m.multicast or None,
            version=version,
        ) as emu:

            def body(p) -> nn.RigidBody:
                return nn.RigidBody(
                    ids[p.robot], *world_position(p.x, p.y, up), *body_quaternion(p.theta, up)
                )

            where = f"multicast {m.multicast}:{m.data_port}" if m.multicast else "unicast"
            print(
                f"natnet-emulator: NatNet {version[0]}.{version[1]} "
                f"on udp {m.server}:{emu.command_address[1]} "
                f"({where}), up axis {up}; rigid bodies "
                + ", ".join(f"{name}={sid}" for _, sid, name in table),
                flush=True,
            )
            if args.follow:
                with open_session(cfg, "natnet-emulator") as session:
                    if cfg.use_frames():  # one NatNet frame per PoseFrame, every body in it
                        _sub = follow_frames(
                            session,
                            args.follow,
                            set(ids),
                            lambda ps: emu.send_frame([body(p) for p in ps], ps[0].capture_time),
                        )
                    else:
                        _sub = follow(
                            session,
                            args.follow,
                            set(ids),
                            lambda p: emu.send_frame([body(p)], p.capture_time),
                        )
                    while not stop.wait(0.2):
                        pass
            else:
                run_synthetic(
                    list(ids),
                    args.motion,
                    args.rate,
                    lambda ps: emu.send_frame([body(p) for p in ps], ps[0].capture_time),
                    stop,
                )
        return 0
    except (ConfigError, TransportError, OSError) as e:
        print(f"natnet-emulator: error: {e}", file=sys.stderr, flush=True)
        return 2


if __name__ == "__main__":
    sys.exit(main())
